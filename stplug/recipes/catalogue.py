"""The fine-tuning settings and the named recipes, as data: what every setting means and each recipe's values.

A recipe is a named set of fine-tuning settings: ``default``, the shipped best, and ``paper``, LHPF's own
configuration; a setting a recipe does not name takes its BASE value, unless the backbone's own part of the
recipe (``Backbone.recipes``) names it. stplug.recipes.settings resolves them into FinetuneSettings.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

COMFORT_CHOICES = ("hinge", "relative")
HISTORY_CHOICES = ("replay", "duplicate", "recentred")
SMOOTHING_CHOICES = ("nuplan", "none")
PAST_VIEW = {"recentred": "current"}  # the STConfig.past_view of a history source; the others: "own"
REPLAYED = ("replay", "recentred")  # history sources whose samples carry logged past frames
COMFORT_ON_WEIGHT = 1.0  # the weight ``comfort=hinge`` / ``comfort=relative`` switches the term on with

# name -> (generic default, meaning): the settings a recipe fills; every one is a --set key and a --grid axis
SETTINGS: dict[str, tuple[Any, str]] = {
    "epochs": (5, "fine-tuning epochs"),
    "lr": (1e-3, "AdamW's peak learning rate, after 3 warm-up epochs, then cosine"),
    "fusion": ("sum", "how past slots join the present queries: sum, attention, or a registered fusion"),
    "interval": (10, "frames between pool slots (10 Hz): 10 = now and 1 s ago; interval >= window: no past slot"),
    "window": (20, "frames of history the pool spans (20 = 2 s)"),
    "decoder_layers": (1, "layers of the adapter's spatio-temporal decoder"),
    "adapter_dropout": (0.1, "dropout inside the adapter while training"),
    "history": (
        "replay",
        "past slots while fine-tuning: replay (the logged past frames through the frozen "
        "backbone), duplicate (the present embedding repeated), recentred (past frames "
        "re-centred in the present ego frame, as LHPF's code; driven so in closed loop too)",
    ),
    "comfort": (
        "relative",
        "the comfort term's form: relative (LHPF's: only discomfort the expert does not show) "
        "or hinge (any excess over nuPlan's limits)",
    ),
    "comfort_weight": (0.0, "weight of the comfort term (0: off)"),
    "comfort_smoothing": (
        "nuplan",
        "filter the plan as nuPlan's comfort metric does before the comfort term "
        "(nuplan) or use raw finite differences (none, the paper's)",
    ),
    "speed_weight": (0.0, "weight of the speed-profile term: the plan's step speeds against the ground truth's"),
    "clearance_weight": (
        0.0,
        "weight of the clearance term: how much closer than the ground truth the plan's "
        "ego box comes to other road users",
    ),
    "hide_ego_acceleration": (
        False,
        "show the frozen backbone the ego's acceleration as 0, in fine-tuning and in "
        "closed loop (the adapter's folder records it)",
    ),
    "slot_motion": (False, "condition every past slot on the ego's motion since its frame"),
    "perception_dropout": (
        0.0,
        "fine-tune on logs seen through perception that loses each object for whole 1 s windows at this rate",
    ),
    "perception_occlusion": (False, "fine-tune on logs seen through line of sight (objects behind others hidden)"),
    "train_heads": (False, "also train copies of the backbone's output heads, as the paper does"),
}
BASE: dict[str, Any] = {name: default for name, (default, _) in SETTINGS.items()}
# the data a fine-tuning reads: --set keys and --grid axes too, but no recipe's (None: the backbone's own)
DATA_SETTINGS: dict[str, str] = {
    "finetune_seeds": "log seeds per type of the fine-tuning data, e.g. 100-111 (default: the backbone's phase-1 "
    "training seeds)",
    "finetune_types": "scenario types of the fine-tuning data, comma-separated (default: the backbone's training "
    "types)",
}


@dataclass(frozen=True)
class Recipe:
    """A named set of fine-tuning settings (the rest from BASE or the backbone's part of the recipe)."""

    name: str
    description: str
    settings: Mapping[str, Any]


RECIPES: dict[str, Recipe] = {
    "default": Recipe(
        "default",
        "the shipped best: each backbone's part chosen on the development scenarios (docs/results says how)",
        {},
    ),
    "paper": Recipe(
        "paper",
        "LHPF as published: a 4-layer decoder, the relative comfort term at weight 1 on raw "
        "finite differences, heads trained, past views re-centred in the present frame, no "
        "other terms",
        {
            "decoder_layers": 4,
            "comfort": "relative",
            "comfort_weight": 1.0,
            "comfort_smoothing": "none",
            "train_heads": True,
            "history": "recentred",
        },
    ),
}
