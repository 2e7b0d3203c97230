"""stplug glue for the bundled Pluto-like planner (stplug.backbones.pluto).

Importing this module registers TAP for PlutoPlanner, so ``stplug.attach(planner)``
needs no tap argument, and BACKBONE, the record through which stplug's drivers
(``stplug train-backbone / finetune / eval / demo --backbone pluto``) train,
fine-tune and drive it. PlutoLoss is the fine-tuning loss with Pluto's target
selection (reference line nearest to the ground truth, progress bin along it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from stplug.backbones.past_frames import PAST_VIEWS
from stplug.backbones.pluto.checkpoint import SHIPPED_SMALL, load_planner, save_planner
from stplug.backbones.pluto.data import collate_logs, select_targets
from stplug.backbones.pluto.encoder_cache import with_encodings
from stplug.backbones.pluto.model import PRESETS, PlutoPlanner
from stplug.backbones.pluto.obstacles import batch_obstacles
from stplug.backbones.pluto.planner import PlutoSimPlanner
from stplug.backbones.pluto.train import train_backbone

from stplug.losses import Obstacles, PlanningLoss
from stplug.recipes.backbone import Backbone, register_backbone
from stplug.tap import Tap
from stplug.tap_registry import register_tap

TAP = Tap(
    planning=("planning_decoder", "b r m d"),
    queries=("planning_decoder@query", "b r m d"),
    scene=("planning_decoder@enc", "b n d"),  # an argument: also there when the encoder is cached
    scene_mask=("planning_decoder@enc_mask", "b n"),
    query_mask=("planning_decoder@ref_padding", "b r"),
    trajectory=("[trajectory]", "b r m t c"),
    score=("[score]", "b r m"),
    ego_pose=("@0[ego_pose]", "b pose"),  # the batch's world pose: read only by adapters with STConfig.slot_motion
    trajectory_channels="x y cos sin vx vy",
)
HEADS = (
    "trajectory_head",
    "score_head",
)  # --train-heads: trained with the adapter, as copies (the paper's STD + MLP heads)
TRAIN_SEEDS = "100-111"  # the shipped weights' log seeds per type
TRAIN_EPOCHS = 15
PERTURBED = 2  # perturbed copies per sample in phase 1 (Pluto's ego-state augmentation)
# its part of the recipes (stplug.recipes.settings): "default" adds the speed-profile and clearance terms and
# hides the ego's acceleration (stplug.sim.ego_view), each of which improved closed-loop driving of the shipped weights
RECIPES = {"default": {"speed_weight": 1.0, "hide_ego_acceleration": True, "clearance_weight": 3.0}}

register_tap(PlutoPlanner, TAP)


class PlutoLoss(PlanningLoss):
    """PlanningLoss supervising Pluto's (r*, m*) candidate (the reference line nearest the ground truth and the
    progress bin along it, data.select_targets); the terms' weights are the recipe's (``_loss``)."""

    def __init__(self, modes: int, **kwargs: Any) -> None:
        super().__init__(TAP.channels, prepend_origin=True, **kwargs)
        self.modes = modes

    def target_index(self, captured: Any, batch: Mapping[str, Any]) -> torch.Tensor:
        inputs = batch["inputs"]
        r, m = select_targets(inputs["refs"], inputs["refs_mask"], batch["target"], batch["target_mask"], self.modes)
        return r * self.modes + m

    def obstacles(self, batch: Mapping[str, Any]) -> Obstacles:
        """The chosen agents along their logged futures and the static objects (stplug.backbones.pluto.obstacles)."""
        return Obstacles(*batch_obstacles(batch))


def _samples(
    logs: Sequence[Any], past_offsets: tuple[int, ...], perturbed: int, past_view: str = "own"
) -> list[dict[str, Any]]:
    return collate_logs(logs, past_offsets=past_offsets, perturbed=perturbed, past_view=past_view)  # type: ignore[return-value]


def _train(
    planner: PlutoPlanner, samples: Sequence[Mapping[str, Any]], epochs: int, batch_size: int, lr: float, seed: int
) -> list[dict[str, float]]:
    return train_backbone(planner, samples, epochs, batch_size, lr, seed=seed)


def _loss(planner: PlutoPlanner, settings: Any) -> PlutoLoss:
    """The fine-tuning loss for stplug.recipes.finetune's FinetuneSettings."""
    return PlutoLoss(
        planner.cfg.modes,
        comfort_weight=settings.comfort_weight,
        comfort_smoothing=settings.comfort_smoothing,
        comfort=settings.comfort,
        speed_weight=settings.speed_weight,
        clearance_weight=settings.clearance_weight,
    )


BACKBONE = Backbone(
    name="pluto",
    weights=SHIPPED_SMALL,
    presets=PRESETS,
    default_preset="small",
    new=PlutoPlanner,
    load=load_planner,
    save=save_planner,
    samples=_samples,
    train=_train,
    loss=_loss,
    drive=PlutoSimPlanner,
    past_views=PAST_VIEWS,
    heads=HEADS,
    frozen_cache=with_encodings,
    recipes=RECIPES,
    train_seeds=TRAIN_SEEDS,
    train_epochs=TRAIN_EPOCHS,
    perturbed=PERTURBED,
)
register_backbone(BACKBONE)
