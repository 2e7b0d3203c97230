"""Self-rollout history: the frozen backbone's own closed loop, labelled by the expert, cached per weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from stplug.recipes.finetune import SELF_ROLLOUT_STRIDE, FinetuneSettings, finetune_adapter, self_rollout_samples
from stplug.recipes.registry import get_backbone
from stplug.recipes.self_rollout import _key as self_rollout_key  # where a log's entry lives
from stplug.recipes.self_rollout import expert_futures, self_rollout_visits
from stplug.sim import generate_log, make_scenario

SHORT = 2.0  # s of closed loop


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
    entry = cache / "self_rollout" / f"{self_rollout_key('sha', logs[damaged], 5)}.npz"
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
