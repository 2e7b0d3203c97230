"""Speed-warped copies labelled by the expert (``--speed-warped-targets expert``, backbones/pluto/warp_labels.py):
the target is what the embedded expert drives from the warped state, with the log's agents replaying."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import stplug.backbones.pluto.warp_labels as warp_labels
from stplug.backbones.pluto.data import log_samples, speed_warps
from stplug.backbones.pluto.features import future_target
from stplug.backbones.pluto.speed_warp import SpeedWarp
from stplug.backbones.pluto.warp_labels import expert_warp_futures, warp_branch
from stplug.conventions import DT
from stplug.recipes.finetune import FinetuneSettings
from stplug.sim import generate_log, make_scenario
from stplug.sim.ego import PLAN_STEPS

DURATION = 6.0  # s of scenario: 13 sample frames, and the log's 80 frames beyond for the last label
SPEED_TOLERANCE = 0.3  # m/s: a label's first step (0.1 s) changes the speed by at most the tracker's 3 m/s^2


@pytest.fixture(scope="module")
def log():  # type: ignore[no-untyped-def]
    return generate_log(make_scenario("following_lane_with_lead", 3, duration=DURATION))


@pytest.fixture(autouse=True)
def own_cache(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))


def _first_speed(log, warp: SpeedWarp, future) -> float:  # type: ignore[no-untyped-def]
    now = warp.observation().ego_now
    return float(np.hypot(future.x[0] - now.x, future.y[0] - now.y) / DT)


def test_at_the_logged_speed_the_label_is_the_log_s_own_future(log) -> None:  # type: ignore[no-untyped-def]
    """Scale 1 is the logged state; non-reactively the expert then drives its log again, to rounding."""
    frames = [log.start, log.start + 20, log.start + 40]
    futures = expert_warp_futures(log, [SpeedWarp(log, f, 1.0) for f in frames], use_cache=False)
    assert futures.shape == (len(frames), PLAN_STEPS)
    for k, f in enumerate(frames):
        np.testing.assert_allclose(futures[k].array, log.ego.array[f + 1 : f + 1 + PLAN_STEPS], atol=1e-9)


@settings(max_examples=6, deadline=None)
@given(scale=st.floats(0.6, 1.2), at=st.sampled_from([0, 15, 30]))
def test_a_label_starts_from_the_warped_speed(log, scale: float, at: int) -> None:  # type: ignore[no-untyped-def]
    """The branch puts the ego where the warp has it, at the warped speed (the start frame included)."""
    warp = SpeedWarp(log, log.start + at, scale)
    future = expert_warp_futures(log, [warp], use_cache=False)[0]
    now = warp.observation().ego_now
    assert abs(_first_speed(log, warp, future) - float(now.v)) < SPEED_TOLERANCE
    script = warp_branch(warp).script
    np.testing.assert_allclose(script.array[-1], warp.past_ego(np.zeros(1)).array[0])  # the branch point is the warp's


def test_several_warps_of_one_frame_drive_apart(log) -> None:  # type: ignore[no-untyped-def]
    """Two branches at one frame drive in one call as each does alone (they once shared the expert's stream)."""
    frame = log.start + 20
    warps = [SpeedWarp(log, frame, 0.7), SpeedWarp(log, frame, 1.0), SpeedWarp(log, frame, 1.15)]
    together = expert_warp_futures(log, warps, use_cache=False)
    for k, warp in enumerate(warps):
        alone = expert_warp_futures(log, [warp], use_cache=False)[0]
        np.testing.assert_allclose(together[k].array, alone.array, atol=1e-9)
    first = [_first_speed(log, w, together[k]) for k, w in enumerate(warps)]
    assert first[0] < first[1] < first[2]


def test_labels_are_cached_and_a_damaged_entry_is_recomputed(log, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    warps = [w for per_frame in speed_warps(log) for w in per_frame]
    first = expert_warp_futures(log, warps)
    real = warp_labels.drive_branches
    monkeypatch.setattr(warp_labels, "drive_branches", lambda *a, **k: pytest.fail("drove a cached set"))
    np.testing.assert_array_equal(expert_warp_futures(log, warps).array, first.array)
    (entry,) = list((warp_labels.cache_dir(warp_labels.CACHE_FOLDER)).glob("*.npz"))
    entry.write_bytes(b"not an npz")
    monkeypatch.setattr(warp_labels, "drive_branches", real)
    with pytest.warns(UserWarning, match="not usable"):
        again = expert_warp_futures(log, warps)
    np.testing.assert_array_equal(again.array, first.array)
    other = [SpeedWarp(log, warps[0].frame, 0.8)]  # another scale: another entry, not the cached one
    assert not np.allclose(expert_warp_futures(log, other)[0].array, first[0].array)


def test_warps_of_another_log_are_refused(log) -> None:  # type: ignore[no-untyped-def]
    other = generate_log(make_scenario("following_lane_with_lead", 4, duration=DURATION))
    with pytest.raises(ValueError, match="of the log"):
        expert_warp_futures(log, [SpeedWarp(other, other.start, 0.8)])


def test_expert_targets_change_only_the_copies_targets(log) -> None:  # type: ignore[no-untyped-def]
    plain = log_samples(log, past_offsets=(-10,), speed_warped=1)
    expert = log_samples(log, past_offsets=(-10,), speed_warped=1, warp_targets="expert")
    assert len(plain) == len(expert) and all("loss_mask" not in s for s in expert)  # supervised whole
    warps = [w for per_frame in speed_warps(log) for w in per_frame]
    futures = expert_warp_futures(log, warps)
    for k, (a, b) in enumerate(zip(plain, expert)):
        assert all(torch.equal(a["inputs"][key], b["inputs"][key]) for key in a["inputs"])  # the same views
        assert all(torch.equal(a["past"][-10][key], b["past"][-10][key]) for key in a["past"][-10])
        if k % 2 == 0:
            assert torch.equal(a["target"], b["target"])  # the logged samples are as they were
        else:
            warp = warps[k // 2]
            target = future_target(futures[k // 2], warp.observation())
            assert torch.equal(b["target"], torch.as_tensor(target["target"]))
            assert bool(b["target_mask"].all())
    assert any(not torch.equal(a["target"], b["target"]) for a, b in zip(plain[1::2], expert[1::2]))


def test_expert_targets_refuse_a_loss_mask_or_a_held_rate(log) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="supervised whole"):
        log_samples(log, speed_warped=1, warp_targets="expert", warped_steps=10)
    with pytest.raises(ValueError, match="supervised whole"):
        log_samples(log, speed_warped=1, warp_targets="expert", warp_held=True)
    with pytest.raises(ValueError, match="warp_targets"):
        log_samples(log, speed_warped=1, warp_targets="driven")


def test_settings_take_expert_targets() -> None:
    assert FinetuneSettings(speed_warped=1, speed_warped_targets="expert").speed_warped_targets == "expert"
    with pytest.raises(ValueError, match="speed_warped=0"):
        FinetuneSettings(speed_warped_targets="expert")


def test_fine_tuning_with_expert_labelled_copies(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The option reaches the fine-tuning: as many samples as with the copies' own targets, another loss."""
    from stplug.recipes.finetune import finetune_adapter

    types, short = ["following_lane_with_lead"], 2.0
    runs = {t: finetune_adapter(FinetuneSettings(epochs=1, finetune_seeds="100", speed_warped=1,
                                                 speed_warped_targets=t), tmp_path / t, types, duration=short,
                                progress=False) for t in ("whole", "expert")}
    assert runs["expert"].samples == runs["whole"].samples
    assert runs["expert"].result.history[-1]["loss"] != runs["whole"].result.history[-1]["loss"]


def test_the_labels_are_prepared_once_in_shares_before_fine_tuning(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """cache_driven_data (what `stplug ablate` runs before its workers) labels each scenario's copies once, split
    between two processes, for every settings of one warp-label set; the samples then drive nothing."""
    from stplug.recipes.finetune import cache_driven_data, driven_data_sets
    from stplug.recipes.logs import logs_for

    types, short = ["following_lane_with_lead", "starting_left_turn"], 2.0
    sets = [FinetuneSettings(finetune_seeds="100", speed_warped=1, speed_warped_targets="expert", seed=k, interval=i)
            for k, i in ((0, 10), (1, 20))]  # other seeds and intervals: one set of labels
    assert len({key for s in sets for key in driven_data_sets(s)}) == 1
    assert driven_data_sets(FinetuneSettings(speed_warped=1)) == {}  # the copies' own targets: nothing to drive
    assert cache_driven_data(sets + [FinetuneSettings(finetune_seeds="100")], types, workers=2, duration=short) == 1
    folder = warp_labels.cache_dir(warp_labels.CACHE_FOLDER)
    assert len(list(folder.glob("*.npz"))) == len(types)
    monkeypatch.setattr(warp_labels, "drive_branches", lambda *a, **k: pytest.fail("drove a prepared set"))
    for log in logs_for(types, [100], "fine-tuning logs", short, workers=1, progress=False):
        log_samples(log, speed_warped=1, warp_targets="expert")


def test_expert_acc_copies_redraw_only_the_present_acceleration(log) -> None:  # type: ignore[no-untyped-def]
    """expert-acc: the same scales and views as expert, but the present acceleration drawn over ACC_RANGE, shown in
    the features and driven from by the expert (another cache entry)."""
    from stplug.backbones.pluto.speed_warp import ACC_RANGE

    plain = [w for per_frame in speed_warps(log) for w in per_frame]
    redrawn = [w for per_frame in speed_warps(log, redraw_acc=True) for w in per_frame]
    assert [w.scale for w in plain] == [w.scale for w in redrawn]
    assert all(ACC_RANGE[0] <= w.acc <= ACC_RANGE[1] for w in redrawn) and len({w.acc for w in redrawn}) == len(redrawn)
    warp = redrawn[3]
    history = warp.past_ego(np.arange(-5, 1))
    np.testing.assert_allclose(history.acc[:-1], plain[3].past_ego(np.arange(-5, 0)).acc)  # the past as before
    assert history.acc[-1] == warp.acc
    expert = log_samples(log, past_offsets=(-10,), speed_warped=1, warp_targets="expert")
    acc = log_samples(log, past_offsets=(-10,), speed_warped=1, warp_targets="expert-acc")
    for k, (a, b) in enumerate(zip(expert, acc)):
        if k % 2 == 0:
            assert torch.equal(a["target"], b["target"]) and torch.equal(a["inputs"]["ego_state"], b["inputs"]["ego_state"])
        else:
            assert float(b["inputs"]["ego_state"][4]) == pytest.approx(redrawn[k // 2].acc, abs=1e-6)
            assert all(torch.equal(a["past"][-10][key], b["past"][-10][key]) for key in a["past"][-10])
    assert any(not torch.equal(a["target"], b["target"]) for a, b in zip(expert[1::2], acc[1::2]))
    assert len(list(warp_labels.cache_dir(warp_labels.CACHE_FOLDER).glob("*.npz"))) == 2
    assert FinetuneSettings(speed_warped=1, speed_warped_targets="expert-acc").speed_warped_targets == "expert-acc"


def test_expert_acc_view_copies_show_the_redrawn_acceleration_with_the_expert_s_label(log) -> None:  # type: ignore[no-untyped-def]
    """expert-acc-view: the views of expert-acc (the redrawn acceleration shown), the targets of expert."""
    expert = log_samples(log, past_offsets=(-10,), speed_warped=1, warp_targets="expert")
    acc = log_samples(log, past_offsets=(-10,), speed_warped=1, warp_targets="expert-acc")
    view = log_samples(log, past_offsets=(-10,), speed_warped=1, warp_targets="expert-acc-view")
    for a, b, c in zip(expert, acc, view):
        assert all(torch.equal(b["inputs"][key], c["inputs"][key]) for key in b["inputs"])
        assert torch.equal(a["target"], c["target"])
    assert any(not torch.equal(a["inputs"]["ego_state"], c["inputs"]["ego_state"]) for a, c in zip(expert, view))
