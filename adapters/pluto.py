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

from stplug.backbones.pluto.cache import with_encodings
from stplug.backbones.past_frames import PAST_VIEWS
from stplug.backbones.pluto.data import collate_logs, select_targets, visited_samples
from stplug.backbones.pluto.files import SHIPPED_SMALL, load_planner, save_planner
from stplug.backbones.pluto.model import PRESETS, PlutoPlanner
from stplug.backbones.pluto.obstacles import batch_obstacles
from stplug.backbones.pluto.planner import PlutoSimPlanner
from stplug.backbones.pluto.train import train_backbone
from stplug.losses import Obstacles, PlanningLoss
from stplug.recipes.registry import Backbone, register_backbone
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
    ego_pose=("@0[ego_pose]", "b pose"),  # the batch's world pose: read only by adapters with STConfig.slot_motion
    trajectory_channels="x y cos sin vx vy",
)
HEADS = ("trajectory_head", "score_head")  # --train-heads: trained with the adapter, as copies (the paper's STD + MLP heads)
TRAIN_SEEDS = "100-111"  # the shipped weights' log seeds per type
TRAIN_EPOCHS = 15
PERTURBED = 2  # perturbed copies per sample in phase 1 (docs/backbone-perturbation.md)
# the fine-tuning's defaults of its own, each chosen on the validation seeds for the shipped weights (3 fine-tuning
# seeds; docs/ablation-test-reference.md): the speed-profile term at weight 1 (R 90.99 against 89.23 without it), and
# the ego's acceleration hidden from the frozen backbone (stplug.sim.ego_view; R 91.97 against 90.99; on test once,
# 2026-12-24, R +2.25 against the backbone over 5 seeds, +1.32 with it shown, +1.76 the backbone's own when driven so),
# and the clearance term at weight 3 (stplug.losses.clearance; validation R 93.46 against 91.97, weight 1: 91.97; on
# test once, 2026-12-24, R +2.69 against the backbone over 5 seeds, +0.44 over the default before it)
FINETUNE_DEFAULTS = {"speed_weight": 1.0, "hide_ego_acceleration": True, "clearance_weight": 3.0}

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

    def obstacles(self, batch: Mapping[str, Any]) -> Obstacles:
        """The chosen agents along their logged futures and the static objects (stplug.backbones.pluto.obstacles)."""
        return Obstacles(*batch_obstacles(batch))


def _samples(logs: Sequence[Any], past_offsets: tuple[int, ...], perturbed: int, past_view: str = "own",
             speed_warped: int = 0, warped_steps: int | None = None, warp_held: bool = False,
             warp_targets: str = "log") -> list[dict[str, Any]]:
    return collate_logs(logs, past_offsets=past_offsets, perturbed=perturbed, past_view=past_view,  # type: ignore[return-value]
                        speed_warped=speed_warped, warped_steps=warped_steps, warp_held=warp_held,
                        warp_targets=warp_targets)


def _visited_samples(visits: Sequence[Any], past_offsets: tuple[int, ...], past_view: str = "own") -> list[dict[str, Any]]:
    return visited_samples(visits, past_offsets=past_offsets, past_view=past_view)  # type: ignore[return-value]


def _train(planner: PlutoPlanner, samples: Sequence[Mapping[str, Any]], epochs: int, batch_size: int, lr: float,
           seed: int) -> list[dict[str, float]]:
    return train_backbone(planner, samples, epochs, batch_size, lr, seed=seed)


def _loss(planner: PlutoPlanner, settings: Any) -> PlutoLoss:
    """The fine-tuning loss for stplug.recipes.finetune's FinetuneSettings."""
    return PlutoLoss(planner.cfg.modes, comfort_weight=settings.comfort_weight,
                     comfort_smoothing=settings.comfort_smoothing, comfort=settings.comfort,
                     comfort_heading=settings.comfort_heading == "channels", speed_weight=settings.speed_weight,
                     speed_start_weight=settings.speed_start_weight, consistency_weight=settings.consistency_weight,
                     drivable_weight=settings.drivable_weight, cross_track_weight=settings.cross_track_weight,
                     clearance_weight=settings.clearance_weight)


BACKBONE = Backbone(
    name="pluto", weights=SHIPPED_SMALL, presets=PRESETS, default_preset="small", new=PlutoPlanner,
    load=load_planner, save=save_planner, samples=_samples, visited_samples=_visited_samples, train=_train, loss=_loss,
    drive=PlutoSimPlanner, past_views=PAST_VIEWS,
    heads=HEADS, frozen_cache=with_encodings, finetune_defaults=FINETUNE_DEFAULTS, train_seeds=TRAIN_SEEDS,
    train_epochs=TRAIN_EPOCHS, perturbed=PERTURBED,
)
register_backbone(BACKBONE)
