"""The past frames a training sample carries for history by replay, shared by the bundled backbones.

A sample at log frame f holds, for every past slot offset o (negative frames, e.g. (-10,) for the
adapter's default interval 10, or (-5, -10, -15) for interval 5), the features of the logged
observation at f + o under ``sample["past"][o]``, and ``sample["past_valid"][o]``: False where f + o
lies before the log's start (an observation there would lack its full history; the log's first
observation stands in and is masked).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from stplug.sim.observation import Observation
from stplug.sim.world import Log

PastOffsets = int | Sequence[int] | None  # one offset, several, or none (no history by replay)
PAST_VIEWS = ("own", "current")  # a past frame in its own ego frame, or the present's: stplug.STConfig.past_view
# (the backbones do not import the core's config)


def check_past_view(past_view: str) -> None:
    if past_view not in PAST_VIEWS:
        raise ValueError(f"past_view must be one of {PAST_VIEWS}, got {past_view!r}")


def as_offsets(past: PastOffsets) -> tuple[int, ...]:
    """The offsets as a tuple (None: none); each must be a negative number of frames."""
    offsets = () if past is None else (int(past),) if isinstance(past, (int, np.integer)) else tuple(map(int, past))
    if any(o >= 0 for o in offsets):
        raise ValueError(f"past offsets are negative numbers of frames, got {offsets}")
    return offsets


def add_past(sample: dict[str, object], log: Log, frame: int, offsets: Sequence[int],
             build: Callable[[Observation], Mapping[str, np.ndarray]]) -> None:
    """Give ``sample`` (at ``frame`` of ``log``) the features ``build(observation)`` of each past offset."""
    if not offsets:
        return
    sample["past"] = {o: {k: torch.as_tensor(v) for k, v in build(log.observation(max(frame + o, log.start))).items()}
                      for o in offsets}
    sample["past_valid"] = {o: torch.tensor(frame + o >= log.start) for o in offsets}
