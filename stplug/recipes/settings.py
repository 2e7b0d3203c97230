"""Fine-tuning settings and the named recipes they come from: the one source of every default.

A recipe is a named set of fine-tuning settings (``RECIPES``): ``default``, the shipped best, and ``paper``,
LHPF's own configuration. A backbone may add its own part to a recipe (``Backbone.recipes``, e.g. the
Pluto-like backbone's speed-profile and clearance terms in ``default``). ``FinetuneSettings`` fills every
setting left at None from its recipe, then from the backbone's part of it, then from ``BASE``; the Python
API (``stplug.recipes.finetune_adapter``), ``stplug finetune`` / ``demo`` / ``ablate`` and their ``--set``
and ``--grid`` all resolve settings here.

    settings = FinetuneSettings(recipe="paper", backbone="pluto", epochs=3)
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field, fields
from dataclasses import replace as replace_fields
from typing import Any

from stplug.config import ConfigError, STConfig
from stplug.sim.scenarios import ALL_TYPES
from stplug.utils.arguments import MAX_EPOCHS, YES_NO_WORDS, parse_seeds, yes_no

from .backbone import backbone_names, get_backbone
from .catalogue import (
    BASE,
    COMFORT_CHOICES,
    COMFORT_ON_WEIGHT,
    DATA_SETTINGS,
    HISTORY_CHOICES,
    PAST_VIEW,
    RECIPES,
    REPLAYED,
    SETTINGS,
    SMOOTHING_CHOICES,
    Recipe,
)

__all__ = [
    "BASE",
    "COMFORT_CHOICES",
    "DATA_SETTINGS",
    "HISTORY_CHOICES",
    "RECIPES",
    "REPLAYED",
    "SETTINGS",
    "FinetuneSettings",
    "Recipe",
    "parse_set",
    "recipe_values",
    "setting_changes",
    "settings_table",
]


def recipe_values(recipe: str, backbone: str) -> dict[str, Any]:
    """Every setting of ``recipe`` for ``backbone``: BASE, the recipe, then the backbone's part of it."""
    if recipe not in RECIPES:
        raise ValueError(f"no recipe {recipe!r} (known: {', '.join(RECIPES)})")
    own = get_backbone(backbone).recipes.get(recipe, {})
    return {**BASE, **RECIPES[recipe].settings, **own}


@dataclass(frozen=True)
class FinetuneSettings:
    """One fine-tuning configuration (what ``stplug ablate`` varies). A setting left at None takes its recipe's
    value for this backbone (``recipe_values``); ``given`` names the settings that were set explicitly."""

    backbone: str = "pluto"
    recipe: str = "default"
    weights: str | None = None  # None: the backbone's shipped weights
    finetune_seeds: str | None = None  # log seeds per type; None: the backbone's phase-1 training seeds
    finetune_types: str | None = None  # comma-separated scenario types; None: the backbone's training types
    seed: int = 0  # the fine-tuning seed
    epochs: int | None = None
    lr: float | None = None
    fusion: str | None = None
    interval: int | None = None
    window: int | None = None
    decoder_layers: int | None = None
    adapter_dropout: float | None = None
    history: str | None = None
    comfort: str | None = None
    comfort_weight: float | None = None
    comfort_smoothing: str | None = None
    speed_weight: float | None = None
    clearance_weight: float | None = None
    hide_ego_acceleration: bool | None = None
    slot_motion: bool | None = None
    perception_dropout: float | None = None
    perception_occlusion: bool | None = None
    train_heads: bool | None = None
    given: frozenset[str] | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.given is None:
            object.__setattr__(self, "given", frozenset(n for n in SETTINGS if getattr(self, n) is not None))
        values = recipe_values(self.recipe, self.backbone)
        for name in SETTINGS:
            if getattr(self, name) is None:
                object.__setattr__(self, name, values[name])
        self._check()

    def _check(self) -> None:
        from stplug.fusion import FUSIONS  # the registry as it is now (a user's fusions included)

        numbers = [
            n for n in SETTINGS if isinstance(getattr(self, n), (int, float)) and not isinstance(getattr(self, n), bool)
        ]
        checks = [(name, math.isfinite(getattr(self, name))) for name in numbers]  # nan, inf: never a setting
        checks += [
            ("epochs", 1 <= self.epochs <= MAX_EPOCHS),
            ("lr", self.lr > 0),
            ("interval", self.interval >= 1),
            ("window", self.window >= 1),
            ("decoder_layers", self.decoder_layers >= 1),
            ("adapter_dropout", 0 <= self.adapter_dropout < 1),
            ("history", self.history in HISTORY_CHOICES),
            ("comfort", self.comfort in COMFORT_CHOICES),
            ("comfort_weight", self.comfort_weight >= 0),
            ("comfort_smoothing", self.comfort_smoothing in SMOOTHING_CHOICES),
            ("speed_weight", self.speed_weight >= 0),
            ("clearance_weight", self.clearance_weight >= 0),
            ("perception_dropout", 0 <= self.perception_dropout < 1),
            ("seed", self.seed >= 0),
            ("fusion", self.fusion in FUSIONS),
        ]
        if self.finetune_seeds is not None:
            parse_seeds(self.finetune_seeds)  # a ValueError that quotes the text
        if self.finetune_types is not None:
            unknown = [t for t in self.types if t not in ALL_TYPES]
            if unknown or not self.types:
                raise ValueError(
                    f"FinetuneSettings: finetune_types={self.finetune_types!r} names no scenario type "
                    f"or unknown ones ({', '.join(unknown)}); known: {', '.join(ALL_TYPES)}"
                )
        bad = list(dict.fromkeys(name for name, ok in checks if not ok))
        if bad:
            hint = f" (registered fusions: {', '.join(sorted(FUSIONS))})" if "fusion" in bad else ""
            raise ValueError(f"FinetuneSettings: invalid {', '.join(f'{n}={getattr(self, n)!r}' for n in bad)}{hint}")
        try:  # the pool these settings make (its bounds: stplug.config.MAX_WINDOW, MAX_SLOTS)
            STConfig(interval=min(self.interval, self.window), window=self.window)
        except ConfigError as err:
            raise ValueError(f"FinetuneSettings: {err}") from None
        if self.slot_motion and self.past_view != "own":
            raise ValueError(
                f"FinetuneSettings: slot_motion conditions past frames seen in their own ego frame on the "
                f"ego's motion since; history={self.history!r} already shows them in the present frame"
            )

    @property
    def types(self) -> tuple[str, ...]:
        """The scenario types of ``finetune_types`` (empty when the backbone's own are meant)."""
        return tuple(t.strip() for t in (self.finetune_types or "").split(",") if t.strip())

    @property
    def past_view(self) -> str:
        """The adapter's STConfig.past_view: "current" for re-centred history, else "own"."""
        return PAST_VIEW.get(self.history, "own")

    def to_dict(self) -> dict[str, Any]:
        """Every setting (``given`` left out): what a run record stores and its key hashes."""
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "given"}

    def replace(self, **changes: Any) -> FinetuneSettings:
        """These settings with ``changes``. A change of recipe or backbone re-resolves every setting that was not
        set explicitly (``given``) from the new recipe and backbone."""
        unknown = sorted(set(changes) - {f.name for f in fields(self)} - {"given"})
        if unknown:
            raise ValueError(f"FinetuneSettings has no setting {', '.join(map(repr, unknown))}")
        given = frozenset(self.given or ()) | (set(changes) & set(SETTINGS))
        if {"recipe", "backbone"} & set(changes):
            kept = {name: getattr(self, name) for name in given if name not in changes}
            plain = {
                f.name: getattr(self, f.name) for f in fields(self) if f.name not in SETTINGS and f.name != "given"
            }
            return FinetuneSettings(**{**plain, **kept, **changes, "given": given})
        return replace_fields(self, **changes, given=given)


# ------------------------------------------------------------------------------ --set, --grid, --list-settings
def typed_value(name: str, text: str) -> Any:
    """A setting's value from text, typed as its BASE default (booleans from yes/no words)."""
    if name in DATA_SETTINGS:
        return text
    if name not in SETTINGS:
        raise ValueError(
            f"{name!r} is not a fine-tuning setting; known: {', '.join([*SETTINGS, *DATA_SETTINGS])} "
            "(stplug finetune --list-settings says what each means)"
        )
    default = BASE[name]
    if isinstance(default, bool):
        flag = yes_no(text)
        if flag is None:
            raise ValueError(f"setting {name!r}: {text!r} is not a yes/no value ({YES_NO_WORDS})")
        return flag
    if isinstance(default, (int, float)):
        try:
            return type(default)(text)
        except ValueError:
            raise ValueError(f"setting {name!r}: {text!r} is not a {type(default).__name__}") from None
    return text


def setting_changes(name: str, text: str) -> dict[str, Any]:
    """``name=text`` of --set or a --grid axis as FinetuneSettings fields. ``comfort`` also takes ``off``
    (the term's weight 0); ``hinge`` / ``relative`` switch it on at COMFORT_ON_WEIGHT unless the weight is set."""
    name = name.strip().replace("-", "_")
    text = text.strip()
    if name == "comfort":
        if text == "off":
            return {"comfort_weight": 0.0}
        if text not in COMFORT_CHOICES:
            raise ValueError(f"setting 'comfort': {text!r} is not one of off, {', '.join(COMFORT_CHOICES)}")
        return {"comfort": text, "comfort_weight": COMFORT_ON_WEIGHT}
    return {name: typed_value(name, text)}


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """Repeated ``--set key=value`` -> FinetuneSettings changes (an explicit comfort_weight wins over comfort)."""
    changes: dict[str, Any] = {}
    pairs = []
    for item in items or []:
        name, equals, value = item.partition("=")
        if not equals or not name.strip():
            raise ValueError(f"--set {item!r}: expected key=value (stplug finetune --list-settings lists the keys)")
        pairs.append((name, value))
    for name, value in sorted(pairs, key=lambda p: p[0].strip().replace("-", "_") == "comfort_weight"):
        changes.update(setting_changes(name, value))
    return changes


def settings_table(backbone: str | None = None) -> str:
    """Every setting, its meaning and each recipe's value (for ``backbone``'s part of the recipes when given)."""
    shown = backbone or backbone_names()[0]
    values = {name: recipe_values(name, shown) for name in RECIPES}
    width = max(map(len, SETTINGS))
    head = f"{'setting':<{width}}  " + "  ".join(f"{r:<10}" for r in RECIPES) + "  meaning"
    lines = [f"fine-tuning settings (recipes as for backbone {shown!r}; --set key=value, --grid key=v1,v2):", head]
    for name, (_, meaning) in SETTINGS.items():
        cells = "  ".join(f"{_shown(values[r][name]):<10}" for r in RECIPES)
        lines.append(f"{name:<{width}}  {cells}  {meaning}")
    lines += [
        f"{name:<{width}}  " + "  ".join(f"{'-':<10}" for _ in RECIPES) + f"  {meaning}"
        for name, meaning in DATA_SETTINGS.items()
    ]
    lines.append("recipes: " + "; ".join(f"{r.name}: {r.description}" for r in RECIPES.values()))
    return "\n".join(lines)


def _shown(value: Any) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    return f"{value:g}" if isinstance(value, float) else str(value)


class ListSettings(argparse.Action):
    """``--list-settings``: print the settings table (for the --backbone given before it) and exit."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        print(settings_table(getattr(namespace, "backbone", None)))
        parser.exit()
