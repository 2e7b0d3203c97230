"""The Pluto-like model (alone or wrapped by stplug) as a stplug.sim closed-loop planner.

Each step (stplug.backbones.sim_planner): features for every active scenario, one
batched forward pass, then per scenario the best-scoring
candidate on a real reference line, or the reference-free trajectory when the
scene has none. Plans are [x, y, heading] in the ego frame, as stplug.sim expects.

What each plan chose (``choose``, stplug.sim.choices): the best candidate's mode query (its index among
the M modes of a line: the same learned query every frame) and its reference line, named by the lanes
the line follows (``features.reference_lanes``: the lines are re-extracted every frame, so a line's row
names nothing from one frame to the next); the reference-free plan chose no mode and no lane.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from stplug.backbones.sim_planner import BatchedSimPlanner, collate_features

from stplug.sim.choices import Choice
from stplug.sim.observation import Observation

from .features import FeatureConfig, build_features, features_in_present_frame, reference_lanes


def best_candidates(batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor]) -> torch.Tensor:
    """The best-scored candidate on a real reference line per row: (b,) indices into the flattened (R * M)."""
    return out["score"].masked_fill(batch["refs_mask"][:, :, None], float("-inf")).flatten(1).argmax(dim=1)


class PlutoSimPlanner(BatchedSimPlanner):
    build = staticmethod(build_features)
    build_in_frame = staticmethod(features_in_present_frame)
    default_features = FeatureConfig()

    def batch(self, observations: Sequence[Observation]) -> dict[str, torch.Tensor]:
        """The step's batch; each row's reference lines are kept (``lines``) for ``choose`` to name the chosen one."""
        self.lines = [reference_lanes(obs) for obs in observations]
        return collate_features(
            [build_features(obs, self.features, lines=lines) for obs, lines in zip(observations, self.lines)]
        )

    def plans(
        self, batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor], observations: Sequence[Observation]
    ) -> np.ndarray:
        best = best_candidates(batch, out)
        trajectory = out["trajectory"].flatten(1, 2)[torch.arange(len(best), device=best.device), best]  # (b, T, 6)
        no_line = batch["refs_mask"].all(dim=1)
        free = out["ref_free"]  # (b, T, 4)
        xy = torch.where(no_line[:, None, None], free[..., :2], trajectory[..., :2])
        cos = torch.where(no_line[:, None], free[..., 2], trajectory[..., 2])
        sin = torch.where(no_line[:, None], free[..., 3], trajectory[..., 3])
        return torch.cat([xy, torch.atan2(sin, cos)[..., None]], -1).double().numpy()

    def choose(
        self,
        batch: dict[str, torch.Tensor],
        out: dict[str, torch.Tensor],
        observations: Sequence[Observation],
        plans: np.ndarray,
    ) -> list[Choice]:
        modes = out["score"].shape[-1]
        best = best_candidates(batch, out).tolist()
        no_line = batch["refs_mask"].all(dim=1).tolist()
        chosen = []
        for lines, index, free in zip(self.lines, best, no_line):
            if free:
                chosen.append(Choice())
                continue
            line = lines[: self.features.max_refs][index // modes]
            chosen.append(Choice(mode=index % modes, lanes=tuple(int(lane) for lane in line)))
        return chosen
