"""Rule-based planners: a PDM-Closed-like expert (who writes the logs) and nuPlan's IDM planner.

Expert, per step (after tuplan_garage's PDM-Closed, extended):
1. Candidate paths: the ego's lane followed along the route, plus the left and
   right neighbour lanes when the route needs a lane change or a slow or
   stopped vehicle ahead is worth overtaking. A lateral offset from the lane
   centre decays smoothly over LANE_CHANGE_DISTANCE.
2. Proposals: each path x IDM target speeds (0.2 .. 1.0 x the speed limit).
3. Forecast: other agents at constant velocity, static objects fixed.
4. Each proposal is rolled out with IDM (gap 1 m, headway 1.5 s, a 1.5, b 3, exponent 10)
   for 4 s against the forecast; the chosen one is extended to 8 s.
5. Score: at-fault collision and drivable-area multipliers, progress (5), TTC (5),
   comfort (2), a route factor and a small lane-change cost; the best wins.
6. A lane change, once chosen, is carried through (sustained intention).
7. Emergency brake when the best proposal still collides within 2 s at low speed.

IDM planner: nuPlan's baseline, the ego lane along the route at the speed limit with
nuPlan's IDM settings, no lane changes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .agents import PEDESTRIAN, STATIC
from .ego import EGO_LENGTH, EGO_WIDTH, PLAN_DT, PLAN_STEPS, REAR_AXLE_TO_CENTER
from .geometry import Array, Polyline, box_corners, boxes_overlap, to_frame
from .observation import Observation
from .roadmap import RoadMap

SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
PATH_SPACING_M = 1.0  # m between candidate path points (lanes are resampled at this spacing)
SCORED_STEPS = 40  # 4 s
LANE_CHANGE_DISTANCE = 35.0  # m over which a lateral offset decays in a lane change
LANE_KEEP_DISTANCE = 8.0  # m over which a drift from the own lane's centre is corrected
PATH_BEHIND = 5.0  # m of path kept behind the ego
PATH_AHEAD = 150.0  # m of path ahead
FORECAST_RADIUS = 70.0  # m: agents further away are ignored
SLOW_LEADER = 0.5  # fraction of the limit below which a leader is worth overtaking
OVERTAKE_LOOKAHEAD = 50.0  # m
ROUTE_FACTOR_OFF = 0.6  # score factor of a path that leaves the route
LANE_CHANGE_COST = 0.97  # score factor of changing lanes at all
EMERGENCY_TIME = 2.0  # s
EMERGENCY_SPEED = 5.0  # m/s
TTC_BOUND = 0.95  # s
COMFORT_DECEL = 4.05  # m/s^2
CURVE_LATERAL_ACC = 2.5  # m/s^2 the expert allows itself in curves
CURVE_PREVIEW_DISTANCE = 30.0  # m of path ahead whose curvature limits the speed now
FORECAST_PROJECTION_STRIDE = 5  # steps between exact projections of the forecast (linear in between)


@dataclass(frozen=True)
class IDMSettings:
    min_gap: float
    headway: float
    a_max: float
    b: float
    exponent: float


PDM_IDM = IDMSettings(1.0, 1.5, 1.5, 3.0, 10.0)
NUPLAN_IDM = IDMSettings(1.0, 1.5, 1.0, 2.0, 4.0)


def _idm(v: Array, v0: Array, gap: Array, leader_v: Array, p: IDMSettings) -> Array:
    desired = p.min_gap + np.maximum(v * p.headway + v * (v - leader_v) / (2 * np.sqrt(p.a_max * p.b)), 0.0)
    interaction = np.where(np.isfinite(gap), (desired / np.maximum(gap, 0.1)) ** 2, 0.0)
    return p.a_max * (1 - (v / np.maximum(v0, 0.1)) ** p.exponent - interaction)


@dataclass
class Candidate:
    lanes: list[int]
    path: Polyline  # the lane centreline, from PATH_BEHIND behind the ego
    s0: float  # ego (centre) arc length on it
    d0: float  # ego lateral offset from it
    on_route: bool
    change: int  # -1 left, +1 right, 0 none

    @property
    def settle(self) -> float:
        """Distance (m) over which the ego's offset from this path is taken back to zero."""
        return LANE_CHANGE_DISTANCE if self.change else LANE_KEEP_DISTANCE


def lane_sequence(roadmap: RoadMap, start: int, route: Sequence[int], length: float) -> list[int]:
    """Lanes from ``start`` following the route where it can, else the first successor."""
    lanes = [start]
    total = roadmap.lanes[start].centerline.length
    route_set = set(route)
    while total < length:
        succ = roadmap.lanes[lanes[-1]].successors
        if not succ:
            break
        on_route = [s for s in succ if s in route_set]
        lanes.append(on_route[0] if on_route else succ[0])
        total += roadmap.lanes[lanes[-1]].centerline.length
    return lanes


def _window(path: Polyline, s: float) -> tuple[Polyline, float]:
    lo = max(s - PATH_BEHIND, 0.0)
    keep = (path.s >= lo - 1) & (path.s <= s + PATH_AHEAD)
    pts = path.points[keep]
    if len(pts) < 2:
        pts = path.points[-2:]
    window = Polyline(pts)
    return window, float(s - path.s[keep][0]) if keep.any() else 0.0


class RulePlanner:
    """Shared machinery of the expert and the IDM planner (see the module docstring)."""

    idm = PDM_IDM
    speed_fractions: tuple[float, ...] = SPEED_FRACTIONS
    lane_changes = True
    slows_for_curves = True

    def __init__(self) -> None:
        self._committed: dict[str, tuple[int, int]] = {}  # stream -> (target lane, direction)

    def end(self, stream_ids: Sequence[str]) -> None:
        for i in stream_ids:
            self._committed.pop(i, None)

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        """Plans for every observation; the proposals of all of them are rolled out as one batch."""
        forecasts = [self.forecast(obs, PLAN_STEPS) for obs in observations]
        owners, jobs = [], []
        for i, (obs, stream) in enumerate(zip(observations, stream_ids)):
            for cand in self.candidates(obs, stream):
                targets = np.array(self.speed_fractions) * obs.roadmap.speed_limit_at(cand.lanes[:1])
                owners.append(i)
                jobs.append((cand, float(obs.ego_now[3]), targets, forecasts[i]))
        proposals: list[list[tuple[Candidate, dict[str, Array]]]] = [[] for _ in observations]
        for owner, job, roll in zip(owners, jobs, self.rollouts(jobs, PLAN_STEPS)):
            proposals[owner].append((job[0], roll))
        return np.stack([self.choose(obs, stream, mine, forecast)
                         for obs, stream, mine, forecast in zip(observations, stream_ids, proposals, forecasts)])

    # ---------------------------------------------------------------- steps
    def candidates(self, obs: Observation, stream: str) -> list[Candidate]:
        roadmap, route = obs.roadmap, obs.route
        x, y, heading, v = obs.ego_now[:4]
        centre = np.array([x + REAR_AXLE_TO_CENTER * np.cos(heading), y + REAR_AXLE_TO_CENTER * np.sin(heading)])
        ego_lane = roadmap.nearest_lane(centre, heading, prefer=route)
        committed = self._committed.get(stream)
        out = [self._candidate(roadmap, ego_lane, route, centre, 0)]
        if not self.lane_changes:
            return out
        if committed is not None:
            target, direction = committed
            if target == ego_lane:  # the lane change is done once the ego is on its target lane
                del self._committed[stream]
            elif target in roadmap.lanes:
                return [self._candidate(roadmap, target, route, centre, direction)]
        lane = roadmap.lanes[ego_lane]
        needs_change = not out[0].on_route
        blocked = self._slow_leader_ahead(obs, out[0])
        for neighbour, direction in ((lane.left, -1), (lane.right, 1)):
            if neighbour is None:
                continue
            cand = self._candidate(roadmap, neighbour, route, centre, direction)
            if (needs_change and cand.on_route) or blocked:
                out.append(cand)
        return out

    def _candidate(self, roadmap: RoadMap, lane: int, route: Sequence[int], centre: Array, change: int) -> Candidate:
        s_on_lane, _ = roadmap.lanes[lane].centerline.project(centre)
        lanes = lane_sequence(roadmap, lane, route, float(s_on_lane) + PATH_AHEAD)
        full = Polyline(roadmap.extended_path(lanes, PATH_AHEAD))  # past the map's end: straight on
        s, d = full.project(centre)
        window, s_local = _window(full, float(s))
        on_route = any(l in set(route) for l in lanes) if route else True
        return Candidate(lanes, window, s_local, float(d), on_route, change)

    def _slow_leader_ahead(self, obs: Observation, cand: Candidate) -> bool:
        agents = obs.agents[-1]
        valid = agents[:, 4] > 0.5
        if not valid.any():
            return False
        s, d = cand.path.project(agents[valid, :2])
        ahead = (s > cand.s0) & (s < cand.s0 + OVERTAKE_LOOKAHEAD) & (np.abs(d) < 1.5)
        limit = obs.roadmap.speed_limit_at(cand.lanes[:1])
        slow = agents[valid, 3] < SLOW_LEADER * limit
        vehicle_like = obs.kind[valid] != PEDESTRIAN
        return bool((ahead & slow & vehicle_like).any())

    def forecast(self, obs: Observation, steps: int) -> tuple[Array, Array, Array, Array]:
        """Constant-velocity boxes of nearby agents: xy (T, A, 2), heading (A,), size (A, 2), v (A,)."""
        agents = obs.agents[-1]
        ego_xy = obs.ego_now[:2]
        near = (agents[:, 4] > 0.5) & (np.linalg.norm(agents[:, :2] - ego_xy, axis=1) < FORECAST_RADIUS)
        a = agents[near]
        v = np.where(obs.kind[near] == STATIC, 0.0, a[:, 3])
        t = np.arange(1, steps + 1)[:, None, None] * PLAN_DT
        direction = np.stack([np.cos(a[:, 2]), np.sin(a[:, 2])], -1)
        xy = a[None, :, :2] + t * (v[:, None] * direction)[None]
        return xy, a[:, 2], obs.size[near], v

    def rollouts(self, jobs: Sequence[tuple[Candidate, float, Array, tuple]], steps: int) -> list[dict[str, Array]]:
        """IDM along each job's path for each of its target speeds, all jobs stepped together.

        A job is (candidate, ego speed, target speeds (K,), forecast); every job has the same K.
        Returns per job s, v, a (K, steps+1) and the ego poses xy (K, steps+1, 2), heading (K, steps+1).
        Agents are padded per job to the largest count (padding is never ahead), curve speeds to the
        longest path (padding repeats the last value), so each row computes what it would alone.
        """
        k = len(jobs[0][2])
        rows = len(jobs) * k
        projected = [_project_forecast(c.path, f[0], steps) for c, _, _, f in jobs]
        width = max(max(s_f.shape[1] for s_f, _ in projected), 1)
        s_f = np.full((len(jobs), steps, width), -np.inf)
        d_f = np.zeros((len(jobs), steps, width))
        half_w, half_l, v_f = (np.zeros((len(jobs), width)) for _ in range(3))
        for j, ((s_j, d_j), (_, _, _, (_, _, size, v))) in enumerate(zip(projected, jobs)):
            n = s_j.shape[1]
            s_f[j, :, :n], d_f[j, :, :n] = s_j, d_j
            if n:
                half_w[j, :n], half_l[j, :n], v_f[j, :n] = size[:, 1] / 2, size[:, 0] / 2, v
        per_row = lambda a: np.repeat(a, k, axis=0)  # noqa: E731  (jobs, ...) -> (rows, ...)
        s_f, d_f, half_w, half_l, v_f = map(per_row, (s_f, d_f, half_w, half_l, v_f))
        s0, d0, settle = (per_row(np.array([getattr(c, name) for c, *_ in jobs], float)) for name in ("s0", "d0", "settle"))
        v_targets = np.concatenate([targets for _, _, targets, _ in jobs])
        curve_speed = None
        if self.slows_for_curves:
            speeds = [self._curve_speeds(c.path) for c, *_ in jobs]
            longest = max(len(c) for c in speeds)
            curve_speed = per_row(np.stack([np.concatenate([c, np.full(longest - len(c), c[-1])]) for c in speeds]))
        s = np.empty((rows, steps + 1))
        v = np.empty((rows, steps + 1))
        acc = np.zeros((rows, steps + 1))
        s[:, 0], v[:, 0] = s0, per_row(np.array([v_ego for _, v_ego, _, _ in jobs], float))
        row = np.arange(rows)
        for t in range(steps):
            d_ego = d0 * _decay(s[:, t] - s0, settle)
            lateral_ok = np.abs(d_f[:, t] - d_ego[:, None]) < EGO_WIDTH / 2 + half_w + 0.3  # (rows, A)
            ahead = s_f[:, t] - s[:, t][:, None]
            gap = np.where(lateral_ok & (ahead > 0), ahead - EGO_LENGTH / 2 - half_l, np.inf)
            j = gap.argmin(axis=1)
            g, lv = gap[row, j], v_f[row, j]
            v0 = v_targets
            if curve_speed is not None:
                index = np.minimum(np.maximum(s[:, t] / PATH_SPACING_M, 0).astype(int), curve_speed.shape[1] - 1)
                v0 = np.minimum(v_targets, curve_speed[row, index])
            a = np.minimum(np.maximum(_idm(v[:, t], v0, np.maximum(g, 0.0), lv, self.idm), -9.0), self.idm.a_max)
            acc[:, t] = a
            v[:, t + 1] = np.maximum(v[:, t] + a * PLAN_DT, 0.0)
            s[:, t + 1] = s[:, t] + (v[:, t] + v[:, t + 1]) / 2 * PLAN_DT
        out = []
        for j, (cand, *_) in enumerate(jobs):
            mine = slice(j * k, (j + 1) * k)
            s_j = s[mine]
            d = cand.d0 * _decay(s_j - cand.s0, cand.settle)
            xy, heading = cand.path.interpolate(s_j)
            normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
            slope = np.gradient(d, axis=1) / np.maximum(np.gradient(s_j, axis=1), 1e-3)
            out.append({"s": s_j, "v": v[mine], "a": acc[mine], "xy": xy + d[..., None] * normal,
                        "heading": heading + np.arctan(slope)})
        return out

    @staticmethod
    def _curve_speeds(path: Polyline) -> Array:
        """Per path point, the lowest speed (m/s) that keeps lateral acceleration at CURVE_LATERAL_ACC
        over the next CURVE_PREVIEW_DISTANCE m (so that the rollout slows before a curve)."""
        heading = np.unwrap(path.heading)
        curvature = np.abs(np.gradient(heading, path.s))
        speed = np.sqrt(CURVE_LATERAL_ACC / np.maximum(curvature, 1e-4))
        window = int(CURVE_PREVIEW_DISTANCE / PATH_SPACING_M)
        padded = np.concatenate([speed, np.full(window, speed[-1])])
        return np.lib.stride_tricks.sliding_window_view(padded, window + 1)[: len(speed)].min(axis=1)

    def score(self, obs: Observation, cand: Candidate, roll: dict[str, Array], forecast: tuple) -> tuple[Array, Array]:
        """Per proposal: the PDM-like score (K,) and the time (s) of its first collision (K,), inf if none."""
        xy_f, heading_f, size_f, v_f = forecast
        k, steps = roll["s"].shape[0], SCORED_STEPS
        collide = np.zeros(k, dtype=bool)
        first_collision = np.full(k, np.inf)
        if xy_f.shape[1]:
            ego_boxes = box_corners(roll["xy"][:, 1:steps + 1, 0], roll["xy"][:, 1:steps + 1, 1],
                                    roll["heading"][:, 1:steps + 1], EGO_LENGTH, EGO_WIDTH)  # (K, T, 4, 2)
            other = box_corners(xy_f[:steps, :, 0], xy_f[:steps, :, 1], heading_f[None].repeat(steps, 0),
                                size_f[None, :, 0], size_f[None, :, 1])  # (T, A, 4, 2)
            hits = boxes_overlap(ego_boxes[:, :, None], other[None])  # (K, T, A)
            moving = roll["v"][:, 1:steps + 1, None] > 0.05  # a stopped ego is never at fault
            hits &= moving
            collide = hits.any(axis=(1, 2))
            any_t = hits.any(axis=2)
            first_collision = np.where(any_t.any(1), any_t.argmax(1) * PLAN_DT + PLAN_DT, np.inf)
        progress = roll["s"][:, steps] - roll["s"][:, 0]
        best = max(float(progress.max()), 1e-3)
        progress_score = np.clip(progress / best, 0, 1)
        # TTC proxy: time headway to the leader along the rollout.
        ttc_ok = np.ones(k, dtype=bool)
        if xy_f.shape[1]:
            d_xy = roll["xy"][:, 1:steps + 1, None, :] - xy_f[None, :steps]
            dist = np.linalg.norm(d_xy, axis=-1) - (EGO_LENGTH + size_f[None, None, :, 0]) / 2
            closing = roll["v"][:, 1:steps + 1, None] - v_f[None, None]
            ttc = np.where(closing > 0.1, dist / np.maximum(closing, 1e-3), np.inf)
            ahead = (d_xy * np.stack([np.cos(roll["heading"][:, 1:steps + 1]), np.sin(roll["heading"][:, 1:steps + 1])], -1)[:, :, None]).sum(-1) < 0
            ttc = np.where(ahead, ttc, np.inf)
            ttc_ok = ~(ttc < TTC_BOUND).any(axis=(1, 2))
        comfort = (roll["a"][:, :steps] >= -COMFORT_DECEL).all(axis=1)
        weighted = (5 * progress_score + 5 * ttc_ok + 2 * comfort) / 12
        factor = (1.0 if cand.on_route else ROUTE_FACTOR_OFF) * (LANE_CHANGE_COST if cand.change else 1.0)
        return np.where(collide, 0.0, weighted * factor), first_collision

    def choose(self, obs: Observation, stream: str, proposals: Sequence[tuple[Candidate, dict[str, Array]]],
               forecast: tuple) -> Array:
        """The best-scoring proposal among the candidates' rollouts, as an ego-frame plan (T, 3)."""
        v_ego = float(obs.ego_now[3])
        best_score, best = -1.0, None
        for cand, roll in proposals:
            scores, first_collision = self.score(obs, cand, roll, forecast)
            k = int(np.argmax(scores))
            if scores[k] > best_score:
                best_score = float(scores[k])
                best = (cand, roll, k, float(first_collision[k]))
        assert best is not None
        cand, roll, k, first_collision = best
        if cand.change and stream not in self._committed:
            self._committed[stream] = (cand.lanes[0], cand.change)
        xy, heading = roll["xy"][k, 1:], roll["heading"][k, 1:]
        if first_collision <= EMERGENCY_TIME and v_ego <= EMERGENCY_SPEED:
            xy = np.repeat(roll["xy"][k, :1], PLAN_STEPS, 0)  # emergency brake: stay
            heading = np.repeat(roll["heading"][k, :1], PLAN_STEPS)
        return self._to_ego_frame(obs, xy, heading)

    @staticmethod
    def _to_ego_frame(obs: Observation, centre_xy: Array, heading: Array) -> Array:
        """Box-centre poses along the plan -> rear-axle poses in the ego frame (T, 3)."""
        rear = centre_xy - REAR_AXLE_TO_CENTER * np.stack([np.cos(heading), np.sin(heading)], -1)
        x, y, h = obs.ego_now[:3]
        local, local_h = to_frame(rear, heading, np.array([x, y]), float(h))
        return np.concatenate([local, local_h[:, None]], axis=1)


def _project_forecast(path: Polyline, xy_f: Array, steps: int) -> tuple[Array, Array]:
    """(s, d) on the path of forecast positions (T, A, 2), projected every few steps: (steps, A) each."""
    if xy_f.shape[1] == 0:
        return np.zeros((steps, 0)), np.zeros((steps, 0))
    exact = np.unique(np.append(np.arange(0, steps, FORECAST_PROJECTION_STRIDE), steps - 1))
    s_k, d_k = path.project(xy_f[exact])  # (K, A)
    t = np.arange(steps)
    s_f = np.stack([np.interp(t, exact, s_k[:, a]) for a in range(xy_f.shape[1])], axis=1)
    d_f = np.stack([np.interp(t, exact, d_k[:, a]) for a in range(xy_f.shape[1])], axis=1)
    return s_f, d_f


def _decay(distance: Array, length: float) -> Array:
    """1 -> 0 smoothly over ``length`` m (smoothstep)."""
    u = np.clip(np.asarray(distance) / length, 0.0, 1.0)
    return 1 - u * u * (3 - 2 * u)


class ExpertPlanner(RulePlanner):
    """The PDM-Closed-like expert that writes the logs (see the module docstring)."""


class IDMPlanner(RulePlanner):
    """nuPlan's IDM baseline: the route's lane at the speed limit, no lane changes."""

    idm = NUPLAN_IDM
    speed_fractions = (1.0,)
    lane_changes = False
    slows_for_curves = False

    def score(self, obs: Observation, cand: Candidate, roll: dict[str, Array], forecast: tuple) -> tuple[Array, Array]:
        k = roll["s"].shape[0]
        return np.ones(k), np.full(k, np.inf)  # nothing to choose between, no emergency brake
