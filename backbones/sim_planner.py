"""A bundled backbone (alone or wrapped by stplug) as a stplug.sim closed-loop planner.

Each step: the backbone's features for every active scenario, collated into one batch, one
forward pass (inside ``model.streams(stream_ids)`` when the model has streams, as a planner
wrapped by stplug does, so that the intention pool follows each episode; nothing here imports
stplug's adapter); the subclass turns the output into plans (B, T, 3) [x, y, heading] in the ego
frame, as stplug.sim expects.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import default_collate

from stplug.sim.observation import Observation


class BatchedSimPlanner:
    """Subclasses set ``build`` (observation, feature config -> arrays) and ``default_features`` (the
    feature config used when none is given), and implement ``plans``."""

    build: Callable[[Observation, Any], Mapping[str, np.ndarray]]
    default_features: Any

    def __init__(self, model: nn.Module, features: Any = None) -> None:
        self.model = model.eval()
        self.features = self.default_features if features is None else features

    def batch(self, observations: Sequence[Observation]) -> dict[str, torch.Tensor]:
        return default_collate([{k: torch.as_tensor(v) for k, v in type(self).build(o, self.features).items()}
                                for o in observations])

    def plans(self, batch: dict[str, torch.Tensor], out: Any, observations: Sequence[Observation]) -> np.ndarray:
        raise NotImplementedError

    @torch.no_grad()
    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        batch = self.batch(observations)
        streams = getattr(self.model, "streams", None)
        with streams(list(stream_ids)) if callable(streams) else nullcontext():
            out = self.model(batch)
        return self.plans(batch, out, observations)

    def end(self, stream_ids: Sequence[str]) -> None:
        end_streams = getattr(self.model, "end_streams", None)
        if callable(end_streams):
            end_streams(stream_ids)
