"""The PlanTF-like planner's glue to stplug: its tap and the Backbone record of stplug's commands.

Importing this module (stplug does, through the entry point ``plantf`` of the group ``stplug.adapters`` that
this package's pyproject.toml declares) registers TAP for PlanTFPlanner, so ``stplug.attach(planner)`` needs no
tap, and BACKBONE under the name "plantf", so every command takes ``--backbone plantf``. Without installing
the package, ``--backbone stplug_plantf.glue:BACKBONE`` names the same record.

The planning embedding is one per mode, (b, m, d): unlike Pluto's (b, r, m, d) it has no reference-line axis.
"""

from __future__ import annotations

from stplug.backbones.past_frames import PAST_VIEWS

from stplug.recipes.backbone import Backbone, register_backbone
from stplug.tap import Tap
from stplug.tap_registry import register_tap

from .checkpoint import SHIPPED, load_planner, save_planner
from .data import examples_of_logs
from .model import PRESETS, PlanTFPlanner
from .planner import PlanTFSimPlanner
from .train import train

TAP = Tap(
    planning=("modes", "b m d"),  # the mode embeddings: replaced by the adapter's; both heads read them
    scene=("encoder", "b n d"),
    scene_mask=("encoder@mask", "b n"),
    trajectory=("[trajectory]", "b m t c"),
    score=("[probability]", "b m"),
    ego_pose=("@0[ego_pose]", "b pose"),  # the world pose, read only by adapters with STConfig.slot_motion
    trajectory_channels="x y cos sin",
)
HEADS = ("trajectory_head", "score_head")  # --train-heads: trained with the adapter, as copies
TRAIN_SEEDS = "100-111"  # log seeds per type of the shipped weights' training logs
TRAIN_EPOCHS = 10
PERTURBED = 1  # perturbed copies per example in phase 1 (PlanTF's ego-state augmentation)

register_tap(PlanTFPlanner, TAP)

BACKBONE = Backbone(
    name="plantf",
    load=load_planner,
    samples=examples_of_logs,
    drive=PlanTFSimPlanner,
    weights=SHIPPED if SHIPPED.exists() else None,
    tap=TAP,
    past_views=PAST_VIEWS,
    heads=HEADS,
    train_seeds=TRAIN_SEEDS,
    presets=PRESETS,
    default_preset="small",
    new=PlanTFPlanner,
    train=train,
    save=save_planner,
    train_epochs=TRAIN_EPOCHS,
    perturbed=PERTURBED,
)
register_backbone(BACKBONE)
