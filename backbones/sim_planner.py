"""A bundled backbone (alone or wrapped by stplug) as a stplug.sim closed-loop planner.

Each step: the backbone's features for every active scenario, collated into one batch, one
forward pass (inside ``model.streams(stream_ids)`` when the model has streams, as a planner
wrapped by stplug does, so that the intention pool follows each episode; nothing here imports
stplug's adapter); the subclass turns the output into plans (B, T, 3) [x, y, heading] in the ego
frame, as stplug.sim expects; ``choose`` (optional) says which candidate each plan is, reported per
stream by ``choices`` (stplug.sim.choices) for the temporal-consistency metrics.

An adapter trained on re-centred past views (its STConfig.past_view is "current") cannot use the
pool's stored embeddings, which were computed in the ego frame of their own time: the planner then
keeps each stream's recent observations, re-expresses those at the slot offsets in the present ego
frame (the subclass's ``build_in_frame``) and runs them through the frozen backbone inside
``model.replay`` every step, as the adapter saw them in fine-tuning. That is one more backbone
pass per past slot and step.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import default_collate

from stplug.sim.choices import Choice
from stplug.sim.observation import Observation

Features = Mapping[str, np.ndarray]


def collate_features(features: Sequence[Features]) -> dict[str, torch.Tensor]:
    """Per-observation feature arrays -> one batch of tensors (stacked along a new first axis)."""
    return default_collate([{k: torch.as_tensor(v) for k, v in f.items()} for f in features])


class BatchedSimPlanner:
    """Subclasses set ``build`` (observation, feature config -> arrays) and ``default_features`` (the
    feature config used when none is given), and implement ``plans``, and ``choose`` to report what each
    plan chose (stplug.sim.choices; default: nothing); ``build_in_frame`` (past
    observation, feature config, present observation -> arrays in the present's ego frame) when the
    backbone supports adapters trained on re-centred past views."""

    build: Callable[[Observation, Any], Features]
    build_in_frame: Callable[[Observation, Any, Observation], Features] | None = None
    default_features: Any

    def __init__(self, model: nn.Module, features: Any = None) -> None:
        self.model = model.eval()
        self.features = self.default_features if features is None else features
        config = getattr(model, "config", None)
        self.offsets: tuple[int, ...] = ()  # slot offsets re-run in the present frame each step (re-centred views)
        if getattr(config, "past_view", "own") == "current":
            if type(self).build_in_frame is None:
                raise ValueError(
                    f"{type(self).__name__} cannot build past views in the present frame, which this "
                    "adapter (STConfig.past_view 'current') was trained on"
                )
            self.offsets = tuple(config.slot_offsets[1:])
        self.seen: dict[str, list[Observation]] = {}  # per stream: its recent observations, newest last
        self.chosen: dict[str, Choice | None] = {}  # per stream: what its latest plan chose (choose)

    def batch(self, observations: Sequence[Observation]) -> dict[str, torch.Tensor]:
        return collate_features([type(self).build(o, self.features) for o in observations])

    def recentred_past(
        self, observations: Sequence[Observation], stream_ids: Sequence[str]
    ) -> tuple[dict[int, dict[str, torch.Tensor] | None], dict[int, torch.Tensor]]:
        """Remember this step's observations; the past batches {offset: batch} in each row's present ego
        frame, and which rows have that frame ({offset: (b,) bool}; a row without one carries its present
        observation as padding)."""
        keep = 1 - min(self.offsets, default=0)
        for obs, stream in zip(observations, stream_ids):
            self.seen[stream] = (self.seen.get(stream, []) + [obs])[-keep:]
        past: dict[int, dict[str, torch.Tensor] | None] = {}
        valid: dict[int, torch.Tensor] = {}
        build = type(self).build_in_frame
        for offset in self.offsets:
            rows = [self.seen[s][offset - 1] if len(self.seen[s]) >= 1 - offset else None for s in stream_ids]
            valid[offset] = torch.tensor([row is not None for row in rows])
            past[offset] = (
                collate_features(
                    [
                        build(row if row is not None else now, self.features, now)  # type: ignore[misc]
                        for row, now in zip(rows, observations)
                    ]
                )
                if valid[offset].any()
                else None
            )
        return past, valid

    def plans(self, batch: dict[str, torch.Tensor], out: Any, observations: Sequence[Observation]) -> np.ndarray:
        raise NotImplementedError

    def choose(
        self, batch: dict[str, torch.Tensor], out: Any, observations: Sequence[Observation], plans: np.ndarray
    ) -> Sequence[Choice | None]:
        """What each row's plan (``plans`` (b, T, 3), as ``plans`` made them) chose: one Choice or None per row."""
        return [None] * len(observations)

    def choices(self, stream_ids: Sequence[str]) -> list[Choice | None]:
        """What each stream's latest plan chose (stplug.sim.choices), None for a stream not planned yet."""
        return [self.chosen.get(stream) for stream in stream_ids]

    @torch.no_grad()
    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        batch = self.batch(observations)
        streams = getattr(self.model, "streams", None)
        if self.offsets:
            context = self.model.replay(*self.recentred_past(observations, stream_ids))
        else:
            context = streams(list(stream_ids)) if callable(streams) else nullcontext()
        with context:
            out = self.model(batch)
        plans = self.plans(batch, out, observations)
        self.chosen.update(zip(stream_ids, self.choose(batch, out, observations, plans)))
        return plans

    def end(self, stream_ids: Sequence[str]) -> None:
        for stream in stream_ids:
            self.seen.pop(stream, None)
            self.chosen.pop(stream, None)
        end_streams = getattr(self.model, "end_streams", None)
        if callable(end_streams):
            end_streams(stream_ids)
