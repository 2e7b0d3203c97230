"""Where a drive's CLS points go (stplug.sim.report.points_lost): the losses and the score add to 1 exactly."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stplug.sim.metrics import METRICS
from stplug.sim.metrics.nuplan import WEIGHTS
from stplug.sim.report import FAILED, Row, points_lost, points_lost_table

MULTIPLIERS = [n for n, spec in METRICS.items() if spec.role == "multiplier"]
WEIGHTED = {n: spec.weight for n, spec in METRICS.items() if spec.role == "weighted"}
TOTAL_WEIGHT = sum(WEIGHTS.values())  # nuPlan's 16


def cls(metrics: dict[str, float]) -> dict[str, float]:
    """``metrics`` with the CLS nuPlan gives them (as stplug.sim.metrics.score.closed_loop_score combines them)."""
    product = 1.0
    for name in MULTIPLIERS:
        product *= metrics[name]
    weighted = sum(w * metrics[n] for n, w in WEIGHTED.items()) / sum(WEIGHTED.values())
    return {**metrics, "score": product * weighted}


def perfect() -> dict[str, float]:
    return {n: 1.0 for n in [*MULTIPLIERS, *WEIGHTED]}


@settings(max_examples=200, deadline=None)
@given(
    multipliers=st.lists(st.sampled_from([0.0, 0.5, 1.0]), min_size=len(MULTIPLIERS), max_size=len(MULTIPLIERS)),
    weighted=st.lists(st.floats(0.0, 1.0), min_size=len(WEIGHTED), max_size=len(WEIGHTED)),
)
def test_the_losses_and_the_score_add_to_one(multipliers: list[float], weighted: list[float]) -> None:
    metrics = cls({**dict(zip(MULTIPLIERS, multipliers)), **dict(zip(WEIGHTED, weighted))})
    lost = points_lost(metrics)
    assert set(lost) == {*MULTIPLIERS, *WEIGHTED}
    assert all(v >= 0.0 for v in lost.values())
    assert sum(lost.values()) + metrics["score"] == pytest.approx(1.0, abs=1e-12)


def test_a_collision_takes_the_whole_drive_and_comfort_its_weight() -> None:
    crashed = cls(
        {**perfect(), "no_at_fault_collisions": 0.0, "drivable_area_compliance": 0.0, "ego_is_comfortable": 0.0}
    )
    lost = points_lost(crashed)
    assert lost["no_at_fault_collisions"] == 1.0  # the first multiplier at 0 takes everything
    assert sum(v for n, v in lost.items() if n != "no_at_fault_collisions") == 0.0
    uncomfortable = points_lost(cls({**perfect(), "ego_is_comfortable": 0.0}))
    assert uncomfortable["ego_is_comfortable"] == pytest.approx(WEIGHTS["comfort"] / TOTAL_WEIGHT)  # 2 of 16
    half = points_lost(cls({**perfect(), "driving_direction_compliance": 0.5, "ego_is_comfortable": 0.0}))
    assert half["driving_direction_compliance"] == pytest.approx(0.5)
    assert half["ego_is_comfortable"] == pytest.approx(0.5 * WEIGHTS["comfort"] / TOTAL_WEIGHT)


def test_failures_missing_metrics_and_changed_scores() -> None:
    assert points_lost(cls(perfect()), failed=True) == {FAILED: 1.0}
    with pytest.raises(ValueError, match="missing"):
        points_lost({"score": 1.0})
    with pytest.raises(ValueError, match="not the CLS"):
        points_lost({**cls(perfect()), "score": 0.5})


def test_the_table_rows_add_to_100_on_real_drives() -> None:
    from stplug.sim import ExpertPlanner, IDMPlanner, generate_log, make_scenario, run_closed_loop
    from stplug.sim.metrics import score_rollout

    logs = [
        generate_log(make_scenario(t, 300, duration=3.0)) for t in ("following_lane_with_lead", "starting_left_turn")
    ]
    rows = []
    for name, planner in (("expert", ExpertPlanner()), ("idm", IDMPlanner())):
        for rollout in run_closed_loop(logs, planner, reactive=True):
            rows.append(
                Row(name, True, rollout.scenario.name, rollout.scenario.type, score_rollout(rollout).metrics, None)
            )
    rows.append(Row("idm", True, "failed", "t", rows[-1].metrics, "planner raised"))
    lines = points_lost_table(rows).splitlines()
    head = lines[0].strip("| ").split(" | ")
    assert head[:4] == ["planner", "mode", "n", "Score"] and FAILED in head and "Collisions" in head
    for line in lines[2:]:
        cells = line.strip("| ").split(" | ")
        assert sum(float(c) for c in cells[3:]) == pytest.approx(100.0, abs=0.01 * len(cells))
    idm = lines[3].strip("| ").split(" | ")
    assert idm[:3] == ["idm", "R", "3"] and float(idm[head.index(FAILED)]) == pytest.approx(100 / 3, abs=0.01)
    assert points_lost_table([]) == "(no results)"
