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

from collections import deque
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
    """

    embedding: Tensor
    padding: Tensor
    keys: Tensor | None = None

    @property
    def nbytes(self) -> int:
        tensors = [self.embedding, self.padding] + ([self.keys] if self.keys is not None else [])
        return sum(t.numel() * t.element_size() for t in tensors)


StreamId = Hashable


def normalise_ids(ids: Iterable[object]) -> list[StreamId]:
    """Stream ids as plain hashables (tensor elements become Python numbers)."""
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


class IntentionPool:
    """Ring buffers of past frames, one per stream id."""

    def __init__(self, span: int) -> None:
        if span < 0:
            raise ValueError(f"span must be >= 0, got {span}")
        self.span = span
        self._streams: dict[StreamId, deque[Frame]] = {}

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

        Offset -k is the frame pushed k steps ago; an unknown stream or a
        stream younger than k steps gives None.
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
        return result

    def push(self, ids: Sequence[StreamId], frames: Sequence[Frame]) -> None:
        """Append each stream's current frame (a new id starts a new stream)."""
        if len(ids) != len(frames):
            raise ValueError(f"push got {len(ids)} ids and {len(frames)} frames")
        for stream, frame in zip(ids, frames):
            buffer = self._streams.get(stream)
            if buffer is None:
                buffer = self._streams[stream] = deque(maxlen=self.span)
            buffer.append(frame)

    def end(self, ids: Iterable[StreamId]) -> None:
        """Forget streams; an id used again later starts empty. Unknown ids are fine."""
        for stream in normalise_ids(ids):
            self._streams.pop(stream, None)

    def clear(self) -> None:
        self._streams.clear()

    def nbytes(self, stream: StreamId) -> int:
        """Bytes held for one stream (embeddings, masks and keys)."""
        return sum(f.nbytes for f in self._streams.get(stream, ()))


def detach_frame(frame: Frame) -> Frame:
    """A frame that holds no autograd graph and owns its memory."""
    keys = frame.keys.detach().clone() if frame.keys is not None else None
    return Frame(frame.embedding.detach().clone(), frame.padding.detach().clone(), keys)


def empty_padding(shape: Sequence[int], device: torch.device) -> Tensor:
    return torch.zeros(tuple(shape), dtype=torch.bool, device=device)
