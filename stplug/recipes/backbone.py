"""Backbone records: what stplug's drivers need to know of one planner family.

An adapter module (``stplug.adapters.pluto`` for the bundled Pluto-like planner)
builds one ``Backbone`` and calls ``register_backbone``; the drivers look it up by
name (``--backbone``), importing the modules announced under the entry-point group
``stplug.adapters`` on the first miss (stplug.tap_registry.ensure_entry_points, shared with the taps).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from stplug.sim import SCENARIO_TYPES
from stplug.sim.ego_view import hides_ego_acceleration
from stplug.sim.perception import occluded, perception_at
from stplug.tap_registry import ensure_entry_points

from .catalogue import RECIPES, SETTINGS

Example = dict[str, Any]


def _unchanged(planner: Any, samples: list[Example]) -> list[Example]:
    return samples


def _any_settings(settings: Any) -> None:
    return None


@dataclass(frozen=True)
class Backbone:
    """One planner family as the drivers see it (every callable is the backbone's own code).

    name          the ``--backbone`` name
    weights       the shipped weight file (the default ``--weights``)
    presets       ``train-backbone --preset`` name -> model config; ``default_preset`` among them
    new           config -> an untrained planner
    load          weight file -> the frozen planner in eval mode (a clear ValueError for a wrong file)
    save          (planner, path, extra metadata) -> path, atomically
    samples       (logs, past offsets (negative frames; () for none), perturbed copies, past_view) -> training
                  examples {"inputs", "target", "target_mask", "past"?: {offset: inputs},
                  "past_valid"?: {offset: bool}, ...}; past_view "own" (a past frame in its own ego frame) or
                  "current" (re-centred in the present's)
    past_views    the past views its samples and its ``drive`` planner support ("current" needs both)
    train         phase 1: (planner, examples, epochs, batch_size, lr, seed) -> per-epoch logs
    loss          (frozen planner, FinetuneSettings) -> stplug.finetune loss_fn
    check_settings  FinetuneSettings -> None, or a ValueError for settings this backbone refuses (run
                  before any work starts)
    drive         planner or STModel -> a stplug.sim planner (plan(observations, stream_ids))
    heads         modules that ``--train-heads`` trains as copies alongside the adapter
    retrained     modules always trained as copies alongside the adapter, by the backbone's design
                  (the PGP-like decoder, as the paper's L-PGP)
    frozen_cache  (frozen planner, examples) -> examples carrying outputs of the frozen part that
                  never change during fine-tuning (e.g. its scene encoding); default: none
    recipes       its own part of named recipes (stplug.recipes.settings.RECIPES): recipe name -> settings,
                  e.g. the Pluto-like backbone's speed-profile and clearance terms in "default"
    train_seeds, train_epochs, perturbed   the defaults of ``stplug train-backbone``
    train_types   scenario types of its training logs (None: every type); also finetune's default --types
    log_duration  s of each training log (None: the world's default, 15 s)
    protocol      the closed-loop protocol it is evaluated in ("nuplan" or "commonroad")
    """

    name: str
    weights: Path
    presets: Mapping[str, Any]
    default_preset: str
    new: Callable[[Any], Any]
    load: Callable[[Path], Any]
    save: Callable[[Any, Path, Mapping[str, Any]], Path]
    samples: Callable[..., list[Example]]  # (logs, offsets, perturbed, past_view)
    train: Callable[..., list[dict[str, float]]]
    loss: Callable[[Any, Any], Callable[..., Any]]
    drive: Callable[[Any], Any]
    heads: tuple[str, ...] = ()
    retrained: tuple[str, ...] = ()
    past_views: tuple[str, ...] = ("own",)
    frozen_cache: Callable[[Any, list[Example]], list[Example]] = field(default=_unchanged)
    check_settings: Callable[[Any], None] = field(default=_any_settings)
    recipes: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    train_seeds: str = "100-111"
    train_epochs: int = 15
    perturbed: int = 0
    train_types: tuple[str, ...] | None = None
    log_duration: float | None = None
    protocol: str = "nuplan"

    @property
    def log_types(self) -> tuple[str, ...]:
        """The scenario types of its training logs: the default --types of the drivers."""
        return tuple(self.train_types or SCENARIO_TYPES)

    def frozen_model(self, weights: Path, adapter: str | Path | None = None) -> Any:
        """The frozen planner of ``weights``, wrapped by the adapter folder ``adapter`` when one is given."""
        planner = self.load(Path(weights))
        if adapter is None:
            return planner
        import stplug

        return stplug.load_adapter(planner, adapter)

    def driven(
        self,
        model: Any,
        perception_dropout: float | None = None,
        perception_occlusion: bool = False,
        hide_ego_acceleration: bool = False,
    ) -> Any:
        """``model`` as a stplug.sim planner (``drive``), shown every observation through perception dropout of
        that rate when given, line of sight with ``perception_occlusion`` and the ego's acceleration as 0 with
        ``hide_ego_acceleration`` (stplug.sim.perception, stplug.sim.ego_view): how every driver drives a
        learned row. An adapter fine-tuned with the acceleration hidden (its STConfig names
        stplug.sim.ego_view.VIEW) is shown it so whatever ``hide_ego_acceleration`` says."""
        hide = hide_ego_acceleration or hides_ego_acceleration(model)
        return occluded(self.drive(model), perception_at(perception_dropout, perception_occlusion, hide))

    def __post_init__(self) -> None:
        if self.default_preset not in self.presets:
            raise ValueError(
                f"backbone {self.name!r}: default preset {self.default_preset!r} "
                f"is not among its presets {sorted(self.presets)}"
            )
        for recipe, settings in self.recipes.items():
            if recipe not in RECIPES:
                raise ValueError(
                    f"backbone {self.name!r}: recipes names {recipe!r}, which is not a recipe "
                    f"(those are: {', '.join(RECIPES)})"
                )
            unknown = sorted(set(settings) - set(SETTINGS))
            if unknown:
                raise ValueError(
                    f"backbone {self.name!r}: its part of recipe {recipe!r} names {unknown}, which are "
                    "not fine-tuning settings"
                )


@dataclass(frozen=True)
class DrivenPlanner:
    """A picklable planner factory: the registered backbone ``backbone``'s frozen planner of ``weights``
    (wrapped by the adapter folder ``adapter`` when given) as a stplug.sim planner (worker processes
    build their own), its perception losing objects at ``perception_dropout`` when given and those out of
    sight with ``perception_occlusion`` (stplug.sim.perception), shown the ego's acceleration as 0 with
    ``hide_ego_acceleration`` (stplug.sim.ego_view)."""

    backbone: str
    weights: Path
    adapter: Path | None = None
    perception_dropout: float | None = None
    perception_occlusion: bool = False
    hide_ego_acceleration: bool = False

    def __call__(self) -> Any:
        record = get_backbone(self.backbone)
        return record.driven(
            record.frozen_model(self.weights, self.adapter),
            self.perception_dropout,
            self.perception_occlusion,
            self.hide_ego_acceleration,
        )


_BACKBONES: dict[str, Backbone] = {}


def register_backbone(backbone: Backbone) -> None:
    """Make ``backbone`` available to the drivers under ``backbone.name``."""
    if not isinstance(backbone, Backbone):
        raise TypeError(f"register_backbone needs a Backbone, got {type(backbone).__name__}")
    _BACKBONES[backbone.name] = backbone


def backbone_names() -> list[str]:
    """Every registered backbone's name (the announced adapter modules imported first)."""
    ensure_entry_points()
    return sorted(_BACKBONES)


def get_backbone(name: str) -> Backbone:
    """The registered backbone called ``name``; an unknown name is a ValueError listing the known ones."""
    if name not in _BACKBONES:
        ensure_entry_points()
    if name not in _BACKBONES:
        raise ValueError(f"no backbone {name!r} is registered (known: {', '.join(sorted(_BACKBONES)) or 'none'})")
    return _BACKBONES[name]
