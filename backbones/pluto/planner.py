"""The Pluto-like model (alone or wrapped by stplug) as a stplug.sim closed-loop planner.

Each step: features for every active scenario, one batched forward pass (inside
``model.streams(stream_ids)`` when the model has streams, as a planner wrapped by
stplug does, so that the intention pool follows each episode; nothing here
imports stplug's adapter), then per scenario the best-scoring
candidate on a real reference line, or the reference-free trajectory when the
scene has none. Plans are [x, y, heading] in the ego frame, as stplug.sim expects.
"""

from __future__ import annotations

from collections.abc import Sequence
from contextlib import nullcontext

import numpy as np
import torch
from torch import nn
from torch.utils.data import default_collate

from stplug.sim.observation import Observation

from .features import FeatureConfig, build_features


class PlutoSimPlanner:
    def __init__(self, model: nn.Module, features: FeatureConfig = FeatureConfig()) -> None:
        self.model = model.eval()
        self.features = features

    def batch(self, observations: Sequence[Observation]) -> dict[str, torch.Tensor]:
        return default_collate([{k: torch.as_tensor(v) for k, v in build_features(o, self.features).items()}
                                for o in observations])

    @torch.no_grad()
    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        batch = self.batch(observations)
        streams = getattr(self.model, "streams", None)
        with streams(list(stream_ids)) if callable(streams) else nullcontext():
            out = self.model(batch)
        score = out["score"].masked_fill(batch["refs_mask"][:, :, None], float("-inf")).flatten(1)
        best = score.argmax(dim=1)
        trajectory = out["trajectory"].flatten(1, 2)[torch.arange(len(best)), best]  # (b, T, 6)
        no_line = batch["refs_mask"].all(dim=1)
        free = out["ref_free"]  # (b, T, 4)
        xy = torch.where(no_line[:, None, None], free[..., :2], trajectory[..., :2])
        cos = torch.where(no_line[:, None], free[..., 2], trajectory[..., 2])
        sin = torch.where(no_line[:, None], free[..., 3], trajectory[..., 3])
        return torch.cat([xy, torch.atan2(sin, cos)[..., None]], -1).double().numpy()

    def end(self, stream_ids: Sequence[str]) -> None:
        end_streams = getattr(self.model, "end_streams", None)
        if callable(end_streams):
            end_streams(stream_ids)
