"""nuPlan's closed-loop score (CLS) terms, following nuplan-devkit's metric definitions.

score = (at-fault collisions x drivable area x driving direction x making progress)
        x (5 progress + 5 TTC + 4 speed limit + 2 comfort) / 16

Each term is a registered metric of one RolloutRecord (base.py; score.py combines
them); the helpers below take the ego's states EgoStates (N,) and the agents'
AgentStates (N, A) of a rollout at DT (arrays in those layouts are accepted).
Each function documents its rule; where the embedded world simplifies nuPlan,
the docstring says how.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ...conventions import COMFORT_TERMS, DT, NUPLAN_LIMITS, TTC_BOUND
from ...savgol import ACC_ORDER, ACC_WINDOW, JERK_ORDER, JERK_WINDOW, YAW_ACC_ORDER, YAW_ORDER, YAW_WINDOW, savgol
from ..agents import PEDESTRIAN, STATIC
from ..ego import EGO_LENGTH, EGO_WIDTH
from ..geometry import Array, Polyline, box_corners, boxes_overlap, wrap_angle
from ..roadmap import LANE_REACH, PREFERENCE_MARGIN, RoadMap
from ..state import AgentStates, EgoStates, as_agent_states, as_ego_states
from .base import RolloutRecord, register_metric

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
TTC_MIN_SPEED = 5e-3  # m/s
SPEED_TOLERANCE = 2.23  # m/s in the speed-limit score's normaliser
COLLISION_THRESHOLDS = {"vru": 0, "vehicle": 0, "object": 1}
WEIGHTS = {"progress": 5.0, "ttc": 5.0, "speed_limit": 4.0, "comfort": 2.0}

STOPPED_EGO, STOPPED_TRACK, ACTIVE_REAR, ACTIVE_FRONT, ACTIVE_LATERAL = (
    "stopped_ego",
    "stopped_track",
    "active_rear",
    "active_front",
    "active_lateral",
)


@dataclass(frozen=True)
class Collision:
    frame: int
    track: int
    category: str
    at_fault: bool
    kind: int


def ego_boxes(ego: EgoStates | Array) -> tuple[Array, Array]:
    """Box centres (N, 2) and corners (N, 4, 2) of the ego from its states (N,)."""
    ego = as_ego_states(ego)
    centre = ego.centre
    return centre, box_corners(centre[:, 0], centre[:, 1], ego.heading, EGO_LENGTH, EGO_WIDTH)


def agent_boxes(agents: AgentStates | Array, size: Array) -> Array:
    """Corners (N, A, 4, 2) of agents (N, A) with sizes (A, 2) [length, width]."""
    agents = as_agent_states(agents)
    return box_corners(agents.x, agents.y, agents.heading, size[None, :, 0], size[None, :, 1])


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


def collisions(
    ego: EgoStates | Array, agents: AgentStates | Array, kind: Array, size: Array, roadmap: RoadMap
) -> list[Collision]:
    """Each track's first contact with the ego, classified as nuPlan does."""
    ego, agents = as_ego_states(ego), as_agent_states(agents)
    centre, corners = ego_boxes(ego)
    boxes = agent_boxes(agents, size)
    touching = boxes_overlap(corners[:, None], boxes) & agents.valid  # (N, A)
    out = []
    for track in np.flatnonzero(touching.any(axis=0)):
        n = int(np.argmax(touching[:, track]))
        category = classify(ego[n], centre[n], corners[n], agents[n, track], boxes[n, track], int(kind[track]))
        at_fault = category in (STOPPED_TRACK, ACTIVE_FRONT) or (
            category == ACTIVE_LATERAL and not in_single_lane(roadmap, corners[n])
        )
        out.append(Collision(n, int(track), category, at_fault, int(kind[track])))
    return out


def classify(ego: EgoStates, centre: Array, corners: Array, track: AgentStates, track_box: Array, kind: int) -> str:
    """nuPlan's order: stopped ego, stopped track, rear, front, lateral (one frame: records of shape ())."""
    if ego.v <= STOPPED_SPEED:
        return STOPPED_EGO
    if kind == STATIC or track.v <= STOPPED_SPEED:
        return STOPPED_TRACK
    rel = track.xy - centre
    if abs(wrap_angle(np.arctan2(rel[1], rel[0]) - ego.heading)) > REAR_ANGLE:
        return ACTIVE_REAR
    heading = ego.heading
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


def drivable_area(ego: EgoStates | Array, roadmap: RoadMap) -> float:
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


def ego_directions(ego: EgoStates | Array, roadmap: RoadMap, route: Sequence[int] = ()) -> Directions:
    """lane_directions at the ego's box centre of every frame (N,), shared by direction and speed limit."""
    centre, _ = ego_boxes(ego)
    return lane_directions(roadmap, centre, route)


def wrong_way_distance(
    ego: EgoStates | Array, roadmap: RoadMap, route: Sequence[int] = (), directions: Directions | None = None
) -> Array:
    """Per step, the distance (m) driven against the direction of the lane under the ego (N-1,)."""
    centre, _ = ego_boxes(ego)
    heading = (directions or ego_directions(ego, roadmap, route))[0][:-1]
    step = np.diff(centre, axis=0)
    return np.maximum(0.0, -(step * np.stack([np.cos(heading), np.sin(heading)], -1)).sum(-1))


def driving_direction(
    ego: EgoStates | Array, roadmap: RoadMap, route: Sequence[int] = (), directions: Directions | None = None
) -> float:
    """Worst 1 s window of wrong-way distance: < 2 m -> 1, < 6 m -> 0.5, else 0."""
    against = wrong_way_distance(ego, roadmap, route, directions)
    if len(against) == 0:
        return 1.0
    window = min(DIRECTION_WINDOW, len(against))
    worst = float(np.convolve(against, np.ones(window), mode="valid").max())
    return 1.0 if worst < DIRECTION_OK else 0.5 if worst < DIRECTION_BAD else 0.0


def progress_along(baseline: Polyline, ego: EgoStates | Array) -> float:
    """Arc length gained along a baseline between the first and last frame (m)."""
    centre, _ = ego_boxes(as_ego_states(ego)[[0, -1]])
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


def time_to_collision(
    ego: EgoStates | Array,
    agents: AgentStates | Array,
    kind: Array,
    size: Array,
    found: Sequence[Collision],
    roadmap: RoadMap | None = None,
) -> float:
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
    ego, agents = as_ego_states(ego), as_agent_states(agents)
    centre, corners = ego_boxes(ego)
    steps = np.arange(1, int(np.floor(TTC_BOUND / TTC_STEP + 1e-9)) + 1) * TTC_STEP  # only TTC <= bound matters
    heading = ego.heading
    direction = ego.direction
    rel = agents.xy - centre[:, None]
    bearing = np.abs(wrap_angle(np.arctan2(rel[..., 1], rel[..., 0]) - heading[:, None]))  # (N, A)
    # Pairs that can meet within the horizon: not behind, valid, near enough, ego moving.
    reach = (ego.v[:, None] + agents.v) * steps[-1] + EGO_LENGTH + size[None, :, 0]
    candidates = (
        agents.valid
        & (bearing <= REAR_ANGLE)
        & (np.linalg.norm(rel, axis=-1) < reach)
        & (ego.v > TTC_MIN_SPEED)[:, None]
    )
    crossing = np.abs(wrap_angle(agents.heading - heading[:, None])) >= CROSSING_ANGLE
    lateral = candidates & (bearing > AHEAD_ANGLE) & ~crossing
    if roadmap is not None and lateral.any():
        frames = np.flatnonzero(lateral.any(axis=1))
        counts = ego_unconstrained(roadmap, corners[frames])
        candidates[frames[~counts]] &= ~lateral[frames[~counts]]
    n_idx, a_idx = np.nonzero(candidates)
    if len(n_idx) == 0:
        return 1.0
    ego_future = centre[n_idx, None] + (ego.v[n_idx, None] * steps[None])[..., None] * direction[n_idx, None]
    ego_b = box_corners(ego_future[..., 0], ego_future[..., 1], heading[n_idx, None], EGO_LENGTH, EGO_WIDTH)
    track = agents[n_idx, a_idx]  # (P,)
    t_future = track.xy[:, None] + (track.v[:, None] * steps[None])[..., None] * track.direction[:, None]
    t_b = box_corners(
        t_future[..., 0], t_future[..., 1], track.heading[:, None], size[a_idx, 0, None], size[a_idx, 1, None]
    )
    early = boxes_overlap(ego_b, t_b).any(axis=1)
    return float(not early.any())


def speed_limit(
    ego: EgoStates | Array, roadmap: RoadMap, route: Sequence[int] = (), directions: Directions | None = None
) -> float:
    """max(0, 1 - integral(overspeed dt) / (SPEED_TOLERANCE * duration))."""
    ego = as_ego_states(ego)
    _, lanes = directions or ego_directions(ego, roadmap, route)
    limits = np.array([roadmap.speed_limit_at(held) for held in lanes])
    over = float(np.maximum(ego.v - limits, 0.0).sum() * DT)
    duration = max((len(ego) - 1) * DT, DT)
    return max(0.0, 1.0 - over / (SPEED_TOLERANCE * duration))


def comfort_signals(ego: EgoStates | Array) -> dict[str, Array]:
    """nuPlan's Savitzky-Golay-filtered comfort signals from the ego's states (N,)."""
    ego = as_ego_states(ego)
    heading = np.unwrap(ego.heading)
    v = ego.v
    yaw_rate = savgol(heading, YAW_WINDOW, YAW_ORDER, deriv=1, delta=DT)
    yaw_acc = savgol(heading, YAW_WINDOW, YAW_ACC_ORDER, deriv=2, delta=DT)
    lon_acc = savgol(ego.acc, ACC_WINDOW, ACC_ORDER)
    lat_acc = savgol(v * yaw_rate, ACC_WINDOW, ACC_ORDER)
    return {
        "lon_acc": lon_acc,
        "lat_acc": lat_acc,
        "yaw_rate": yaw_rate,
        "yaw_acc": yaw_acc,
        "lon_jerk": savgol(lon_acc, JERK_WINDOW, JERK_ORDER, deriv=1, delta=DT),
        "jerk": savgol(np.hypot(lon_acc, lat_acc), JERK_WINDOW, JERK_ORDER, deriv=1, delta=DT),
    }


def comfort_bounds(ego: EgoStates | Array) -> dict[str, bool]:
    """Per nuPlan comfort bound (stplug.conventions.COMFORT_TERMS), whether the filtered signal keeps it at every
    sample: which of the seven a drive breaks (ego_is_comfortable needs them all)."""
    s, lim = comfort_signals(ego), NUPLAN_LIMITS
    return {
        "lon_acc_max": bool((s["lon_acc"] <= lim.lon_acc_max).all()),
        "lon_acc_min": bool((s["lon_acc"] >= lim.lon_acc_min).all()),
        "lat_acc": bool((np.abs(s["lat_acc"]) <= lim.lat_acc).all()),
        "yaw_acc": bool((np.abs(s["yaw_acc"]) <= lim.yaw_acc).all()),
        "yaw_rate": bool((np.abs(s["yaw_rate"]) <= lim.yaw_rate).all()),
        "lon_jerk": bool((np.abs(s["lon_jerk"]) <= lim.lon_jerk).all()),
        "jerk": bool((np.abs(s["jerk"]) <= lim.jerk).all()),
    }


def comfort(ego: EgoStates | Array) -> float:
    """1 if every filtered signal stays within nuPlan's bound (stplug.conventions) at every sample, else 0."""
    return float(all(comfort_bounds(ego).values()))


# ------------------------------------------------------------ the registered CLS terms
def found_collisions(record: RolloutRecord) -> list[Collision]:
    """The rollout's collisions, classified (memoised per record by the metrics that use them)."""
    return collisions(record.ego, record.agents, record.kind, record.size, record.roadmap)


def _directions_of(record: RolloutRecord) -> Directions:
    return ego_directions(record.ego, record.roadmap, record.route)


def ego_progress(record: RolloutRecord) -> float:
    """Progress (m) along the route's baseline; 0 without a route."""
    return progress_along(record.baseline, record.ego) if record.baseline is not None else 0.0


def _progress_ratio_of(record: RolloutRecord) -> float:
    expert = record.expert_progress if record.baseline is not None else None
    return progress_ratio(record.memo(ego_progress), expert)


@register_metric("no_at_fault_collisions", "multiplier")
def no_at_fault_collisions(record: RolloutRecord) -> float:
    return collision_score(record.memo(found_collisions))


@register_metric("drivable_area_compliance", "multiplier")
def drivable_area_compliance(record: RolloutRecord) -> float:
    return drivable_area(record.ego, record.roadmap)


@register_metric("driving_direction_compliance", "multiplier")
def driving_direction_compliance(record: RolloutRecord) -> float:
    return driving_direction(record.ego, record.roadmap, record.route, record.memo(_directions_of))


@register_metric("ego_is_making_progress", "multiplier")
def ego_is_making_progress(record: RolloutRecord) -> float:
    return float(record.memo(_progress_ratio_of) >= MIN_PROGRESS_RATIO)


@register_metric("ego_progress_along_expert_route", "weighted", WEIGHTS["progress"])
def ego_progress_along_expert_route(record: RolloutRecord) -> float:
    return record.memo(_progress_ratio_of)


@register_metric("time_to_collision_within_bound", "weighted", WEIGHTS["ttc"])
def time_to_collision_within_bound(record: RolloutRecord) -> float:
    return time_to_collision(
        record.ego, record.agents, record.kind, record.size, record.memo(found_collisions), record.roadmap
    )


@register_metric("speed_limit_compliance", "weighted", WEIGHTS["speed_limit"])
def speed_limit_compliance(record: RolloutRecord) -> float:
    return speed_limit(record.ego, record.roadmap, record.route, record.memo(_directions_of))


@register_metric("ego_is_comfortable", "weighted", WEIGHTS["comfort"])
def ego_is_comfortable(record: RolloutRecord) -> float:
    return float(all(record.memo(_bounds_of).values()))


def _bounds_of(record: RolloutRecord) -> dict[str, bool]:
    return comfort_bounds(record.ego)


def _comfort_bound_metric(term: str) -> None:
    """Register ``comfortable_<term>``: 1 where the drive keeps that one comfort bound (reported, not scored)."""
    register_metric(f"{COMFORT_BOUND_PREFIX}{term}", "reported")(lambda record: float(record.memo(_bounds_of)[term]))


COMFORT_BOUND_PREFIX = "comfortable_"
for _term in COMFORT_TERMS:
    _comfort_bound_metric(_term)


@register_metric("ego_progress_m", "reported")
def ego_progress_m(record: RolloutRecord) -> float:
    return record.memo(ego_progress)


__all__ = [
    "ACTIVE_FRONT",
    "ACTIVE_LATERAL",
    "ACTIVE_REAR",
    "Collision",
    "STOPPED_EGO",
    "STOPPED_TRACK",
    "COMFORT_BOUND_PREFIX",
    "classify",
    "collision_score",
    "collisions",
    "comfort",
    "comfort_bounds",
    "comfort_signals",
    "driving_direction",
    "drivable_area",
    "progress_ratio",
    "speed_limit",
    "time_to_collision",
]
