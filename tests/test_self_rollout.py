"""Self-rollout history: the frozen backbone's own closed loop, labelled by the expert, cached per weights."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

from stplug.recipes.finetune import SELF_ROLLOUT_STRIDE, FinetuneSettings, finetune_adapter, self_rollout_samples
from stplug.recipes.registry import get_backbone
from stplug.recipes.self_rollout import _key as self_rollout_key  # where a log's entry lives
from stplug.recipes.self_rollout import driven_futures, expert_futures, self_rollout_visits
from stplug.sim import Branch, ExpertPlanner, Replanning, drive_branches, generate_log, make_scenario, run_closed_loop
from stplug.sim.world import EXPERT_REPLAN_STEPS

SHORT = 2.0  # s of closed loop
PLAN_KEY = "e05a7a321d32e89d2e9d"  # the cache name of the first log's plan-labelled entry for weights "sha", stride 5


@pytest.fixture()
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def logs() -> list:
    return [generate_log(make_scenario(t, 100, duration=SHORT)) for t in ("following_lane_with_lead", "starting_left_turn")]


def test_visits_follow_the_rollout_and_the_expert_labels_them(cache: Path, logs: list) -> None:
    backbone = get_backbone("pluto")
    visits = self_rollout_visits(backbone, backbone.load(backbone.weights), logs, "sha", stride=5)
    for log, visit in zip(logs, visits):
        start = log.start
        assert np.array_equal(visit.log.ego.array[: start + 1], log.ego.array[: start + 1])  # history, then the start
        assert list(visit.frames) == list(range(start, start + int(SHORT / 0.1) + 1, 5))
        assert visit.futures.shape == (len(visit.frames), 80)
    # from the start state the backbone has not yet moved: the expert's plan is the log's own future
    first = visits[0]
    log = logs[0]
    future = log.ego[log.start + 1 : log.start + 81]
    assert np.linalg.norm(first.futures[0].xy - future.xy, axis=-1).mean() < 0.3
    again = expert_futures([first.log.observation(int(f)) for f in first.frames], ["a"] * len(first.frames))
    assert np.array_equal(again.array, first.futures.array)  # the expert is deterministic


def test_visits_are_cached_per_weights_and_recomputed_when_damaged(cache: Path, logs: list) -> None:
    backbone = get_backbone("pluto")
    planner = backbone.load(backbone.weights)
    first = self_rollout_visits(backbone, planner, logs, "sha", stride=5)
    files = sorted((cache / "self_rollout").glob("*.npz"))
    assert len(files) == 2
    damaged = 1
    entry = cache / "self_rollout" / f"{self_rollout_key('sha', logs[damaged], 5, 'plan')}.npz"
    assert entry in files
    entry.write_bytes(b"damaged")
    with pytest.warns(UserWarning, match="not usable"):
        second = self_rollout_visits(backbone, planner, logs, "sha", stride=5)
    for k, (a, b) in enumerate(zip(first, second)):
        if k == damaged:  # driven again alone: the planner's batch of one rounds differently from a batch of two
            assert np.allclose(a.log.ego.array, b.log.ego.array, atol=1e-4)
        else:  # read back from the cache
            assert np.array_equal(a.log.ego.array, b.log.ego.array) and np.array_equal(a.futures.array, b.futures.array)
    self_rollout_visits(backbone, planner, logs, "other weights", stride=5)
    assert len(list((cache / "self_rollout").glob("*.npz"))) == 4  # another weight file: its own entries


def test_samples_replay_the_backbone_s_own_past(cache: Path, logs: list) -> None:
    backbone = get_backbone("pluto")
    samples = self_rollout_samples(backbone, backbone.weights, logs, (-10,))
    per_log = len(range(0, int(SHORT / 0.1) + 1, SELF_ROLLOUT_STRIDE))
    assert len(samples) == 2 * per_log
    valid = [bool(s["past_valid"][-10]) for s in samples[:per_log]]
    assert valid == [f >= 10 for f in range(0, int(SHORT / 0.1) + 1, SELF_ROLLOUT_STRIDE)]
    assert all(torch.isfinite(s["target"]).all() for s in samples)


def test_finetuning_with_self_rollout_history(cache: Path, tmp_path: Path) -> None:
    settings = FinetuneSettings(history="self-rollout", epochs=1, finetune_seeds="100")
    done = finetune_adapter(settings, tmp_path / "out", ["following_lane_with_lead"], duration=SHORT, progress=False)
    log_only = finetune_adapter(FinetuneSettings(epochs=1, finetune_seeds="100"), tmp_path / "plain",
                                ["following_lane_with_lead"], duration=SHORT, progress=False)
    assert done.samples == 2 * log_only.samples  # the log's samples and as many visited ones
    assert (tmp_path / "out" / "adapter" / "adapter_config.json").is_file()


def test_driven_labels_are_what_the_expert_drives_from_each_visited_state(cache: Path, logs: list) -> None:
    backbone = get_backbone("pluto")
    planner = backbone.load(backbone.weights)
    plans = self_rollout_visits(backbone, planner, logs, "sha", stride=5)
    driven = self_rollout_visits(backbone, planner, logs, "sha", stride=5, labels="driven")
    assert len(list((cache / "self_rollout").glob("*.npz"))) == 4  # each label kind has its own entries
    log, plan, visit = logs[1], plans[1], driven[1]
    assert np.array_equal(plan.frames, visit.frames) and np.array_equal(plan.log.ego.array, visit.log.ego.array)
    assert visit.futures.shape == plan.futures.shape == (len(visit.frames), 80)
    # the label from the k-th visited frame: the expert drives on from the backbone's state, agents reacting
    k = 2
    frame = int(visit.frames[k])
    rollout_ego = visit.log.ego[log.start :]
    alone = drive_branches([Branch(log, rollout_ego[: frame - log.start + 1])],
                           Replanning(ExpertPlanner(), EXPERT_REPLAN_STEPS), reactive=True, steps=80)[0]
    assert np.allclose(visit.futures[k].array, alone.array, atol=1e-9)
    step = np.linalg.norm(visit.futures[k][0].xy - visit.log.ego[frame].xy)
    assert step == pytest.approx(float(visit.log.ego[frame].v) * 0.1, abs=0.05)  # one 0.1 s step on from the state
    assert not np.allclose(visit.futures.array, plan.futures.array, atol=1e-2)  # a plan is not a drive


@pytest.mark.parametrize("reactive", [True, False])
def test_driven_labels_of_the_expert_s_own_drive_are_its_drive(logs: list, reactive: bool) -> None:
    """A rollout of the expert (replanning as in the logs) labels itself: each label is that drive on.
    Non-reactive that drive is the log, so every label is the log's own future."""
    log = logs[0]
    rollout = run_closed_loop([log], Replanning(ExpertPlanner(), EXPERT_REPLAN_STEPS), reactive=reactive)[0]
    steps = len(rollout.ego) - 1
    frames = np.arange(log.start, log.start + steps + 1, 5)
    futures = driven_futures(log, rollout, frames)
    for label, frame in zip(futures, frames):
        k = int(frame) - log.start
        assert np.allclose(label.array[: steps - k], rollout.ego.array[k + 1 :], atol=1e-9)
        if not reactive:
            assert np.allclose(label.array, log.ego.array[int(frame) + 1 : int(frame) + 81], atol=1e-9)


def test_plan_labels_keep_their_cache_entries_and_unknown_labels_are_refused(cache: Path, logs: list) -> None:
    assert self_rollout_key("sha", logs[0], 5, "plan") == PLAN_KEY  # entries written before the driven labels
    assert self_rollout_key("sha", logs[0], 5, "plan", reactive=True) == PLAN_KEY
    keys = {self_rollout_key("sha", logs[0], 5, labels, reactive) for labels in ("plan", "driven") for reactive in (True, False)}
    assert len(keys) == 4
    backbone = get_backbone("pluto")
    with pytest.raises(ValueError, match="labels must be one of"):
        self_rollout_visits(backbone, backbone.load(backbone.weights), logs, "sha", stride=5, labels="dreamt")
    with pytest.raises(ValueError, match="rollout_labels='driven' sets up self-rollout samples"):
        FinetuneSettings(rollout_labels="driven")
    with pytest.raises(ValueError, match="rollout_reactive=False sets up self-rollout samples"):
        FinetuneSettings(rollout_reactive=False)


def test_finetuning_with_driven_self_rollout_labels(cache: Path, tmp_path: Path) -> None:
    for reactive in (True, False):
        settings = FinetuneSettings(history="self-rollout", rollout_labels="driven", rollout_reactive=reactive,
                                    epochs=1, finetune_seeds="100")
        done = finetune_adapter(settings, tmp_path / f"out-{reactive}", ["following_lane_with_lead"], duration=SHORT,
                                progress=False)
        assert done.samples == 2 * len(range(0, int(SHORT / 0.1) + 1, SELF_ROLLOUT_STRIDE))
    assert len(list((cache / "self_rollout").glob("*.npz"))) == 2  # one entry per mode


def test_a_self_rollout_set_is_driven_once_in_shares_and_then_only_read(cache: Path, logs: list,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """cache_driven_data (what `stplug ablate` runs before its workers) writes one entry per scenario for each
    distinct data set, its scenarios split between two processes; a fine-tuning then drives nothing."""
    import stplug.recipes.self_rollout as module
    from stplug.recipes.finetune import cache_driven_data

    types = ["following_lane_with_lead", "starting_left_turn"]
    sets = [FinetuneSettings(history="self-rollout", finetune_seeds="100", seed=k) for k in (0, 1)]  # one data set
    plain = FinetuneSettings(finetune_seeds="100")  # no self-rollout: nothing to drive
    assert cache_driven_data(sets + [plain], types, workers=2, duration=SHORT) == 1
    assert len(list((cache / "self_rollout").glob("*.npz"))) == len(types)
    assert cache_driven_data([plain], types, workers=2, duration=SHORT) == 0

    def must_not_drive(*args: object, **kwargs: object) -> None:
        raise AssertionError("the self-rollout cache was filled beforehand: nothing should be driven again")

    backbone = get_backbone("pluto")
    sha = hashlib.sha256(backbone.weights.read_bytes()).hexdigest()
    with monkeypatch.context() as patched:
        patched.setattr(module, "run_closed_loop", must_not_drive)
        read = self_rollout_visits(backbone, backbone.load(backbone.weights), logs, sha, SELF_ROLLOUT_STRIDE,
                                   hide_ego_acceleration=True)  # the Pluto-like default's set
    monkeypatch.setenv("STPLUG_CACHE", str(cache.parent / "fresh"))  # the same set driven in one pass
    fresh = self_rollout_visits(backbone, backbone.load(backbone.weights), logs, sha, SELF_ROLLOUT_STRIDE,
                                hide_ego_acceleration=True)
    for a, b in zip(read, fresh):  # each share batched alone: equal up to the planner's float rounding
        assert np.array_equal(a.frames, b.frames)
        assert np.allclose(a.log.ego.array, b.log.ego.array, atol=1e-4)
        assert np.allclose(a.futures.array, b.futures.array, atol=1e-3)


def test_the_shipped_weights_named_or_left_to_their_default_are_one_self_rollout_set() -> None:
    from stplug.recipes.finetune import self_rollout_data_set

    backbone = get_backbone("pluto")
    default = FinetuneSettings(history="self-rollout")
    named = FinetuneSettings(history="self-rollout", weights=str(backbone.weights), finetune_seeds=backbone.train_seeds)
    assert self_rollout_data_set(default) == self_rollout_data_set(named)
    assert self_rollout_data_set(default) != self_rollout_data_set(FinetuneSettings(history="self-rollout",
                                                                                    rollout_labels="driven"))
    assert self_rollout_data_set(default) != self_rollout_data_set(FinetuneSettings(history="self-rollout",
                                                                                    finetune_seeds="100"))
