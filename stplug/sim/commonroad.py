"""CommonRoad scenario files as stplug.sim scenarios (the optional extra ``stplug[commonroad]``: commonroad-io).

    from stplug.sim.commonroad import load_commonroad
    scenarios = load_commonroad("USA_US101-3_3_T-1.xml")        # one Scenario per planning problem
    logs = [generate_log(s) for s in scenarios]                  # recorded traffic, the expert as the ego
    rollouts = run_closed_loop(logs, planner, reactive=False)

Nothing here imports commonroad-io until a file is opened. The mapping:

- lanelets -> ``Lane``s with the lanelet's id: the centreline (midway between the left and right
  bounds, resampled every LANE_SPACING m), the mean width, successors / predecessors, left / right
  neighbours of the same direction (``Lane.left`` / ``right``: what lane changes may use) and of the
  opposite direction (``left_oncoming`` / ``right_oncoming``); the lanelets an intersection's
  incomings lead into are connectors; the speed limit is the lanelet's MAX_SPEED sign where it has
  one, else DEFAULT_SPEED_LIMITS by lanelet type (URBAN_SPEED_LIMIT when the type is not listed).
- dynamic obstacles -> agents: the recorded states (position = the shape's centre, orientation,
  velocity) resampled to the world's 0.1 s (positions, unwrapped headings and speeds interpolated
  linearly, so the recorded times are met exactly) are the log, replayed in non-reactive mode.
  Before the scenario's first time step nothing is recorded: the 2 s of history an observation
  needs are the first state extrapolated backwards at constant speed and heading. After an
  obstacle's last recorded step it is gone (invalid). Cars, trucks, buses, motorcycles and
  bicycles are vehicles, pedestrians pedestrians. In reactive mode the vehicles recorded from the
  first step drive as IDM agents from their first state along the path their recording takes
  (continued along the lanelets' successors after it ends); the others replay their recording.
- static obstacles -> at their position: parked vehicles (a vehicle type: parkedVehicle, car, truck,
  ...) as vehicles at speed 0 (agents.PARKED), the others (construction zones, pillars, unknown ...)
  as static road objects.
- the planning problem -> the ego's initial state (the position is the vehicle's centre, as
  CommonRoad states it; the world keeps the rear axle) and the route: the shortest lanelet chain
  by length through successors from the start lanelet to a goal lanelet (the goal's lanelets, or
  those containing its shape's centre); without a goal position, the longest successor chain
  ahead. A goal that needs a lane change is reached over the same-direction neighbours: the route
  is then the chain from the lanelet the last change lands on. The goal is kept on the scenario.
- time: files at another step than 0.1 s (DEU_A9-3_1_T-1 is at 0.2 s) are resampled. The
  scenario lasts as long as the recording (at least MIN_DURATION).

Anything that cannot be mapped (a lanelet without bounds, an obstacle with no states, a planning
problem starting off every lanelet, a file commonroad-io cannot read) is a CommonRoadError naming
the file and the element; nothing partial is returned.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import logging
import math
import os
import re
import tempfile
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..conventions import DT
from .agents import PARKED, PATH_SPACING, PEDESTRIAN, STATIC, VEHICLE
from .ego import EgoState
from .geometry import Array, Polyline, extrapolated_back, resample
from .observation import HISTORY_STEPS
from .roadmap import LANE_SPACING, Lane, MapError, RoadMap
from .scenarios import AgentSpec, Scenario
from .state import AgentStates, centre_to_rear_axle, rear_axle_to_centre

URBAN_SPEED_LIMIT = 50 / 3.6  # m/s
DEFAULT_SPEED_LIMITS = {  # m/s by CommonRoad lanelet type, where the lanelet has no MAX_SPEED sign
    "interstate": 130 / 3.6,
    "highway": 130 / 3.6,
    "country": 100 / 3.6,
    "urban": URBAN_SPEED_LIMIT,
    "intersection": URBAN_SPEED_LIMIT,
    "driveWay": 30 / 3.6,
    "busLane": URBAN_SPEED_LIMIT,
    "accessRamp": 80 / 3.6,
    "exitRamp": 80 / 3.6,
    "shoulder": 60 / 3.6,
}
VEHICLE_TYPES = {
    "car",
    "truck",
    "bus",
    "motorcycle",
    "bicycle",
    "priorityVehicle",
    "taxi",
    "parkedVehicle",
    "unknown",
    "train",
}
PEDESTRIAN_TYPES = {"pedestrian"}
PARKED_TYPES = VEHICLE_TYPES - {"unknown"}  # static obstacles of these types are parked vehicles
MIN_DURATION = 1.0  # s
CONTINUATION = 200.0  # m of lanelets followed past the end of a recorded path
TIME_TOLERANCE = 1e-9  # s
BUNDLED_FOLDER = Path(__file__).resolve().parent / "data" / "commonroad"  # real files shipped with the package


def bundled_files() -> list[Path]:
    """The real CommonRoad scenario files shipped with stplug (BSD-3, see the folder's README), sorted."""
    return sorted(BUNDLED_FOLDER.glob("*.xml"))


class CommonRoadError(ValueError):
    """A CommonRoad file or one of its elements that cannot be mapped (names both)."""


@dataclass(frozen=True)
class RecordedTraffic:
    """The file's dynamic obstacles as the world sees them.

    states    (F, A) AgentStates every 0.1 s from frame 0 = the scenario's first time step
    ids       (A,) the obstacles' CommonRoad ids
    reactive  (A,) bool: vehicles recorded from the first step (IDM agents in reactive mode)
    """

    states: AgentStates
    ids: tuple[int, ...]
    reactive: Array


@dataclass(frozen=True)
class Goal:
    """The planning problem's goal: lanelets (may be empty), a centre point (or None) and a time window (s)."""

    lanelets: tuple[int, ...]
    centre: Array | None
    time: tuple[float, float] | None


def _reader() -> Any:
    try:
        from commonroad.common.file_reader import CommonRoadFileReader
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError('reading CommonRoad files needs commonroad-io: pip install "stplug[commonroad]"') from err
    return CommonRoadFileReader


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """commonroad-io's chatter silenced (printed lines, warnings, log records): it reports every deprecated tag
    of older files, and the mapping it applies is what we want; failures still raise."""
    with (
        contextlib.redirect_stdout(io.StringIO()),
        contextlib.redirect_stderr(io.StringIO()),
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore")
        logging.disable(logging.WARNING)
        try:
            yield
        finally:
            logging.disable(logging.NOTSET)


Z_COORDINATE = re.compile(rb"\s*<z>[^<]*</z>")  # a point's height: the world is planar, so it is dropped


def _open(path: Path) -> tuple[Any, Any]:
    """The scenario and planning problems of a CommonRoad file; points given in 3-D are read in the plane."""
    if not path.is_file():
        raise CommonRoadError(f"{path}: no such CommonRoad file")
    reader = _reader()
    data = path.read_bytes()
    try:
        with _quiet(), tempfile.TemporaryDirectory() as folder:
            if Z_COORDINATE.search(data):
                planar = Path(folder) / path.name
                planar.write_bytes(Z_COORDINATE.sub(b"", data))
                return reader(str(planar)).open()
            return reader(str(path)).open()
    except Exception as err:  # noqa: BLE001 - any parse failure is the file's fault
        raise CommonRoadError(f"{path}: commonroad-io cannot read it ({type(err).__name__}: {err})") from err


# --------------------------------------------------------------------------------------- lanelets
def _speed_limits(network: Any) -> dict[int, float]:
    """MAX_SPEED signs by lanelet id (m/s)."""
    signs = {}
    for sign in network.traffic_signs:
        for element in sign.traffic_sign_elements:
            if str(element.traffic_sign_element_id).endswith("MAX_SPEED") and element.additional_values:
                signs[sign.traffic_sign_id] = float(element.additional_values[0])
    limits = {}
    for lanelet in network.lanelets:
        found = [signs[s] for s in lanelet.traffic_signs if s in signs]
        if found:
            limits[lanelet.lanelet_id] = min(found)
    return limits


def _default_limit(lanelet: Any) -> float:
    types = [getattr(t, "value", str(t)) for t in (lanelet.lanelet_type or ())]
    known = [DEFAULT_SPEED_LIMITS[t] for t in types if t in DEFAULT_SPEED_LIMITS]
    return max(known) if known else URBAN_SPEED_LIMIT


def _connectors(network: Any) -> set[int]:
    """The lanelets an intersection's incomings lead into, and those typed "intersection"."""
    out: set[int] = {
        lanelet.lanelet_id
        for lanelet in network.lanelets
        if any(getattr(t, "value", str(t)) == "intersection" for t in (lanelet.lanelet_type or ()))
    }
    for intersection in network.intersections:
        for incoming in intersection.incomings:
            for name in ("outgoing_right", "outgoing_straight", "outgoing_left"):
                out |= set(getattr(incoming, name, None) or ())
    return out


def _lanes(path: Path, network: Any) -> dict[int, Lane]:
    limits, connectors = _speed_limits(network), _connectors(network)
    lanes = {}
    for lanelet in network.lanelets:
        where = f"{path}: lanelet {lanelet.lanelet_id}"
        left, right = np.asarray(lanelet.left_vertices, float), np.asarray(lanelet.right_vertices, float)
        if left.ndim != 2 or right.ndim != 2 or len(left) < 2 or len(right) < 2 or left.shape != right.shape:
            raise CommonRoadError(
                f"{where} needs a left and a right bound of >= 2 vertices each, found {left.shape} and {right.shape}"
            )
        centre = (left + right) / 2
        if np.linalg.norm(np.diff(centre, axis=0), axis=1).sum() < 1e-3:
            raise CommonRoadError(f"{where} has a centreline of zero length")
        width = float(np.linalg.norm(left - right, axis=1).mean())
        same_left = lanelet.adj_left if lanelet.adj_left is not None and lanelet.adj_left_same_direction else None
        same_right = lanelet.adj_right if lanelet.adj_right is not None and lanelet.adj_right_same_direction else None
        # resampled every LANE_SPACING m, unless the vertices are that dense already (a file stplug wrote)
        dense = np.linalg.norm(np.diff(centre, axis=0), axis=1).max() <= LANE_SPACING * (1 + 1e-6)
        lanes[lanelet.lanelet_id] = Lane(
            lanelet.lanelet_id,
            Polyline(centre if dense else resample(centre, LANE_SPACING)),
            width,
            limits.get(lanelet.lanelet_id, _default_limit(lanelet)),
            successors=list(lanelet.successor or ()),
            predecessors=list(lanelet.predecessor or ()),
            left=same_left,
            right=same_right,
            is_connector=lanelet.lanelet_id in connectors,
            left_oncoming=lanelet.adj_left
            if lanelet.adj_left is not None and not lanelet.adj_left_same_direction
            else None,
            right_oncoming=(
                lanelet.adj_right if lanelet.adj_right is not None and not lanelet.adj_right_same_direction else None
            ),
        )
    if not lanes:
        raise CommonRoadError(f"{path}: the lanelet network has no lanelets")
    for lane in lanes.values():  # drop links to lanelets the file does not hold (CommonRoad tolerates them)
        lane.successors = [s for s in lane.successors if s in lanes]
        lane.predecessors = [p for p in lane.predecessors if p in lanes]
        for side in ("left", "right", "left_oncoming", "right_oncoming"):
            if getattr(lane, side) not in lanes:
                setattr(lane, side, None)
    return lanes


# --------------------------------------------------------------------------------------- obstacles
def _resample_track(times: Array, xy: Array, heading: Array, v: Array, frames: int) -> tuple[Array, Array]:
    """One recording onto the 0.1 s grid 0 .. frames-1: states (frames, 5) and valid (frames,)."""
    grid = np.arange(frames) * DT
    valid = (grid >= times[0] - TIME_TOLERANCE) & (grid <= times[-1] + TIME_TOLERANCE)
    unwrapped = np.unwrap(heading)
    out = np.zeros((frames, 5))
    if valid.any():
        g = np.clip(grid[valid], times[0], times[-1])
        out[valid, 0] = np.interp(g, times, xy[:, 0])
        out[valid, 1] = np.interp(g, times, xy[:, 1])
        out[valid, 2] = np.interp(g, times, unwrapped)
        out[valid, 3] = np.interp(g, times, v)
        out[valid, 4] = 1.0
    return out, valid


def _obstacle_track(path: Path, obstacle: Any, dt: float) -> tuple[Array, Array, Array, Array]:
    """Times (s from the file's step 0), centres (N, 2), orientations (N,), speeds (N,) of one obstacle."""
    states = [obstacle.initial_state]
    prediction = getattr(obstacle, "prediction", None)
    trajectory = getattr(prediction, "trajectory", None)
    if trajectory is not None:
        first = _value(obstacle.initial_state.time_step)
        states += [s for s in trajectory.state_list if _value(s.time_step) > first]
    where = f"{path}: obstacle {obstacle.obstacle_id}"
    try:
        times = np.array([_value(s.time_step) * dt for s in states])
        xy = np.array([_point(s.position) for s in states]).reshape(len(states), 2)
        heading = np.array([_value(s.orientation) for s in states])
        v = np.array([_value(getattr(s, "velocity", 0.0) or 0.0) for s in states])
    except (AttributeError, TypeError, ValueError) as err:
        raise CommonRoadError(f"{where} has states without position, orientation or time ({err})") from err
    if not len(times) or not np.all(np.isfinite(xy)) or np.any(np.diff(times) <= 0):
        raise CommonRoadError(f"{where}: no usable states (times must increase, positions be finite)")
    return times, xy, heading, v


def _value(value: Any) -> float:
    """A number, or the middle of an interval (files of 2018 give uncertain values as intervals)."""
    if hasattr(value, "start") and hasattr(value, "end"):
        return (float(value.start) + float(value.end)) / 2
    return float(value)


def _point(position: Any) -> Array:
    """A state's position: a point, or the centre of a shape (files of 2018 give uncertain positions as shapes)."""
    centre = getattr(position, "center", None)
    if centre is not None:
        if hasattr(centre, "x"):  # a shapely point
            return np.array([float(centre.x), float(centre.y)])
        return np.asarray(centre, float).reshape(-1)[:2]
    return np.asarray(position, float).reshape(2)


def _type_name(obstacle: Any) -> str:
    return getattr(obstacle.obstacle_type, "value", str(obstacle.obstacle_type))


def _kind(obstacle: Any) -> int:
    return PEDESTRIAN if _type_name(obstacle) in PEDESTRIAN_TYPES else VEHICLE


def _static_kind(obstacle: Any) -> int:
    return PARKED if _type_name(obstacle) in PARKED_TYPES else STATIC


def _size(path: Path, obstacle: Any) -> tuple[float, float]:
    shape = obstacle.obstacle_shape
    length, width = getattr(shape, "length", None), getattr(shape, "width", None)
    if length is None or width is None:
        radius = getattr(shape, "radius", None)
        if radius is None:
            raise CommonRoadError(
                f"{path}: obstacle {obstacle.obstacle_id} has a {type(shape).__name__} shape; "
                "rectangles and circles are supported"
            )
        length = width = 2 * float(radius)
    return float(length), float(width)


def _continued_path(roadmap: RoadMap, xy: Array) -> Array:
    """The recorded positions as a path, continued along the lanelets' first successors, then straight."""
    points = xy if len(xy) >= 2 else np.concatenate([xy, xy + [[0.1, 0.0]]])
    lane = roadmap.nearest_lane(points[-1])
    s_end, _ = roadmap.lanes[lane].centerline.project(points[-1])
    tail = [roadmap.lanes[lane].centerline.points[roadmap.lanes[lane].centerline.s > float(s_end) + 1.0]]
    length, seen = 0.0, {lane}
    while length < CONTINUATION and roadmap.lanes[lane].successors:
        lane = roadmap.lanes[lane].successors[0]
        if lane in seen:
            break
        seen.add(lane)
        tail.append(roadmap.lanes[lane].centerline.points)
        length += roadmap.lanes[lane].centerline.length
    joined = np.concatenate([points] + [t for t in tail if len(t)])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(joined, axis=0), axis=1) > 1e-6])
    path = resample(joined[keep], PATH_SPACING)
    return path if len(path) >= 2 else np.concatenate([path, path + [[PATH_SPACING, 0.0]]])


# ------------------------------------------------------------------------------------------ route
def _lanelets_at(roadmap: RoadMap, xy: Array) -> list[int]:
    return [int(i) for i in roadmap.lanes_containing(np.asarray(xy, float)[None], margin=0.5)[0]]


def _route(where: str, roadmap: RoadMap, start_xy: Array, heading: float, goal: Goal) -> tuple[int, ...]:
    """The lanelet route of a planning problem; ``where`` (file and problem) opens every error message."""
    if not _lanelets_at(roadmap, start_xy):
        raise CommonRoadError(
            f"{where}: the planning problem starts at {np.round(start_xy, 2).tolist()}, off every lanelet"
        )
    start = roadmap.nearest_lane(start_xy, heading)
    targets = set(goal.lanelets)
    if not targets and goal.centre is not None:
        targets = set(_lanelets_at(roadmap, goal.centre))
    if not targets:  # no goal position: the longest chain of successors ahead
        return _longest_chain(roadmap, start)
    # Dijkstra over successors (cost: length) and same-direction lane changes (cost: LANE_CHANGE_COST), from
    # every lanelet that holds the start and runs within 90 degrees of the ego's heading (lanelets overlap
    # inside intersections: the one that leads to the goal is the start)
    sources = [start]
    for lane in _lanelets_at(roadmap, start_xy):
        s_here, _ = roadmap.lanes[lane].centerline.project(start_xy)
        if lane != start and np.cos(float(roadmap.lanes[lane].centerline.heading_at(s_here)) - heading) > 0:
            sources.append(lane)
    best: dict[int, float] = {lane: 0.0 for lane in sources}
    parent: dict[int, tuple[int, bool]] = {}
    queue = [(0.0, lane) for lane in sources]
    heapq.heapify(queue)
    while queue:
        cost, lane = heapq.heappop(queue)
        if lane in targets:
            chain = [lane]
            while chain[-1] in parent:
                previous, lateral = parent[chain[-1]]
                if lateral:
                    break  # the route starts where the last lane change lands
                chain.append(previous)
            return tuple(reversed(chain))
        if cost > best.get(lane, math.inf):
            continue
        here = roadmap.lanes[lane]
        steps = [(s, here.centerline.length, False) for s in here.successors]
        steps += [(n, LANE_CHANGE_COST, True) for n in (here.left, here.right) if n is not None]
        for nxt, length, lateral in steps:
            total = cost + length
            if total < best.get(nxt, math.inf):
                best[nxt], parent[nxt] = total, (lane, lateral)
                heapq.heappush(queue, (total, nxt))
    raise CommonRoadError(
        f"{where}: no lanelet path from the start lanelets {sources} to the goal lanelets {sorted(targets)}"
    )


LANE_CHANGE_COST = 30.0  # m: a lane change costs as much as this much driving, in the route search


def _longest_chain(roadmap: RoadMap, start: int) -> tuple[int, ...]:
    chain, lane = [start], start
    while roadmap.lanes[lane].successors:
        nxt = max(roadmap.lanes[lane].successors, key=lambda s: roadmap.lanes[s].centerline.length)
        if nxt in chain:
            break
        chain.append(nxt)
        lane = nxt
    return tuple(chain)


def _goal(problem: Any, dt: float, first_step: int) -> Goal:
    lanelets: set[int] = set()
    for ids in (problem.goal.lanelets_of_goal_position or {}).values():
        lanelets |= set(ids)
    centres, times = [], []
    for state in problem.goal.state_list:
        position = getattr(state, "position", None)
        if position is not None and getattr(position, "center", None) is not None:
            centres.append(_point(position))
        step = getattr(state, "time_step", None)
        if step is not None:
            times.append(((step.start - first_step) * dt, (step.end - first_step) * dt))
    time = (min(t[0] for t in times), max(t[1] for t in times)) if times else None
    return Goal(tuple(sorted(lanelets)), np.mean(centres, axis=0) if centres else None, time)


# ------------------------------------------------------------------------------------------- load
COMMONROAD_PROTOCOL_DURATION = 20.0  # s: the CommonRoad protocol's closed loop (IR-STP, LHPF)


def load_commonroad(path: str | os.PathLike[str], duration: float | None = None) -> list[Scenario]:
    """Every planning problem of a CommonRoad file as a Scenario (see the module docstring).

    duration  s of closed loop; None: the recording's length (obstacles are gone once their
              recording ends; the CommonRoad protocol runs COMMONROAD_PROTOCOL_DURATION)."""
    path = Path(path)
    if duration is not None and not (isinstance(duration, (int, float)) and 0 < duration < math.inf):
        raise ValueError(f"duration must be a positive number of seconds or None, got {duration!r}")
    scenario, problems = _open(path)
    dt = float(scenario.dt)
    if not dt > 0:
        raise CommonRoadError(f"{path}: time step {dt!r} s; expected a positive step")
    benchmark = str(getattr(scenario, "scenario_id", path.stem))
    try:
        roadmap = RoadMap(_lanes(path, scenario.lanelet_network), name=benchmark).validate()
    except MapError as err:
        raise CommonRoadError(f"{path}: {err}") from err
    problem_list = list(problems.planning_problem_dict.values())
    if not problem_list:
        raise CommonRoadError(f"{path}: no planning problem")
    # dynamic and static obstacles in one list, ordered by id (the order a file stplug wrote keeps its agents in)
    obstacles = sorted([*scenario.dynamic_obstacles, *scenario.static_obstacles], key=lambda o: int(o.obstacle_id))
    static_ids = {id(o) for o in scenario.static_obstacles}
    is_static = [id(o) in static_ids for o in obstacles]
    tracks = [None if static else _obstacle_track(path, o, dt) for o, static in zip(obstacles, is_static)]
    out = []
    for problem in problem_list:
        where = f"{path}: planning problem {problem.planning_problem_id}"
        initial = problem.initial_state
        first_step = int(round(_value(initial.time_step)))
        t0 = first_step * dt
        ends = [track[0][-1] - t0 for track in tracks if track is not None] + [0.0]
        goal = _goal(problem, dt, first_step)
        length = (
            float(duration)
            if duration is not None
            else max(max(ends), goal.time[1] if goal.time else 0.0, MIN_DURATION)
        )
        frames = HISTORY_STEPS + int(round(length / DT)) + 1
        states = np.zeros((frames, len(obstacles), 5))
        reactive = np.zeros(len(obstacles), bool)
        specs = []
        for a, (obstacle, recording) in enumerate(zip(obstacles, tracks)):
            if recording is None:  # a static obstacle: where it stands, for the whole scenario
                xy = _point(obstacle.initial_state.position)
                heading_s = _value(obstacle.initial_state.orientation)
                direction = np.array([np.cos(heading_s), np.sin(heading_s)])
                specs.append(
                    AgentSpec(
                        _static_kind(obstacle),
                        _size(path, obstacle),
                        np.stack([xy, xy + direction * PATH_SPACING]),
                        0.0,
                        0.0,
                        v0=0.0,
                    )
                )
                states[:, a, :2], states[:, a, 2], states[:, a, 4] = xy, heading_s, 1.0
                continue
            times, xy, heading, v = recording
            track, valid = _resample_track(times - t0, xy, heading, v, frames - HISTORY_STEPS)
            states[HISTORY_STEPS:, a] = track
            if valid[0]:  # recorded from the start: 2 s of history extrapolated backwards
                states[:HISTORY_STEPS, a, :2] = extrapolated_back(*track[0, :4], HISTORY_STEPS, DT)
                states[:HISTORY_STEPS, a, 2:] = track[0, 2:]
            kind = _kind(obstacle)
            reactive[a] = bool(valid[0]) and kind == VEHICLE
            if not valid.any():
                raise CommonRoadError(
                    f"{path}: obstacle {obstacle.obstacle_id} is recorded only outside planning "
                    f"problem {problem.planning_problem_id}'s time"
                )
            recorded = track[valid, :2]
            agent_path = (
                _continued_path(roadmap, recorded)
                if kind == VEHICLE
                else resample(
                    recorded if len(recorded) >= 2 else np.concatenate([recorded, recorded + [[0.1, 0.0]]]),
                    PATH_SPACING,
                )
            )
            first = track[valid][0]
            specs.append(
                AgentSpec(kind, _size(path, obstacle), agent_path, 0.0, float(first[3]), v0=float(max(v.max(), 1.0)))
            )
        centre = _point(initial.position)
        heading = _value(initial.orientation)
        rear = centre_to_rear_axle(centre, np.asarray(heading))
        ego = EgoState(float(rear[0]), float(rear[1]), heading, _value(getattr(initial, "velocity", 0.0) or 0.0))
        route = _route(where, roadmap, centre, heading, goal)
        recorded_traffic = RecordedTraffic(AgentStates(states), tuple(int(o.obstacle_id) for o in obstacles), reactive)
        out.append(
            Scenario(
                benchmark,
                int(problem.planning_problem_id),
                roadmap,
                route,
                ego,
                specs,
                length,
                recorded=recorded_traffic,
                goal=goal,
                source=str(path),
            )
        )
    return out


# ------------------------------------------------------------------- generated intersection scenes
INTERSECTION_TYPES = ("starting_left_turn", "starting_right_turn", "starting_straight_intersection_traversal")
INTERSECTION_SEEDS = 18  # per type: 3 x 18 = the paper's 54 intersection scenarios


def intersection_scenarios(
    seeds: Sequence[int] = range(INTERSECTION_SEEDS), duration: float = COMMONROAD_PROTOCOL_DURATION
) -> list[Scenario]:
    """Generated intersection scenes for the CommonRoad protocol (LHPF evaluates L-PGP on 54 of them):
    every intersection type of stplug.sim x ``seeds``, ``duration`` s each. ``to_commonroad`` writes any of
    them as a CommonRoad file."""
    from .scenarios import make_scenario

    return [make_scenario(t, int(seed), duration) for t in INTERSECTION_TYPES for seed in seeds]


# ------------------------------------------------------------------------------------------ write
WRITE_AUTHOR = "stplug.sim"
LANELET_ID_OFFSET = 1  # CommonRoad ids are positive: lane i of a generated map is written as lanelet i + 1
WRITE_DECIMALS = 10  # digits after the point in written coordinates (commonroad-io's default, 4, rounds to 0.1 mm)


def to_commonroad(log: Any, path: str | os.PathLike[str]) -> Path:
    """Write a scenario (or its Log) as a CommonRoad 2020a file that CommonRoad's own tools open.

    Lanes become lanelets (bounds at half the lane's width either side of the centreline;
    connectors typed "intersection"; each lane's speed limit a virtual MAX_SPEED sign), the logged
    agents from the scenario's start become dynamic obstacles (vehicles as cars, pedestrians;
    parked vehicles and static objects as static obstacles of types parkedVehicle and unknown), the ego's start a planning problem whose goal is the
    route's last lane over the scenario's duration. Lane i is written as lanelet ``lanelet_id(i)``
    (= i + 1: commonroad-io ignores links to a lanelet 0). ``load_commonroad`` reads it back with the
    same lanes (ids shifted so), agent states and route; the round trip is tested to 1e-6. Written
    atomically."""
    from .scenarios import Scenario as _Scenario
    from .world import Log, generate_log

    if isinstance(log, _Scenario):
        log = generate_log(log)
    if not isinstance(log, Log):
        raise TypeError(f"to_commonroad needs a Scenario or a Log, got {type(log).__name__}")
    _reader()  # the clear ImportError when commonroad-io is missing
    import shapely
    from commonroad.common.common_lanelet import LaneletType
    from commonroad.common.file_writer import CommonRoadFileWriter, OverwriteExistingFile
    from commonroad.common.util import FileFormat, Interval
    from commonroad.geometry.obstacle_shapes.rect_obstacle_shape import RectObstacleShape
    from commonroad.geometry.occupancy.occupancy_group import OccupancyGroup
    from commonroad.geometry.occupancy.rect_occupancy import RectOccupancy
    from commonroad.planning.goal import GoalRegion
    from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
    from commonroad.prediction.prediction import TrajectoryPrediction
    from commonroad.scenario.lanelet import Lanelet
    from commonroad.scenario.obstacle import DynamicObstacle, ObstacleType, StaticObstacle
    from commonroad.scenario.scenario import Scenario as CRScenario
    from commonroad.scenario.scenario import ScenarioID, Tag
    from commonroad.scenario.state import CustomState, InitialState
    from commonroad.scenario.traffic_sign import TrafficSign, TrafficSignElement, TrafficSignIDZamunda
    from commonroad.scenario.trajectory import Trajectory

    from ..utils import write_file_atomic

    scenario = log.scenario
    roadmap = scenario.roadmap
    cr = CRScenario(DT, ScenarioID(country_id="ZAM", map_name=_map_name(scenario.name), map_id=1))
    next_id = max([lanelet_id(i) for i in roadmap.lanes] + [0]) + 1
    lanelets, signs = [], []
    for lane in roadmap.lanes.values():
        left, right = lane.boundaries()
        adj_left, same_left = (lane.left, True) if lane.left is not None else (lane.left_oncoming, False)
        adj_right, same_right = (lane.right, True) if lane.right is not None else (lane.right_oncoming, False)
        sign_id = None
        if np.isfinite(lane.speed_limit):
            sign_id = next_id
            next_id += 1
            signs.append(
                TrafficSign(
                    sign_id,
                    [TrafficSignElement(TrafficSignIDZamunda.MAX_SPEED, [repr(float(lane.speed_limit))])],
                    {lanelet_id(lane.id)},
                    lane.centerline.points[0].copy(),
                    virtual=True,
                )
            )
        lanelets.append(
            Lanelet(
                left,
                lane.centerline.points.copy(),
                right,
                lanelet_id(lane.id),
                predecessor=[lanelet_id(i) for i in lane.predecessors],
                successor=[lanelet_id(i) for i in lane.successors],
                adjacent_left=None if adj_left is None else lanelet_id(adj_left),
                adjacent_left_same_direction=same_left if adj_left is not None else None,
                adjacent_right=None if adj_right is None else lanelet_id(adj_right),
                adjacent_right_same_direction=same_right if adj_right is not None else None,
                lanelet_type={LaneletType.INTERSECTION if lane.is_connector else LaneletType.URBAN},
                traffic_signs={sign_id} if sign_id is not None else None,
            )
        )
    cr.add_objects(lanelets)
    for sign in signs:
        cr.add_objects(sign, lanelet_ids=set(sign.first_occurrence))
    start, steps = log.start, int(round(scenario.duration / DT))
    agents = log.agents[start : start + steps + 1]
    for a in range(agents.shape[1]):
        track = agents[:, a]
        valid = np.flatnonzero(track.valid > 0)
        if not len(valid):
            continue
        length, width = (float(x) for x in log.size[a])
        shape = RectObstacleShape(width=width, length=length)
        obstacle_id = next_id
        next_id += 1

        def state(k: int, initial: bool = False) -> Any:
            kind = InitialState if initial else CustomState
            return kind(
                time_step=int(k),
                position=np.array([track.x[k], track.y[k]]),
                orientation=float(track.heading[k]),
                velocity=float(track.v[k]),
                **({"acceleration": 0.0, "yaw_rate": 0.0, "slip_angle": 0.0} if initial else {}),
            )

        if log.kind[a] in (STATIC, PARKED):
            obstacle_type = ObstacleType.PARKED_VEHICLE if log.kind[a] == PARKED else ObstacleType.UNKNOWN
            cr.add_objects(StaticObstacle(obstacle_id, obstacle_type, shape, state(valid[0], True)))
            continue
        obstacle_type = ObstacleType.PEDESTRIAN if log.kind[a] == PEDESTRIAN else ObstacleType.CAR
        first = int(valid[0])
        run = valid[: np.argmax(np.diff(np.concatenate([valid, [valid[-1] + 2]])) > 1) + 1]  # the first visible run
        states = [state(k) for k in run[1:]]
        prediction = TrajectoryPrediction(Trajectory(first + 1, states), shape) if states else None
        cr.add_objects(DynamicObstacle(obstacle_id, obstacle_type, shape, state(first, True), prediction))
    ego = log.ego[start]
    centre = rear_axle_to_centre(np.array([ego.x, ego.y]), np.asarray(ego.heading))
    initial = InitialState(
        time_step=0,
        position=centre,
        orientation=float(ego.heading),
        velocity=float(ego.v),
        acceleration=0.0,
        yaw_rate=0.0,
        slip_angle=0.0,
    )
    goal_lane = scenario.route[-1] if scenario.route else roadmap.nearest_lane(centre)
    end_xy, end_heading = roadmap.lanes[goal_lane].centerline.interpolate(
        roadmap.lanes[goal_lane].centerline.length / 2
    )
    area = OccupancyGroup(
        (
            RectOccupancy(
                shapely.Point(*end_xy),
                roadmap.lanes[goal_lane].width,
                roadmap.lanes[goal_lane].centerline.length,
                float(end_heading),
            ),
        )
    )
    goal = GoalRegion([CustomState(time_step=Interval(0, steps), position=area)], {0: [lanelet_id(goal_lane)]})
    problems = PlanningProblemSet([PlanningProblem(max(next_id, 1), initial, goal)])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.writing.xml")
    try:
        with _quiet():
            CommonRoadFileWriter(
                cr,
                problems,
                author=WRITE_AUTHOR,
                affiliation=WRITE_AUTHOR,
                source=f"{WRITE_AUTHOR} {scenario.name}",
                tags={Tag.URBAN},
                decimal_precision=WRITE_DECIMALS,
                file_format=FileFormat.XML,
            ).write_to_file(str(tmp), OverwriteExistingFile.ALWAYS)
        write_file_atomic(path, tmp.read_bytes())
    finally:
        tmp.unlink(missing_ok=True)
    return path


def lanelet_id(lane: int) -> int:
    """The CommonRoad id a written lane gets: its id + LANELET_ID_OFFSET (commonroad-io drops links to id 0)."""
    return int(lane) + LANELET_ID_OFFSET


def _map_name(name: str) -> str:
    """A CommonRoad map name from a scenario name (letters only, as benchmark ids need)."""
    return "".join(ch for ch in name.title() if ch.isalpha())[:30] or "Stplug"
