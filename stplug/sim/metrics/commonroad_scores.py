"""The CommonRoad-style closed-loop metrics LHPF reports (after IR-STP).

DIST  sum of v dt over the ego's trajectory (m)
JERK  mean over steps of j^2 dt, with a = dv/dt, j = da/dt clipped to +-JERK_CLIP
FCT   front collisions (and collisions with stopped tracks), SCT side collisions: each
      obstacle counts once per contact episode; a new contact NEW_EPISODE_STEPS or more
      after the last one counts again. The ego box ignores its rearmost REAR_IGNORED m;
      obstacle boxes are clamped to OBSTACLE_MAX. The ego outline's segment (front
      edge, left or right side) the obstacle overlaps most names the collision; an ego
      at rest (<= STOPPED) is never counted, a stopped obstacle counts as front.
"""

from __future__ import annotations

import numpy as np

from ...conventions import DT
from ..ego import EGO_LENGTH, EGO_WIDTH
from ..geometry import Array, box_corners, boxes_overlap
from ..state import AgentStates, EgoStates, as_agent_states, as_ego_states
from .base import RolloutRecord, register_metric
from .nuplan import ego_boxes

JERK_CLIP = 30.0  # m/s^3
REAR_IGNORED = 0.25  # m
OBSTACLE_MAX = (6.5, 1.8)  # m length, width
NEW_EPISODE_STEPS = 10
STOPPED = 0.1  # m/s
SEGMENT_DEPTH = 0.3  # m: thickness of the ego outline segments used to name a contact


def dist(ego: EgoStates | Array) -> float:
    return float(np.sum(as_ego_states(ego).v[:-1]) * DT)


def jerk_cost(ego: EgoStates | Array) -> float:
    v = as_ego_states(ego).v
    a = np.diff(v) / DT
    j = np.clip(np.diff(a) / DT, -JERK_CLIP, JERK_CLIP)
    return float(np.mean(j**2 * DT)) if len(j) else 0.0


def _segments(centre: Array, heading: float) -> dict[str, Array]:
    """Thin boxes along the ego's front edge and its two sides."""
    fwd = np.array([np.cos(heading), np.sin(heading)])
    left = np.array([-fwd[1], fwd[0]])
    half_l, half_w = EGO_LENGTH / 2, EGO_WIDTH / 2
    front = centre + fwd * (half_l - SEGMENT_DEPTH / 2)
    return {
        "front": box_corners(front[0], front[1], heading, SEGMENT_DEPTH, EGO_WIDTH),
        "left": box_corners(
            *(centre + left * (half_w - SEGMENT_DEPTH / 2)), heading, EGO_LENGTH - 2 * SEGMENT_DEPTH, SEGMENT_DEPTH
        ),
        "right": box_corners(
            *(centre - left * (half_w - SEGMENT_DEPTH / 2)), heading, EGO_LENGTH - 2 * SEGMENT_DEPTH, SEGMENT_DEPTH
        ),
    }


def front_side_collisions(ego: EgoStates | Array, agents: AgentStates | Array, size: Array) -> tuple[int, int]:
    """(FCT, SCT) over a rollout: ego (N,), agents (N, A), size (A, 2)."""
    ego, agents = as_ego_states(ego), as_agent_states(agents)
    centre, _ = ego_boxes(ego)
    heading = ego.heading
    fwd = ego.direction
    trimmed_centre = centre + fwd * (REAR_IGNORED / 2)
    ego_b = box_corners(trimmed_centre[:, 0], trimmed_centre[:, 1], heading, EGO_LENGTH - REAR_IGNORED, EGO_WIDTH)
    length = np.minimum(size[:, 0], OBSTACLE_MAX[0])
    width = np.minimum(size[:, 1], OBSTACLE_MAX[1])
    obs_b = box_corners(agents.x, agents.y, agents.heading, length[None], width[None])
    contact = boxes_overlap(ego_b[:, None], obs_b) & agents.valid  # (N, A)
    fct = sct = 0
    for track in range(contact.shape[1]):
        last = -NEW_EPISODE_STEPS
        for n in np.flatnonzero(contact[:, track]):
            new_episode = n - last >= NEW_EPISODE_STEPS
            last = n
            if not new_episode or ego.v[n] <= STOPPED:
                continue
            if agents.v[n, track] <= STOPPED:
                fct += 1
                continue
            segs = _segments(centre[n], heading[n])
            hit = {name: bool(boxes_overlap(box, obs_b[n, track])) for name, box in segs.items()}
            if hit["front"]:
                fct += 1
            elif hit["left"] or hit["right"]:
                sct += 1
    return fct, sct


def commonroad_metrics(ego: EgoStates | Array, agents: AgentStates | Array, size: Array) -> dict[str, float]:
    """DIST, JERK, FCT and SCT of one rollout."""
    fct, sct = front_side_collisions(ego, agents, size)
    return {"DIST": dist(ego), "JERK": jerk_cost(ego), "FCT": float(fct), "SCT": float(sct)}


def _contacts(record: RolloutRecord) -> tuple[int, int]:
    return front_side_collisions(record.ego, record.agents, record.size)


@register_metric("DIST", "reported")
def dist_metric(record: RolloutRecord) -> float:
    return dist(record.ego)


@register_metric("JERK", "reported")
def jerk_metric(record: RolloutRecord) -> float:
    return jerk_cost(record.ego)


@register_metric("FCT", "reported")
def front_collisions(record: RolloutRecord) -> float:
    return float(record.memo(_contacts)[0])


@register_metric("SCT", "reported")
def side_collisions(record: RolloutRecord) -> float:
    return float(record.memo(_contacts)[1])


GOAL_MARGIN = 0.5  # m the ego's centre may lie outside a goal lanelet's edge


def goal_reached(record: RolloutRecord) -> float | None:
    """1 if the ego's centre is on one of the goal's lanelets at some step inside the goal's time window (every
    step when it has none), else 0; None (left out of the metrics) without a CommonRoad goal with lanelets."""
    goal = record.goal
    if goal is None or not goal.lanelets:
        return None
    steps = np.arange(len(record.ego)) * DT
    window = (
        np.ones(len(steps), bool)
        if goal.time is None
        else (steps >= goal.time[0] - DT / 2) & (steps <= goal.time[1] + DT / 2)
    )
    if not window.any():
        return 0.0
    lanes = record.roadmap.lanes_containing(record.ego.centre[window], margin=GOAL_MARGIN)
    targets = set(goal.lanelets)
    return float(any(targets & set(here) for here in lanes))


register_metric("goal_reached", "reported")(goal_reached)
