"""The intention pool: ring-buffer semantics against a reference model (hypothesis)."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import stplug
from stplug.pool import Frame, IntentionPool, normalise_ids


def frame(value: float) -> Frame:
    return Frame(torch.full((2, 3), float(value)), torch.zeros(2, dtype=torch.bool))


@pytest.mark.parametrize(
    ("interval", "window", "offsets", "span"),
    [(10, 20, (0, -10), 10), (20, 20, (0,), 0), (1, 20, tuple(-k for k in range(20)), 19), (7, 20, (0, -7, -14), 14)],
)
def test_slot_offsets(interval: int, window: int, offsets: tuple[int, ...], span: int) -> None:
    config = stplug.STConfig(interval=interval, window=window)
    assert config.slot_offsets == offsets
    assert config.n_slots == len(offsets)
    assert config.span == span <= window - 1


def test_interval_larger_than_window_is_an_error() -> None:
    with pytest.raises(stplug.ConfigError, match="cannot exceed the window"):
        stplug.STConfig(interval=30, window=20)


def test_a_window_or_slot_count_beyond_its_bound_is_an_error_at_once() -> None:
    """window=10**9 once built a tuple of 10**8 slot offsets and ran out of memory at the first call."""
    from stplug.config import MAX_SLOTS, MAX_WINDOW

    with pytest.raises(
        stplug.ConfigError, match=f"STConfig.window must be at most {MAX_WINDOW} frames, got 1000000000"
    ):
        stplug.STConfig(window=10**9)
    with pytest.raises(stplug.ConfigError, match=f"window 3000 at interval 1 gives 3000 slots; at most {MAX_SLOTS}"):
        stplug.STConfig(window=3000, interval=1)
    assert stplug.STConfig(window=MAX_WINDOW, interval=MAX_WINDOW // MAX_SLOTS + 1).n_slots <= MAX_SLOTS


# One operation: ("step", streams in batch order) or ("end", streams).
operation = st.one_of(
    st.tuples(st.just("step"), st.lists(st.integers(0, 4), min_size=1, max_size=5, unique=True)),
    st.tuples(st.just("end"), st.lists(st.integers(0, 6), min_size=1, max_size=3, unique=True)),
)


@settings(max_examples=150, deadline=None)
@given(
    ops=st.lists(operation, min_size=1, max_size=40),
    interval=st.integers(1, 6),
    window=st.integers(1, 12),
)
def test_pool_matches_a_reference_model(ops: list[tuple[str, list[int]]], interval: int, window: int) -> None:
    interval = min(interval, window)
    config = stplug.STConfig(interval=interval, window=window)
    pool = IntentionPool(config.span)
    reference: dict[int, list[float]] = {}
    counter = 0.0
    for kind, ids in ops:
        if kind == "end":
            pool.end(ids)
            for i in ids:
                reference.pop(i, None)
            continue
        looked_up = pool.lookup(ids, config.slot_offsets[1:])
        for s, offset in enumerate(config.slot_offsets[1:]):
            for row, stream in enumerate(ids):
                history = reference.get(stream, [])
                expected = history[offset] if -offset <= len(history) else None
                got = looked_up[s][row]
                if expected is None:
                    assert got is None
                else:
                    assert got is not None and float(got.embedding[0, 0]) == expected
        frames = []
        for stream in ids:
            counter += 1
            frames.append(frame(counter))
            reference.setdefault(stream, []).append(counter)
        pool.push(ids, frames)
        for stream in ids:
            # Memory per stream is bounded by the window.
            assert pool.history_length(stream) == min(len(reference[stream]), config.span) <= window - 1
            assert pool.nbytes(stream) == pool.history_length(stream) * frame(0).nbytes
    assert set(pool.stream_ids) == set(reference)


def test_ids_are_normalised_and_must_be_distinct() -> None:
    assert normalise_ids(torch.tensor([3, 1])) == [3, 1]
    assert normalise_ids(["a", 2]) == ["a", 2]
    with pytest.raises(ValueError, match="repeated: \\[1\\]"):
        normalise_ids([1, 2, 1])
    with pytest.raises(TypeError, match="hashable"):
        normalise_ids([[1]])


def test_a_bare_string_is_one_stream_id() -> None:
    assert normalise_ids("ep0") == ["ep0"]
    assert normalise_ids(b"ep0") == [b"ep0"]
    assert normalise_ids(torch.tensor(7)) == [7]
    pool = IntentionPool(span=2)
    pool.push(["s1", "s2"], [frame(1), frame(2)])
    pool.end("s1")
    assert pool.stream_ids == ["s2"]


def test_streams_and_end_streams_take_a_bare_string() -> None:
    from stplug.toys import TINY, TOYS

    toy = TOYS["pluto"]
    model = stplug.attach(toy.build(TINY).eval(), toy.tap(TINY))
    with torch.no_grad(), model.streams("ep0"):
        model(toy.inputs(TINY, 1, seed=0))
    assert model.pool.stream_ids == ["ep0"]
    model.end_streams("ep0")
    assert len(model.pool) == 0


def test_pool_keeps_at_most_max_streams_forgetting_the_least_recently_used() -> None:
    pool = IntentionPool(span=3, max_streams=3)
    with pytest.warns(stplug.pool.PoolEvictionWarning, match="max_streams=3"):
        for i in range(5):
            pool.push([i], [frame(i)])
            if i == 2:
                pool.lookup([0], [-1])  # stream 0 was used last: stream 1 is the least recently used
    assert pool.stream_ids == [0, 3, 4] and pool.evicted == 2
    pool.push([0, 3, 4], [frame(9)] * 3)  # pushing streams that are kept evicts nothing
    assert pool.evicted == 2 and pool.history_length(0) == 2


def test_pool_memory_is_bounded_when_streams_are_never_ended() -> None:
    pool = IntentionPool(span=4, max_streams=8)
    with pytest.warns(stplug.pool.PoolEvictionWarning):
        for i in range(1000):
            pool.push([i], [frame(i)])
    assert len(pool) == 8 and sum(pool.nbytes(s) for s in pool.stream_ids) == 8 * frame(0).nbytes


def test_max_streams_is_validated() -> None:
    with pytest.raises(stplug.ConfigError, match="max_streams"):
        stplug.STConfig(max_streams=0)
    assert stplug.STConfig(max_streams=None).max_streams is None


def test_timed_calls_faster_than_half_a_step_warn_once() -> None:
    """At 20 Hz with dt 0.1 s every call replaces the frame before it: past slots would stay empty without a word."""
    import warnings

    from stplug.pool import IntentionPool, PoolTimingWarning

    pool = IntentionPool(span=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pool.push(["a"], [1], times=[0.0], dt=0.1)
        pool.push(["a"], [2], times=[0.0], dt=0.1)  # a repeated call at the same time: no warning
        pool.push(["a"], [3], times=[0.1], dt=0.1)  # one step on: kept beside the first
    with pytest.warns(PoolTimingWarning, match="called 0.05 s after its last frame"):
        pool.push(["a"], [4], times=[0.15], dt=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pool.push(["a"], [5], times=[0.2], dt=0.1)  # once per pool
