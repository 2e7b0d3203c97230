"""Branches from a driven state (drive_branches) and the replanning rhythm of the logging expert (Replanning)."""

from __future__ import annotations

import numpy as np
import pytest

from stplug.sim import (
    Branch,
    ExpertPlanner,
    PlannerError,
    Replanning,
    drive_branches,
    generate_log,
    make_scenario,
    run_closed_loop,
)
from stplug.sim.world import EXPERT_REPLAN_STEPS

SHORT = 3.0  # s of closed loop
FUTURE = 40  # steps driven after a branch point in these tests
POINTS = (0, 10, 30)  # branch points, steps after the start


@pytest.fixture(scope="module")
def log():
    return generate_log(make_scenario("following_lane_with_lead", 5, duration=SHORT))


def test_the_expert_branched_from_its_own_log_drives_the_log_again(log) -> None:
    """Non-reactive, replanning every 0.5 s in phase with the log: the log's own ego, to rounding."""
    start = log.start
    branches = [Branch(log, log.ego[start : start + k + 1]) for k in POINTS]
    driven = drive_branches(branches, Replanning(ExpertPlanner(), EXPERT_REPLAN_STEPS), reactive=False, steps=FUTURE)
    for k, ego in zip(POINTS, driven):
        assert ego.shape == (FUTURE,)
        assert np.allclose(ego.array, log.ego.array[start + k + 1 : start + k + 1 + FUTURE], atol=1e-9)


def test_replanning_every_step_is_the_planner_itself(log) -> None:
    plain = run_closed_loop([log], ExpertPlanner(), reactive=True, duration=1.0)[0]
    every = run_closed_loop([log], Replanning(ExpertPlanner(), 1), reactive=True, duration=1.0)[0]
    assert np.allclose(plain.ego.array, every.ego.array, atol=1e-9)
    held = run_closed_loop([log], Replanning(ExpertPlanner(), EXPERT_REPLAN_STEPS), reactive=True, duration=1.0)[0]
    assert not np.allclose(plain.ego.array, held.ego.array, atol=1e-6)  # the rhythm does change the drive


def test_a_branch_meets_the_reactive_agents_where_the_scripted_drive_left_them(log) -> None:
    """Script = a reactive rollout's ego; the same planner after the branch point drives that rollout on."""
    rollout = run_closed_loop([log], ExpertPlanner(), reactive=True)[0]
    points = (0, 10, 20)
    branches = [Branch(log, rollout.ego[: k + 1]) for k in points]
    steps = len(rollout.ego) - 1 - max(points)
    for k, ego in zip(points, drive_branches(branches, ExpertPlanner(), reactive=True, steps=steps)):
        assert np.allclose(ego.array, rollout.ego.array[k + 1 : k + 1 + steps], atol=1e-9)
    # the reactive agents do matter here: replaying the log instead, the expert drives otherwise
    replayed = drive_branches(branches[-1:], ExpertPlanner(), reactive=False, steps=steps)[0]
    assert not np.allclose(replayed.array, rollout.ego.array[max(points) + 1 :], atol=1e-3)


def test_a_branch_past_the_log_s_end_is_refused(log) -> None:
    start = log.start
    too_far = len(log.ego) - start  # scripted steps + driven ones beyond the last frame
    with pytest.raises(ValueError, match="need log frames up to"):
        drive_branches([Branch(log, log.ego[start : start + 11])], ExpertPlanner(), reactive=False, steps=too_far)


def test_a_failing_planner_in_a_branch_raises(log) -> None:
    class Broken:
        def plan(self, observations, stream_ids):
            return np.full((len(observations), 80, 3), np.nan)

    with pytest.raises(PlannerError, match="branch"):
        drive_branches([Branch(log, log.ego[log.start : log.start + 3])], Broken(), reactive=False, steps=5)


@pytest.mark.parametrize("every", [0, 80])
def test_replanning_needs_a_rhythm_shorter_than_a_plan(every: int) -> None:
    with pytest.raises(ValueError, match="every"):
        Replanning(ExpertPlanner(), every)
