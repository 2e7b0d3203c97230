"""The commitment scenes (stplug.sim.scenarios.COMMITMENT_TYPES): the expert makes the scene's decision and holds it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stplug.conventions import DT
from stplug.sim import COMMITMENT_TYPES, SCENARIO_TYPES, generate_log, make_scenario, maps
from stplug.sim import agents as ag
from stplug.sim.ego import EGO_LENGTH, EgoState
from stplug.sim.metrics.base import RolloutRecord
from stplug.sim.metrics.nuplan import collisions
from stplug.sim.metrics.rules import ego_front, red_light_runs
from stplug.sim.scenarios import (
    ALL_TYPES,
    BUILDERS,
    CAR,
    HISTORY_TIME,
    AgentSpec,
    Scenario,
    _ego_on,
    lane_path,
    signal_cycle,
)
from stplug.sim.state import AgentStates, EgoStates, centre_to_rear_axle
from stplug.sim.traffic_lights import (
    AMBER,
    GREEN,
    RED,
    TrafficLight,
    TrafficLightError,
    TrafficLights,
    agent_stops,
)
from stplug.sim.world import Log, blockers, build_agents


def _lanes_driven(log: Log) -> list[int]:
    """The ego's lane (nearest, heading-aware) at each frame from the start, repeats dropped."""
    ego = log.ego[log.start :]
    roadmap = log.scenario.roadmap
    lanes = [roadmap.nearest_lane(c, float(h)) for c, h in zip(ego.centre, ego.heading)]
    return [lane for i, lane in enumerate(lanes) if i == 0 or lane != lanes[i - 1]]


def _at_fault(log: Log) -> list:
    ego = log.ego[log.start :]
    return [c for c in collisions(ego, log.agents[log.start :], log.kind, log.size, log.scenario.roadmap) if c.at_fault]


def test_commitment_types_are_apart_from_the_val14_types() -> None:
    assert len(SCENARIO_TYPES) == 14 and not set(COMMITMENT_TYPES) & set(SCENARIO_TYPES)
    assert set(BUILDERS) == set(ALL_TYPES) == set(SCENARIO_TYPES) | set(COMMITMENT_TYPES)
    assert ALL_TYPES[: len(SCENARIO_TYPES)] == SCENARIO_TYPES  # the Val14 types keep their random streams
    for scenario_type in COMMITMENT_TYPES:
        assert make_scenario(scenario_type, 3).type == scenario_type


# ------------------------------------------------------------------------------------------------ overtaking
@pytest.mark.parametrize("seed", [0, 1, 4])
def test_expert_overtakes_a_stopped_car_and_returns_to_its_lane(seed: int) -> None:
    log = generate_log(make_scenario("overtaking_stopped_vehicle", seed))
    roadmap = log.scenario.roadmap
    own = roadmap.lanes[1].centerline
    ego = log.ego[log.start :]
    s_ego, d_ego = own.project(ego.centre)
    s_blocker, _ = own.project(log.agents[log.start :, 0].xy)
    assert _lanes_driven(log)[-2:] == [0, 1]  # out into the passing lane, back into its own
    passing = np.flatnonzero(np.abs(d_ego) > 2.5)  # frames well into the passing lane
    assert len(passing) and (s_ego[passing[-1]] > s_blocker[passing[-1]])  # still out there until past the car
    assert s_ego[-1] - s_blocker[-1] > 50.0 and abs(d_ego[-1]) < 0.3  # well past it, on its lane's centre
    assert not _at_fault(log)


def test_expert_keeps_to_its_decision_while_overtaking() -> None:
    """Once out, the expert never turns back behind the car: the lane sequence is out-and-back, nothing more."""
    for seed in (2, 3):
        log = generate_log(make_scenario("overtaking_stopped_vehicle", seed))
        lanes = _lanes_driven(log)
        assert lanes in ([1, 0, 1], [0, 1]), lanes


# -------------------------------------------------------------------------------------------- traffic lights
ENTRY = 10  # the intersection's east arm, driven west (maps.intersection)


def _stop_line(roadmap) -> float:
    return next(line.s for line in roadmap.stop_lines if line.lane == ENTRY)


def _ego_approaching(roadmap, front_to_line: float, speed: float) -> EgoState:
    """The ego on the east arm with its front ``front_to_line`` m before the stop line, at ``speed`` m/s."""
    return _ego_on(roadmap, ENTRY, _stop_line(roadmap) - front_to_line - EGO_LENGTH / 2, speed)


def _front_along(log_or_ego, roadmap) -> np.ndarray:
    """The ego's front along the entry lane, minus the stop line (m; > 0 past it), per state."""
    ego = log_or_ego
    s, _ = roadmap.lanes[ENTRY].centerline.project(ego_front(ego))
    return s - _stop_line(roadmap)


def _record(ego: EgoStates, roadmap, lights: TrafficLights) -> RolloutRecord:
    empty = AgentStates.zeros(len(ego), 0)
    return RolloutRecord(ego, empty, np.zeros(0, int), np.zeros((0, 2)), roadmap, lights=lights)


def _straight_drive(roadmap, start_before: float, speed: float, steps: int) -> EgoStates:
    """A hand-made drive along the entry lane at constant speed from ``start_before`` m before its stop line."""
    line = roadmap.lanes[ENTRY].centerline
    s = _stop_line(roadmap) - start_before - EGO_LENGTH / 2 + speed * DT * np.arange(steps)
    xy, heading = line.interpolate(s)
    rear = centre_to_rear_axle(xy, heading)
    return EgoStates.from_fields(
        x=rear[:, 0], y=rear[:, 1], heading=heading, v=np.full(steps, speed), acc=np.zeros(steps), steer=np.zeros(steps)
    )


@pytest.mark.parametrize(("state", "runs"), [(GREEN, 0.0), (AMBER, 0.0), (RED, 1.0)])
def test_red_light_metric_counts_crossing_on_red_only(state: int, runs: float) -> None:
    roadmap = maps.intersection(crosswalks=False)
    ego = _straight_drive(roadmap, 10.0, 10.0, 30)  # crosses the line after 1 s
    lights = TrafficLights((TrafficLight(ENTRY, (-10.0,), (state,)),))
    assert red_light_runs(_record(ego, roadmap, lights)) == runs


def test_red_light_metric_reads_the_state_at_the_crossing() -> None:
    roadmap = maps.intersection(crosswalks=False)
    ego = _straight_drive(roadmap, 10.0, 10.0, 30)  # the front reaches the line at 1.0 s
    turns_red_after = TrafficLights((TrafficLight(ENTRY, (-10.0, 1.5), (AMBER, RED)),))
    turns_red_before = TrafficLights((TrafficLight(ENTRY, (-10.0, 0.5), (AMBER, RED)),))
    assert red_light_runs(_record(ego, roadmap, turns_red_after)) == 0.0
    assert red_light_runs(_record(ego, roadmap, turns_red_before)) == 1.0
    other_lane = TrafficLights((TrafficLight(11, (-10.0,), (RED,)),))  # a red light on the crossing road
    assert red_light_runs(_record(ego, roadmap, other_lane)) == 0.0
    stopped = _straight_drive(roadmap, 10.0, 0.0, 30)
    assert red_light_runs(_record(stopped, roadmap, turns_red_before)) == 0.0


def test_red_light_metric_is_not_applicable_without_lights() -> None:
    roadmap = maps.intersection(crosswalks=False)
    assert red_light_runs(_record(_straight_drive(roadmap, 10.0, 10.0, 30), roadmap, None)) is None


def test_lights_are_part_of_the_observation() -> None:
    scenario = make_scenario("amber_light_dilemma", 0)
    log = generate_log(scenario)
    amber_at = scenario.lights.lights[0].times[1]
    before = log.observation(log.start + int(round(amber_at / DT)) - 1).traffic_lights
    after = log.observation(log.start + int(round(amber_at / DT)) + 1).traffic_lights
    assert before[ENTRY] == GREEN and after[ENTRY] == AMBER and after[11] == RED
    assert after[102] == AMBER  # the connectors leaving a lane with a light carry its state
    assert make_scenario("following_lane_with_lead", 0).lights is None
    assert generate_log(make_scenario("following_lane_with_lead", 0, 1.0)).observation(20).traffic_lights == {}


def test_a_light_on_a_lane_without_a_stop_line_is_refused() -> None:
    roadmap = maps.straight_road(100.0, 1)
    with pytest.raises(TrafficLightError, match="no stop line"):
        TrafficLights((TrafficLight(0, (0.0,), (RED,)),)).check(roadmap)
    with pytest.raises(TrafficLightError, match="increase"):
        TrafficLight(0, (1.0, 0.0), (RED, GREEN))


@pytest.mark.parametrize("state", [RED, AMBER])
def test_idm_agents_stop_for_red_and_for_an_amber_they_can_stop_for(state: int) -> None:
    roadmap = maps.intersection(crosswalks=False)
    path = lane_path(roadmap, [ENTRY, 102, 22])
    stop_s = _stop_line(roadmap)
    spec = AgentSpec(ag.VEHICLE, CAR, path, stop_s - 60.0, 10.0, v0=13.0)
    agents = build_agents([spec], lane_changes=False)
    lights = TrafficLights((TrafficLight(ENTRY, (-10.0,), (state,)),))
    nobody = EgoStates.from_fields(x=[500.0], y=[500.0], heading=[0.0], v=[0.0], acc=[0.0], steer=[0.0])
    fronts, speeds = [], []
    for k in range(200):
        stops = agent_stops(
            agents.paths, agents.s, agents.v, agents.length / 2, agents.scenes, [lights], [roadmap], k * DT, 1.0
        )
        agents = ag.step(agents, DT, blockers(agents, nobody), roadmap, k * DT, stops=stops)
        fronts.append(float(agents.s[0] + CAR[0] / 2 - stop_s))
        speeds.append(float(agents.v[0]))
    assert max(fronts) < 0.0 and speeds[-1] < 0.05 and fronts[-1] > -3.0  # stopped just before the line


def test_idm_agents_drive_through_green_and_through_an_amber_too_late_to_stop_for() -> None:
    roadmap = maps.intersection(crosswalks=False)
    path = lane_path(roadmap, [ENTRY, 102, 22])
    stop_s = _stop_line(roadmap)
    for start_before, state in ((60.0, GREEN), (8.0, AMBER)):
        spec = AgentSpec(ag.VEHICLE, CAR, path, stop_s - start_before - CAR[0] / 2, 12.0, v0=13.0)
        agents = build_agents([spec], lane_changes=False)
        lights = TrafficLights((TrafficLight(ENTRY, (-10.0,), (state,)),))
        nobody = EgoStates.from_fields(x=[500.0], y=[500.0], heading=[0.0], v=[0.0], acc=[0.0], steer=[0.0])
        for k in range(100):
            stops = agent_stops(
                agents.paths, agents.s, agents.v, agents.length / 2, agents.scenes, [lights], [roadmap], k * DT, 1.0
            )
            agents = ag.step(agents, DT, blockers(agents, nobody), roadmap, k * DT, stops=stops)
        assert agents.s[0] - stop_s > 20.0, state


def _amber_drive(front_to_line: float, speed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, Log]:
    """The expert's log towards a light that turns amber when it is ``front_to_line`` m from the stop line at
    ``speed`` m/s (the log's first frame) and red AMBER_TIME later; its front minus the line (m), speeds (m/s),
    times (s) from that frame on, and the log."""
    roadmap = maps.intersection(crosswalks=False)
    amber_at = -HISTORY_TIME  # the log's first frame
    lights = TrafficLights(signal_cycle(amber_at))
    ego = _ego_approaching(roadmap, front_to_line, speed)
    scenario = Scenario("amber_test", 0, roadmap, (ENTRY, 102, 22), ego, [], 8.0, lights=lights).validate()
    log = generate_log(scenario)
    times = (np.arange(len(log.ego)) - log.start) * DT
    return _front_along(log.ego, roadmap), log.ego.v, times, log


@settings(max_examples=12, deadline=None, derandomize=True)
@given(front_to_line=st.floats(1.0, 70.0), speed=st.floats(3.0, maps.URBAN_LIMIT))
def test_at_amber_the_expert_either_stops_before_the_line_or_clears_it_before_red(
    front_to_line: float, speed: float
) -> None:
    front, v, times, log = _amber_drive(front_to_line, speed)
    red_at = log.scenario.lights.lights[0].times[2]
    green_again = log.scenario.lights.lights[0].times[3]
    crossed = np.flatnonzero(front >= 0)
    if len(crossed) and times[crossed[0]] < red_at:  # went: through on amber, never having stopped for it
        assert v[: crossed[0]].min() > 1.0
    else:  # stopping: it stays before the line until green, braking from its speed at the switch
        waiting = (times >= 0) & (times < green_again)
        assert front[waiting].max() < 0.0
        assert v[waiting][-1] < max(speed, 0.5) and np.diff(v[waiting]).max() < 1e-6  # never speeds up again
    assert red_light_runs(_record(log.ego[log.start :], log.scenario.roadmap, log.scenario.lights)) == 0.0


def test_amber_decision_follows_the_stopping_distance() -> None:
    """Far and slow: it stops; close and fast: it goes."""
    front, v, times, log = _amber_drive(60.0, 10.0)
    assert front.max() < 0.0 and v[-1] < 0.05  # stopped, before the line
    front, _, times, log = _amber_drive(8.0, 12.0)
    assert times[np.flatnonzero(front >= 0)[0]] < log.scenario.lights.lights[0].times[2]


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_expert_never_runs_the_red_of_the_amber_scene_and_never_collides(seed: int) -> None:
    log = generate_log(make_scenario("amber_light_dilemma", seed))
    scenario = log.scenario
    assert red_light_runs(_record(log.ego[log.start :], scenario.roadmap, scenario.lights)) == 0.0
    assert not _at_fault(log)


def test_agents_of_the_amber_scene_wait_at_their_red() -> None:
    """The crossing road's cars never cross their stop line before their green."""
    for seed in (0, 1):
        log = generate_log(make_scenario("amber_light_dilemma", seed))
        scenario = log.scenario
        times = (np.arange(len(log.ego)) - log.start) * DT
        for light, point in zip(scenario.lights.lights, scenario.lights.stop_points(scenario.roadmap)):
            if light.lane not in (11, 13):
                continue
            direction = np.array([np.cos(point.heading), np.sin(point.heading)])
            for a in range(len(log.kind)):
                track = log.agents[:, a]
                front = track.xy + CAR[0] / 2 * np.stack([np.cos(track.heading), np.sin(track.heading)], -1)
                rel = front - point.xy
                along = rel @ direction
                lateral = np.abs(rel[:, 0] * direction[1] - rel[:, 1] * direction[0])
                crossing = np.flatnonzero((along[:-1] < 0) & (along[1:] >= 0) & (lateral[1:] < 2.0)) + 1
                for k in crossing:
                    assert light.state_at(times[k]) != RED, (seed, a, times[k])


# ------------------------------------------------------------------------------------ lane change before an exit
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_expert_changes_into_the_exit_lane_before_the_exit(seed: int) -> None:
    log = generate_log(make_scenario("lane_change_before_exit", seed))
    roadmap = log.scenario.roadmap
    exit_at = roadmap.lanes[1].centerline.length  # where the right lane becomes the exit ramp
    ego = log.ego[log.start :]
    lanes = np.array([roadmap.nearest_lane(c, float(h)) for c, h in zip(ego.centre, ego.heading)])
    assert (log.kind == ag.VEHICLE).sum() >= 4  # in a stream of traffic
    first_on_exit_lane = int(np.flatnonzero(lanes != 0)[0])
    assert ego.centre[first_on_exit_lane, 0] < exit_at - 10.0  # changed before the exit
    assert (lanes[first_on_exit_lane:] != 0).all()  # and never went back
    assert _lanes_driven(log)[:2] == [0, 1]
    assert not _at_fault(log)


# ------------------------------------------------------------------------------------------ unprotected left turn
def _turn_phases(log: Log) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The ego's front minus the stop line along the entry lane (m), its speeds (m/s), and whether it is on the
    exit lane, per frame from the start."""
    ego = log.ego[log.start :]
    roadmap = log.scenario.roadmap
    lanes = np.array(
        [roadmap.nearest_lane(c, float(h), prefer=log.scenario.route) for c, h in zip(ego.centre, ego.heading)]
    )
    return _front_along(ego, roadmap), ego.v, lanes == 23


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_expert_never_stops_in_the_junction_once_it_turns_and_never_collides(seed: int) -> None:
    log = generate_log(make_scenario("unprotected_left_turn", seed))
    front, v, on_exit = _turn_phases(log)
    inside = np.flatnonzero((front >= 0) & ~np.maximum.accumulate(on_exit))  # past the line, not yet out
    if len(inside):
        assert v[inside].min() > 1.0  # it goes once: no start-and-stop in the conflict zone
        assert (front[inside[0] :] >= 0).all()  # and never back behind the line
    ego = log.ego[log.start :]
    assert not collisions(ego, log.agents[log.start :], log.kind, log.size, log.scenario.roadmap)


@pytest.mark.parametrize("seed", [8, 9])
def test_expert_waits_at_the_line_for_a_gap_then_turns(seed: int) -> None:
    log = generate_log(make_scenario("unprotected_left_turn", seed))
    front, v, on_exit = _turn_phases(log)
    entered = int(np.flatnonzero(front >= 0)[0])
    assert v[:entered].min() < 0.1 and front[:entered].max() < 0.0  # waited, before the line
    assert on_exit.any()  # and then turned into the exit lane
    # the gap it took: while it crosses, every oncoming car still to come (eastbound, west of the junction's
    # middle) is more than two car lengths away
    crossing = np.arange(entered, int(np.flatnonzero(on_exit)[0]))
    agents = log.agents[log.start :][crossing]
    centre = log.ego[log.start :].centre[crossing]
    to_come = (np.cos(agents.heading) > 0.7) & (agents.x < 0.0) & (log.kind == ag.VEHICLE)
    gaps = np.linalg.norm(agents.xy - centre[:, None], axis=-1)
    assert gaps[to_come].min() > 2 * CAR[0]


def test_red_light_runs_are_reported_beside_the_score_in_closed_loop() -> None:
    from stplug.sim import ExpertPlanner, cached_log
    from stplug.sim.report import NOT_APPLICABLE, evaluate, summarise

    logs = [cached_log("amber_light_dilemma", 0, duration=8.0), cached_log("following_lane_with_lead", 0, duration=8.0)]
    rows = evaluate({"expert": ExpertPlanner}, logs, progress=False)
    for row in rows:
        if row.scenario_type == "amber_light_dilemma":
            assert row.metrics["red_light_runs"] == 0.0
        else:
            assert "red_light_runs" not in row.metrics  # no lights: no value
    by_type = {(e["type"], e["mode"]): e for e in summarise(rows, by_type=True)}
    assert by_type[("amber_light_dilemma", "R")]["Red-light runs"] == 0.0
    assert by_type[("following_lane_with_lead", "NR")]["Red-light runs"] == NOT_APPLICABLE
