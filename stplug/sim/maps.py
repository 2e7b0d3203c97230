"""Procedural maps: multi-lane roads (straight or curved), 4-way intersections, on-ramps.

Every builder returns a validated RoadMap. Lane ids are stable functions of
the builder's arguments, so scenarios can name them.
"""

from __future__ import annotations

import numpy as np

from .geometry import Array
from .roadmap import Crosswalk, Lane, RoadMap, StopLine

LANE_WIDTH = 3.5  # m
CROSSWALK_DEPTH = 4.0  # m
URBAN_LIMIT = 13.4  # m/s (30 mph)
CORNER_FLARE = 3.0  # m the drivable square of an intersection reaches past its lanes' ends


def _offset(points: Array, d: float) -> Array:
    """A polyline shifted sideways by d (left +)."""
    grad = np.gradient(points, axis=0)
    heading = np.arctan2(grad[:, 1], grad[:, 0])
    return points + d * np.stack([-np.sin(heading), np.cos(heading)], -1)


def _link_neighbours(lanes: list[Lane]) -> None:
    """Lanes given left to right become each other's neighbours."""
    for left, right in zip(lanes, lanes[1:]):
        left.right, right.left = right.id, left.id


def multilane_road(reference: Array, n_lanes: int, speed_limit: float, name: str, width: float = LANE_WIDTH) -> RoadMap:
    """Parallel lanes along a reference polyline (the leftmost lane's centre), ids 0..n-1 left to right."""
    lanes = [Lane.from_points(i, _offset(reference, -i * width), width, speed_limit) for i in range(n_lanes)]
    _link_neighbours(lanes)
    return RoadMap({lane.id: lane for lane in lanes}, name=name).validate()


def straight_road(length: float = 300.0, n_lanes: int = 3, speed_limit: float = URBAN_LIMIT) -> RoadMap:
    xs = np.linspace(0.0, length, int(length) + 1)
    return multilane_road(np.stack([xs, np.zeros_like(xs)], -1), n_lanes, speed_limit, "straight")


def curved_road(
    radius: float = 60.0,
    angle: float = np.pi,
    n_lanes: int = 2,
    speed_limit: float = URBAN_LIMIT,
    lead_in: float = 40.0,
) -> RoadMap:
    """A straight lead-in, then a left-hand arc of ``radius`` (m) over ``angle`` (rad), then a straight."""
    lead = np.stack([np.linspace(-lead_in, 0, int(lead_in) + 1), np.full(int(lead_in) + 1, 0.0)], -1)
    theta = np.linspace(0, angle, max(int(radius * angle), 8))
    arc = np.stack([radius * np.sin(theta), radius * (1 - np.cos(theta))], -1)
    end = arc[-1] + np.outer(np.linspace(0, lead_in, int(lead_in) + 1)[1:], [np.cos(angle), np.sin(angle)])
    return multilane_road(np.concatenate([lead, arc[1:], end]), n_lanes, speed_limit, "curved")


def intersection(
    arm: float = 250.0,
    half: float = 2 * LANE_WIDTH,
    speed_limit: float = URBAN_LIMIT,
    crosswalks: bool = True,
    left_turns_yield: bool = False,
) -> RoadMap:
    """A 4-way intersection of two-lane roads (one lane each way) around a square of side 2*half.

    Arms k = 0..3 point east, north, west, south. Ids: incoming lane of arm k = 10 + k,
    outgoing = 20 + k; connector from arm i to arm j = 100 + 10 i + j (straight, left, right).
    With ``left_turns_yield`` each left turn gives way to the oncoming approach (``Lane.yield_to``):
    an unprotected left turn.
    """
    lanes: dict[int, Lane] = {}
    stop_lines, walks = [], []
    directions = [np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), np.array([0.0, -1.0])]
    lateral = LANE_WIDTH / 2
    for k, out in enumerate(directions):
        left_of_out = np.array([-out[1], out[0]])
        # Outgoing lane drives away from the centre on the right of the arm's axis.
        start_out = out * half - left_of_out * lateral
        lanes[20 + k] = Lane.from_points(20 + k, np.stack([start_out, start_out + out * arm]), LANE_WIDTH, speed_limit)
        # Incoming lane drives towards the centre on the other side.
        end_in = out * half + left_of_out * lateral
        lanes[10 + k] = Lane.from_points(10 + k, np.stack([end_in + out * arm, end_in]), LANE_WIDTH, speed_limit)
        stop_lines.append(StopLine(10 + k, lanes[10 + k].centerline.length - 1.0))
        if crosswalks:
            across = left_of_out * (half + 1.0)
            near, far = out * (half + 0.5), out * (half + 0.5 + CROSSWALK_DEPTH)
            walks.append(Crosswalk(np.stack([near - across, near + across, far + across, far - across])))
    for i in range(4):
        entry = lanes[10 + i].centerline.points[-1]
        entry_heading = -directions[i]
        for turn, j in (("straight", (i + 2) % 4), ("left", (i + 3) % 4), ("right", (i + 1) % 4)):
            exit_ = lanes[20 + j].centerline.points[0]
            exit_heading = directions[j]
            # A cubic Bezier that leaves along the entry heading and arrives along the exit heading.
            reach = np.linalg.norm(exit_ - entry) * 0.5
            control = np.stack([entry, entry + entry_heading * reach, exit_ - exit_heading * reach, exit_])
            t = np.linspace(0, 1, 40)[:, None]
            curve = (
                (1 - t) ** 3 * control[0]
                + 3 * (1 - t) ** 2 * t * control[1]
                + 3 * (1 - t) * t**2 * control[2]
                + t**3 * control[3]
            )
            cid = 100 + 10 * i + j
            lanes[cid] = Lane.from_points(cid, curve, LANE_WIDTH, speed_limit, is_connector=True)
            if left_turns_yield and turn == "left":
                lanes[cid].yield_to = (10 + (i + 2) % 4,)  # the oncoming approach
            lanes[10 + i].successors.append(cid)
            lanes[cid].successors.append(20 + j)
    flare = half + CORNER_FLARE  # kerbs are rounded: a little more than the lanes is drivable
    square = np.array([[-flare, -flare], [flare, -flare], [flare, flare], [-flare, flare]])
    return RoadMap(lanes, walks, stop_lines, [square], name="intersection").validate()


def on_ramp(
    length: float = 500.0, merge_at: float = 120.0, ramp_length: float = 80.0, speed_limit: float = 22.0
) -> RoadMap:
    """A two-lane road (ids 0 left, 1 right until the merge, 2 right after) and a ramp 3 joining lane 2."""
    xs_before = np.linspace(0, merge_at, int(merge_at) + 1)
    xs_after = np.linspace(merge_at, length, int(length - merge_at) + 1)
    xs_all = np.linspace(0, length, int(length) + 1)
    lanes = {
        0: Lane.from_points(0, np.stack([xs_all, np.zeros_like(xs_all)], -1), LANE_WIDTH, speed_limit),
        1: Lane.from_points(
            1, np.stack([xs_before, np.full_like(xs_before, -LANE_WIDTH)], -1), LANE_WIDTH, speed_limit
        ),
        2: Lane.from_points(2, np.stack([xs_after, np.full_like(xs_after, -LANE_WIDTH)], -1), LANE_WIDTH, speed_limit),
    }
    t = np.linspace(0, 1, int(ramp_length) + 1)
    ramp_x = merge_at - ramp_length + ramp_length * t
    ramp_y = -LANE_WIDTH - 3 * LANE_WIDTH * (1 - t) ** 2  # joins lane 2 tangentially
    lanes[3] = Lane.from_points(3, np.stack([ramp_x, ramp_y], -1), LANE_WIDTH, speed_limit * 0.7, is_connector=True)
    lanes[0].right, lanes[1].left, lanes[2].left = 1, 0, 0
    lanes[1].successors.append(2)
    lanes[3].successors.append(2)
    return RoadMap(lanes, name="on_ramp").validate()


def exit_ramp(
    length: float = 500.0, exit_at: float = 220.0, ramp_length: float = 100.0, speed_limit: float = URBAN_LIMIT
) -> RoadMap:
    """A two-lane road whose right lane leaves as an exit: ids 0 (left, through, ``length`` m) and 1 (right, ending
    at ``exit_at`` m), and the exit ramp 3 that continues lane 1, curving off to the right over ``ramp_length`` m
    (one lane width to the side in its first half, then straight on, away from the road)."""
    xs_all = np.linspace(0, length, int(length) + 1)
    xs_before = np.linspace(0, exit_at, int(exit_at) + 1)
    lanes = {
        0: Lane.from_points(0, np.stack([xs_all, np.zeros_like(xs_all)], -1), LANE_WIDTH, speed_limit),
        1: Lane.from_points(
            1, np.stack([xs_before, np.full_like(xs_before, -LANE_WIDTH)], -1), LANE_WIDTH, speed_limit
        ),
    }
    t = np.linspace(0, 1, int(ramp_length) + 1)
    ramp_x = exit_at + ramp_length * t
    ramp_y = -LANE_WIDTH - 2 * LANE_WIDTH * t**2  # leaves lane 1 tangentially
    lanes[3] = Lane.from_points(3, np.stack([ramp_x, ramp_y], -1), LANE_WIDTH, speed_limit)
    lanes[0].right, lanes[1].left = 1, 0
    lanes[1].successors.append(3)
    return RoadMap(lanes, name="exit_ramp").validate()
