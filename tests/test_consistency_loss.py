"""The consistency term (stplug.losses.consistency): past plans moved into the present, the loss, and its wiring.

The geometry is checked against a trajectory written once in world coordinates: a plan made at a past
frame and one made now describe the same world points, so moving the past plan into the present frame
and onto the present's time grid must give the present frame's view of those points.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

import stplug
from stplug.backbones.past_frames import past_pose
from stplug.backbones.pluto import TINY, PlutoPlanner
from stplug.candidates import Candidates
from stplug.losses import PlanningLoss, consistency_loss, shift_past_plan
from stplug.sim.geometry import points_to_frame
from stplug.sim.state import EgoStates

DT = 0.1  # s between plan steps
T = 80  # plan steps (8 s)


def world_path(speed: float, yaw_rate: float, heading0: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions (steps, 2) and headings (steps,) at 0.1 s of a body turning at a constant rate from the origin."""
    heading = heading0 + yaw_rate * DT * np.arange(steps)
    step = speed * DT * np.stack([np.cos(heading), np.sin(heading)], -1)
    return np.cumsum(step, axis=0) - step[0], heading


def ego_at(xy: np.ndarray, heading: float) -> EgoStates:
    return EgoStates.from_fields(x=float(xy[0]), y=float(xy[1]), heading=heading, v=0.0, acc=0.0, steer=0.0)


@settings(max_examples=60, deadline=None)
@given(speed=st.floats(0.0, 25.0), yaw_rate=st.floats(-0.4, 0.4), heading0=st.floats(-3.1, 3.1),
       lag=st.integers(1, 30), start=st.integers(0, 20))
def test_a_past_plan_moved_into_the_present_is_the_present_view_of_the_same_world_points(
        speed: float, yaw_rate: float, heading0: float, lag: int, start: int) -> None:
    xy, heading = world_path(speed, yaw_rate, heading0, start + lag + T + 1)
    past, now = start, start + lag  # frames of the past plan and of the present
    past_ego, present_ego = ego_at(xy[past], heading[past]), ego_at(xy[now], heading[now])
    plan_then = points_to_frame(xy[past + 1 : past + 1 + T], past_ego.xy, float(past_ego.heading))  # (T, 2)
    shifted, valid = shift_past_plan(plan_then, past_pose(past_ego, present_ego), -lag)
    expected = points_to_frame(xy[now + 1 : now + 1 + T], present_ego.xy, float(present_ego.heading))
    assert valid.tolist() == [True] * (T - lag) + [False] * lag
    np.testing.assert_allclose(shifted[valid], expected[: T - lag], atol=1e-4)
    assert not shifted[~valid].any()  # beyond the overlap: zeros, never read


def test_shift_past_plan_refuses_bad_shapes_and_offsets() -> None:
    with pytest.raises(ValueError, match=r"plan_xy must be \(T, 2\)"):
        shift_past_plan(np.zeros((T, 3)), np.zeros(3), -10)
    with pytest.raises(ValueError, match=r"past_pose must be \(x, y, heading\)"):
        shift_past_plan(np.zeros((T, 2)), np.zeros(2), -10)
    with pytest.raises(ValueError, match="negative number of frames, got 0"):
        shift_past_plan(np.zeros((T, 2)), np.zeros(3), 0)
    _, valid = shift_past_plan(np.zeros((T, 2)), np.zeros(3), -(T + 5))  # older than the plan is long
    assert not valid.any()


def test_consistency_loss_is_smooth_l1_over_the_overlap_only() -> None:
    plan = torch.zeros(2, T, 2)
    past = torch.zeros(2, T, 2)
    past[0, :10] = torch.tensor([2.0, 0.0])  # 2 m off in x over 10 steps
    past[:, 70:] = float("nan")  # outside the overlap: never read
    valid = torch.zeros(2, T, dtype=torch.bool)
    valid[0, :70] = True  # row 1 has no overlap
    per_row = consistency_loss(plan, past, valid)
    expected = 10 * (float(F.smooth_l1_loss(torch.tensor(2.0), torch.tensor(0.0))) + 0.0) / 2 / 70
    assert per_row.tolist() == pytest.approx([expected, 0.0], abs=1e-6)
    with pytest.raises(ValueError, match=r"must both be \(b, T, 2\)"):
        consistency_loss(plan[..., :1], past[..., :1], valid)
    with pytest.raises(ValueError, match="valid must be"):
        consistency_loss(plan, past, valid[:, :5])


def test_planning_loss_adds_the_weighted_term_over_the_rows_that_have_a_past_plan() -> None:
    torch.manual_seed(0)
    trajectory = torch.randn(3, 2, T, 2, requires_grad=True)  # (b, K, T, x y)
    target = trajectory.detach()[:, 0].clone()  # candidate 0 is the target: imitation picks it
    past = target + 0.5
    valid = torch.ones(3, T, dtype=torch.bool)
    valid[2] = False  # no past slot: must not dilute the mean of the others
    batch = {"target": target, "past_plan": past, "past_plan_mask": valid}
    cand = Candidates(trajectory, torch.zeros(3, 2), None)
    loss = PlanningLoss(("x", "y"), comfort_weight=0.0, consistency_weight=0.3)
    total, logs = loss(None, cand, batch)
    shift = float(F.smooth_l1_loss(torch.tensor(0.5), torch.tensor(0.0)))  # every step 0.5 m off in x and y
    assert logs["consistency"] == pytest.approx(shift, abs=1e-6)
    assert float(total.detach()) == pytest.approx(logs["imitation"] + 0.3 * shift, abs=1e-6)
    total.backward()
    assert trajectory.grad is not None and trajectory.grad[:, 0].abs().sum() > 0
    off = PlanningLoss(("x", "y"), comfort_weight=0.0)
    assert "consistency" not in off(None, cand, {"target": target})[1]  # off: no past plan needed
    with pytest.raises(KeyError, match="needs batch\\['past_plan'\\]"):
        loss(None, cand, {"target": target})
    with pytest.raises(ValueError, match="past_plan'\\] must be"):
        loss(None, cand, {**batch, "past_plan": past[:, :10], "past_plan_mask": valid[:, :10]})
    with pytest.raises(ValueError, match="consistency_weight must be"):
        PlanningLoss(("x", "y"), consistency_weight=-1.0)


@pytest.fixture(scope="module")
def logs() -> list:
    from stplug.sim import generate_log, make_scenario

    return [generate_log(make_scenario(t, 0, duration=3.0)) for t in ("following_lane_with_lead", "starting_right_turn")]


def test_samples_carry_the_past_egos_pose_in_the_present_frame_the_perturbed_ones_in_their_moved_frame(logs: list) -> None:
    from stplug.backbones.pluto.data import log_samples

    log = logs[1]
    samples = log_samples(log, stride=5, past_offsets=(-10,), perturbed=1)
    plain, moved = samples[4], samples[5]  # frame start + 10: the past slot is the start, valid
    frame = log.start + 10
    assert bool(plain["past_valid"][-10]) and bool(moved["past_valid"][-10])
    then, now = log.ego[frame - 10], log.ego[frame]
    c, s = np.cos(now.heading), np.sin(now.heading)
    rel = then.xy - now.xy
    expected = [rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c, then.heading - now.heading]
    assert plain["past_pose"][-10].tolist() == pytest.approx(expected, abs=1e-4)
    # the perturbed copy's present is its moved pose, so the same past is seen from elsewhere
    assert not torch.allclose(moved["past_pose"][-10], plain["past_pose"][-10], atol=1e-3)
    # add_past with a given present: the past ego seen from there
    from stplug.backbones.past_frames import add_past

    present = ego_at(now.xy + np.array([1.0, -2.0]), float(now.heading) + 0.3)
    sample: dict = {}
    add_past(sample, log, frame, (-10,), lambda obs: {"x": np.zeros(1)}, present)
    c, s = np.cos(present.heading), np.sin(present.heading)
    rel = then.xy - present.xy
    expected = [rel[0] * c + rel[1] * s, -rel[0] * s + rel[1] * c, then.heading - present.heading]
    assert sample["past_pose"][-10].tolist() == pytest.approx(expected, abs=1e-4)


def test_with_past_plans_moves_the_backbones_plan_at_the_past_slot_into_the_present(logs: list) -> None:
    from torch.utils.data import default_collate

    from stplug.backbones.pluto.data import collate_logs
    from stplug.recipes.past_frames import with_past_plans

    torch.manual_seed(0)
    model = stplug.attach(PlutoPlanner(TINY).eval(), config=stplug.STConfig(dropout=0.0))
    samples = collate_logs(logs, stride=5, past_offsets=(-10,))
    out = with_past_plans(model, samples, -10)
    assert all(s["past_plan"].shape == (T, 2) for s in out) and "past_plan" not in samples[0]  # copies
    for i in (0, 4):
        sample = samples[i]
        with model.disabled():  # the planner alone, best-scored candidate among the valid reference lines
            output = model(default_collate([sample["past"][-10]]))
        score = output["score"][0].masked_fill(sample["past"][-10]["refs_mask"][:, None], float("-inf"))
        r, m = divmod(int(score.flatten().argmax()), score.shape[1])
        plan = output["trajectory"][0, r, m, :, :2].detach().numpy()
        expected, valid = shift_past_plan(plan, sample["past_pose"][-10].numpy(), -10)
        valid &= bool(sample["past_valid"][-10])
        assert out[i]["past_plan_mask"].tolist() == valid.tolist()
        np.testing.assert_allclose(out[i]["past_plan"].numpy(), expected, atol=1e-5)
    assert not out[0]["past_plan_mask"].any()  # the first frame has no past slot
    assert out[4]["past_plan_mask"].sum() == T - 10
    bare = [dict(samples[4], past_pose={})]
    with pytest.raises(KeyError, match="no past_pose\\[-10\\]"):
        with_past_plans(model, bare, -10)


def test_the_setting_reaches_the_loss_and_fine_tuning_reports_the_term(logs: list) -> None:
    from stplug.adapters.pluto import BACKBONE
    from stplug.backbones.pluto.data import collate_logs
    from stplug.recipes.finetune import FinetuneSettings, consistency_offset
    from stplug.recipes.past_frames import with_past_frames, with_past_plans

    settings_ = FinetuneSettings(consistency_weight=0.3, speed_weight=0.0, clearance_weight=0.0)  # the term alone
    assert consistency_offset(settings_) == -10 and consistency_offset(FinetuneSettings()) is None
    assert consistency_offset(FinetuneSettings(interval=5, consistency_weight=0.3)) == -5  # the nearest slot
    torch.manual_seed(0)
    planner = PlutoPlanner(TINY).eval()
    loss = BACKBONE.loss(planner, settings_)
    assert loss.consistency_weight == 0.3
    model = stplug.attach(planner, config=stplug.STConfig(dropout=0.0))
    samples = with_past_frames(model, with_past_plans(model, collate_logs(logs, stride=5, past_offsets=(-10,)), -10))
    result = stplug.finetune(model, samples, loss, epochs=1, batch_size=8, progress=False)
    first = result.history[0]
    assert first["consistency"] > 0.0
    assert first["loss"] == pytest.approx(first["imitation"] + 0.3 * first["consistency"], rel=1e-5)


@pytest.mark.parametrize("kwargs", [{"interval": 20}, {"history": "duplicate"}, {"history": "recentred"}])
def test_the_term_needs_a_logged_past_slot_in_its_own_frame(kwargs: dict) -> None:
    from stplug.recipes.finetune import FinetuneSettings

    with pytest.raises(ValueError, match="needs a logged past slot in the window"):
        FinetuneSettings(consistency_weight=0.1, **kwargs)
    FinetuneSettings(consistency_weight=0.0, **kwargs)  # off: anything goes
    with pytest.raises(ValueError, match="consistency_weight=-0.1"):
        FinetuneSettings(consistency_weight=-0.1)


def test_pgp_refuses_the_term_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stplug.recipes import finetune

    with pytest.raises(SystemExit) as stop:
        finetune.main(["--backbone", "pgp", "--consistency-weight", "0.3", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and "no supervised plan to take a consistency term" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_ablate_keys_runs_recorded_before_the_setting_as_before() -> None:
    from stplug.recipes.ablate import EvalSet, Run
    from stplug.recipes.finetune import FinetuneSettings

    evaluation = EvalSet(("following_lane_with_lead",), (300,))
    off = Run(FinetuneSettings(speed_weight=0.0, hide_ego_acceleration=False, clearance_weight=0.0, consistency_weight=0.0), evaluation, ("following_lane_with_lead",), "sha")
    assert off.key() == "b671ff7e097ddbc6"  # the pinned key of the run without the speed term (tests/test_ablate.py)
    on = Run(FinetuneSettings(consistency_weight=0.3), evaluation, ("following_lane_with_lead",), "sha")
    assert on.key() != off.key()
