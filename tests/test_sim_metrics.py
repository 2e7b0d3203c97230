"""nuPlan and CommonRoad metrics on hand-built cases whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from stplug.conventions import COMFORT_TERMS, DT
from stplug.savgol import savgol
from stplug.sim import maps
from stplug.sim.agents import PARKED, STATIC, VEHICLE
from stplug.sim.ego import EGO_LENGTH, EGO_WIDTH
from stplug.sim.geometry import Polyline
from stplug.sim.metrics import RolloutRecord, closed_loop_score, commonroad_scores, nuplan
from stplug.sim.state import AgentStates, EgoStates, centre_to_rear_axle

ROAD = maps.straight_road(300.0, 2, 15.0)  # lane 0 centred on y = 0, lane 1 on y = -3.5, x in [0, 300]
CAR = np.array([[4.7, 1.9]])


def ego_states(
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray | float = 0.0,
    v: np.ndarray | float | None = None,
    a: np.ndarray | float = 0.0,
) -> EgoStates:
    """Ego states (N,) from box-centre positions."""
    heading = np.broadcast_to(np.asarray(heading, float), x.shape)
    if v is None:
        v = np.gradient(x, DT) if len(x) > 1 else np.zeros_like(x)
    rear = centre_to_rear_axle(np.stack([x, y], -1), heading)
    return EgoStates.from_fields(x=rear[:, 0], y=rear[:, 1], heading=heading, v=v, acc=a, steer=0.0)


def agent_states(x: np.ndarray, y: np.ndarray, heading: float, v: float) -> AgentStates:
    """States (N, 1) of one agent."""
    return AgentStates.from_fields(x=x, y=y, heading=heading, v=v, valid=1.0)[:, None]


def test_rear_end_by_another_car_is_not_at_fault() -> None:
    n = 20
    ego = ego_states(50 + 5 * DT * np.arange(n), np.zeros(n), v=5.0)
    behind = agent_states(
        50 + 5 * DT * np.arange(n) - (EGO_LENGTH + 4.7) / 2 + 0.3, np.zeros(n), 0.0, 8.0
    )  # into the rear
    found = nuplan.collisions(ego, behind, np.array([VEHICLE]), CAR, ROAD)
    assert [c.category for c in found] == [nuplan.ACTIVE_REAR] and not found[0].at_fault
    assert nuplan.collision_score(found) == 1.0


def test_front_collision_is_at_fault() -> None:
    n = 20
    ego = ego_states(50 + 8 * DT * np.arange(n), np.zeros(n), v=8.0)
    ahead = agent_states(np.full(n, 50 + (EGO_LENGTH + 4.7) / 2 + 0.5), np.zeros(n), 0.0, 1.0)
    found = nuplan.collisions(ego, ahead, np.array([VEHICLE]), CAR, ROAD)
    assert found[0].category == nuplan.ACTIVE_FRONT and found[0].at_fault
    assert nuplan.collision_score(found) == 0.0


@pytest.mark.parametrize(("kind", "score"), [(STATIC, 0.5), (PARKED, 0.0)])
def test_stopped_tracks_score_by_their_kind(kind: int, score: float) -> None:
    """A road object is an object (threshold 1: one costs half); a parked car is a stopped vehicle (threshold 0)."""
    n = 20
    ego = ego_states(50 + 8 * DT * np.arange(n), np.zeros(n), v=8.0)
    standing = agent_states(np.full(n, 60.0), np.zeros(n), 0.0, 0.0)
    found = nuplan.collisions(ego, standing, np.array([kind]), CAR, ROAD)
    assert found[0].category == nuplan.STOPPED_TRACK and found[0].at_fault
    assert nuplan.collision_score(found) == score
    assert nuplan.collision_score(found * 2) == 0.0


@pytest.mark.parametrize(("ego_y", "at_fault"), [(-0.3, False), (-1.75, True)])
def test_lateral_collision_is_at_fault_only_when_straddling_lanes(ego_y: float, at_fault: bool) -> None:
    n = 10
    ego = ego_states(100 + 5 * DT * np.arange(n), np.full(n, ego_y), v=5.0)
    # A car in the other lane drifting into the ego's side.
    side = agent_states(100 + 5 * DT * np.arange(n) - 1.5, np.linspace(-3.5, ego_y - 1.9, n), 0.0, 5.0)
    found = nuplan.collisions(ego, side, np.array([VEHICLE]), CAR, ROAD)
    assert found and found[0].category == nuplan.ACTIVE_LATERAL
    assert found[0].at_fault is at_fault


@pytest.mark.parametrize(("outside", "expected"), [(0.4, 0.0), (0.2, 1.0)])
def test_drivable_area_tolerance(outside: float, expected: float) -> None:
    # The left lane's edge is y = 1.75; put the ego's left corners `outside` m beyond it.
    y = 1.75 + outside - EGO_WIDTH / 2
    ego = ego_states(np.array([100.0, 100.5]), np.array([y, y]), v=5.0)
    assert nuplan.drivable_area(ego, ROAD) == expected


def test_three_metres_wrong_way_in_the_last_second_gives_half() -> None:
    n = 30
    forward = 100 + 0.5 * np.arange(20)  # 10 m forward
    backward = forward[-1] - 0.3 * np.arange(1, 11)  # then 3 m backwards in the last second
    ego = ego_states(np.concatenate([forward, backward]), np.zeros(n), heading=0.0, v=3.0)
    assert nuplan.wrong_way_distance(ego, ROAD).sum() == pytest.approx(3.0)
    assert nuplan.driving_direction(ego, ROAD) == 0.5
    assert nuplan.driving_direction(ego[:20], ROAD) == 1.0


@pytest.mark.parametrize(
    ("ego", "expert", "expected"),
    [(10.0, 20.0, 0.5), (1.0, 1.5, 1.0), (1.0, 4.0, 0.5), (30.0, 20.0, 1.0), (-3.0, 10.0, 0.0), (-1.0, 10.0, 0.2)],
)
def test_progress_ratio_with_tau(ego: float, expert: float, expected: float) -> None:
    assert nuplan.progress_ratio(ego, expert) == pytest.approx(expected)


def test_progress_is_measured_along_the_baseline() -> None:
    baseline = Polyline(np.stack([np.linspace(0, 100, 101), np.zeros(101)], -1))
    ego = ego_states(np.linspace(10, 35, 26), np.full(26, 1.0))
    assert nuplan.progress_along(baseline, ego) == pytest.approx(25.0)


def test_comfort_on_analytic_trajectories() -> None:
    t = np.arange(0, 6, DT)
    gentle = ego_states(5 * t + 0.5 * 1.0 * t**2, np.zeros_like(t), v=5 + 1.0 * t, a=1.0)
    assert nuplan.comfort(gentle) == 1.0
    hard = ego_states(5 * t + 0.5 * 3.0 * t**2, np.zeros_like(t), v=5 + 3.0 * t, a=3.0)  # 3.0 > 2.40
    assert nuplan.comfort(hard) == 0.0
    radius, speed = 20.0, 10.0  # yaw rate 0.5 rad/s, lateral acceleration 5 m/s^2 > 4.89
    theta = speed / radius * t
    turn = ego_states(radius * np.sin(theta), radius * (1 - np.cos(theta)), heading=theta, v=speed)
    signals = nuplan.comfort_signals(turn)
    assert np.allclose(signals["yaw_rate"], 0.5, atol=1e-6)
    assert np.allclose(signals["lat_acc"], 5.0, atol=1e-6)
    assert nuplan.comfort(turn) == 0.0
    kept = {name: True for name in COMFORT_TERMS}
    assert nuplan.comfort_bounds(gentle) == kept
    assert nuplan.comfort_bounds(hard) == {**kept, "lon_acc_max": False}  # the one bound a hard start breaks
    assert nuplan.comfort_bounds(turn) == {**kept, "lat_acc": False}  # yaw rate 0.5 < 0.95 is kept


def test_comfort_bound_metrics_are_reported_beside_the_scored_one() -> None:
    """comfortable_<bound> per scenario, not scored; ego_is_comfortable is 1 exactly where all seven are."""
    from stplug.sim import ExpertPlanner, generate_log, make_scenario, run_closed_loop
    from stplug.sim.metrics import METRICS, score_rollout
    from stplug.sim.report import Row, comfort_table

    names = [nuplan.COMFORT_BOUND_PREFIX + t for t in COMFORT_TERMS]
    assert all(METRICS[n].role == "reported" for n in names)
    log = generate_log(make_scenario("traversing_pickup_dropoff", 300, duration=2.0))
    rollout = run_closed_loop([log], ExpertPlanner(), reactive=False)[0]
    metrics = score_rollout(rollout).metrics
    assert [metrics[n] for n in names] == [float(v) for v in nuplan.comfort_bounds(rollout.ego).values()]
    assert metrics["ego_is_comfortable"] == min(metrics[n] for n in names)
    broken = {**metrics, names[0]: 0.0, "ego_is_comfortable": 0.0}
    rows = [Row("p", True, "a", "t", metrics, None), Row("p", True, "b", "t", broken, None)]
    table = comfort_table(rows).splitlines()
    assert table[0].split(" | ")[3:5] == ["comfortable", "lon_acc_max"]
    assert table[2].split(" | ")[3:5] == [f"{50 * metrics['ego_is_comfortable']:.2f}", f"{50 * metrics[names[0]]:.2f}"]


def test_savgol_reproduces_polynomials_exactly() -> None:
    x = np.arange(40) * DT
    quadratic = 3 + 2 * x - 0.7 * x**2
    for window in (5, 7, 15):  # odd windows are centred (an even one lags half a sample, as scipy's does)
        assert np.allclose(savgol(quadratic, window, 2), quadratic)
        assert np.allclose(savgol(quadratic, window, 2, deriv=1, delta=DT), 2 - 1.4 * x)
    scipy_signal = pytest.importorskip("scipy.signal")
    noisy = np.cumsum(np.random.default_rng(0).normal(size=50))
    for window, order, deriv in ((8, 2, 0), (15, 2, 1), (5, 3, 2)):
        expected = scipy_signal.savgol_filter(noisy, window, order, deriv, DT, mode="interp")
        assert np.allclose(savgol(noisy, window, order, deriv, DT), expected)


@pytest.mark.parametrize(("gap", "expected"), [(12.0, 1.0), (6.0, 0.0)])
def test_ttc_on_two_cars_closing_at_a_known_speed(gap: float, expected: float) -> None:
    """Ego at 10 m/s behind a car at 0: closing 10 m/s, TTC = bumper gap / 10."""
    n = 5
    x = 50 + np.arange(n) * 0.0
    ego = ego_states(x, np.zeros(n), v=10.0)
    lead = agent_states(x + (EGO_LENGTH + 4.7) / 2 + gap, np.zeros(n), 0.0, 0.0)
    # TTC 1.2 s passes the 0.95 s bound; TTC 0.6 s fails it.
    assert nuplan.time_to_collision(ego, lead, np.array([VEHICLE]), CAR, []) == expected


def test_ttc_ignores_cars_behind() -> None:
    n = 5
    ego = ego_states(np.full(n, 50.0), np.zeros(n), v=1.0)
    behind = agent_states(np.full(n, 50.0 - EGO_LENGTH - 1.0), np.zeros(n), 0.0, 10.0)
    assert nuplan.time_to_collision(ego, behind, np.array([VEHICLE]), CAR, []) == 1.0


@pytest.mark.parametrize(("ego_y", "expected"), [(-3.5, 1.0), (-1.75, 0.0)])
def test_ttc_counts_a_lateral_track_only_when_the_ego_straddles_lanes(ego_y: float, expected: float) -> None:
    """A car beside the ego in the other lane, converging at 17 degrees (neither ahead nor crossing):
    it would touch the ego within the bound either way, but nuPlan counts it only when the ego is across lanes."""
    n = 3
    ego = ego_states(np.full(n, 100.0), np.full(n, ego_y), v=10.0)
    beside = agent_states(np.full(n, 100.5), np.full(n, 1.0), -0.3, 10.0)
    assert nuplan.time_to_collision(ego, beside, np.array([VEHICLE]), CAR, [], ROAD) == expected
    assert nuplan.time_to_collision(ego, beside, np.array([VEHICLE]), CAR, []) == 0.0  # no map: lateral ones count


def test_speed_limit_score() -> None:
    n = 101
    ego = ego_states(np.linspace(0, 170, n), np.zeros(n), v=17.0)  # 2 m/s over 15 m/s for 10 s
    assert nuplan.speed_limit(ego, ROAD) == pytest.approx(1 - 2.0 * 10.0 / (2.23 * 10.0), abs=0.02)


def test_cls_combines_multipliers_and_weights() -> None:
    n = 50
    ego = ego_states(10 + 5 * DT * np.arange(n), np.zeros(n), v=5.0)
    far = agent_states(np.full(n, 250.0), np.full(n, -3.5), 0.0, 0.0)
    baseline = Polyline(ROAD.lanes[0].centerline.points)
    result = closed_loop_score(RolloutRecord(ego, far, np.array([VEHICLE]), CAR, ROAD, (0,), baseline, 2 * 24.5))
    m = result.metrics
    assert m["ego_progress_along_expert_route"] == pytest.approx(0.5, abs=0.01)
    assert m["score"] == pytest.approx((5 * m["ego_progress_along_expert_route"] + 5 + 4 + 2) / 16, abs=1e-6)


def test_commonroad_dist_jerk_and_collision_counts() -> None:
    n = 30
    t = np.arange(n) * DT
    ego = ego_states(20 + 5 * t + 0.5 * 2.0 * t**2, np.zeros(n), v=5 + 2.0 * t)
    assert commonroad_scores.dist(ego) == pytest.approx(float(np.sum(ego.v[:-1]) * DT))
    assert commonroad_scores.jerk_cost(ego) == pytest.approx(0.0, abs=1e-9)  # constant acceleration
    wall = agent_states(np.full(n, 40.0), np.zeros(n), 0.0, 0.0)
    side = agent_states(20 + 5 * t + 0.5 * 2.0 * t**2 - 1.0, np.full(n, 2.0), np.pi, 3.0)
    fct, sct = commonroad_scores.front_side_collisions(ego, np.concatenate([wall, side], 1), np.array([[4.7, 1.9]] * 2))
    assert (fct, sct) == (1, 1)
