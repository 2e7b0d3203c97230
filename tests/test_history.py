"""Where history comes from: streams, replay, duplicate; alignment and unaligned axes."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

import stplug
from stplug.testing import max_abs_diff, randomise_adapter
from stplug.toys import TINY, TOYS, Toy, stream_inputs
from stplug.toys.toy_data import unbatch


def adapted(toy: Toy, seed: int = 0, **config: object) -> stplug.STModel:
    torch.manual_seed(seed)
    model = stplug.attach(toy.build(TINY), toy.tap(TINY), stplug.STConfig(dropout=0.0, **config))  # type: ignore[arg-type]
    randomise_adapter(model)
    return model.eval()


def rows(batch: object, index: list[int]) -> object:
    """A batch of the given rows of ``batch`` (in that order)."""
    if isinstance(batch, torch.Tensor):
        return batch[index]
    if isinstance(batch, dict):
        return {k: rows(v, index) for k, v in batch.items()}
    if isinstance(batch, tuple):
        return tuple(rows(v, index) for v in batch)
    raise TypeError(type(batch))


@settings(max_examples=12, deadline=None)
@given(
    swaps=st.lists(st.booleans(), min_size=12, max_size=12),
    toy_name=st.sampled_from(sorted(TOYS)),
    fusion=st.sampled_from(["sum", "attention"]),
)
def test_interleaved_streams_equal_streams_run_alone(swaps: list[bool], toy_name: str, fusion: str) -> None:
    toy = TOYS[toy_name]
    frames = stream_inputs(toy, TINY, 2, steps=len(swaps), seed=3)
    together, alone = adapted(toy, fusion=fusion), adapted(toy, fusion=fusion)
    with torch.no_grad():
        for t, swap in enumerate(swaps):
            order = [1, 0] if swap else [0, 1]
            names = ["A", "B"]
            with together.streams([names[i] for i in order]):
                both = together(rows(frames[t], order))
            for position, i in enumerate(order):
                with alone.streams([names[i]]):
                    single = alone(rows(frames[t], [i]))
                assert max_abs_diff(rows(both, [position]), single) <= 1e-5


def test_history_changes_the_output_and_interval_window_is_current_only(toy: Toy) -> None:
    frames = stream_inputs(toy, TINY, 2, steps=11, seed=4)
    model = adapted(toy)
    current_only = adapted(toy, interval=20)
    with torch.no_grad():
        fresh = model(frames[10])  # no context: history "current"
        with model.streams([0, 1]):
            for t in range(11):
                out = model(frames[t])
        assert max_abs_diff(out, fresh) > 1e-4  # slot -10 is filled at step 10
        with current_only.streams([0, 1]):
            for t in range(11):
                out = current_only(frames[t])
        assert max_abs_diff(out, current_only(frames[10])) <= 1e-6


def test_new_and_ended_streams_start_empty() -> None:
    toy = TOYS["pluto"]
    frames = stream_inputs(toy, TINY, 1, steps=11, seed=5)
    model = adapted(toy)
    with torch.no_grad():
        first = model(frames[0])
        with model.streams(["x"]):
            for t in range(11):
                model(frames[t])
        model.end_streams(["x"])
        assert "x" not in model.pool
        with model.streams(["x"]):
            again = model(frames[0])
        with model.streams(["never-seen"]):
            new = model(frames[0])
    assert max_abs_diff(again, first) <= 1e-6
    assert max_abs_diff(new, first) <= 1e-6


def test_replay_equals_streams(toy: Toy, fusion: str) -> None:
    frames = stream_inputs(toy, TINY, 3, steps=11, seed=6)
    model = adapted(toy, fusion=fusion)
    with torch.no_grad():
        with model.streams(["a", "b", "c"]):
            for t in range(11):
                streamed = model(frames[t])
        with model.replay({-10: frames[0]}):
            replayed = model(frames[10])
        with model.replay(frames[:10]):  # consecutive frames, the last is -1
            replayed_seq = model(frames[10])
        with model.replay({-10: model.past_frame(frames[0])}):  # the past frame computed beforehand
            precomputed = model(frames[10])
    assert max_abs_diff(replayed, streamed) <= 1e-5
    assert max_abs_diff(replayed_seq, streamed) <= 1e-5
    assert max_abs_diff(precomputed, replayed) == 0.0


def test_replay_valid_mask_and_none_mean_missing() -> None:
    toy = TOYS["pluto"]
    frames = stream_inputs(toy, TINY, 2, steps=11, seed=7)
    model = adapted(toy)
    with torch.no_grad():
        no_history = model(frames[10])
        with model.replay({-10: frames[0]}, valid={-10: torch.tensor([True, False])}):
            partial = model(frames[10])
        with model.replay({-10: None}):
            none = model(frames[10])
        with model.replay({-10: frames[0]}):
            full = model(frames[10])
    assert max_abs_diff(rows(partial, [1]), rows(no_history, [1])) <= 1e-6
    assert max_abs_diff(rows(partial, [0]), rows(full, [0])) <= 1e-6
    assert max_abs_diff(none, no_history) <= 1e-6
    with pytest.raises(ValueError, match="not slot offsets"), model.replay({-5: frames[0]}):
        pass


def test_duplicate_history_equals_a_stream_of_identical_frames(toy: Toy) -> None:
    batch = toy.inputs(TINY, 2, seed=8)
    streamed_model, duplicate = adapted(toy), adapted(toy, history="duplicate")
    repeat_missing = adapted(toy, missing="repeat")
    with torch.no_grad():
        with streamed_model.streams([0, 1]):
            for _ in range(11):
                streamed = streamed_model(batch)
        assert max_abs_diff(duplicate(batch), streamed) <= 1e-5
        # "repeat" fills missing slots with the newest frame: at a stream's start, a duplicate.
        with repeat_missing.streams([0, 1]):
            assert max_abs_diff(repeat_missing(batch), streamed) <= 1e-5


def _permute_reference_lines(batch: dict, order: list[int]) -> dict:
    out = dict(batch)
    refs = dict(batch["reference_line"])
    refs = {k: v[:, order] for k, v in refs.items()}
    out["reference_line"] = refs
    out["refs"] = batch["refs"][:, order]
    return out


def test_keys_align_past_reference_lines() -> None:
    toy = TOYS["upstream_pluto"]
    frames = stream_inputs(toy, TINY, 2, steps=11, seed=9)
    for batch in frames:
        batch["reference_line"]["padding"][:] = False
    keyed = adapted(toy)
    unkeyed = adapted(toy)
    unkeyed.tap = unkeyed.tap.replace(keys=None)
    permuted = _permute_reference_lines(frames[0], [2, 0, 1])
    with torch.no_grad():
        results = {}
        for name, model in (("keyed", keyed), ("unkeyed", unkeyed)):
            with model.replay({-10: frames[0]}):
                straight = model(frames[10])
            with model.replay({-10: permuted}):
                shuffled = model(frames[10])
            results[name] = max_abs_diff(straight, shuffled)
    assert results["keyed"] <= 1e-5
    assert results["unkeyed"] > 1e-4  # without keys, slot r meets whatever line was r then


def test_past_frames_with_fewer_reference_lines() -> None:
    toy = TOYS["upstream_pluto"]
    frames = stream_inputs(toy, TINY, 2, steps=11, seed=10)
    past = frames[0]
    past["reference_line"]["padding"][:] = torch.tensor([False, False, True])
    cropped = {k: v for k, v in past.items()}
    cropped["reference_line"] = {k: v[:, :2] for k, v in past["reference_line"].items()}
    cropped["refs"] = past["refs"][:, :2]
    model = adapted(toy)
    with torch.no_grad():
        with model.replay({-10: past}):
            padded_out = model(frames[10])
        with model.replay({-10: cropped}):
            cropped_out = model(frames[10])
    assert max_abs_diff(padded_out, cropped_out) <= 1e-5


class SamplingPlanner(nn.Module):
    """PGP-like: random traversal samples per frame, "b s d", whose order means nothing."""

    def __init__(self, d: int = 16, samples: int = 5) -> None:
        super().__init__()
        self.encoder = nn.Linear(4, d)
        self.samples = SampleSpread(d, samples)
        self.head = nn.Linear(d, 2 * 6)

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        emb = self.samples(self.encoder(batch["x"]), batch["noise"])
        return self.head(emb).unflatten(-1, (6, 2))


class SampleSpread(nn.Module):
    def __init__(self, d: int, samples: int) -> None:
        super().__init__()
        self.proj = nn.Linear(d, d)
        self.samples = samples

    def forward(self, emb: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.proj(emb[:, None, :] + noise)


def test_unaligned_axes_are_pooled_per_frame() -> None:
    torch.manual_seed(0)
    planner = SamplingPlanner().eval()
    tap = stplug.Tap(planning=("samples", "b s d"), unaligned=("s",))
    model = stplug.attach(planner, tap, stplug.STConfig(dropout=0.0))
    randomise_adapter(model)
    g = torch.Generator().manual_seed(1)
    now = {"x": torch.randn(3, 4, generator=g), "noise": torch.randn(3, 5, 16, generator=g)}
    past = {"x": torch.randn(3, 4, generator=g), "noise": torch.randn(3, 5, 16, generator=g)}
    shuffled = {"x": past["x"], "noise": past["noise"][:, [4, 2, 0, 1, 3]]}
    with torch.no_grad():
        with model.replay({-10: past}):
            a = model(now)
        with model.replay({-10: shuffled}):
            b = model(now)
        stored, _ = model.adapter.frame(
            planner.samples(planner.encoder(past["x"]), past["noise"]), torch.zeros(3, 5, dtype=torch.bool)
        )
    assert max_abs_diff(a, b) <= 1e-5
    assert stored.shape == (3, 16)  # the frame in the pool has no sample axis
    assert max_abs_diff(a, model(now)) > 1e-4


def test_unbatch_helper_roundtrip() -> None:
    batch = TOYS["upstream_pluto"].inputs(TINY, 2, seed=0)
    row = unbatch(batch, 1)
    assert torch.equal(row["reference_line"]["ids"], batch["reference_line"]["ids"][1])
