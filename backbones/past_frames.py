"""The past frames a training sample carries for history by replay, shared by the bundled backbones.

A sample at log frame f holds, for every past slot offset o (negative frames, e.g. (-10,) for the
adapter's default interval 10, or (-5, -10, -15) for interval 5), the features of the logged
observation at f + o under ``sample["past"][o]``, and ``sample["past_valid"][o]``: False where f + o
lies before the log's start (an observation there would lack its full history; the log's first
observation stands in and is masked), and ``sample["past_pose"][o]``: the past ego's (x, y, heading)
in the present ego frame.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch

from stplug.sim.geometry import to_frame
from stplug.sim.observation import Observation
from stplug.sim.state import EgoStates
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


def past_pose(past: EgoStates, present: EgoStates) -> np.ndarray:
    """The pose (x, y, heading) (3,) of one ego state ``past`` in the ego frame of ``present`` (float32)."""
    xy, heading = to_frame(past.xy, past.heading, present.xy, float(present.heading))
    return np.array([xy[0], xy[1], heading], np.float32)


def add_past(
    sample: dict[str, object],
    log: Log,
    frame: int,
    offsets: Sequence[int],
    build: Callable[[Observation], Mapping[str, np.ndarray]],
    present: EgoStates | None = None,
    observe: Callable[[int], Observation | None] | None = None,
) -> None:
    """Give ``sample`` (at ``frame`` of ``log``) the features ``build(observation)`` of each past offset and
    the past ego's pose in the present ego frame; ``present``: the sample's ego state (default the log's at
    ``frame``; a perturbed sample's moved pose); ``observe(offset)``: the observation a past offset shows, None
    where it lies before the log's start (default the log's own)."""
    if not offsets:
        return
    now = log.ego[frame] if present is None else present
    if observe is None:
        observe = lambda o: log.observation(frame + o) if frame + o >= log.start else None  # noqa: E731
    seen = {o: observe(o) for o in offsets}
    first = log.observation(log.start)  # stands in for a slot before the log's start (masked)
    views = {o: first if view is None else view for o, view in seen.items()}
    sample["past"] = {o: {k: torch.as_tensor(v) for k, v in build(view).items()} for o, view in views.items()}
    sample["past_valid"] = {o: torch.tensor(view is not None) for o, view in seen.items()}
    sample["past_pose"] = {o: torch.as_tensor(past_pose(view.ego_now, now)) for o, view in views.items()}
