"""stplug glue for the bundled Pluto-like planner (stplug.backbones.pluto).

Importing this module registers TAP for PlutoPlanner, so ``stplug.attach(planner)``
needs no tap argument. PlutoLoss is the fine-tuning loss with Pluto's target
selection (reference line nearest to the ground truth, progress bin along it).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

from stplug.backbones.pluto.data import select_targets
from stplug.backbones.pluto.model import PlutoPlanner
from stplug.losses import PlanningLoss
from stplug.registry import register_tap
from stplug.tap import Tap

TAP = Tap(
    planning=("planning_decoder", "b r m d"),
    queries=("planning_decoder@query", "b r m d"),
    scene=("planning_decoder@enc", "b n d"),  # an argument: also there when the encoder is cached
    scene_mask=("planning_decoder@enc_mask", "b n"),
    query_mask=("planning_decoder@ref_padding", "b r"),
    trajectory=("[trajectory]", "b r m t c"),
    score=("[score]", "b r m"),
    trajectory_channels="x y cos sin vx vy",
)

register_tap(PlutoPlanner, TAP)


class PlutoLoss(PlanningLoss):
    """PlanningLoss (imitation + comfort, weights 1.0) supervising Pluto's (r*, m*) candidate."""

    def __init__(self, modes: int, **kwargs: Any) -> None:
        super().__init__(TAP.channels, prepend_origin=True, **kwargs)
        self.modes = modes

    def target_index(self, captured: Any, batch: Mapping[str, Any]) -> torch.Tensor:
        inputs = batch["inputs"]
        r, m = select_targets(inputs["refs"], inputs["refs_mask"], batch["target"], batch["target_mask"], self.modes)
        return r * self.modes + m
