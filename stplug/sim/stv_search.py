"""CA and N-CA: the CommonRoad baselines of LHPF's table, an s-t-v graph search along the route.

The ego's path is its route lane sequence (from the lane it is on); the search runs over
LAYERS time layers of LAYER_DT seconds. A node is a speed bin at a layer, holding the best
arc length reached there; an edge applies one of ACCELERATIONS for a layer (speed kept in
[0, the lane's limit]), costs its squared acceleration and squared change of acceleration,
and the plan with the largest progress minus those costs wins. CA ("collision-aware") rejects
every edge whose ego footprint along the path comes within SAFETY_GAP m of an agent's predicted
footprint (agents predicted at constant velocity, those within the path's corridor counted);
N-CA searches the same graph ignoring the predictions. The lateral offset from the path at the
start decays to zero over LATERAL_DECAY s, so that a plan starts where the ego is.

Plans are PLAN_STEPS points at 0.1 s in the ego frame, like every stplug.sim planner.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..conventions import DT
from .ego import EGO_LENGTH, PLAN_STEPS
from .expert import lane_sequence
from .geometry import Array, Polyline, to_frame
from .observation import Observation
from .state import rear_axle_to_centre

LAYER_DT = 0.5  # s per search layer
LAYERS = int(PLAN_STEPS * DT / LAYER_DT)  # 16 layers: the 8 s horizon
ACCELERATIONS = np.array([-6.0, -4.0, -2.0, -1.0, 0.0, 1.0, 2.0])  # m/s^2
SPEED_BIN = 0.5  # m/s
ACCELERATION_WEIGHT = 0.5  # progress metres one (m/s^2)^2 of acceleration costs, per layer
JERK_WEIGHT = 0.5  # the same for a change of acceleration between layers
SAFETY_GAP = 2.0  # m kept to a predicted agent along the path (CA)
CORRIDOR = 2.5  # m either side of the path within which an agent blocks it
LATERAL_DECAY = 2.0  # s
PATH_LENGTH = 250.0  # m of route ahead the search may use
FALLBACK_LIMIT = 13.9  # m/s when the lane has no finite speed limit


def _path(obs: Observation) -> tuple[Polyline, float]:
    """The route's lanes from the ego's lane as one polyline, and the speed limit on it (m/s)."""
    roadmap = obs.roadmap
    centre = obs.ego_now.centre
    lane = roadmap.nearest_lane(centre, float(obs.ego_now.heading), prefer=obs.route)
    lanes = lane_sequence(roadmap, lane, obs.route, PATH_LENGTH)
    limit = min(roadmap.lanes[i].speed_limit for i in lanes)
    points = roadmap.extended_path(lanes, PATH_LENGTH)
    return Polyline(points), float(limit) if np.isfinite(limit) else FALLBACK_LIMIT


def _blocked(obs: Observation, path: Polyline, times: Array, s_ego: float) -> list[Array]:
    """Per time (L,), the [lo, hi] arc-length intervals (K, 2) that predicted agents ahead of the ego occupy on
    the path (agents whose centre is behind the ego's rear axle now never block: they follow it)."""
    now = obs.agents_now
    valid = now.valid > 0
    if valid.any():
        s_now, _ = path.project(now.xy[valid])
        valid[np.flatnonzero(valid)[s_now <= s_ego]] = False
    if not valid.any():
        return [np.zeros((0, 2)) for _ in times]
    xy, heading, v = now.xy[valid], now.heading[valid], now.v[valid]
    length = obs.size[valid, 0]
    width = obs.size[valid, 1]
    out = []
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)
    for t in times:
        predicted = xy + direction * (v * t)[:, None]
        s, d = path.project(predicted)
        near = np.abs(d) <= CORRIDOR + width / 2
        half = length[near] / 2
        out.append(np.stack([s[near] - half, s[near] + half], -1))
    return out


class STVSearchPlanner:
    """The s-t-v search; ``collision_aware`` False is N-CA (predictions ignored)."""

    def __init__(self, collision_aware: bool = True) -> None:
        self.collision_aware = collision_aware

    def end(self, stream_ids: Sequence[str]) -> None:  # stateless
        return None

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        return np.stack([self._plan(obs) for obs in observations])

    def _plan(self, obs: Observation) -> Array:
        path, limit = _path(obs)
        ego = obs.ego_now
        s0, d0 = path.project(ego.xy)
        s0, d0, v0 = float(s0), float(d0), max(float(ego.v), 0.0)
        profile = self._search(obs, path, s0, v0, limit)  # (LAYERS + 1, 3): s, v, a at each layer
        t = np.arange(1, PLAN_STEPS + 1) * DT
        layer = np.minimum((t // LAYER_DT).astype(int), LAYERS - 1)
        tau = t - layer * LAYER_DT
        s = profile[layer, 0] + profile[layer, 1] * tau + 0.5 * profile[layer + 1, 2] * tau**2
        xy, heading = path.interpolate(s)
        normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
        xy = xy + normal * (d0 * np.exp(-t / LATERAL_DECAY * 3.0))[:, None]
        local, local_heading = to_frame(xy, heading, ego.xy.copy(), float(ego.heading))
        return np.concatenate([local, local_heading[:, None]], -1)

    def _search(self, obs: Observation, path: Polyline, s0: float, v0: float, limit: float) -> Array:
        bins = np.arange(0.0, max(limit, v0) + SPEED_BIN / 2, SPEED_BIN)  # speed bins (V,)
        n = len(bins)
        times = np.arange(1, LAYERS + 1) * LAYER_DT  # each layer's end
        blocked = _blocked(obs, path, times, s0) if self.collision_aware else None
        front = EGO_LENGTH / 2 + float(np.linalg.norm(rear_axle_to_centre(np.zeros(2), np.asarray(0.0))))
        rear = EGO_LENGTH - front
        cost = np.full(n, np.inf)
        s_at = np.zeros(n)
        a_at = np.zeros(n)
        start = int(np.argmin(np.abs(bins - v0)))
        cost[start], s_at[start] = 0.0, s0
        v_now = np.full(n, np.nan)
        v_now[start] = v0
        parents = []
        for k in range(LAYERS):
            # every (from, action) edge at once: (V, A)
            v_new = v_now[:, None] + ACCELERATIONS[None] * LAYER_DT
            ok = np.isfinite(cost)[:, None] & (v_new >= -1e-9) & (v_new <= bins[-1] + 1e-9)
            v_new = np.clip(v_new, 0.0, bins[-1])
            s_new = s_at[:, None] + (v_now[:, None] + v_new) / 2 * LAYER_DT
            step_cost = (
                ACCELERATION_WEIGHT * ACCELERATIONS[None] ** 2
                + JERK_WEIGHT * (ACCELERATIONS[None] - a_at[:, None]) ** 2
            )
            total = cost[:, None] + step_cost - (s_new - s_at[:, None])
            if blocked is not None:
                when = blocked[k]  # where the agents are at the edge's end
                if len(when):
                    ego_lo, ego_hi = s_new - rear - SAFETY_GAP, s_new + front + SAFETY_GAP
                    ok &= ~((ego_lo[..., None] < when[:, 1]) & (ego_hi[..., None] > when[:, 0])).any(-1)
            total = np.where(ok, total, np.inf)
            target = np.clip(np.rint(np.nan_to_num(v_new) / SPEED_BIN).astype(int), 0, n - 1)
            new_cost = np.full(n, np.inf)
            choice = np.full(n, -1)
            flat_target, flat_total = target.ravel(), total.ravel()
            order = np.lexsort((flat_total, flat_target))  # by bin, then by cost: the first of each bin is its best
            first = np.concatenate([[True], flat_target[order][1:] != flat_target[order][:-1]])
            picks = order[first & np.isfinite(flat_total[order])]
            new_cost[flat_target[picks]] = flat_total[picks]
            choice[flat_target[picks]] = picks
            if not np.isfinite(new_cost).any():  # every edge blocked: brake as hard as the graph allows
                return _profile(s0, v0, np.full(LAYERS, ACCELERATIONS[0]), bins[-1])
            src, act = np.divmod(np.maximum(choice, 0), len(ACCELERATIONS))
            parents.append((src, act))
            s_at = np.where(choice >= 0, s_new[src, act], 0.0)
            v_now = np.where(choice >= 0, v_new[src, act], np.nan)
            a_at = np.where(choice >= 0, ACCELERATIONS[act], 0.0)
            cost = new_cost
        node = int(np.argmin(cost))
        chosen = []
        for src, act in reversed(parents):
            chosen.append(ACCELERATIONS[act[node]])
            node = int(src[node])
        return _profile(s0, v0, np.array(chosen[::-1]), bins[-1])


def _profile(s0: float, v0: float, accelerations: Array, v_max: float) -> Array:
    """(LAYERS + 1, 3): arc length and speed at each layer's start, and the acceleration that reached it
    (speed kept in [0, v_max]); the plan reads (s, v) of a layer and the next row's acceleration."""
    profile = np.zeros((len(accelerations) + 1, 3))
    s, v = s0, v0
    profile[0] = (s, v, 0.0)
    for k, a in enumerate(accelerations):
        v_next = min(max(v + a * LAYER_DT, 0.0), v_max)
        a_eff = (v_next - v) / LAYER_DT
        s += (v + v_next) / 2 * LAYER_DT
        v = v_next
        profile[k + 1] = (s, v, a_eff)
    return profile


def CAPlanner() -> STVSearchPlanner:  # noqa: N802 - named as the paper's table names it
    """CA: the s-t-v search that rejects edges near other agents' predicted positions."""
    return STVSearchPlanner(collision_aware=True)


def NCAPlanner() -> STVSearchPlanner:  # noqa: N802
    """N-CA: the same search, predictions ignored."""
    return STVSearchPlanner(collision_aware=False)
