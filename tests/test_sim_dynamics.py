"""The world's dynamics on cases with known answers: IDM in closed form, MOBIL's decision, the tracker's
accuracy on a circle, and the expert behind a slower car."""

from __future__ import annotations

import numpy as np
import pytest

from stplug.conventions import DT
from stplug.sim import agents as ag
from stplug.sim import maps
from stplug.sim.ego import PLAN_STEPS, WHEELBASE, plans_to_world, track_many
from stplug.sim.geometry import to_frame
from stplug.sim.idm import NUPLAN_IDM, PDM_IDM, IDMParams, idm_acceleration
from stplug.sim.scenarios import CAR, AgentSpec, Scenario, _ego_on, lane_path
from stplug.sim.state import EgoStates
from stplug.sim.world import blockers, build_agents, generate_log

ROAD = maps.straight_road(400.0, 2, 15.0)  # lane 0 on y = 0, lane 1 on y = -3.5
FAR_EGO = EgoStates.from_fields(x=np.array([390.0]), y=30.0, heading=0.0, v=0.0, acc=0.0, steer=0.0)


# ------------------------------------------------------------------------------------------- IDM
def test_idm_free_road_is_the_free_term() -> None:
    v = np.array([0.0, 5.0, 10.0, 20.0])
    a = idm_acceleration(v, 10.0, np.full(4, np.inf), np.zeros(4), NUPLAN_IDM)
    np.testing.assert_allclose(a, 1.0 * (1 - (v / 10.0) ** 4))  # a_max (1 - (v / v0)^4): 0 at v0, a_max at rest
    assert a[2] == 0.0 and a[0] == NUPLAN_IDM.a_max


def test_idm_interaction_term_in_closed_form() -> None:
    v, v0, gap, lead = 10.0, 20.0, 30.0, 6.0
    for p in (NUPLAN_IDM, PDM_IDM):
        desired = p.min_gap + v * p.headway + v * (v - lead) / (2 * np.sqrt(p.a_max * p.b_comfort))
        expected = p.a_max * (1 - (v / v0) ** p.exponent - (desired / gap) ** 2)
        assert idm_acceleration(np.array(v), v0, np.array(gap), np.array(lead), p) == pytest.approx(expected, rel=1e-12)


def test_idm_at_rest_behind_a_stopped_leader_at_the_minimum_gap_stays() -> None:
    p = IDMParams(min_gap=2.0, headway=1.5, a_max=1.2, b_comfort=2.0)
    assert idm_acceleration(np.array(0.0), 10.0, np.array(2.0), np.array(0.0), p) == pytest.approx(0.0, abs=1e-12)
    closer = idm_acceleration(np.array(0.0), 10.0, np.array(1.0), np.array(0.0), p)
    assert closer == pytest.approx(1.2 * (1 - 4.0))  # (s0 / s)^2 = 4: it brakes


def test_idm_params_per_agent_take_and_concat() -> None:
    many = NUPLAN_IDM.per_agent(3)
    np.testing.assert_array_equal(many.headway, np.full(3, 1.5))
    joined = IDMParams.concat([many, NUPLAN_IDM.per_agent(2)])
    assert joined.a_max.shape == (5,) and joined.take(np.array([4])).min_gap.tolist() == [1.0]
    with pytest.raises(ValueError, match="different exponents"):
        IDMParams.concat([many, PDM_IDM.per_agent(1)])


# ------------------------------------------------------------------------------------------ MOBIL
def _car(lane: int, s: float, v: float, kind: int = ag.VEHICLE) -> AgentSpec:
    sides = tuple(
        lane_path(ROAD, [n]) if n is not None else None for n in (ROAD.lanes[lane].left, ROAD.lanes[lane].right)
    )
    return AgentSpec(kind, CAR, lane_path(ROAD, [lane]), s, v, v0=14.0 if kind == ag.VEHICLE else 0.0, neighbours=sides)


def _lane_after_mobil(specs: list[AgentSpec]) -> float:
    """The y of the first vehicle's path after one MOBIL decision (0: lane 0, -3.5: lane 1)."""
    agents = build_agents(specs, lane_changes=True)
    return float(ag.mobil(agents, blockers(agents, FAR_EGO)).paths[0, 60, 1])


def test_mobil_leaves_a_blocked_lane_for_a_free_one() -> None:
    blocked = [_car(1, 50.0, 10.0), _car(1, 70.0, 0.0, ag.STATIC)]
    assert _lane_after_mobil(blocked) == pytest.approx(0.0)


def test_mobil_stays_when_the_change_is_unsafe_or_gains_nothing() -> None:
    blocked = [_car(1, 50.0, 10.0), _car(1, 70.0, 0.0, ag.STATIC)]
    fast_follower = blocked + [_car(0, 45.0, 14.0)]  # the new follower would have to brake hard
    blocked_too = blocked + [_car(0, 70.0, 0.0, ag.STATIC)]  # the other lane is just as blocked
    assert _lane_after_mobil(fast_follower) == pytest.approx(-3.5)
    assert _lane_after_mobil(blocked_too) == pytest.approx(-3.5)


# ---------------------------------------------------------------------------------------- tracker
RADIUS = 30.0  # m
SPEED = 8.0  # m/s


def _track_circle(start_offset: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The ego on a counter-clockwise circle about the origin, replanning along it every step (as the
    closed loop does); its radial error (m) and speed error (m/s) after each step."""
    t = np.arange(1, PLAN_STEPS + 1) * DT
    ego = EgoStates.from_fields(
        x=np.array([RADIUS + start_offset]),
        y=0.0,
        heading=np.pi / 2,
        v=SPEED,
        acc=0.0,
        steer=np.arctan(WHEELBASE / RADIUS),
    )
    radial, speed = [], []
    for _ in range(steps):
        angle = np.arctan2(ego.y[0], ego.x[0]) + SPEED * t / RADIUS
        points = RADIUS * np.stack([np.cos(angle), np.sin(angle)], -1)
        local, heading = to_frame(points, angle + np.pi / 2, ego.xy[0], float(ego.heading[0]))
        plan = np.concatenate([local, heading[:, None]], 1)[None]
        ego = track_many(ego, plans_to_world(plan, ego), DT)
        radial.append(abs(np.hypot(ego.x[0], ego.y[0]) - RADIUS))
        speed.append(abs(ego.v[0] - SPEED))
    return np.array(radial), np.array(speed)


def test_tracker_follows_a_circle() -> None:
    radial, speed = _track_circle(0.0, 150)
    assert radial.max() < 0.01 and speed.max() < 0.05


def test_tracker_converges_onto_a_circle_from_a_metre_off() -> None:
    radial, speed = _track_circle(1.0, 150)
    assert radial[0] > 0.5  # it starts off the path
    assert radial[50:].max() < 0.01 and speed[50:].max() < 0.05  # and is on it within 5 s


# ----------------------------------------------------------------------------------------- expert
def _expert_behind_slow_car(n_lanes: int, slow_speed: float) -> tuple[EgoStates, np.ndarray]:
    """The expert's 15 s log behind a car at ``slow_speed`` 30 m ahead in its lane (the rightmost);
    its states and the gap (m, box centre to box centre) to that car at every frame."""
    road = maps.straight_road(500.0, n_lanes, maps.URBAN_LIMIT)
    lane = n_lanes - 1
    slow = AgentSpec(ag.VEHICLE, CAR, lane_path(road, [lane]), 70.0, slow_speed, v0=slow_speed)
    scenario = Scenario("expert_test", 0, road, (lane,), _ego_on(road, lane, 40.0, 10.0), [slow], 15.0).validate()
    log = generate_log(scenario)
    ego = log.ego[log.start :]
    return ego, log.agents[log.start :, 0].x - ego.centre[:, 0]


def test_expert_keeps_its_lane_behind_a_slower_car_on_a_one_lane_road() -> None:
    ego, gap = _expert_behind_slow_car(1, 3.0)
    assert np.abs(ego.y).max() < 0.2  # on the lane's centre (y = 0) throughout
    assert gap.min() > CAR[0] + 2.0  # never closer than a car length and a 2 m margin
    assert np.abs(ego.v[-30:] - 3.0).max() < 0.3  # settled at the slow car's speed


def test_expert_overtakes_a_slow_car_on_a_two_lane_road() -> None:
    ego, gap = _expert_behind_slow_car(2, 1.0)
    assert gap[-1] < 0  # the ego is ahead of the slow car at the end
