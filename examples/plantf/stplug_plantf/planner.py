"""The PlanTF-like planner (alone or wrapped by stplug) as a stplug.sim closed-loop planner: each step the features
of every active scenario, one batched forward pass, and per scenario the best-scored mode's trajectory as
[x, y, heading] in the ego frame.

What each plan chose (stplug.sim.choices, for the temporal-consistency metrics): the mode (one of the learned
mode projections, the same one every step) and the lanes its plan follows, read from the plan's geometry (the
planner has no reference lines of its own)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from stplug.backbones.sim_planner import BatchedSimPlanner

from stplug.sim.choices import Choice, lanes_followed
from stplug.sim.observation import Observation

from .features import FeatureConfig, build_features, features_in_present_frame


class PlanTFSimPlanner(BatchedSimPlanner):
    build = staticmethod(build_features)
    build_in_frame = staticmethod(features_in_present_frame)
    default_features = FeatureConfig()

    def plans(
        self, batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor], observations: Sequence[Observation]
    ) -> np.ndarray:
        best = out["probability"].argmax(dim=1)  # (b,)
        chosen = out["trajectory"][torch.arange(len(best)), best]  # (b, T, 4) x, y, cos, sin
        heading = torch.atan2(chosen[..., 3], chosen[..., 2])
        return torch.cat([chosen[..., :2], heading[..., None]], -1).double().numpy()

    def choose(
        self,
        batch: dict[str, torch.Tensor],
        out: dict[str, torch.Tensor],
        observations: Sequence[Observation],
        plans: np.ndarray,
    ) -> list[Choice]:
        best = out["probability"].argmax(dim=1).tolist()
        return [
            Choice(mode=int(mode), lanes=lanes_followed(obs, plan))
            for mode, obs, plan in zip(best, observations, plans)
        ]
