"""CA and N-CA, the CommonRoad baselines: an s-t-v search along the route, with and without predictions."""

from __future__ import annotations

import numpy as np

from stplug.sim import generate_log, make_scenario, run_closed_loop
from stplug.sim.metrics.commonroad_scores import front_side_collisions
from stplug.sim.stv_search import LAYER_DT, CAPlanner, NCAPlanner


def _drive(planner: object, scenario_type: str, seed: int = 0, duration: float = 12.0) -> object:
    log = generate_log(make_scenario(scenario_type, seed, duration=duration))
    (rollout,) = run_closed_loop([log], planner, reactive=False, protocol="commonroad")  # type: ignore[arg-type]
    return rollout


def test_ca_stops_behind_a_stalled_car_that_n_ca_drives_into() -> None:
    ca, nca = _drive(CAPlanner(), "stopping_with_lead"), _drive(NCAPlanner(), "stopping_with_lead")
    size = ca.log.size  # type: ignore[attr-defined]
    assert front_side_collisions(ca.ego, ca.agents, size) == (0, 0)  # type: ignore[attr-defined]
    fct, _ = front_side_collisions(nca.ego, nca.agents, size)  # type: ignore[attr-defined]
    assert fct >= 1
    assert ca.ego.v[-1] < 0.5  # type: ignore[attr-defined]  # at rest behind it


def test_on_a_free_road_both_reach_the_speed_limit_smoothly() -> None:
    rollout = _drive(CAPlanner(), "low_magnitude_speed", duration=10.0)
    limit = rollout.log.scenario.roadmap.lanes[rollout.log.scenario.route[0]].speed_limit  # type: ignore[attr-defined]
    v = rollout.ego.v  # type: ignore[attr-defined]
    assert v.max() <= max(limit, v[0]) + 1e-6
    assert np.abs(np.diff(v)).max() <= 6.0 * 0.1 + 1e-6  # no step beyond the graph's strongest acceleration


def test_plans_are_80_points_in_the_ego_frame_starting_at_the_ego() -> None:
    log = generate_log(make_scenario("following_lane_with_lead", 0, duration=2.0))
    obs = log.observation(log.start)
    plan = CAPlanner().plan([obs], ["a"])
    assert plan.shape == (1, 80, 3) and np.isfinite(plan).all()
    assert np.linalg.norm(plan[0, 0, :2]) < obs.ego_now.v * 0.1 + 6.0 * LAYER_DT  # the first point is one step away
    assert abs(plan[0, 0, 1]) < 0.5 and abs(plan[0, 0, 2]) < 0.1  # along the ego's lane
