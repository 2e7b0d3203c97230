"""Rule-based planners: a PDM-Closed-like expert (who writes the logs) and nuPlan's IDM planner.

Expert, per step (after tuplan_garage's PDM-Closed, extended):
1. Candidate paths: the ego's lane followed along the route, plus the left and
   right neighbour lanes when the route needs a lane change or a slow or
   stopped vehicle ahead is worth overtaking. A lateral offset from the lane
   centre decays smoothly over LANE_CHANGE_DISTANCE.
2. Proposals: each path x IDM target speeds (0.2 .. 1.0 x the speed limit).
3. Forecast: other agents at constant velocity, static objects fixed; a vehicle that a red
   light (or an amber it can stop for) stops is forecast to stop at its line.
4. Each proposal is rolled out with IDM (gap 1 m, headway 1.5 s, a 1.5, b 3, exponent 10)
   for 4 s against the forecast; the chosen one is extended to 8 s.
5. Score: at-fault collision and drivable-area multipliers, progress (5), TTC (5),
   comfort (2), a route factor and a small lane-change cost; the best wins.
6. A lane change, once chosen, is carried through (sustained intention).
7. Emergency brake when the best proposal still collides within 2 s at low speed.
8. Overtaking: where the nearest vehicle ahead in the ego's lane is parked, or has been
   slower than OVERTAKE_SPEED over the whole observed history, has been the nearest road
   user ahead in the ego's lane over that history, is not itself queued
   behind another road user, and the neighbour lane is clear from PASS_CLEAR_BEHIND behind
   the ego to PASS_CLEAR_AHEAD past it, and the ego approaches at OVERTAKE_EGO_SPEED or
   more (it does not pull out of a stop), that lane is an overtaking candidate: every
   candidate's progress is normalised by the best progress of all candidates (as
   PDM-Closed does), and an overtaking lane is not scored as off the route. Once the
   expert pulls out it stays in the passing lane until its rear is RETURN_MARGIN past
   the overtaken vehicle's front, then the route brings it back.
9. Traffic lights (Observation.traffic_lights): a red light on a candidate's lanes stops the
   ego LIGHT_STOP_MARGIN before its stop line, braking evenly (the constant deceleration that
   stops it there), until it turns green; a forecast that would run into it from behind
   meanwhile is not its collision (a follower's to avoid, as nuPlan scores it). At
   amber the expert decides once, when it first sees it: stop if it can stop before the
   line braking at EXPERT_AMBER_DECEL or less, else go; the decision holds through red
   (a scene's amber lasts long enough to clear the line from where stopping was too hard).
10. Giving way (a connector's ``Lane.yield_to``, e.g. an unprotected left turn): the ego
    stops at the line before the connector, as for a red light, until it accepts a gap, which
    it judges within GAP_DECISION_DISTANCE of the line: every vehicle of the approaches it
    yields to reaches the conflict point (where its paths come within CONFLICT_DISTANCE of
    the connector) at least GAP_MARGIN after the ego would clear it, accelerating at
    GAP_ACCEL from its speed. A gap once accepted is taken: the expert does not stop for
    those approaches again before the junction is behind it.

IDM planner: nuPlan's baseline, the ego lane along the route at the speed limit with
nuPlan's IDM settings, no lane changes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..conventions import NUPLAN_LIMITS, TTC_BOUND
from .agents import MAX_BRAKE, PARKED, PEDESTRIAN, STANDING, VEHICLE
from .ego import EGO_LENGTH, EGO_WIDTH, PLAN_DT, PLAN_STEPS
from .geometry import Array, Polyline, box_corners, boxes_overlap, to_frame
from .idm import NUPLAN_IDM, PDM_IDM, IDMParams, idm_acceleration
from .observation import Observation
from .roadmap import RoadMap
from .state import AgentStates, centre_to_rear_axle
from .traffic_lights import AGENT_AMBER_DECEL, AMBER, GREEN, RED, STOP_LINE_GAP, STOP_LINE_HEADING, STOP_LINE_SEARCH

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
OVERTAKE_LATERAL = 1.5  # m: a leader further off the candidate's centreline is not in the way
ROUTE_FACTOR_OFF = 0.6  # score factor of a path that leaves the route
LANE_CHANGE_COST = 0.97  # score factor of changing lanes at all
EMERGENCY_TIME = 2.0  # s
EMERGENCY_SPEED = 5.0  # m/s
COMFORT_DECEL = -NUPLAN_LIMITS.lon_acc_min  # m/s^2: proposals braking harder are not comfortable
CURVE_LATERAL_ACC = 2.5  # m/s^2 the expert allows itself in curves
CURVE_PREVIEW_DISTANCE = 30.0  # m of path ahead whose curvature limits the speed now
FORECAST_PROJECTION_STRIDE = 5  # steps between exact projections of the forecast (linear in between)
OVERTAKE_SPEED = 1.5  # m/s: a vehicle this slow over the whole observed history is worth overtaking
QUEUE_GAP = 15.0  # m, bumper to bumper: a vehicle this close behind another road user is queued, not overtaken
EXPERT_AMBER_DECEL = 3.0  # m/s^2: at amber the expert stops if it needs no harder braking than this, else goes
LIGHT_STOP_MARGIN = 1.0  # m before the stop line where the expert's front stops
STOP_REACHED = 0.05  # m: a front this close to its stop point has reached it (and holds there)
LIGHT_LATERAL = 2.0  # m: a stop line further than this from a candidate's path is not on it
STOP, GO = "stop", "go"  # the expert's decision at an amber light
GAP_DECISION_DISTANCE = 15.0  # m: the expert judges a gap to give way for from this close to the stop line
CONFLICT_DISTANCE = 2.5  # m: a yielded approach's path this close to the connector conflicts with it there
GAP_ACCEL = 1.5  # m/s^2 the expert assumes it accelerates at to clear a conflict point
GAP_MARGIN = 1.5  # s: a yielded vehicle must arrive this long after the ego has cleared the conflict point
CLEAR_MARGIN = 2.0  # m past the conflict point that the ego's rear must reach to have cleared it
OVERTAKE_EGO_SPEED = 5.0  # m/s: overtaking is begun while approaching at this speed or more, not from a stop
QUEUE_LATERAL = 2.5  # m from a lane's centre within which a road user is on the lane (straddling it counts)
PASS_CLEAR_BEHIND = 20.0  # m behind the ego the passing lane must be clear to begin overtaking
PASS_CLEAR_AHEAD = 20.0  # m past the overtaken vehicle the passing lane must be clear
RETURN_MARGIN = 6.0  # m the ego's rear must be past the overtaken vehicle's front before it returns
PULL_OUT_TIME = 2.5  # s: pulling out to overtake, the lateral offset decays over this many seconds of driving
PULL_OUT_DISTANCE = (8.0, 25.0)  # m, the least and most distance it decays over
OVERTAKE_WAIT_GAP = 5.0  # m, bumper gap kept behind a vehicle to overtake (room to pull out from a stop)
OVERTAKE_TTC_MARGIN = 0.5  # m beyond both half widths within which a track counts for the TTC proxy


@dataclass
class Candidate:
    lanes: list[int]
    path: Polyline  # the lane centreline, from PATH_BEHIND behind the ego
    s0: float  # ego (centre) arc length on it
    d0: float  # ego lateral offset from it
    on_route: bool
    change: int  # -1 left, +1 right, 0 none
    overtake: int | None = None  # agent index of the vehicle this candidate (or the lane it leaves) overtakes
    pull_out: float = PULL_OUT_DISTANCE[1]  # m over which an overtaking lane change's offset decays
    committed: bool = False  # it goes through a light it decided to go at, or a gap it accepted
    stops_at: float = np.inf  # m along the path where its front stops at a line (a light, giving way); inf: none

    @property
    def settle(self) -> float:
        """Distance (m) over which the ego's offset from this path is taken back to zero."""
        if self.pulls_out:
            return self.pull_out
        return LANE_CHANGE_DISTANCE if self.change else LANE_KEEP_DISTANCE

    @property
    def pulls_out(self) -> bool:
        """Whether this candidate pulls out to overtake: its offset decays with a lateral speed from the start
        (``_pull_out``), not from rest, so that replanning every 0.5 s still moves the ego across."""
        return bool(self.change) and self.overtake is not None


@dataclass(frozen=True)
class Forecast:
    """Constant-velocity boxes of the agents near the ego (static objects fixed), A of them over T steps."""

    xy: Array  # (T, A, 2) m, box centres at steps 1..T
    heading: Array  # (A,) rad
    size: Array  # (A, 2) m, length and width
    v: Array  # (A,) m/s


@dataclass(frozen=True)
class ProposalSet:
    """One candidate path with the IDM target speeds to roll out along it (K proposals)."""

    candidate: Candidate
    ego_speed: float  # m/s now
    targets: Array  # (K,) m/s
    forecast: Forecast
    stop_s: float = np.inf  # m along the candidate's path where the ego's front must stop (a light); inf: none


@dataclass(frozen=True)
class ProposalRollout:
    """K proposals of one candidate rolled out with IDM for T steps (index 0 is now)."""

    s: Array  # (K, T+1) m along the candidate's path
    v: Array  # (K, T+1) m/s
    acc: Array  # (K, T+1) m/s^2
    xy: Array  # (K, T+1, 2) m, box centres
    heading: Array  # (K, T+1) rad


@dataclass(frozen=True)
class LaneChange:
    """A lane change the planner has begun and carries through."""

    target: int  # lane index
    direction: int  # -1 left, +1 right


@dataclass(frozen=True)
class Overtaking:
    """An overtaking manoeuvre the planner has begun: it keeps to the passing lane until past the vehicle."""

    origin: int  # lane id the ego pulled out of
    vehicle: int  # agent index of the overtaken vehicle
    passed_at: float  # m along the origin lane's centreline: the ego's rear past this has passed the vehicle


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


def _path_window(path: Polyline, s: float) -> tuple[Polyline, float]:
    """The piece of ``path`` from PATH_BEHIND behind to PATH_AHEAD ahead of arc length s, and s on it."""
    lo = max(s - PATH_BEHIND, 0.0)
    keep = (path.s >= lo - 1) & (path.s <= s + PATH_AHEAD)
    pts = path.points[keep]
    if len(pts) < 2:
        pts = path.points[-2:]
    window = Polyline(pts)
    return window, float(s - path.s[keep][0]) if keep.any() else 0.0


class RulePlanner:
    """Shared machinery of the expert and the IDM planner (see the module docstring)."""

    idm: IDMParams = PDM_IDM
    speed_fractions: tuple[float, ...] = SPEED_FRACTIONS
    lane_changes = True
    slows_for_curves = True

    def __init__(self) -> None:
        self._committed: dict[str, LaneChange] = {}  # stream -> the lane change it carries through
        self._overtaking: dict[str, Overtaking] = {}  # stream -> the overtaking manoeuvre it carries through
        self._lights: dict[str, dict[int, str]] = {}  # stream -> {lane with a light: STOP or GO at its amber}
        self._gaps: dict[str, set[int]] = {}  # stream -> the give-way connectors whose gap it has accepted

    def end(self, stream_ids: Sequence[str]) -> None:
        for i in stream_ids:
            self._committed.pop(i, None)
            self._overtaking.pop(i, None)
            self._lights.pop(i, None)
            self._gaps.pop(i, None)

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        """Plans for every observation; the proposals of all of them are rolled out as one batch."""
        forecasts = [self.forecast(obs, PLAN_STEPS) for obs in observations]
        owners, jobs = [], []
        for i, (obs, stream) in enumerate(zip(observations, stream_ids)):
            for cand in self.candidates(obs, stream):
                targets = np.array(self.speed_fractions) * obs.roadmap.speed_limit_at(cand.lanes[:1])
                owners.append(i)
                stop_s = self.light_stop(obs, stream, cand) if obs.traffic_lights else np.inf
                if any(obs.roadmap.lanes[lane].yield_to for lane in cand.lanes):
                    stop_s = min(stop_s, self.give_way_stop(obs, stream, cand))
                cand.committed = self._goes_through(obs, stream, cand)
                cand.stops_at = stop_s
                jobs.append(ProposalSet(cand, float(obs.ego_now.v), targets, forecasts[i], stop_s))
        proposals: list[list[tuple[Candidate, ProposalRollout]]] = [[] for _ in observations]
        for owner, job, roll in zip(owners, jobs, self.rollouts(jobs, PLAN_STEPS)):
            proposals[owner].append((job.candidate, roll))
        return np.stack(
            [
                self.choose(obs, stream, mine, forecast)
                for obs, stream, mine, forecast in zip(observations, stream_ids, proposals, forecasts)
            ]
        )

    # ---------------------------------------------------------------- steps
    def candidates(self, obs: Observation, stream: str) -> list[Candidate]:
        roadmap, route = obs.roadmap, obs.route
        heading = float(obs.ego_now.heading)
        centre = obs.ego_now.centre
        ego_lane = roadmap.nearest_lane(centre, heading, prefer=route)
        committed = self._committed.get(stream)
        out = [self._candidate(roadmap, ego_lane, route, centre, 0)]
        if not self.lane_changes:
            return out
        if committed is not None:
            if committed.target == ego_lane:  # the lane change is done once the ego is on its target lane
                del self._committed[stream]
            elif committed.target in roadmap.lanes:
                cand = self._candidate(roadmap, committed.target, route, centre, committed.direction)
                overtaking = self._overtaking.get(stream)
                if overtaking is not None and cand.lanes[0] != overtaking.origin:
                    cand.overtake = overtaking.vehicle  # pulling out: the overtaking lane change's shorter settle
                    cand.pull_out = _pull_out_distance(float(obs.ego_now.v))
                return [cand]
        overtaking = self._overtaking.get(stream)
        if overtaking is not None:
            passed_at = self._passed_at(obs, overtaking.origin, overtaking.vehicle, overtaking.passed_at)
            s_ego, _ = roadmap.lanes[overtaking.origin].centerline.project(centre[None])
            if float(s_ego[0]) - EGO_LENGTH / 2 <= passed_at:
                self._overtaking[stream] = Overtaking(overtaking.origin, overtaking.vehicle, passed_at)
                return out  # in the passing lane until the overtaken vehicle is behind
            del self._overtaking[stream]
        lane = roadmap.lanes[ego_lane]
        needs_change = not out[0].on_route
        blocked = self._slow_leader_ahead(obs, out[0])
        approaching = float(obs.ego_now.v) >= OVERTAKE_EGO_SPEED and not lane.is_connector
        overtake = self._vehicle_to_overtake(obs, out[0]) if blocked and approaching else None
        for neighbour, direction in ((lane.left, -1), (lane.right, 1)):
            if neighbour is None:
                continue
            cand = self._candidate(roadmap, neighbour, route, centre, direction)
            if (needs_change and cand.on_route) or blocked:
                if overtake is not None and self._clear_to_pass(obs, cand, overtake):
                    cand.overtake, out[0].overtake = overtake, overtake
                    cand.pull_out = _pull_out_distance(float(obs.ego_now.v))
                out.append(cand)
        return out

    @staticmethod
    def _leader_throughout(obs: Observation, line: Polyline, index: int) -> bool:
        """Whether agent ``index`` was the nearest road user ahead of the ego on ``line`` (within OVERTAKE_LATERAL)
        in every frame of the observed history: a vehicle that came into view by another's leaving is not
        overtaken until it has been the ego's leader for the whole history."""
        agents = obs.agents  # (H+1, A)
        frames, count = agents.valid.shape
        s, d = line.project(agents.xy.reshape(-1, 2))
        s, d = s.reshape(frames, count), d.reshape(frames, count)
        s_ego, _ = line.project(obs.ego.centre)
        ahead = (agents.valid > 0) & (np.abs(d) < OVERTAKE_LATERAL) & (s > s_ego[:, None]) & (obs.kind != PEDESTRIAN)
        nearest = np.where(ahead, s, np.inf).argmin(axis=1)
        return bool((ahead.any(axis=1) & (nearest == index)).all())

    @staticmethod
    def _clear_to_pass(obs: Observation, cand: Candidate, vehicle: int) -> bool:
        """Whether no road user is on ``cand``'s lane (within QUEUE_LATERAL of its centre) from PASS_CLEAR_BEHIND
        behind the ego to PASS_CLEAR_AHEAD past agent ``vehicle``."""
        agents = obs.agents_now
        others = (agents.valid > 0) & (np.arange(len(agents.valid)) != vehicle)
        if not others.any():
            return True
        s, d = cand.path.project(agents.xy[others])
        s_vehicle, _ = cand.path.project(agents.xy[vehicle][None])
        on_lane = np.abs(d) < QUEUE_LATERAL
        within = (s > cand.s0 - PASS_CLEAR_BEHIND) & (s < float(s_vehicle[0]) + PASS_CLEAR_AHEAD)
        return not (on_lane & within).any()

    def _vehicle_to_overtake(self, obs: Observation, cand: Candidate) -> int | None:
        """The agent index of the nearest vehicle ahead on ``cand`` if it is worth overtaking: parked, or slower
        than OVERTAKE_SPEED in every frame of the observed history, and not queued behind another road user
        within QUEUE_GAP; else None."""
        agents = obs.agents_now
        valid = np.flatnonzero(agents.valid > 0)
        if len(valid) == 0:
            return None
        s, d = cand.path.project(agents.xy[valid])
        on_path = (np.abs(d) < OVERTAKE_LATERAL) & (obs.kind[valid] != PEDESTRIAN)
        ahead = on_path & (s > cand.s0) & (s < cand.s0 + OVERTAKE_LOOKAHEAD)
        if not ahead.any():
            return None
        nearest = int(np.flatnonzero(ahead)[np.argmin(s[ahead])])
        index = int(valid[nearest])
        if obs.kind[index] not in (VEHICLE, PARKED):
            return None
        if obs.kind[index] != PARKED:
            history = obs.agents[:, index]
            seen = history.valid > 0
            if not (history.v[seen] < OVERTAKE_SPEED).all():
                return None
        if not self._leader_throughout(obs, obs.roadmap.lanes[cand.lanes[0]].centerline, index):
            return None
        front = s[nearest] + obs.size[index, 0] / 2
        beyond = (np.abs(d) < QUEUE_LATERAL) & (s > s[nearest])  # straddling the lane counts
        rears = s[beyond] - obs.size[valid[beyond], 0] / 2
        if (rears - front < QUEUE_GAP).any():
            return None  # queued: waiting behind something, not worth passing
        return index

    @staticmethod
    def _passed_at(obs: Observation, origin: int, vehicle: int, last: float) -> float:
        """Arc length (m) along lane ``origin`` that the ego's rear must pass to have overtaken agent ``vehicle``:
        its front plus RETURN_MARGIN; ``last`` (the value when it was last seen) while it is not seen."""
        agent = obs.agents_now[vehicle]
        if not agent.valid > 0:
            return last
        s_agent, _ = obs.roadmap.lanes[origin].centerline.project(agent.xy[None])
        return float(s_agent[0]) + float(obs.size[vehicle, 0]) / 2 + RETURN_MARGIN

    def light_stop(self, obs: Observation, stream: str, cand: Candidate) -> float:
        """Arc length (m) along ``cand``'s path where the ego's front stops for a light, inf where none does
        (see the module docstring, 9). Decisions at amber are kept per stream and lane until green."""
        decisions = self._lights.setdefault(stream, {})
        roadmap = obs.roadmap
        front = cand.s0 + EGO_LENGTH / 2
        stop = np.inf
        for line in roadmap.stop_lines:
            state = obs.traffic_lights.get(line.lane)
            if state is None or line.lane not in cand.lanes:
                continue
            if state == GREEN:
                decisions.pop(line.lane, None)
                continue
            xy, _ = roadmap.lanes[line.lane].centerline.interpolate(line.s)
            s_line, d_line = cand.path.project(np.asarray(xy, float)[None])
            distance = float(s_line[0]) - front
            if abs(float(d_line[0])) > LIGHT_LATERAL:
                continue  # not on this path
            if distance < 0:  # the front is past the line: drive on, through the junction
                decisions.setdefault(line.lane, GO)
                continue
            decision = decisions.get(line.lane)
            if decision is None and state == AMBER:
                speed = float(obs.ego_now.v)
                can_stop = speed**2 <= 2 * EXPERT_AMBER_DECEL * max(distance - LIGHT_STOP_MARGIN, 1e-3)
                decision = decisions[line.lane] = STOP if can_stop else GO
            if decision == GO:
                continue
            if state in (AMBER, RED):
                stop = min(stop, float(s_line[0]) - LIGHT_STOP_MARGIN)
        return stop

    def _goes_through(self, obs: Observation, stream: str, cand: Candidate) -> bool:
        """Whether ``cand`` has the right of way through a junction ahead or under it: it starts on a connector
        with a light or an accepted gap (in the junction, clearing it), or follows a lane whose light is green or
        whose amber the expert decided to go at, or a connector whose gap it accepted. Committed so, it is not
        held back by a track passing beside it (the TTC proxy's lateral test)."""
        first = obs.roadmap.lanes[cand.lanes[0]]
        if first.is_connector and (first.id in obs.traffic_lights or first.id in self._gaps.get(stream, set())):
            return True  # in the junction: clearing it
        went = {lane for lane, decision in self._lights.get(stream, {}).items() if decision == GO}
        green = {lane for lane, state in obs.traffic_lights.items() if state == GREEN}
        return bool(set(cand.lanes) & (went | green | self._gaps.get(stream, set())))

    def give_way_stop(self, obs: Observation, stream: str, cand: Candidate) -> float:
        """Arc length (m) along ``cand``'s path where the ego's front stops to give way, inf where it need not
        (see the module docstring, 10). Accepted gaps are kept per stream and connector."""
        accepted = self._gaps.setdefault(stream, set())
        roadmap = obs.roadmap
        front = cand.s0 + EGO_LENGTH / 2
        stop = np.inf
        for k, lane in enumerate(cand.lanes):
            connector = roadmap.lanes[lane]
            if not connector.yield_to or k == 0 or lane in accepted:
                continue  # no right of way to give, on the connector already, or the gap is taken
            entry = cand.lanes[k - 1]
            line_s = next((line.s for line in roadmap.stop_lines if line.lane == entry), None)
            end_xy = roadmap.lanes[entry].centerline.points[-1] if line_s is None else None
            xy = end_xy if line_s is None else roadmap.lanes[entry].centerline.interpolate(line_s)[0]
            s_line, _ = cand.path.project(np.asarray(xy, float)[None])
            distance = float(s_line[0]) - front
            if distance < 0:
                accepted.add(lane)  # past the line: committed
                continue
            if distance <= GAP_DECISION_DISTANCE and self._gap_is_clear(obs, cand, lane, front):
                accepted.add(lane)
                continue
            stop = min(stop, float(s_line[0]) - LIGHT_STOP_MARGIN)
        return stop

    @staticmethod
    def _gap_is_clear(obs: Observation, cand: Candidate, connector: int, front: float) -> bool:
        """Whether every vehicle of the approaches ``connector`` yields to reaches its conflict point GAP_MARGIN
        after the ego, from its front at ``front`` m along ``cand``'s path, has cleared it."""
        agents = obs.agents_now
        vehicles = np.flatnonzero((agents.valid > 0) & (obs.kind == VEHICLE))
        speed = float(obs.ego_now.v)
        for ego_xy, path, s_conflict in conflicts(obs.roadmap, connector):
            s_ego, _ = cand.path.project(ego_xy[None])
            to_clear = max(float(s_ego[0]) - front, 0.0) + EGO_LENGTH + CLEAR_MARGIN
            t_clear = (np.sqrt(speed**2 + 2 * GAP_ACCEL * to_clear) - speed) / GAP_ACCEL
            if len(vehicles) == 0:
                continue
            s, d = path.project(agents.xy[vehicles])
            _, heading = path.interpolate(np.clip(s, 0.0, path.length))
            on = (np.abs(d) < CONFLICT_DISTANCE) & (np.cos(agents.heading[vehicles] - heading) > 0.5)
            half = obs.size[vehicles, 0] / 2
            coming = on & (s - half < s_conflict + CONFLICT_DISTANCE)  # not yet past the conflict point
            t_arrive = np.maximum(s_conflict - CONFLICT_DISTANCE - (s + half), 0.0) / np.maximum(
                agents.v[vehicles], 0.1
            )
            if (coming & (t_arrive < t_clear + GAP_MARGIN)).any():
                return False
        return True

    def _candidate(self, roadmap: RoadMap, lane: int, route: Sequence[int], centre: Array, change: int) -> Candidate:
        s_on_lane, _ = roadmap.lanes[lane].centerline.project(centre)
        lanes = lane_sequence(roadmap, lane, route, float(s_on_lane) + PATH_AHEAD)
        full = Polyline(roadmap.extended_path(lanes, PATH_AHEAD))  # past the map's end: straight on
        s, d = full.project(centre)
        window, s_local = _path_window(full, float(s))
        on_route = any(lane in set(route) for lane in lanes) if route else True
        return Candidate(lanes, window, s_local, float(d), on_route, change)

    def _slow_leader_ahead(self, obs: Observation, cand: Candidate) -> bool:
        agents = obs.agents_now
        valid = agents.valid
        if not valid.any():
            return False
        s, d = cand.path.project(agents.xy[valid])
        ahead = (s > cand.s0) & (s < cand.s0 + OVERTAKE_LOOKAHEAD) & (np.abs(d) < OVERTAKE_LATERAL)
        limit = obs.roadmap.speed_limit_at(cand.lanes[:1])
        slow = agents.v[valid] < SLOW_LEADER * limit
        vehicle_like = obs.kind[valid] != PEDESTRIAN
        return bool((ahead & slow & vehicle_like).any())

    def forecast(self, obs: Observation, steps: int) -> Forecast:
        """Constant-velocity boxes of the agents within FORECAST_RADIUS of the ego, ``steps`` steps ahead."""
        agents = obs.agents_now
        near = agents.valid & (np.linalg.norm(agents.xy - obs.ego_now.xy, axis=1) < FORECAST_RADIUS)
        a = agents[near]
        v = np.where(np.isin(obs.kind[near], STANDING), 0.0, a.v)
        t = np.arange(1, steps + 1)[:, None, None] * PLAN_DT
        if obs.traffic_lights:  # (T, A, 1) m along each agent's heading, up to where a light stops it
            travel = np.minimum(t * v[:, None], self._light_reach(obs, a, obs.size[near], obs.kind[near])[:, None])
            xy = a.xy[None] + travel * a.direction[None]
        else:
            xy = a.xy[None] + t * (v[:, None] * a.direction)[None]
        return Forecast(xy, a.heading, obs.size[near], v)

    @staticmethod
    def _light_reach(obs: Observation, agents: AgentStates, size: Array, kind: Array) -> Array:
        """How far (m) each vehicle (A,) drives before it stops for a light, as stplug.sim.traffic_lights'
        vehicles do (at red, and at an amber they can stop for); inf where no light stops it. The forecast
        of a car approaching its red stops at the line instead of crossing the ego's path."""
        reach = np.full(len(kind), np.inf)
        for line in obs.roadmap.stop_lines:
            state = obs.traffic_lights.get(line.lane)
            if state not in (AMBER, RED):
                continue
            lane = obs.roadmap.lanes[line.lane]
            point, heading = lane.centerline.interpolate(line.s)
            direction = np.array([np.cos(heading), np.sin(heading)])
            rel = np.asarray(point, float) - agents.xy
            along = rel @ direction - size[:, 0] / 2  # (A,) m from each front to the line
            lateral = np.abs(rel[:, 0] * direction[1] - rel[:, 1] * direction[0])
            aligned = np.cos(agents.heading - float(heading)) > np.cos(STOP_LINE_HEADING)
            stops = (kind == VEHICLE) & aligned & (lateral < lane.width / 2 + 0.5) & (along > 0)
            stops &= along < STOP_LINE_SEARCH
            if state == AMBER:
                stops &= agents.v**2 <= 2 * AGENT_AMBER_DECEL * np.maximum(along - STOP_LINE_GAP, 1e-3)
            reach = np.where(stops, np.minimum(reach, np.maximum(along - STOP_LINE_GAP, 0.0)), reach)
        return reach

    def rollouts(self, jobs: Sequence[ProposalSet], steps: int) -> list[ProposalRollout]:
        """IDM along each job's path for each of its target speeds, all jobs stepped together.

        Every job has the same number K of target speeds. Agents are padded per job to the largest
        count (padding is never ahead), curve speeds to the longest path (padding repeats the last
        value), so each row computes what it would alone.
        """
        k = len(jobs[0].targets)
        rows = len(jobs) * k
        projected = [_project_forecast(job.candidate.path, job.forecast.xy, steps) for job in jobs]
        width = max(max(s_f.shape[1] for s_f, _ in projected), 1)
        s_f = np.full((len(jobs), steps, width), -np.inf)
        d_f = np.zeros((len(jobs), steps, width))
        half_w, half_l, v_f = (np.zeros((len(jobs), width)) for _ in range(3))
        for j, ((s_j, d_j), job) in enumerate(zip(projected, jobs)):
            n = s_j.shape[1]
            s_f[j, :, :n], d_f[j, :, :n] = s_j, d_j
            if n:
                size = job.forecast.size
                half_w[j, :n], half_l[j, :n], v_f[j, :n] = size[:, 1] / 2, size[:, 0] / 2, job.forecast.v
        per_row = lambda a: np.repeat(a, k, axis=0)  # noqa: E731  (jobs, ...) -> (rows, ...)
        s_f, d_f, half_w, half_l, v_f = map(per_row, (s_f, d_f, half_w, half_l, v_f))
        s0, d0, settle = (
            per_row(np.array([getattr(job.candidate, name) for job in jobs], float)) for name in ("s0", "d0", "settle")
        )
        pulls_out = per_row(np.array([job.candidate.pulls_out for job in jobs], bool))
        any_pull_out = bool(pulls_out.any())

        def offset(distance: Array) -> Array:
            """The share (rows,) of each row's lateral offset left after ``distance`` m."""
            if not any_pull_out:
                return _decay(distance, settle)
            return np.where(pulls_out, _pull_out(distance, settle), _decay(distance, settle))

        v_targets = np.concatenate([job.targets for job in jobs])
        curve_speed = None
        if self.slows_for_curves:
            speeds = [self._curve_speeds(job.candidate.path) for job in jobs]
            longest = max(len(c) for c in speeds)
            curve_speed = per_row(np.stack([np.concatenate([c, np.full(longest - len(c), c[-1])]) for c in speeds]))
        s = np.empty((rows, steps + 1))
        v = np.empty((rows, steps + 1))
        acc = np.zeros((rows, steps + 1))
        s[:, 0], v[:, 0] = s0, per_row(np.array([job.ego_speed for job in jobs], float))
        row = np.arange(rows)
        stop_s = per_row(np.array([job.stop_s for job in jobs], float))
        stops = bool(np.isfinite(stop_s).any())
        idm = self.idm
        waits = per_row(np.array([job.candidate.overtake is not None and not job.candidate.change for job in jobs]))
        if waits.any():  # behind a vehicle to overtake: room to pull out
            idm = IDMParams(
                np.where(waits, OVERTAKE_WAIT_GAP, idm.min_gap), idm.headway, idm.a_max, idm.b_comfort, idm.exponent
            )
        for t in range(steps):
            d_ego = d0 * offset(s[:, t] - s0)
            lateral_ok = np.abs(d_f[:, t] - d_ego[:, None]) < EGO_WIDTH / 2 + half_w + 0.3  # (rows, A)
            ahead = s_f[:, t] - s[:, t][:, None]
            gap = np.where(lateral_ok & (ahead > 0), ahead - EGO_LENGTH / 2 - half_l, np.inf)
            j = gap.argmin(axis=1)
            g, lv = gap[row, j], v_f[row, j]
            v0 = v_targets
            if curve_speed is not None:
                index = np.minimum(np.maximum(s[:, t] / PATH_SPACING_M, 0).astype(int), curve_speed.shape[1] - 1)
                v0 = np.minimum(v_targets, curve_speed[row, index])
            a = np.minimum(
                np.maximum(idm_acceleration(v[:, t], v0, np.maximum(g, 0.0), lv, idm), -MAX_BRAKE), idm.a_max
            )
            if stops:  # a stop line (a light, giving way): the constant deceleration that stops the front at it
                a = np.minimum(a, _stopping_acceleration(v[:, t], stop_s - s[:, t] - EGO_LENGTH / 2))
            acc[:, t] = a
            v[:, t + 1] = np.maximum(v[:, t] + a * PLAN_DT, 0.0)
            s[:, t + 1] = s[:, t] + (v[:, t] + v[:, t + 1]) / 2 * PLAN_DT
        out = []
        for j, job in enumerate(jobs):
            cand = job.candidate
            mine = slice(j * k, (j + 1) * k)
            s_j = s[mine]
            d = cand.d0 * (_pull_out if cand.pulls_out else _decay)(s_j - cand.s0, cand.settle)
            xy, heading = cand.path.interpolate(s_j)
            normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
            slope = np.gradient(d, axis=1) / np.maximum(np.gradient(s_j, axis=1), 1e-3)
            out.append(ProposalRollout(s_j, v[mine], acc[mine], xy + d[..., None] * normal, heading + np.arctan(slope)))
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

    def score(
        self,
        obs: Observation,
        cand: Candidate,
        roll: ProposalRollout,
        forecast: Forecast,
        best_progress: float | None = None,
    ) -> tuple[Array, Array]:
        """Per proposal: the PDM-like score (K,) and the time (s) of its first collision (K,), inf if none.

        Progress is normalised by ``best_progress`` (m over the scored steps; overtaking: the best of all
        candidates), else by this candidate's best proposal; with it, and for a committed candidate, the TTC
        proxy counts only tracks within OVERTAKE_TTC_MARGIN of the ego's width sideways (a car passed in the
        next lane is not closed on)."""
        xy_f, heading_f, size_f, v_f = forecast.xy, forecast.heading, forecast.size, forecast.v
        k, steps = roll.s.shape[0], SCORED_STEPS
        collide = np.zeros(k, dtype=bool)
        first_collision = np.full(k, np.inf)
        if xy_f.shape[1]:
            ego_boxes = box_corners(
                roll.xy[:, 1 : steps + 1, 0],
                roll.xy[:, 1 : steps + 1, 1],
                roll.heading[:, 1 : steps + 1],
                EGO_LENGTH,
                EGO_WIDTH,
            )  # (K, T, 4, 2)
            other = box_corners(
                xy_f[:steps, :, 0],
                xy_f[:steps, :, 1],
                heading_f[None].repeat(steps, 0),
                size_f[None, :, 0],
                size_f[None, :, 1],
            )  # (T, A, 4, 2)
            hits = boxes_overlap(ego_boxes[:, :, None], other[None])  # (K, T, A)
            moving = roll.v[:, 1 : steps + 1, None] > 0.05  # a stopped ego is never at fault
            hits &= moving
            if np.isfinite(cand.stops_at):  # stopping at a line: a forecast running into the ego from behind is
                heading = roll.heading[:, 1 : steps + 1, None]  # that track's to avoid (nuPlan: not at fault)
                rel = xy_f[None, :steps] - roll.xy[:, 1 : steps + 1, None]  # (K, T, A, 2)
                behind = rel[..., 0] * np.cos(heading) + rel[..., 1] * np.sin(heading) < -EGO_LENGTH / 2
                first = hits.argmax(axis=1)  # (K, A): each track's first contact
                from_behind = np.take_along_axis(behind, first[:, None], axis=1)  # (K, 1, A)
                hits &= ~from_behind
            collide = hits.any(axis=(1, 2))
            any_t = hits.any(axis=2)
            first_collision = np.where(any_t.any(1), any_t.argmax(1) * PLAN_DT + PLAN_DT, np.inf)
        progress = roll.s[:, steps] - roll.s[:, 0]
        best = max(float(progress.max() if best_progress is None else best_progress), 1e-3)
        progress_score = np.clip(progress / best, 0, 1)
        # TTC proxy: time headway to the leader along the rollout.
        ttc_ok = np.ones(k, dtype=bool)
        if xy_f.shape[1]:
            d_xy = roll.xy[:, 1 : steps + 1, None, :] - xy_f[None, :steps]
            dist = np.linalg.norm(d_xy, axis=-1) - (EGO_LENGTH + size_f[None, None, :, 0]) / 2
            closing = roll.v[:, 1 : steps + 1, None] - v_f[None, None]
            ttc = np.where(closing > 0.1, dist / np.maximum(closing, 1e-3), np.inf)
            ahead = (
                d_xy
                * np.stack([np.cos(roll.heading[:, 1 : steps + 1]), np.sin(roll.heading[:, 1 : steps + 1])], -1)[
                    :, :, None
                ]
            ).sum(-1) < 0
            if best_progress is not None or cand.committed:  # a track beside the ego's path is passed, not closed on
                heading = roll.heading[:, 1 : steps + 1, None]
                lateral = np.abs(d_xy[..., 1] * np.cos(heading) - d_xy[..., 0] * np.sin(heading))
                ahead &= lateral < (EGO_WIDTH + size_f[None, None, :, 1]) / 2 + OVERTAKE_TTC_MARGIN
            ttc = np.where(ahead, ttc, np.inf)
            ttc_ok = ~(ttc < TTC_BOUND).any(axis=(1, 2))
        comfort = (roll.acc[:, :steps] >= -COMFORT_DECEL).all(axis=1)
        weighted = (5 * progress_score + 5 * ttc_ok + 2 * comfort) / 12
        on_route = cand.on_route or (cand.overtake is not None and cand.change != 0)
        factor = (1.0 if on_route else ROUTE_FACTOR_OFF) * (LANE_CHANGE_COST if cand.change else 1.0)
        return np.where(collide, 0.0, weighted * factor), first_collision

    def choose(
        self, obs: Observation, stream: str, proposals: Sequence[tuple[Candidate, ProposalRollout]], forecast: Forecast
    ) -> Array:
        """The best-scoring proposal among the candidates' rollouts, as an ego-frame plan (T, 3)."""
        v_ego = float(obs.ego_now.v)
        best_score, best = -1.0, None
        best_progress = None
        if any(cand.overtake is not None for cand, _ in proposals):
            best_progress = max(float((roll.s[:, SCORED_STEPS] - roll.s[:, 0]).max()) for _, roll in proposals)
        for cand, roll in proposals:
            scores, first_collision = self.score(obs, cand, roll, forecast, best_progress)
            k = int(np.argmax(scores))
            if scores[k] > best_score:
                best_score = float(scores[k])
                best = (cand, roll, k, float(first_collision[k]))
        assert best is not None
        cand, roll, k, first_collision = best
        if cand.change and stream not in self._committed:
            self._committed[stream] = LaneChange(cand.lanes[0], cand.change)
            if cand.overtake is not None and stream not in self._overtaking:
                origin = proposals[0][0].lanes[0]  # the first candidate follows the ego's own lane
                passed_at = self._passed_at(obs, origin, cand.overtake, np.inf)
                self._overtaking[stream] = Overtaking(origin, cand.overtake, passed_at)
        xy, heading = roll.xy[k, 1:], roll.heading[k, 1:]
        if first_collision <= EMERGENCY_TIME and v_ego <= EMERGENCY_SPEED:
            xy = np.repeat(roll.xy[k, :1], PLAN_STEPS, 0)  # emergency brake: stay
            heading = np.repeat(roll.heading[k, :1], PLAN_STEPS)
        return self._to_ego_frame(obs, xy, heading)

    @staticmethod
    def _to_ego_frame(obs: Observation, centre_xy: Array, heading: Array) -> Array:
        """Box-centre poses along the plan -> rear-axle poses in the ego frame (T, 3)."""
        rear = centre_to_rear_axle(centre_xy, heading)
        now = obs.ego_now
        local, local_h = to_frame(rear, heading, now.xy, float(now.heading))
        return np.concatenate([local, local_h[:, None]], axis=1)


def conflicts(roadmap: RoadMap, connector: int) -> list[tuple[Array, Polyline, float]]:
    """Where the paths of the approaches ``connector`` yields to meet it, once per map: for each path through a
    yielded approach lane and one of its successors, the connector's point nearest to it (2,), the path, and
    the arc length (m) along the path there; paths that come no nearer than CONFLICT_DISTANCE are left out."""
    key = ("conflicts", connector)
    cached = roadmap.derived.get(key)
    if cached is not None:
        return cached
    points = roadmap.lanes[connector].centerline.points
    out = []
    for approach in roadmap.lanes[connector].yield_to:
        for succ in roadmap.lanes[approach].successors or [None]:
            path = roadmap.path([approach] if succ is None else [approach, succ])
            gaps = np.linalg.norm(points[:, None] - path.points[None], axis=-1)  # (P, Q)
            i, j = np.unravel_index(int(gaps.argmin()), gaps.shape)
            if gaps[i, j] < CONFLICT_DISTANCE:
                out.append((points[i].copy(), path, float(path.s[j])))
    roadmap.derived[key] = out
    return out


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


def _stopping_acceleration(speed: Array, to_stop: Array) -> Array:
    """The acceleration (m/s^2, <= 0) that stops a front ``to_stop`` m (rows,) before its stop point at constant
    deceleration from ``speed`` (rows,) m/s: -v^2 / (2 d); -MAX_BRAKE at or past the point (holding there); inf
    where there is no stop point (to_stop inf). A planner that decided to stop brakes evenly, not as the IDM
    does near a standing obstacle (harder than its comfortable deceleration towards the end)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        need = -(speed**2) / (2 * np.maximum(to_stop, STOP_REACHED))
    return np.where(
        np.isfinite(to_stop), np.where(to_stop > STOP_REACHED, np.maximum(need, -MAX_BRAKE), -MAX_BRAKE), np.inf
    )


def _pull_out_distance(speed: float) -> float:
    """Distance (m) over which pulling out at ``speed`` (m/s) decays the lateral offset: PULL_OUT_TIME of driving,
    within PULL_OUT_DISTANCE (a lateral acceleration of about 2 x 3.5 m / PULL_OUT_TIME^2 = 1.1 m/s^2)."""
    return float(np.clip(speed * PULL_OUT_TIME, *PULL_OUT_DISTANCE))


def _pull_out(distance: Array, length: float | Array) -> Array:
    """1 -> 0 over ``length`` m as (1 - u)^2: leaving at slope -2/length, arriving tangentially."""
    u = np.clip(np.asarray(distance) / length, 0.0, 1.0)
    return (1 - u) ** 2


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

    def score(
        self,
        obs: Observation,
        cand: Candidate,
        roll: ProposalRollout,
        forecast: Forecast,
        best_progress: float | None = None,
    ) -> tuple[Array, Array]:
        k = roll.s.shape[0]
        return np.ones(k), np.full(k, np.inf)  # nothing to choose between, no emergency brake
