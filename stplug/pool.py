"""The historical intention pool: per-stream ring buffers of planning frames.

A *stream* is one driving episode (one simulated scenario, one vehicle). Each
call of the wrapped planner inside ``model.streams(ids)`` is one planning
step of every stream in ``ids``: the pool hands back the frames stored
``interval``, ``2 * interval``, ... steps ago and then stores the current one.
Each stream keeps at most ``span`` frames (``STConfig.span`` <= window - 1),
so memory per stream is bounded by the window; nothing is ever shared
between streams.
"""

from __future__ import annotations

import warnings
from collections import OrderedDict, deque
from collections.abc import Hashable, Iterable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class Frame:
    """One stream's planning frame at one step.

    embedding  (*A, d)  the planning embedding over the aligned query axes A
    padding    (*A)     True where the position was padding at that step
    keys       (K,)     ids along the key axis (e.g. reference-line ids), or None
    pose       (3,)     the ego's pose (x, y, heading) at that step, in the stream's fixed frame, or
                        None (kept for adapters with STConfig.slot_motion only)
    """

    embedding: Tensor
    padding: Tensor
    keys: Tensor | None = None
    pose: Tensor | None = None

    @property
    def nbytes(self) -> int:
        tensors = [self.embedding, self.padding] + [t for t in (self.keys, self.pose) if t is not None]
        return sum(t.numel() * t.element_size() for t in tensors)


StreamId = Hashable
TIME_TOLERANCE = 1e-6  # s: float slack when comparing frame times
MAX_TIMED_FRAMES_PER_SLOT = 4  # a timed stream keeps at most this many frames per frame of span (calls faster than dt)


def normalise_ids(ids: Iterable[object] | str | bytes) -> list[StreamId]:
    """Stream ids as plain hashables (tensor elements become Python numbers).

    A bare string (or bytes) is one id, not a sequence of one-letter ids.
    """
    if isinstance(ids, (str, bytes)):
        return [ids]
    if isinstance(ids, Tensor) and ids.dim() == 0:
        ids = ids.reshape(1)
    if isinstance(ids, Tensor):
        ids = ids.tolist()
    out: list[StreamId] = []
    for i in ids:
        if isinstance(i, Tensor):
            i = i.item()
        try:
            hash(i)
        except TypeError as err:
            raise TypeError(f"stream ids must be hashable (int, str, ...), got {type(i).__name__}") from err
        out.append(i)  # type: ignore[arg-type]
    if len(set(out)) != len(out):
        seen: set[StreamId] = set()
        dup = [i for i in out if i in seen or seen.add(i)]  # type: ignore[func-returns-value]
        raise ValueError(f"stream ids must be distinct within one batch; repeated: {dup}")
    return out


class PoolEvictionWarning(UserWarning):
    """More streams than ``max_streams`` were open: the least recently used ones were forgotten."""


class PoolTimingWarning(UserWarning):
    """A timed stream was called faster than every dt / 2: each call replaced the frame before it, so no frame
    lives long enough to fill a past slot."""


class IntentionPool:
    """Ring buffers of past frames, one per stream id.

    At most ``max_streams`` streams are kept: pushing a frame for a new stream
    beyond that forgets the least recently used stream (looked up or pushed
    longest ago), with a PoolEvictionWarning the first time. Memory is thus
    bounded by max_streams x span frames, even when streams are never ended.
    """

    def __init__(self, span: int, max_streams: int | None = None) -> None:
        if span < 0:
            raise ValueError(f"span must be >= 0, got {span}")
        if max_streams is not None and (not isinstance(max_streams, int) or max_streams < 1):
            raise ValueError(f"max_streams must be a positive integer or None, got {max_streams!r}")
        self.span = span
        self.max_streams = max_streams
        self.evicted = 0  # streams forgotten so far because of max_streams
        self._streams: OrderedDict[StreamId, deque[Frame | None]] = OrderedDict()
        self._times: dict[StreamId, deque[float]] = {}  # timed streams only: one time (s) per frame
        self._warned_timing = False

    def __contains__(self, stream: StreamId) -> bool:
        return stream in self._streams

    def __len__(self) -> int:
        return len(self._streams)

    @property
    def stream_ids(self) -> list[StreamId]:
        return list(self._streams)

    def history_length(self, stream: StreamId) -> int:
        """How many past frames the stream holds now (0 for an unknown id)."""
        return len(self._streams.get(stream, ()))

    def lookup(self, ids: Sequence[StreamId], offsets: Sequence[int]) -> list[list[Frame | None]]:
        """Frames at each (negative) offset for each stream: result[slot][row].

        Offset -k is the frame pushed k steps ago; an unknown stream, a
        stream younger than k steps or an empty frame pushed then (None: a
        call that skipped the planning site) gives None.
        """
        result: list[list[Frame | None]] = []
        for offset in offsets:
            if offset >= 0:
                raise ValueError(f"pool offsets are past frames and must be negative, got {offset}")
            row: list[Frame | None] = []
            for stream in ids:
                frames = self._streams.get(stream)
                row.append(frames[offset] if frames is not None and -offset <= len(frames) else None)
            result.append(row)
        self._touch(ids)
        return result

    def _touch(self, ids: Sequence[StreamId]) -> None:
        """Mark streams as used now (the least recently used are forgotten first)."""
        for stream in ids:
            if stream in self._streams:
                self._streams.move_to_end(stream)

    def lookup_at(
        self, ids: Sequence[StreamId], times: Sequence[float], offsets: Sequence[int], dt: float
    ) -> list[list[Frame | None]]:
        """Timed lookup: for offset -k, the frame whose time is nearest ``times[i] - k * dt`` within dt / 2.

        Frames are placed by time, not by call count, so a dropped or repeated call does not shift
        history: a slot whose time has no frame is None (masked).
        """
        result: list[list[Frame | None]] = []
        for offset in offsets:
            if offset >= 0:
                raise ValueError(f"pool offsets are past frames and must be negative, got {offset}")
            row: list[Frame | None] = []
            for stream, now in zip(ids, times):
                frames, stamps = self._streams.get(stream), self._times.get(stream)
                if frames is not None and stamps is None:
                    raise ValueError(f"stream {stream!r} was stepped without times; give t on every call or none")
                best: Frame | None = None
                if frames is not None and stamps is not None:
                    target = now + offset * dt
                    gaps = [abs(t - target) for t in stamps]
                    nearest = min(range(len(gaps)), key=gaps.__getitem__, default=None)
                    if nearest is not None and gaps[nearest] <= dt / 2 + TIME_TOLERANCE:
                        best = frames[nearest]
                row.append(best)
            result.append(row)
        self._touch(ids)
        return result

    def push(
        self,
        ids: Sequence[StreamId],
        frames: Sequence[Frame | None],
        times: Sequence[float] | None = None,
        dt: float | None = None,
    ) -> None:
        """Append each stream's current frame (a new id starts a new stream); None is an empty step.

        With ``times`` (seconds, one per stream) and ``dt``, frames are kept by time: those older than
        ``span * dt + dt / 2`` before the newest are dropped, a frame at the newest one's time (within
        dt / 2) replaces it (a repeated call), and a time before the newest is an error.
        """
        if len(ids) != len(frames):
            raise ValueError(f"push got {len(ids)} ids and {len(frames)} frames")
        if times is not None and (dt is None or len(times) != len(ids)):
            raise ValueError(f"a timed push needs one time per id ({len(ids)}) and dt; got {times!r}, dt={dt!r}")
        for i, (stream, frame) in enumerate(zip(ids, frames)):
            buffer = self._streams.get(stream)
            timed = times is not None
            if buffer is not None and timed != (stream in self._times):
                raise ValueError(
                    f"stream {stream!r} was stepped {'without' if timed else 'with'} times before; "
                    "give t on every call of a stream or on none"
                )
            if buffer is None:
                buffer = self._streams[stream] = deque(maxlen=None if timed else self.span)
                if timed:
                    self._times[stream] = deque()
            else:
                self._streams.move_to_end(stream)
            if not timed:
                buffer.append(frame)
                continue
            assert times is not None and dt is not None
            now, stamps = float(times[i]), self._times[stream]
            if stamps and now < stamps[-1] - dt / 2 - TIME_TOLERANCE:
                raise ValueError(
                    f"stream {stream!r} got t={now} after t={stamps[-1]}: times must not go back "
                    "(end the stream with end_streams to start it again)"
                )
            if stamps and abs(now - stamps[-1]) <= dt / 2 + TIME_TOLERANCE:
                if abs(now - stamps[-1]) > TIME_TOLERANCE and not self._warned_timing:  # not a repeated call
                    self._warned_timing = True
                    warnings.warn(
                        f"stream {stream!r} was called {now - stamps[-1]:.3g} s after its last frame, within dt / 2 "
                        f"= {dt / 2:g} s: each such call replaces the frame before it, so past slots stay empty; "
                        "call every dt (STConfig.dt) or set STConfig.dt to your planning period",
                        PoolTimingWarning,
                        stacklevel=3,
                    )
                buffer.pop()
                stamps.pop()
            buffer.append(frame)
            stamps.append(now)
            oldest = now - self.span * dt - dt / 2 - TIME_TOLERANCE
            while stamps and (stamps[0] < oldest or len(stamps) > MAX_TIMED_FRAMES_PER_SLOT * (self.span + 1)):
                stamps.popleft()
                buffer.popleft()
        self._evict(keep=set(ids))

    def _evict(self, keep: set[StreamId]) -> None:
        if self.max_streams is None or len(self._streams) <= self.max_streams:
            return
        excess = len(self._streams) - self.max_streams
        oldest = [s for s in self._streams if s not in keep][:excess]
        if self.evicted == 0:
            warnings.warn(
                f"the intention pool holds more than max_streams={self.max_streams} streams; forgetting the least "
                "recently used (end finished episodes with model.end_streams(ids), or raise STConfig.max_streams)",
                PoolEvictionWarning,
                stacklevel=4,
            )
        for stream in oldest:
            del self._streams[stream]
            self._times.pop(stream, None)
        self.evicted += len(oldest)

    def end(self, ids: Iterable[StreamId]) -> None:
        """Forget streams; an id used again later starts empty. Unknown ids are fine."""
        for stream in normalise_ids(ids):
            self._streams.pop(stream, None)
            self._times.pop(stream, None)

    def clear(self) -> None:
        self._streams.clear()
        self._times.clear()

    def nbytes(self, stream: StreamId) -> int:
        """Bytes held for one stream (embeddings, masks and keys)."""
        return sum(f.nbytes for f in self._streams.get(stream, ()) if f is not None)


def detach_frame(frame: Frame) -> Frame:
    """A frame that holds no autograd graph and owns its memory."""
    keys = frame.keys.detach().clone() if frame.keys is not None else None
    pose = frame.pose.detach().clone() if frame.pose is not None else None
    return Frame(frame.embedding.detach().clone(), frame.padding.detach().clone(), keys, pose)


def empty_padding(shape: Sequence[int], device: torch.device) -> Tensor:
    return torch.zeros(tuple(shape), dtype=torch.bool, device=device)
