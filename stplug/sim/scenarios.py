"""Scenario types: Val14's 14 (SCENARIO_TYPES) and the commitment scenes (COMMITMENT_TYPES), each a pure
function of (type, seed).

The commitment scenes ask for one decision that must then be held: overtaking a stopped car, a lane change
that must be made before the route leaves, an unprotected turn across oncoming traffic, a light that turns
amber. They are not among SCENARIO_TYPES, which define every default training and evaluation set.

A Scenario holds the map, the ego's route and start, and the other agents'
starting states, paths and driver parameters; stplug.sim.world.generate_log runs it with the
expert to make the log. The state given is the one at the log's first frame,
2 s (HISTORY) before the closed-loop start.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import maps
from .agents import PARKED, PATH_SPACING, PEDESTRIAN, VEHICLE
from .ego import EGO_LENGTH, EgoState
from .geometry import Array, Polyline, resample
from .roadmap import Crosswalk, MapError, RoadMap
from .state import centre_to_rear_axle
from .traffic_lights import AMBER, GREEN, RED, TrafficLight, TrafficLightError, TrafficLights

# The 14 Val14 types; the position of a type numbers its random stream (make_scenario), so the order is fixed.
SCENARIO_TYPES = (
    "following_lane_with_lead",
    "stopping_with_lead",
    "behind_long_vehicle",
    "changing_lane",
    "near_multiple_vehicles",
    "stationary_in_traffic",
    "high_magnitude_speed",
    "low_magnitude_speed",
    "high_lateral_acceleration",
    "starting_left_turn",
    "starting_right_turn",
    "starting_straight_intersection_traversal",
    "waiting_for_pedestrian_to_cross",
    "traversing_pickup_dropoff",
)
# Scenes where a decision must be made once and held; their random streams follow SCENARIO_TYPES' (ALL_TYPES).
COMMITMENT_TYPES = (
    "overtaking_stopped_vehicle",
    "amber_light_dilemma",
    "lane_change_before_exit",
    "unprotected_left_turn",
)
ALL_TYPES = SCENARIO_TYPES + COMMITMENT_TYPES  # every type make_scenario accepts; the position numbers its stream
DURATION = 15.0  # s of closed loop, like nuPlan
AMBER_TIME = 4.0  # s of amber: at 13.4 m/s, 1 s to react and 13.4 / (2 x 3 m/s^2) s to clear (ITE), with margin
ALL_RED_TIME = 1.5  # s every approach is red between one's amber and the next's green
CROSS_GREEN_TIME = 12.0  # s of green for the crossing road
CAR = (4.7, 1.9)  # m length, width
TRUCK = (12.0, 2.6)
PEDESTRIAN_SIZE = (0.6, 0.6)
PATH_EXTENSION = 400.0  # m of straight path added past a lane sequence's end
HISTORY_TIME = 2.0  # s from a scenario's first state (the log's first frame) to its start


AGENT_LANE_MARGIN = 0.5  # m a vehicle's start may lie outside a lane's edge


class ScenarioError(ValueError):
    """A scenario that cannot be simulated (names the scenario)."""


@dataclass(frozen=True)
class AgentSpec:
    kind: int
    size: tuple[float, float]  # length, width (m)
    path: Array  # (P, 2) every PATH_SPACING m
    s: float  # m along the path
    v: float  # m/s
    v0: float = 10.0  # desired speed, m/s
    headway: float = 1.5  # s
    min_gap: float = 2.0  # m
    a_max: float = 1.5  # m/s^2
    b: float = 2.5  # m/s^2
    start_delay: float = 0.0  # s (pedestrians)
    neighbours: tuple[Array | None, Array | None] = (None, None)  # left, right lane paths for lane changes


@dataclass
class Scenario:
    type: str
    seed: int
    roadmap: RoadMap
    route: tuple[int, ...]
    ego: EgoState
    agents: list[AgentSpec] = field(default_factory=list)
    duration: float = DURATION
    recorded: Any = None  # stplug.sim.commonroad.RecordedTraffic: agents replayed from a recording (else simulated)
    goal: Any = None  # stplug.sim.commonroad.Goal of a CommonRoad planning problem, for reporting
    source: str | None = None  # the file the scenario was read from
    lights: TrafficLights | None = None  # the traffic lights and their timetables; None: no lights

    @property
    def name(self) -> str:
        return f"{self.type}-{self.seed}"

    def validate(self) -> "Scenario":
        """Raise ScenarioError for a broken map, a route that is no lane chain, or a vehicle off every lane."""
        try:
            self.roadmap.validate()
            if self.route:
                self.roadmap.path(list(self.route))
            if self.lights is not None:
                self.lights.check(self.roadmap)
        except (MapError, TrafficLightError) as err:
            raise ScenarioError(f"scenario {self.name}: {err}") from err
        for i, agent in enumerate(self.agents):
            if agent.kind != VEHICLE:
                continue
            xy = agent.path[min(int(agent.s / PATH_SPACING), len(agent.path) - 1)]
            if not self.roadmap.lanes_containing(xy[None], margin=AGENT_LANE_MARGIN)[0]:
                raise ScenarioError(
                    f"scenario {self.name}: vehicle {i} starts at {xy.round(2).tolist()}, outside every lane"
                )
        return self


def lane_path(roadmap: RoadMap, lanes: list[int]) -> Array:
    """A lane sequence as a path every PATH_SPACING m, extended straight past its end."""
    return roadmap.extended_path(lanes, PATH_EXTENSION, PATH_SPACING)


def _ego_on(roadmap: RoadMap, lane: int, s: float, v: float) -> EgoState:
    xy, heading = roadmap.lanes[lane].centerline.interpolate(s)
    rear = centre_to_rear_axle(xy, np.asarray(heading))
    return EgoState(float(rear[0]), float(rear[1]), float(heading), v)


class _Builder:
    """Small helpers shared by the scenario functions."""

    def __init__(self, roadmap: RoadMap, rng: np.random.Generator) -> None:
        self.roadmap, self.rng = roadmap, rng
        self.agents: list[AgentSpec] = []

    def human(self, limit: float) -> dict[str, float]:
        r = self.rng
        return dict(
            v0=limit * r.uniform(0.8, 1.05),
            headway=r.uniform(1.0, 2.0),
            min_gap=r.uniform(1.5, 3.0),
            a_max=r.uniform(0.8, 2.0),
            b=r.uniform(1.5, 3.0),
        )

    def vehicle(self, lanes: list[int], s: float, v: float, size: tuple[float, float] = CAR, **params: float) -> None:
        lane = self.roadmap.lanes[lanes[0]]
        limit = lane.speed_limit
        neighbours = tuple(lane_path(self.roadmap, [n]) if n is not None else None for n in (lane.left, lane.right))
        spec = {**self.human(limit), **params}
        self.agents.append(
            AgentSpec(VEHICLE, size, lane_path(self.roadmap, lanes), s, v, neighbours=neighbours, **spec)
        )  # type: ignore[arg-type]

    def parked(self, xy: Array, heading: float, size: tuple[float, float] = CAR) -> None:
        """A parked or stalled car: a vehicle at speed 0 that never moves (agents.PARKED)."""
        direction = np.array([np.cos(heading), np.sin(heading)])
        path = np.stack([xy, xy + direction * PATH_SPACING])
        self.agents.append(AgentSpec(PARKED, size, path, 0.0, 0.0, v0=0.0))

    def pedestrian(self, start: Array, end: Array, speed: float, delay: float) -> None:
        path = resample(np.stack([start, end, end + (end - start)]), PATH_SPACING)
        self.agents.append(AgentSpec(PEDESTRIAN, PEDESTRIAN_SIZE, path, 0.0, speed, v0=speed, start_delay=delay))

    def traffic(
        self, lanes: list[int], count: int, avoid: tuple[int, float] | None, spread: tuple[float, float]
    ) -> None:
        """``count`` vehicles on random lanes at random gaps, keeping clear of ``avoid`` = (lane, s)."""
        placed: dict[int, list[float]] = {}
        if avoid is not None:
            placed.setdefault(avoid[0], []).append(avoid[1])
        for _ in range(count * 4):
            if sum(len(v) for v in placed.values()) >= count + (avoid is not None):
                break
            lane = int(self.rng.choice(lanes))
            s = float(self.rng.uniform(*spread))
            if any(abs(s - other) < 12.0 for other in placed.get(lane, [])):
                continue
            placed.setdefault(lane, []).append(s)
            limit = self.roadmap.lanes[lane].speed_limit
            self.vehicle([lane], s, float(self.rng.uniform(0.5, 0.9) * limit))


@dataclass(frozen=True)
class Setup:
    """What a scenario-type function builds: the map, the ego's start lane, s (m) and speed (m/s),
    the other agents (in the builder) and the route."""

    roadmap: RoadMap
    ego_lane: int
    ego_s: float
    ego_v: float
    builder: _Builder
    route: tuple[int, ...]
    lights: TrafficLights | None = None


Builder = Callable[[np.random.Generator], Setup]
BUILDERS: dict[str, Builder] = {}  # scenario type -> its builder (the function of that name)


def _builder(build: Builder) -> Builder:
    """Register ``build`` as the builder of the scenario type named like it."""
    BUILDERS[build.__name__] = build
    return build


def _road(rng: np.random.Generator, n_lanes: int, limit: float) -> RoadMap:
    if rng.random() < 0.5:
        return maps.straight_road(400.0, n_lanes, limit)
    return maps.curved_road(float(rng.uniform(80, 140)), float(rng.uniform(0.6, 1.2)), n_lanes, limit, lead_in=120.0)


@_builder
def following_lane_with_lead(rng: np.random.Generator) -> Setup:
    roadmap = _road(rng, 2, maps.URBAN_LIMIT)
    b = _Builder(roadmap, rng)
    b.vehicle([1], 40 + rng.uniform(18, 30), rng.uniform(6, 9), v0=rng.uniform(7, 10))
    b.traffic([0], 2, None, (20, 160))
    return Setup(roadmap, 1, 40.0, float(rng.uniform(7, 10)), b, (1,))


@_builder
def stopping_with_lead(rng: np.random.Generator) -> Setup:
    roadmap = _road(rng, 2, maps.URBAN_LIMIT)
    b = _Builder(roadmap, rng)
    lead_s = 40 + rng.uniform(18, 28)
    b.vehicle([1], lead_s, rng.uniform(7, 9), v0=11.0)
    xy, heading = roadmap.lanes[1].centerline.interpolate(lead_s + rng.uniform(45, 70))
    b.parked(xy, float(heading))  # a stalled car: the lead and the ego must stop
    return Setup(roadmap, 1, 40.0, float(rng.uniform(8, 10)), b, (1,))


@_builder
def behind_long_vehicle(rng: np.random.Generator) -> Setup:
    roadmap = _road(rng, 2, maps.URBAN_LIMIT)
    b = _Builder(roadmap, rng)
    b.vehicle([1], 40 + rng.uniform(20, 28), rng.uniform(5, 7), size=TRUCK, v0=rng.uniform(5, 7))
    b.traffic([0], 2, None, (0, 200))
    return Setup(roadmap, 1, 40.0, float(rng.uniform(6, 8)), b, (1,))


@_builder
def changing_lane(rng: np.random.Generator) -> Setup:
    if rng.random() < 0.5:
        roadmap = maps.on_ramp()
        b = _Builder(roadmap, rng)
        b.traffic([0], 2, None, (30, 200))
        b.vehicle([1, 2], rng.uniform(10, 40), rng.uniform(12, 16))
        return Setup(roadmap, 3, 10.0, float(rng.uniform(10, 13)), b, (3, 2))
    roadmap = maps.straight_road(400.0, 3, maps.URBAN_LIMIT)
    b = _Builder(roadmap, rng)
    b.traffic([0, 1], 3, (1, 40.0), (10, 200))
    return Setup(roadmap, 2, 40.0, float(rng.uniform(8, 11)), b, (1,))


@_builder
def near_multiple_vehicles(rng: np.random.Generator) -> Setup:
    roadmap = maps.straight_road(400.0, 3, maps.URBAN_LIMIT)
    b = _Builder(roadmap, rng)
    b.traffic([0, 1, 2], int(rng.integers(10, 16)), (1, 60.0), (20, 180))
    return Setup(roadmap, 1, 60.0, float(rng.uniform(6, 9)), b, (1,))


@_builder
def stationary_in_traffic(rng: np.random.Generator) -> Setup:
    roadmap = _road(rng, 2, maps.URBAN_LIMIT)
    b = _Builder(roadmap, rng)
    s = 40.0 + CAR[0] + rng.uniform(2.5, 4.0)
    for k in range(int(rng.integers(3, 6))):
        b.vehicle([1], s, 0.0, v0=rng.uniform(3, 6) if k == 0 else rng.uniform(8, 11))
        s += CAR[0] + rng.uniform(2.5, 4.0)
    b.traffic([0], 3, None, (0, 200))
    return Setup(roadmap, 1, 40.0, 0.0, b, (1,))


@_builder
def high_magnitude_speed(rng: np.random.Generator) -> Setup:
    roadmap = maps.straight_road(600.0, 3, 25.0)
    b = _Builder(roadmap, rng)
    b.traffic([0, 2], 3, None, (40, 400))
    b.vehicle([1], 40 + rng.uniform(70, 100), rng.uniform(18, 21), v0=rng.uniform(19, 22))
    return Setup(roadmap, 1, 40.0, float(rng.uniform(17, 21)), b, (1,))


@_builder
def low_magnitude_speed(rng: np.random.Generator) -> Setup:
    roadmap = _road(rng, 2, maps.URBAN_LIMIT)
    b = _Builder(roadmap, rng)
    b.vehicle([1], 40 + rng.uniform(10, 15), rng.uniform(1.5, 3), v0=rng.uniform(2, 3.5))
    b.traffic([0], 2, None, (0, 200))
    return Setup(roadmap, 1, 40.0, float(rng.uniform(1.5, 3)), b, (1,))


@_builder
def high_lateral_acceleration(rng: np.random.Generator) -> Setup:
    radius = float(rng.uniform(28, 40))
    limit = float(np.sqrt(3.5 * radius))  # about 3.5 m/s^2 at the limit
    roadmap = maps.curved_road(radius, float(rng.uniform(1.8, 2.6)), 2, limit, lead_in=60.0)
    b = _Builder(roadmap, rng)
    b.traffic([0], 2, None, (0, 120))
    return Setup(roadmap, 1, 20.0, float(rng.uniform(0.8, 1.0) * limit), b, (1,))


def _turn(rng: np.random.Generator, turn: str) -> Setup:
    roadmap = maps.intersection(crosswalks=False)
    b = _Builder(roadmap, rng)
    entry = 10  # ego comes from the east arm, heading west
    exit_arm = {"straight": 2, "left": 3, "right": 1}[turn]
    connector = 100 + exit_arm
    route = (entry, connector, 20 + exit_arm)
    incoming = roadmap.lanes[entry].centerline.length
    ego_s = incoming - float(rng.uniform(30, 40))
    # Oncoming traffic from the west arm, going straight or turning; cross traffic arriving later.
    b.vehicle([12, 120 + 0, 20], incoming - rng.uniform(35, 55), rng.uniform(6, 9))
    b.vehicle([11, 110 + 3, 23], incoming - rng.uniform(60, 80), rng.uniform(5, 8))
    b.vehicle([13, 130 + 1, 21], incoming - rng.uniform(70, 90), rng.uniform(5, 8))
    b.vehicle([entry, connector, 20 + exit_arm], ego_s - rng.uniform(18, 25), rng.uniform(5, 8))
    return Setup(roadmap, entry, ego_s, float(rng.uniform(5, 8)), b, route)


@_builder
def starting_left_turn(rng: np.random.Generator) -> Setup:
    return _turn(rng, "left")


@_builder
def starting_right_turn(rng: np.random.Generator) -> Setup:
    return _turn(rng, "right")


@_builder
def starting_straight_intersection_traversal(rng: np.random.Generator) -> Setup:
    return _turn(rng, "straight")


@_builder
def waiting_for_pedestrian_to_cross(rng: np.random.Generator) -> Setup:
    roadmap = maps.straight_road(400.0, 2, maps.URBAN_LIMIT)
    x = 40.0 + float(rng.uniform(35, 50))
    y_top, y_bottom = maps.LANE_WIDTH / 2 + 1.0, -1.5 * maps.LANE_WIDTH - 1.0
    roadmap.crosswalks.append(Crosswalk(np.array([[x, y_bottom], [x + 4, y_bottom], [x + 4, y_top], [x, y_top]])))
    b = _Builder(roadmap, rng)
    for k in range(int(rng.integers(1, 3))):
        start = np.array([x + 1 + 2 * k, y_top + 1.0])
        b.pedestrian(
            start, np.array([x + 1 + 2 * k, y_bottom - 1.0]), float(rng.uniform(1.0, 1.5)), float(rng.uniform(0.5, 3.0))
        )
    b.traffic([0], 1, None, (0, 150))
    return Setup(roadmap, 1, 40.0, float(rng.uniform(7, 10)), b, (1,))


@_builder
def traversing_pickup_dropoff(rng: np.random.Generator) -> Setup:
    roadmap = maps.straight_road(400.0, 2, 8.0)
    b = _Builder(roadmap, rng)
    for k in range(int(rng.integers(2, 4))):
        x = 40.0 + 25 + 18 * k + float(rng.uniform(0, 6))
        b.parked(np.array([x, -1.5 * maps.LANE_WIDTH - 1.0]), 0.0)  # parked at the kerb, just off the lane
    b.pedestrian(np.array([60.0, -2 * maps.LANE_WIDTH - 1.5]), np.array([160.0, -2 * maps.LANE_WIDTH - 1.5]), 1.2, 0.0)
    b.vehicle([1], 40 + rng.uniform(20, 30), rng.uniform(3, 5), v0=rng.uniform(4, 6))
    return Setup(roadmap, 1, 40.0, float(rng.uniform(4, 6)), b, (1,))


# ------------------------------------------------------------------------------------- commitment scenes
@_builder
def overtaking_stopped_vehicle(rng: np.random.Generator) -> Setup:
    """A stalled car (or one crawling below 1 m/s) in the ego's lane of a two-lane road; the neighbour lane is
    free, or a car on it is about to pass the stalled one (the ego pulls out once it has gone by)."""
    roadmap = _road(rng, 2, maps.URBAN_LIMIT)
    b = _Builder(roadmap, rng)
    blocker_s = 40.0 + float(rng.uniform(50, 70))
    if rng.random() < 0.5:
        xy, heading = roadmap.lanes[1].centerline.interpolate(blocker_s)
        b.parked(xy, float(heading))  # stalled, hazard lights on
    else:
        crawl = float(rng.uniform(0.3, 1.0))
        b.vehicle([1], blocker_s, crawl, v0=crawl, a_max=0.5)
    if rng.random() < 0.5:  # a car on the neighbour lane, about to pass the stalled one: the ego waits for it
        b.vehicle([0], 40.0 + float(rng.uniform(25, 45)), float(rng.uniform(12, 13.4)), v0=maps.URBAN_LIMIT)
    b.vehicle([0], blocker_s + float(rng.uniform(90, 140)), float(rng.uniform(9, 12)))  # traffic far ahead
    return Setup(roadmap, 1, 40.0, float(rng.uniform(8, 11)), b, (1,))


def signal_cycle(amber_at: float) -> tuple[TrafficLight, ...]:
    """The lights of an intersection's four approaches (lanes 10..13, maps.intersection): the east-west ones
    (10, 12) green until ``amber_at`` (s), amber for AMBER_TIME, then red while the north-south ones (11, 13)
    have their green after ALL_RED_TIME, and green again after theirs."""
    red_at = amber_at + AMBER_TIME
    cross_green = red_at + ALL_RED_TIME
    cross_amber = cross_green + CROSS_GREEN_TIME
    green_again = cross_amber + AMBER_TIME + ALL_RED_TIME
    main = ((-10.0, amber_at, red_at, green_again), (GREEN, AMBER, RED, GREEN))
    cross = ((-10.0, cross_green, cross_amber, cross_amber + AMBER_TIME), (RED, GREEN, AMBER, RED))
    return tuple(TrafficLight(lane, *(main if lane in (10, 12) else cross)) for lane in (10, 11, 12, 13))


@_builder
def amber_light_dilemma(rng: np.random.Generator) -> Setup:
    """Straight through a signalised 4-way intersection whose light turns amber as the ego approaches: at the
    switch it is about 5 to 55 m from the stop line near the speed limit (driving at the limit from a start at
    11 m/s or more), so it must decide stop or go. A car follows it; crossing traffic waits at its red and goes
    on its green."""
    roadmap = maps.intersection(crosswalks=False)
    b = _Builder(roadmap, rng)
    entry, incoming = 10, roadmap.lanes[10].centerline.length
    stop_s = next(line.s for line in roadmap.stop_lines if line.lane == entry)
    speed = float(rng.uniform(11, maps.URBAN_LIMIT))
    at_switch = float(rng.uniform(5, 55))  # m from the ego's front to the stop line when amber shows
    amber_at = float(rng.uniform(0.5, 2.5))  # s since the scenario's start
    ego_front = stop_s - at_switch - maps.URBAN_LIMIT * (amber_at + HISTORY_TIME)  # the expert keeps to the limit
    ego_s = ego_front - EGO_LENGTH / 2
    b.vehicle([entry, 102, 22], ego_s - float(rng.uniform(15, 25)), speed)
    b.vehicle(
        [11, 113, 23], incoming - float(rng.uniform(40, 70)), float(rng.uniform(6, 10))
    )  # crossing, from the north
    b.vehicle(
        [13, 131, 21], incoming - float(rng.uniform(50, 90)), float(rng.uniform(6, 10))
    )  # crossing, from the south
    b.vehicle([12, 120, 20], incoming - float(rng.uniform(30, 80)), float(rng.uniform(6, 10)))  # oncoming, straight on
    return Setup(roadmap, entry, ego_s, speed, b, (entry, 102, 22), TrafficLights(signal_cycle(amber_at)))


@_builder
def lane_change_before_exit(rng: np.random.Generator) -> Setup:
    """The route leaves by an exit that the right lane becomes, 110 to 170 m ahead; the ego is on the left lane
    and the right lane carries a stream of cars with gaps, so it must find one and take it before the exit."""
    exit_at = 40.0 + float(rng.uniform(110, 170))
    roadmap = maps.exit_ramp(exit_at=exit_at)
    b = _Builder(roadmap, rng)
    speed = float(rng.uniform(8, 11))
    s = 40.0 + float(rng.uniform(-30, 0))
    while s < exit_at - 10.0:  # the stream on the right lane, leaving by the exit
        b.vehicle([1, 3], s, float(rng.uniform(0.9, 1.1) * speed), v0=float(rng.uniform(0.9, 1.1) * speed))
        s += float(rng.uniform(12, 30))
    b.vehicle([0], 40.0 + float(rng.uniform(25, 40)), speed, v0=float(rng.uniform(1.0, 1.2) * speed))  # a car ahead
    return Setup(roadmap, 0, 40.0, speed, b, (1, 3))


@_builder
def unprotected_left_turn(rng: np.random.Generator) -> Setup:
    """A left turn at an intersection without lights, giving way to a stream of oncoming cars going straight on
    (maps.intersection with left_turns_yield): the ego waits at the stop line for a gap, then turns."""
    roadmap = maps.intersection(crosswalks=False, left_turns_yield=True)
    b = _Builder(roadmap, rng)
    entry, incoming = 10, roadmap.lanes[10].centerline.length
    s = incoming - float(rng.uniform(5, 25))
    for _ in range(int(rng.integers(4, 7))):  # oncoming from the west arm, straight on
        if s < 10.0:
            break
        speed = float(rng.uniform(8, 11))
        b.vehicle([12, 120, 20], s, speed, v0=speed)
        s -= float(rng.uniform(15, 100))
    ego_s = incoming - float(rng.uniform(25, 40))
    b.vehicle([entry, 103, 23], ego_s - float(rng.uniform(15, 25)), float(rng.uniform(4, 7)))  # a car behind
    return Setup(roadmap, entry, ego_s, float(rng.uniform(5, 8)), b, (entry, 103, 23))


if set(BUILDERS) != set(ALL_TYPES):
    raise RuntimeError(
        f"scenario builders {sorted(BUILDERS)} do not match SCENARIO_TYPES + COMMITMENT_TYPES {ALL_TYPES}"
    )


def make_scenario(scenario_type: str, seed: int, duration: float = DURATION) -> Scenario:
    """The scenario of this type and seed (bit-for-bit reproducible)."""
    if scenario_type not in BUILDERS:
        raise ValueError(f"unknown scenario type {scenario_type!r}; known: {', '.join(ALL_TYPES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"a scenario seed is a non-negative integer, got {seed!r} (scenario type {scenario_type!r})")
    if isinstance(duration, bool) or not isinstance(duration, (int, float, np.number)) or not 0 < duration < math.inf:
        raise ValueError(f"a scenario's duration is a positive number of seconds, got {duration!r}")
    seed, duration = int(seed), float(duration)
    rng = np.random.default_rng([ALL_TYPES.index(scenario_type), seed])
    setup = BUILDERS[scenario_type](rng)
    setup.roadmap.name = f"{scenario_type}-{seed}"
    ego = _ego_on(setup.roadmap, setup.ego_lane, setup.ego_s, setup.ego_v)
    return Scenario(
        scenario_type, seed, setup.roadmap, tuple(setup.route), ego, setup.builder.agents, duration, lights=setup.lights
    ).validate()


def route_baseline(scenario: Scenario) -> Polyline:
    """The route's lane centrelines as one polyline (progress is measured along it)."""
    return Polyline(lane_path(scenario.roadmap, list(scenario.route)))
