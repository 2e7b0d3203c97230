"""Speed-warped copies supervised over their first second only (``--speed-warped-targets start``): a
"loss_mask" on every sample (backbones/pluto/data.py), honoured by every target term of PlanningLoss, while
Pluto's supervised candidate is still chosen from the whole target."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stplug.backbones.pluto.data import log_samples
from stplug.backbones.pluto.speed_warp import SpeedWarp, logged_ego_at
from stplug.candidates import Candidates
from stplug.conventions import DT
from stplug.losses import PlanningLoss
from stplug.losses.speed import START_HORIZON
from stplug.recipes.ablate import KEYED_FROM_CHANGE, EvalSet, Run
from stplug.recipes.finetune import FinetuneSettings, add_arguments
from stplug.sim import generate_log, make_scenario

START_STEPS = round(START_HORIZON / DT)  # target steps a warped copy keeps
T = 30  # target steps of the hand-made batches
K = 3  # candidates


@pytest.fixture(scope="module")
def log():  # type: ignore[no-untyped-def]
    return generate_log(make_scenario("following_lane_with_lead", 3, duration=6.0))


def test_only_the_warped_copies_lose_their_later_steps(log) -> None:  # type: ignore[no-untyped-def]
    plain = log_samples(log, past_offsets=(-10,), speed_warped=1)
    masked = log_samples(log, past_offsets=(-10,), speed_warped=1, warped_steps=START_STEPS)
    assert len(masked) == len(plain)
    assert all("loss_mask" not in s for s in plain)  # without the option the samples are as they were
    for k, (a, b) in enumerate(zip(plain, masked)):
        assert torch.equal(a["target"], b["target"]) and torch.equal(a["target_mask"], b["target_mask"])
        kept = b["loss_mask"]
        assert kept.dtype == torch.bool and kept.shape == b["target_mask"].shape
        if k % 2 == 0:  # the log's own sample: every step
            assert bool(kept.all())
        else:  # its warped copy: the first second only
            assert bool(kept[:START_STEPS].all()) and not bool(kept[START_STEPS:].any())
    with pytest.raises(ValueError, match="warped_steps"):
        log_samples(log, speed_warped=1, warped_steps=0)


def _batch(later_offset: float, keep: int | None) -> tuple[Candidates, dict[str, torch.Tensor]]:
    """Two rows, K candidates each straight along x; candidate 1 is the target's path up to step ``START_STEPS``
    and ``later_offset`` m off it after; row 1 keeps its first ``keep`` steps (None: no loss mask)."""
    x = torch.arange(1, T + 1, dtype=torch.float32) * 0.8
    target = torch.stack([x, torch.zeros(T)], -1)  # (T, 2)
    candidates = torch.stack([target + 3.0, target.clone(), target - 3.0])  # (K, T, 2)
    candidates[1, START_STEPS:, 1] += later_offset
    trajectory = torch.stack([candidates, candidates]).requires_grad_(True)  # (2, K, T, 2)
    batch = {"target": torch.stack([target, target]), "target_mask": torch.ones(2, T, dtype=torch.bool)}
    if keep is not None:
        mask = torch.ones(2, T, dtype=torch.bool)
        mask[1, keep:] = False
        batch["loss_mask"] = mask
    return Candidates(trajectory, torch.zeros(2, K), None), batch


class _Fixed(PlanningLoss):
    """Supervises candidate 1, as Pluto's loss supervises the candidate its target names."""

    def target_index(self, captured, batch):  # type: ignore[no-untyped-def]
        return torch.ones(len(batch["target"]), dtype=torch.long)


@settings(max_examples=25, deadline=None)
@given(offset=st.floats(0.5, 20.0))
def test_masked_steps_reach_no_term(offset: float) -> None:
    """Row 1's steps after the first second cost nothing and get no gradient, whatever they hold; row 0 is
    supervised over all of them."""
    loss = _Fixed(("x", "y"), prepend_origin=True, comfort="relative", comfort_weight=1.0, speed_weight=1.0,
                  speed_start_weight=1.0, cross_track_weight=1.0)
    cand, batch = _batch(offset, START_STEPS)
    total, _ = loss(None, cand, batch)
    total.backward()
    grad = cand.trajectory.grad
    assert float(grad[1, :, START_STEPS:].abs().sum()) == 0.0
    assert float(grad[0, 1, START_STEPS:].abs().sum()) > 0.0
    on_path, batch_on_path = _batch(0.0, START_STEPS)  # the same with row 1's later steps on the path
    assert float(loss(None, on_path, batch_on_path)[0].detach()) < float(total.detach())  # row 0 still pays for its offset
    only_row_1 = {k: v[1:] for k, v in batch.items()}
    one = Candidates(cand.trajectory.detach()[1:], cand.score[1:], None)
    assert float(loss(None, one, only_row_1)[0].detach()) == pytest.approx(
        float(loss(None, Candidates(on_path.trajectory.detach()[1:], on_path.score[1:], None),
                   {k: v[1:] for k, v in batch_on_path.items()})[0]), abs=1e-6)


def test_the_loss_mask_equals_a_target_mask_cut_there_for_target_free_selection() -> None:
    """With winner-takes-all (no target_index), the loss mask acts as the target mask cut after the first second;
    a loss mask of all steps changes nothing."""
    loss = PlanningLoss(("x", "y"), prepend_origin=True, comfort_weight=0.0, speed_weight=1.0)
    cand, batch = _batch(5.0, START_STEPS)
    cut = {"target": batch["target"], "target_mask": batch["target_mask"] & batch["loss_mask"]}
    assert float(loss(None, cand, batch)[0].detach()) == pytest.approx(float(loss(None, cand, cut)[0].detach()), abs=1e-6)
    _, whole = _batch(5.0, None)
    everything = {**batch, "loss_mask": torch.ones(2, T, dtype=torch.bool)}
    assert float(loss(None, cand, everything)[0].detach()) == pytest.approx(float(loss(None, cand, whole)[0].detach()), abs=1e-6)


def test_a_wrong_loss_mask_is_refused() -> None:
    loss = PlanningLoss(("x", "y"), comfort_weight=0.0)
    cand, batch = _batch(1.0, START_STEPS)
    with pytest.raises(ValueError, match="loss_mask"):
        loss(None, cand, {**batch, "loss_mask": torch.ones(2, T - 1, dtype=torch.bool)})
    with pytest.raises(ValueError, match="bool"):
        loss(None, cand, {**batch, "loss_mask": torch.ones(2, T)})


def test_pluto_chooses_the_candidate_from_the_whole_target() -> None:
    """PlutoLoss names the same (r*, m*) with or without the loss mask: it reads the whole target."""
    from stplug.recipes.registry import get_backbone

    pluto = get_backbone("pluto")
    planner = pluto.new(pluto.presets["tiny"])
    loss = pluto.loss(planner, FinetuneSettings())
    refs = torch.zeros(2, 1, 130, 3)
    refs[..., 0] = torch.arange(130, dtype=torch.float32)
    target = torch.zeros(2, 80, 6)
    target[..., 0] = torch.linspace(1.0, 70.0, 80)
    batch = {"inputs": {"refs": refs, "refs_mask": torch.zeros(2, 1, dtype=torch.bool)}, "target": target,
             "target_mask": torch.ones(2, 80, dtype=torch.bool)}
    masked = {**batch, "loss_mask": torch.arange(80).expand(2, 80) < START_STEPS}
    assert torch.equal(loss.target_index(None, batch), loss.target_index(None, masked))


def test_settings_cli_keys_and_refusals() -> None:
    assert FinetuneSettings().speed_warped_targets == "whole"
    assert KEYED_FROM_CHANGE["speed_warped_targets"] == "whole"
    evaluation = EvalSet(("following_lane_with_lead",), (300,))
    key = Run(FinetuneSettings(speed_warped=1), evaluation, evaluation.types, "sha").key()
    assert Run(FinetuneSettings(speed_warped=1, speed_warped_targets="whole"), evaluation, evaluation.types,
               "sha").key() == key
    assert Run(FinetuneSettings(speed_warped=1, speed_warped_targets="start"), evaluation, evaluation.types,
               "sha").key() != key
    with pytest.raises(ValueError, match="speed_warped=0 makes none"):
        FinetuneSettings(speed_warped_targets="start")
    with pytest.raises(ValueError, match="speed_warped_targets"):
        FinetuneSettings(speed_warped=1, speed_warped_targets="end")
    with pytest.raises(ValueError, match="self-rollout"):
        FinetuneSettings(speed_warped=1, speed_warped_targets="start", history="self-rollout")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--speed-warped", "1", "--speed-warped-targets", "start"])
    assert FinetuneSettings.from_args(args).speed_warped_targets == "start"
    with pytest.raises(SystemExit):
        parser.parse_args(["--speed-warped-targets", "middle"])


def test_fine_tuning_with_start_only_copies(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The option reaches the fine-tuning: as many samples as whole-target copies, another loss."""
    from stplug.recipes.finetune import finetune_adapter

    types, short = ["following_lane_with_lead"], 2.0
    runs = {t: finetune_adapter(FinetuneSettings(epochs=1, finetune_seeds="100", speed_warped=1,
                                                 speed_warped_targets=t), tmp_path / t, types, duration=short,
                                progress=False) for t in ("whole", "start", "start-held")}
    assert runs["start"].samples == runs["whole"].samples == runs["start-held"].samples
    losses = {t: run.result.history[-1]["loss"] for t, run in runs.items()}
    assert len(set(losses.values())) == 3, losses


@settings(max_examples=20, deadline=None)
@given(scale=st.floats(0.6, 1.2), at=st.integers(12, 40))
def test_a_held_warp_is_the_logged_drive_at_its_scale(log, scale: float, at: int) -> None:  # type: ignore[no-untyped-def]
    """held: the future keeps the copy's rate, so its speed is scale times the log's at the log frame reached
    and its acceleration scale^2 times the log's; without it the rate starts returning to 1 at once."""
    frame = log.start + at
    held = SpeedWarp(log, frame, scale, held=True)
    steps = min(START_STEPS, len(log.ego) - 1 - frame - 2)
    future = held.future(steps)
    reached = frame + scale * np.arange(1, len(future) + 1)
    logged = logged_ego_at(log.ego, reached)
    np.testing.assert_allclose(future.v, scale * logged.v, atol=1e-9)
    np.testing.assert_allclose(future.acc, scale**2 * logged.acc, atol=1e-9)
    assert np.all(held.rates(steps) == scale)
    returning = SpeedWarp(log, frame, scale).rates(steps)
    if scale != 1.0:
        assert abs(returning[-1] - 1.0) < abs(scale - 1.0)  # on its way back to the logged speed


def test_start_held_copies_differ_from_start_copies_only_in_their_targets(log) -> None:  # type: ignore[no-untyped-def]
    start = log_samples(log, past_offsets=(-10,), speed_warped=1, warped_steps=START_STEPS)
    held = log_samples(log, past_offsets=(-10,), speed_warped=1, warped_steps=START_STEPS, warp_held=True)
    for k, (a, b) in enumerate(zip(start, held)):
        assert torch.equal(a["loss_mask"], b["loss_mask"])
        assert all(torch.equal(a["inputs"][key], b["inputs"][key]) for key in a["inputs"])  # same scales, same views
        if k % 2 == 0:
            assert torch.equal(a["target"], b["target"])
    assert any(not torch.equal(a["target"], b["target"]) for a, b in zip(start[1::2], held[1::2]))
    assert FinetuneSettings(speed_warped=1, speed_warped_targets="start-held").speed_warped_targets == "start-held"
