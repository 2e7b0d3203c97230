"""Speed-warped samples (stplug.backbones.pluto.speed_warp): the logged drive at another speed around a frame."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from stplug.backbones.pluto import build_features
from stplug.backbones.pluto.data import log_samples
from stplug.backbones.pluto.speed_warp import (MAX_RECOVERY_ACC, MIN_RECOVERY_STEPS, SPEED_SCALE_RANGE, SpeedWarp,
                                               logged_ego_at)
from stplug.conventions import DT
from stplug.sim import generate_log, make_scenario
from stplug.sim.observation import HISTORY_STEPS

STEPS = 80
SPEED_TOLERANCE = 0.05  # m/s: a step's mean speed against its displacement (linear interpolation of v)


@pytest.fixture(scope="module")
def log():  # type: ignore[no-untyped-def]
    return generate_log(make_scenario("following_lane_with_lead", 3, duration=6.0))


def test_interpolating_the_log_at_whole_frames_gives_the_log(log) -> None:  # type: ignore[no-untyped-def]
    frames = np.arange(len(log.ego))
    np.testing.assert_allclose(logged_ego_at(log.ego, frames).array, log.ego.array, atol=1e-12)
    half = logged_ego_at(log.ego, np.array([10.5]))
    np.testing.assert_allclose(half.xy[0], (log.ego.xy[10] + log.ego.xy[11]) / 2)
    with pytest.raises(ValueError, match="inside the log"):
        logged_ego_at(log.ego, np.array([len(log.ego) - 0.5]))


def test_a_warp_of_scale_one_is_the_log(log) -> None:  # type: ignore[no-untyped-def]
    frame = log.start + 20
    warp = SpeedWarp(log, frame, 1.0)
    np.testing.assert_allclose(warp.observation().ego.array, log.observation(frame).ego.array, atol=1e-12)
    np.testing.assert_allclose(warp.observation(-10).ego.array, log.observation(frame - 10).ego.array, atol=1e-12)
    np.testing.assert_allclose(warp.future(STEPS).array, log.ego[frame + 1 : frame + 1 + STEPS].array, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(scale=st.floats(*SPEED_SCALE_RANGE), at=st.integers(10, 40))
def test_the_warped_drive_is_one_consistent_drive_along_the_logged_path(log, scale: float, at: int) -> None:  # type: ignore[no-untyped-def]
    frame = log.start + at
    warp = SpeedWarp(log, frame, scale)
    now = warp.observation().ego_now
    assert now.v == pytest.approx(scale * log.ego[frame].v) and now.acc == pytest.approx(scale**2 * log.ego[frame].acc)
    np.testing.assert_allclose(now.pose, log.ego[frame].pose, atol=1e-12)  # the same place, another speed
    # the past: where the log was at frame + scale * offset, so it moved scale times the logged distance
    past = warp.observation(-10)
    np.testing.assert_allclose(past.agents.array, log.observation(frame - 10).agents.array)  # the others as logged
    np.testing.assert_allclose(past.ego_now.xy, logged_ego_at(log.ego, np.array(frame - 10 * scale)).xy, atol=1e-9)
    assert len(past.ego) == HISTORY_STEPS + 1
    # the future: speeds agree with the displacements, continuous from the present, back to the log's rate
    future = warp.future(STEPS)
    path = np.concatenate([now.xy[None], future.xy])
    speeds = np.concatenate([[now.v], future.v])
    moved = np.linalg.norm(np.diff(path, axis=0), axis=1) / DT
    np.testing.assert_allclose(moved, (speeds[1:] + speeds[:-1]) / 2, atol=SPEED_TOLERANCE + 0.02 * speeds.max())
    recovery = warp.recovery_steps()
    assert recovery >= MIN_RECOVERY_STEPS
    rates = warp.rates(STEPS)
    assert rates[0] == pytest.approx(scale) and np.all(rates[recovery:] == pytest.approx(1.0))
    extra = future.acc - rates[1 : len(future) + 1] ** 2 * logged_ego_at(log.ego, frame + np.cumsum(
        (rates[1:] + rates[:-1]) / 2)[: len(future)]).acc
    assert np.abs(extra).max() <= MAX_RECOVERY_ACC * 1.01 + 1e-9  # the way back is a comfortable one
    if len(future) > recovery:  # after the recovery the logged speed profile, a few metres behind or ahead
        reached = frame + np.cumsum((rates[1:] + rates[:-1]) / 2)[recovery]
        assert future.v[recovery] == pytest.approx(logged_ego_at(log.ego, np.array(reached)).v, abs=1e-9)


def test_a_warped_past_before_the_log_is_masked(log) -> None:  # type: ignore[no-untyped-def]
    fast = SpeedWarp(log, log.start + 11, 1.2)  # 1 s back it would be 1.2 s back in the log: before its start
    assert not fast.reaches_back(-10) and SpeedWarp(log, log.start + 12, 1.2).reaches_back(-10)
    assert fast.past_observation(-10) is None and SpeedWarp(log, log.start + 12, 1.2).past_observation(-10) is not None
    with pytest.raises(ValueError, match="scale"):
        SpeedWarp(log, log.start, 0.0)


def test_log_samples_add_reproducible_speed_warped_copies(log) -> None:  # type: ignore[no-untyped-def]
    plain = log_samples(log, past_offsets=(-10,))
    warped = log_samples(log, past_offsets=(-10,), speed_warped=1)
    assert len(warped) == 2 * len(plain)
    for k, sample in enumerate(plain):  # the log's own samples are unchanged, each followed by its warped copy
        assert torch.equal(warped[2 * k]["target"], sample["target"])
        assert torch.equal(warped[2 * k]["past"][-10]["agents"], sample["past"][-10]["agents"])
    copy, own = warped[9], warped[8]  # frame start + 20: a past slot inside the log
    scale = float(copy["inputs"]["ego_state"][3] / own["inputs"]["ego_state"][3])
    assert SPEED_SCALE_RANGE[0] <= scale <= SPEED_SCALE_RANGE[1]
    warp = SpeedWarp(log, log.start + 20, scale)
    expected = build_features(warp.observation(-10))
    assert all(np.allclose(copy["past"][-10][key].numpy(), v, atol=1e-5) for key, v in expected.items())
    assert bool(copy["past_valid"][-10])
    again = log_samples(log, past_offsets=(-10,), speed_warped=1)
    assert all(torch.equal(a["target"], b["target"]) for a, b in zip(warped, again))
    with_pose_copies = log_samples(log, past_offsets=(-10,), perturbed=1, speed_warped=1)
    only_pose = log_samples(log, past_offsets=(-10,), perturbed=1)
    assert all(torch.equal(with_pose_copies[3 * k + 1]["target"], only_pose[2 * k + 1]["target"])
               for k in range(len(plain)))  # the warps draw from their own random stream
    with pytest.raises(ValueError, match="copies per sample"):
        log_samples(log, speed_warped=-1)


def test_fine_tuning_with_speed_warped_copies(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """--speed-warped N: each log sample and N speed-warped copies of it reach the fine-tuning."""
    from stplug.recipes.ablate import EvalSet, Run
    from stplug.recipes.finetune import FinetuneSettings, finetune_adapter

    types, short = ["following_lane_with_lead"], 2.0
    runs = {n: finetune_adapter(FinetuneSettings(epochs=1, finetune_seeds="100", speed_warped=n), tmp_path / f"w{n}",
                                types, duration=short, progress=False) for n in (0, 1)}
    assert runs[1].samples == 2 * runs[0].samples
    assert runs[1].result.history[-1]["loss"] != runs[0].result.history[-1]["loss"]
    evaluation = EvalSet(tuple(types), (300,))
    plain = Run(FinetuneSettings(), evaluation, tuple(types), "sha").key()
    assert Run(FinetuneSettings(speed_warped=1), evaluation, tuple(types), "sha").key() != plain
    with pytest.raises(ValueError, match="speed_warped=-1"):
        FinetuneSettings(speed_warped=-1)
