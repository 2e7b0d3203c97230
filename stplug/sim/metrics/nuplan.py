"""nuPlan's closed-loop score (CLS) per scenario, following ../shared/reference/nuplan-metrics.md.

score = (at-fault collisions x drivable area x driving direction x making progress)
        x (5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16

Inputs are the ego's rear-axle states (N, 6) and the agents' box states
(N, A, 5) of a rollout, at DT. Each function documents its rule; where the
embedded world simplifies nuPlan, the docstring says how.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from ..agents import PEDESTRIAN, STATIC
from ..ego import EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER
from ..geometry import Array, Polyline, box_corners, boxes_overlap, wrap_angle
from ..roadmap import LANE_REACH, PREFERENCE_MARGIN, RoadMap
from ...savgol import (ACC_ORDER, ACC_WINDOW, JERK_ORDER, JERK_WINDOW, YAW_ACC_ORDER, YAW_ORDER, YAW_WINDOW,
                        savgol)

DT = 0.1  # s
STOPPED_SPEED = 0.05  # m/s
REAR_ANGLE = np.deg2rad(150.0)  # a track beyond this angle from the ego's heading is behind
AHEAD_ANGLE = np.deg2rad(30.0)  # TTC: a track within this angle of the ego's heading is ahead
CROSSING_ANGLE = np.deg2rad(30.0)  # TTC: a track heading this far from the ego's crosses its path
FRONT_EDGE_DEPTH = 0.2  # m: the strip at the ego's front counted as its front bumper
DRIVABLE_TOLERANCE = 0.3  # m a corner may stray outside the drivable area
DIRECTION_WINDOW = 10  # steps (1 s)
DIRECTION_OK, DIRECTION_BAD = 2.0, 6.0  # m of wrong-way driving per window
PROGRESS_TAU = 2.0  # m
MIN_PROGRESS_RATIO = 0.2
TTC_HORIZON = 3.0  # s
TTC_STEP = 0.1  # s
TTC_BOUND = 0.95  # s
TTC_MIN_SPEED = 5e-3  # m/s
SPEED_TOLERANCE = 2.23  # m/s in the speed-limit score's normaliser
COLLISION_THRESHOLDS = {"vru": 0, "vehicle": 0, "object": 1}
WEIGHTS = {"progress": 5.0, "ttc": 5.0, "speed_limit": 4.0, "comfort": 2.0}

LIMITS = {  # ego_is_comfortable bounds
    "lon_acc_min": -4.05, "lon_acc_max": 2.40, "lat_acc": 4.89, "yaw_acc": 1.93, "yaw_rate": 0.95,
    "lon_jerk": 4.13, "jerk": 8.37,
}

STOPPED_EGO, STOPPED_TRACK, ACTIVE_REAR, ACTIVE_FRONT, ACTIVE_LATERAL = (
    "stopped_ego", "stopped_track", "active_rear", "active_front", "active_lateral")


@dataclass(frozen=True)
class Collision:
    frame: int
    track: int
    category: str
    at_fault: bool
    kind: int


@dataclass
class ScenarioScore:
    metrics: dict[str, float] = field(default_factory=dict)
    collisions: list[Collision] = field(default_factory=list)

    @property
    def score(self) -> float:
        return self.metrics["score"]


def ego_boxes(ego: Array) -> tuple[Array, Array]:
    """Box centres (N, 2) and corners (N, 4, 2) of the ego from rear-axle states (N, >=3)."""
    heading = ego[:, 2]
    centre = ego[:, :2] + REAR_AXLE_TO_CENTER * np.stack([np.cos(heading), np.sin(heading)], -1)
    return centre, box_corners(centre[:, 0], centre[:, 1], heading, EGO_LENGTH, EGO_WIDTH)


def agent_boxes(agents: Array, size: Array) -> Array:
    """Corners (N, A, 4, 2) of agents (N, A, 5) with sizes (A, 2)."""
    return box_corners(agents[..., 0], agents[..., 1], agents[..., 2], size[None, :, 0], size[None, :, 1])


def in_single_lane(roadmap: RoadMap, corners: Array) -> bool:
    """True if one lane, or a lane and its successors/predecessors, holds all four corners."""
    return _one_lane_holds(roadmap, [set(ids) for ids in roadmap.lanes_containing(corners)])


def _one_lane_holds(roadmap: RoadMap, holders: Sequence[set[int]]) -> bool:
    """in_single_lane from the lanes holding each corner."""
    if any(not h for h in holders):
        return False
    for lane in set.union(*holders):
        connected = {lane, *roadmap.lanes[lane].successors, *roadmap.lanes[lane].predecessors}
        if all(h & connected for h in holders):
            return True
    return False


def collisions(ego: Array, agents: Array, kind: Array, size: Array, roadmap: RoadMap) -> list[Collision]:
    """Each track's first contact with the ego, classified as nuPlan does."""
    centre, corners = ego_boxes(ego)
    boxes = agent_boxes(agents, size)
    valid = agents[..., 4] > 0.5
    touching = boxes_overlap(corners[:, None], boxes) & valid  # (N, A)
    out = []
    for track in np.flatnonzero(touching.any(axis=0)):
        n = int(np.argmax(touching[:, track]))
        category = classify(ego[n], centre[n], corners[n], agents[n, track], boxes[n, track], int(kind[track]))
        at_fault = category in (STOPPED_TRACK, ACTIVE_FRONT) or (
            category == ACTIVE_LATERAL and not in_single_lane(roadmap, corners[n]))
        out.append(Collision(n, int(track), category, at_fault, int(kind[track])))
    return out


def classify(ego: Array, centre: Array, corners: Array, track: Array, track_box: Array, kind: int) -> str:
    """nuPlan's order: stopped ego, stopped track, rear, front, lateral."""
    if ego[3] <= STOPPED_SPEED:
        return STOPPED_EGO
    if kind == STATIC or track[3] <= STOPPED_SPEED:
        return STOPPED_TRACK
    rel = track[:2] - centre
    if abs(wrap_angle(np.arctan2(rel[1], rel[0]) - ego[2])) > REAR_ANGLE:
        return ACTIVE_REAR
    heading = ego[2]
    front_centre = centre + (EGO_LENGTH / 2 - FRONT_EDGE_DEPTH / 2) * np.array([np.cos(heading), np.sin(heading)])
    bumper = box_corners(front_centre[0], front_centre[1], heading, FRONT_EDGE_DEPTH, EGO_WIDTH)
    if bool(boxes_overlap(bumper, track_box)):
        return ACTIVE_FRONT
    return ACTIVE_LATERAL


def collision_score(found: Sequence[Collision]) -> float:
    """Product over categories of max(0, 1 - n / (threshold + 1)) over at-fault collisions."""
    groups = {"vru": 0, "vehicle": 0, "object": 0}
    for c in found:
        if c.at_fault:
            groups["vru" if c.kind == PEDESTRIAN else "object" if c.kind == STATIC else "vehicle"] += 1
    score = 1.0
    for group, n in groups.items():
        score *= max(0.0, 1.0 - n / (COLLISION_THRESHOLDS[group] + 1))
    return score


def drivable_area(ego: Array, roadmap: RoadMap) -> float:
    """0 if any corner is ever more than DRIVABLE_TOLERANCE outside the drivable area, else 1."""
    _, corners = ego_boxes(ego)
    return float(roadmap.outside_distance(corners.reshape(-1, 2)).max() <= DRIVABLE_TOLERANCE)


def lane_directions(roadmap: RoadMap, xy: Array, route: Sequence[int] = ()) -> tuple[Array, list[list[int]]]:
    """For points (N, 2): the heading of the nearest lane (route lanes preferred) and the lanes holding each."""
    s, d, ids = roadmap.lane_offsets(xy, LANE_REACH)
    lengths = np.array([roadmap.lanes[i].centerline.length for i in ids])
    widths = np.array([roadmap.lanes[i].width for i in ids])
    cost = np.abs(d) + np.maximum(np.maximum(-s, s - lengths), 0.0)
    if route:
        cost = cost + PREFERENCE_MARGIN * ~np.isin(ids, list(route))[None]
    nearest = cost.argmin(axis=1)
    heading = np.empty(len(nearest))
    for j in np.unique(nearest):  # one interpolation per lane
        rows = np.flatnonzero(nearest == j)
        heading[rows] = roadmap.lanes[ids[j]].centerline.interpolate(np.clip(s[rows, j], 0, lengths[j]))[1]
    inside = (np.abs(d) <= widths / 2) & (s >= 0) & (s <= lengths)
    return heading, [list(ids[row]) or [int(ids[j])] for row, j in zip(inside, nearest)]


Directions = tuple[Array, list[list[int]]]  # lane_directions of the ego's box centres at every frame


def ego_directions(ego: Array, roadmap: RoadMap, route: Sequence[int] = ()) -> Directions:
    """lane_directions at the ego's box centre of every frame (N,), shared by direction and speed limit."""
    centre, _ = ego_boxes(ego)
    return lane_directions(roadmap, centre, route)


def wrong_way_distance(ego: Array, roadmap: RoadMap, route: Sequence[int] = (),
                       directions: Directions | None = None) -> Array:
    """Per step, the distance (m) driven against the direction of the lane under the ego (N-1,)."""
    centre, _ = ego_boxes(ego)
    heading = (directions or ego_directions(ego, roadmap, route))[0][:-1]
    step = np.diff(centre, axis=0)
    return np.maximum(0.0, -(step * np.stack([np.cos(heading), np.sin(heading)], -1)).sum(-1))


def driving_direction(ego: Array, roadmap: RoadMap, route: Sequence[int] = (),
                      directions: Directions | None = None) -> float:
    """Worst 1 s window of wrong-way distance: < 2 m -> 1, < 6 m -> 0.5, else 0."""
    against = wrong_way_distance(ego, roadmap, route, directions)
    if len(against) == 0:
        return 1.0
    window = min(DIRECTION_WINDOW, len(against))
    worst = float(np.convolve(against, np.ones(window), mode="valid").max())
    return 1.0 if worst < DIRECTION_OK else 0.5 if worst < DIRECTION_BAD else 0.0


def progress_along(baseline: Polyline, ego: Array) -> float:
    """Arc length gained along a baseline between the first and last frame (m)."""
    centre, _ = ego_boxes(ego[[0, -1]])
    s, _ = baseline.project(centre)
    return float(s[1] - s[0])


def progress_ratio(ego_progress: float, expert_progress: float | None) -> float:
    """min(1, max(ego, tau) / max(expert, tau)); 0 if the ego went back more than tau; 1 without a route."""
    if expert_progress is None:
        return 1.0
    if ego_progress < -PROGRESS_TAU:
        return 0.0
    return min(1.0, max(ego_progress, PROGRESS_TAU) / max(expert_progress, PROGRESS_TAU))


def ego_unconstrained(roadmap: RoadMap, corners: Array) -> Array:
    """nuPlan's condition for counting lateral tracks in TTC, per frame of corners (F, 4, 2): the ego
    across lanes, off-road, or in an intersection (F,) bool."""
    held = roadmap.lanes_containing(corners.reshape(-1, 2))
    out = np.empty(len(corners), dtype=bool)
    for f in range(len(corners)):
        holders = [set(ids) for ids in held[4 * f : 4 * f + 4]]
        connector = any(roadmap.lanes[i].is_connector for h in holders for i in h)
        out[f] = connector or not _one_lane_holds(roadmap, holders)
    return out


def time_to_collision(ego: Array, agents: Array, kind: Array, size: Array, found: Sequence[Collision],
                      roadmap: RoadMap | None = None) -> float:
    """1 if the TTC exceeds TTC_BOUND at every frame, else 0.

    Ego and tracks are projected at constant velocity and heading in TTC_STEP steps to
    TTC_HORIZON. Tracks considered, as nuPlan does: ahead of the ego (bearing within
    AHEAD_ANGLE of its heading) or crossing its path (heading apart by CROSSING_ANGLE or
    more), and the other not-behind (lateral) ones only at frames where the ego is across
    lanes, off-road or in an intersection (with no ``roadmap``, always). Frames of at-fault
    collisions count as TTC 0; frames with the ego at rest are skipped.
    """
    if any(c.at_fault for c in found):
        return 0.0
    centre, corners = ego_boxes(ego)
    steps = np.arange(1, int(np.floor(TTC_BOUND / TTC_STEP + 1e-9)) + 1) * TTC_STEP  # only TTC <= bound matters
    heading = ego[:, 2]
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)
    rel = agents[..., :2] - centre[:, None]
    bearing = np.abs(wrap_angle(np.arctan2(rel[..., 1], rel[..., 0]) - heading[:, None]))  # (N, A)
    # Pairs that can meet within the horizon: not behind, valid, near enough, ego moving.
    reach = (ego[:, 3, None] + agents[..., 3]) * steps[-1] + EGO_LENGTH + size[None, :, 0]
    candidates = ((agents[..., 4] > 0.5) & (bearing <= REAR_ANGLE) & (np.linalg.norm(rel, axis=-1) < reach)
                  & (ego[:, 3] > TTC_MIN_SPEED)[:, None])
    crossing = np.abs(wrap_angle(agents[..., 2] - heading[:, None])) >= CROSSING_ANGLE
    lateral = candidates & (bearing > AHEAD_ANGLE) & ~crossing
    if roadmap is not None and lateral.any():
        frames = np.flatnonzero(lateral.any(axis=1))
        counts = ego_unconstrained(roadmap, corners[frames])
        candidates[frames[~counts]] &= ~lateral[frames[~counts]]
    n_idx, a_idx = np.nonzero(candidates)
    if len(n_idx) == 0:
        return 1.0
    ego_future = centre[n_idx, None] + (ego[n_idx, 3, None] * steps[None])[..., None] * direction[n_idx, None]
    ego_b = box_corners(ego_future[..., 0], ego_future[..., 1], heading[n_idx, None], EGO_LENGTH, EGO_WIDTH)
    track = agents[n_idx, a_idx]  # (P, 5)
    t_dir = np.stack([np.cos(track[:, 2]), np.sin(track[:, 2])], -1)
    t_future = track[:, None, :2] + (track[:, 3, None] * steps[None])[..., None] * t_dir[:, None]
    t_b = box_corners(t_future[..., 0], t_future[..., 1], track[:, 2, None], size[a_idx, 0, None], size[a_idx, 1, None])
    early = boxes_overlap(ego_b, t_b).any(axis=1)
    return float(not early.any())


def speed_limit(ego: Array, roadmap: RoadMap, route: Sequence[int] = (), directions: Directions | None = None) -> float:
    """max(0, 1 - integral(overspeed dt) / (SPEED_TOLERANCE * duration))."""
    _, lanes = directions or ego_directions(ego, roadmap, route)
    limits = np.array([roadmap.speed_limit_at(held) for held in lanes])
    over = float(np.maximum(ego[:, 3] - limits, 0.0).sum() * DT)
    duration = max((len(ego) - 1) * DT, DT)
    return max(0.0, 1.0 - over / (SPEED_TOLERANCE * duration))


def comfort_signals(ego: Array) -> dict[str, Array]:
    """nuPlan's Savitzky-Golay-filtered comfort signals from rear-axle states (N, 6)."""
    heading = np.unwrap(ego[:, 2])
    v = ego[:, 3]
    yaw_rate = savgol(heading, YAW_WINDOW, YAW_ORDER, deriv=1, delta=DT)
    yaw_acc = savgol(heading, YAW_WINDOW, YAW_ACC_ORDER, deriv=2, delta=DT)
    lon_acc = savgol(ego[:, 4], ACC_WINDOW, ACC_ORDER)
    lat_acc = savgol(v * yaw_rate, ACC_WINDOW, ACC_ORDER)
    return {
        "lon_acc": lon_acc, "lat_acc": lat_acc, "yaw_rate": yaw_rate, "yaw_acc": yaw_acc,
        "lon_jerk": savgol(lon_acc, JERK_WINDOW, JERK_ORDER, deriv=1, delta=DT),
        "jerk": savgol(np.hypot(lon_acc, lat_acc), JERK_WINDOW, JERK_ORDER, deriv=1, delta=DT),
    }


def comfort(ego: Array) -> float:
    """1 if every filtered signal stays within its bound at every sample, else 0."""
    s = comfort_signals(ego)
    ok = (
        (s["lon_acc"] >= LIMITS["lon_acc_min"]).all() and (s["lon_acc"] <= LIMITS["lon_acc_max"]).all()
        and (np.abs(s["lat_acc"]) <= LIMITS["lat_acc"]).all() and (np.abs(s["yaw_acc"]) <= LIMITS["yaw_acc"]).all()
        and (np.abs(s["yaw_rate"]) <= LIMITS["yaw_rate"]).all()
        and (np.abs(s["lon_jerk"]) <= LIMITS["lon_jerk"]).all() and (np.abs(s["jerk"]) <= LIMITS["jerk"]).all()
    )
    return float(ok)


def closed_loop_score(
    ego: Array, agents: Array, kind: Array, size: Array, roadmap: RoadMap, route: Sequence[int],
    baseline: Polyline | None, expert_progress: float | None,
) -> ScenarioScore:
    """Every metric and the per-scenario CLS (in [0, 1])."""
    found = collisions(ego, agents, kind, size, roadmap)
    ego_progress = progress_along(baseline, ego) if baseline is not None else 0.0
    ratio = progress_ratio(ego_progress, expert_progress if baseline is not None else None)
    directions = ego_directions(ego, roadmap, route)
    m = {
        "no_at_fault_collisions": collision_score(found),
        "drivable_area_compliance": drivable_area(ego, roadmap),
        "driving_direction_compliance": driving_direction(ego, roadmap, route, directions),
        "ego_is_making_progress": float(ratio >= MIN_PROGRESS_RATIO),
        "ego_progress_along_expert_route": ratio,
        "time_to_collision_within_bound": time_to_collision(ego, agents, kind, size, found, roadmap),
        "speed_limit_compliance": speed_limit(ego, roadmap, route, directions),
        "ego_is_comfortable": comfort(ego),
    }
    multiplier = (m["no_at_fault_collisions"] * m["drivable_area_compliance"]
                  * m["driving_direction_compliance"] * m["ego_is_making_progress"])
    weighted = (WEIGHTS["progress"] * m["ego_progress_along_expert_route"]
                + WEIGHTS["ttc"] * m["time_to_collision_within_bound"]
                + WEIGHTS["speed_limit"] * m["speed_limit_compliance"]
                + WEIGHTS["comfort"] * m["ego_is_comfortable"]) / sum(WEIGHTS.values())
    m["score"] = multiplier * weighted
    m["ego_progress_m"] = ego_progress
    return ScenarioScore(m, found)


__all__ = [
    "ACTIVE_FRONT", "ACTIVE_LATERAL", "ACTIVE_REAR", "Collision", "STOPPED_EGO", "STOPPED_TRACK", "ScenarioScore",
    "classify", "closed_loop_score", "collision_score", "collisions", "comfort", "comfort_signals",
    "driving_direction", "drivable_area", "progress_ratio", "speed_limit", "time_to_collision",
]
