"""A backbone's own fine-tuning defaults (Backbone.finetune_defaults): the Pluto-like backbone fine-tunes with the
speed-profile and clearance terms and the ego's acceleration hidden unless told otherwise, the PGP-like backbone
(whose loss refuses both terms) without."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

import stplug.adapters.pgp  # noqa: F401  (registers the PGP-like backbone)
from stplug.adapters.pluto import BACKBONE, FINETUNE_DEFAULTS
from stplug.backbones.pluto.model import TINY, PlutoPlanner
from stplug.recipes.ablate import EvalSet, Run
from stplug.recipes.finetune import FinetuneSettings, add_arguments, resolve, settings_or_exit
from stplug.recipes.registry import FINETUNE_DEFAULTED, get_backbone


def _settings(argv: list[str]) -> FinetuneSettings:
    parser = argparse.ArgumentParser(prog="stplug finetune")
    add_arguments(parser)
    return settings_or_exit(parser, parser.parse_args(argv))


def test_each_backbone_fills_in_its_own_default_and_an_explicit_value_wins() -> None:
    assert FINETUNE_DEFAULTS == {"speed_weight": 1.0, "hide_ego_acceleration": True, "clearance_weight": 3.0}
    assert FinetuneSettings().clearance_weight == 3.0  # pluto: the clearance term (stplug.losses.clearance)
    assert FinetuneSettings(backbone="pgp").clearance_weight == 0.0  # its loss has no supervised plan for it
    assert FinetuneSettings(clearance_weight=0.0).clearance_weight == 0.0
    resolve(FinetuneSettings(backbone="pgp"))  # accepted with its own defaults
    with pytest.raises(ValueError, match="clearance"):
        resolve(FinetuneSettings(backbone="pgp", clearance_weight=3.0))
    assert FinetuneSettings().hide_ego_acceleration is True  # pluto: the acceleration hidden (stplug.sim.ego_view)
    assert FinetuneSettings(backbone="pgp").hide_ego_acceleration is False  # its features never read it
    assert FinetuneSettings(hide_ego_acceleration=False).hide_ego_acceleration is False
    assert FinetuneSettings().speed_weight == 1.0  # pluto, the default backbone
    assert FinetuneSettings(backbone="pgp").speed_weight == 0.0  # pgp names no default: the term's "off"
    assert FinetuneSettings(speed_weight=0.0).speed_weight == 0.0
    assert FinetuneSettings(speed_weight=0.3).to_dict()["speed_weight"] == 0.3
    resolve(FinetuneSettings(backbone="pgp"))  # accepted: its check refuses any speed term above 0
    with pytest.raises(ValueError, match="speed-profile"):
        resolve(FinetuneSettings(backbone="pgp", speed_weight=1.0))
    with pytest.raises(ValueError, match="no backbone 'nonesuch' is registered"):
        FinetuneSettings(backbone="nonesuch")
    with pytest.raises(ValueError, match="speed_weight=-1"):
        FinetuneSettings(speed_weight=-1.0)


def test_the_command_line_leaves_the_default_to_the_backbone() -> None:
    assert _settings([]).speed_weight == 1.0
    assert _settings(["--speed-weight", "0"]).speed_weight == 0.0
    assert _settings(["--speed-weight", "0.3"]).speed_weight == 0.3
    assert _settings(["--backbone", "pgp"]).speed_weight == 0.0
    assert _settings([]).hide_ego_acceleration is True
    assert _settings(["--no-hide-ego-acceleration"]).hide_ego_acceleration is False
    assert _settings(["--backbone", "pgp"]).hide_ego_acceleration is False
    assert _settings(["--backbone", "pgp", "--hide-ego-acceleration"]).hide_ego_acceleration is True
    assert _settings([]).clearance_weight == 3.0
    assert _settings(["--clearance-weight", "0"]).clearance_weight == 0.0
    assert _settings(["--backbone", "pgp"]).clearance_weight == 0.0
    with pytest.raises(SystemExit):  # the PGP-like backbone's loss has no supervised plan for the term
        _settings(["--backbone", "pgp", "--speed-weight", "1"])
    parser = argparse.ArgumentParser(prog="stplug finetune")
    add_arguments(parser)
    assert "backbone's own: pgp 0, pluto 1" in " ".join(parser.format_help().split())  # read from the records
    assert "backbone's own: pgp off, pluto on" in " ".join(parser.format_help().split())
    assert "backbone's own: pgp 0, pluto 3" in " ".join(parser.format_help().split())


def test_the_default_fine_tuning_loss_carries_the_speed_term() -> None:
    planner = PlutoPlanner(TINY)
    assert BACKBONE.loss(planner, FinetuneSettings()).speed_weight == 1.0
    assert BACKBONE.loss(planner, FinetuneSettings(speed_weight=0.0)).speed_weight == 0.0
    assert BACKBONE.loss(planner, FinetuneSettings()).clearance_weight == 3.0


def test_the_default_run_is_keyed_as_the_runs_measured_with_the_term_set_by_hand() -> None:
    """Runs recorded with ``--grid speed_weight=1`` (and, since 2026-12-24, ``hide_ego_acceleration=true`` and
    ``clearance_weight=3``) before each was the default are the default's runs (reused, not recomputed); runs without
    them keep their own keys."""
    evaluation = EvalSet(("following_lane_with_lead",), (300,))
    default = Run(FinetuneSettings(), evaluation, ("following_lane_with_lead",), "sha")
    assert default.key() == Run(FinetuneSettings(speed_weight=1.0, hide_ego_acceleration=True, clearance_weight=3.0),
                                evaluation, ("following_lane_with_lead",), "sha").key()
    assert Run(FinetuneSettings(clearance_weight=0.0), evaluation, ("following_lane_with_lead",),
               "sha").key() == "d56d1b974f3fe537"  # pinned: the default before the clearance term
    assert Run(FinetuneSettings(hide_ego_acceleration=False, clearance_weight=0.0), evaluation,
               ("following_lane_with_lead",),
               "sha").key() == "6cba949710679a35"  # pinned: the default before the acceleration was hidden
    assert Run(FinetuneSettings(speed_weight=0.0, hide_ego_acceleration=False, clearance_weight=0.0), evaluation, ("following_lane_with_lead",),
               "sha").key() == "b671ff7e097ddbc6"  # the runs without it, as before


def test_a_backbone_may_only_default_the_settings_meant_for_it() -> None:
    assert set(FINETUNE_DEFAULTED) == {"speed_weight", "hide_ego_acceleration", "clearance_weight"}
    with pytest.raises(ValueError, match=r"finetune_defaults names \['epochs'\]"):
        dataclasses.replace(BACKBONE, finetune_defaults={"epochs": 3})
    assert get_backbone("pgp").finetune_default("speed_weight") == 0.0
    with pytest.raises(KeyError, match="'epochs' is not a backbone-defaulted"):
        BACKBONE.finetune_default("epochs")


def test_replace_lets_a_changed_backbone_bring_its_own_defaults() -> None:
    """dataclasses.replace keeps a resolved default across a backbone change; FinetuneSettings.replace does not,
    and keeps a value that was set by hand."""
    pluto = FinetuneSettings()
    assert dataclasses.replace(pluto, backbone="pgp").speed_weight == 1.0  # the trap the method is for
    moved = pluto.replace(backbone="pgp")
    assert moved.backbone == "pgp" and moved.speed_weight == 0.0
    resolve(moved)  # the PGP-like loss accepts it
    assert moved.replace(backbone="pluto").speed_weight == 1.0  # and back
    assert FinetuneSettings(speed_weight=0.3).replace(backbone="pgp").speed_weight == 0.3  # set by hand: kept
    assert pluto.replace(backbone="pgp", speed_weight=0.5).speed_weight == 0.5  # named in the change: wins
    same = pluto.replace(interval=20)
    assert same == dataclasses.replace(pluto, interval=20) and same.speed_weight == 1.0
    for name in FINETUNE_DEFAULTED:  # every backbone-defaulted setting follows, not just the speed weight
        assert getattr(moved, name) == get_backbone("pgp").finetune_default(name)
    with pytest.raises(TypeError):
        pluto.replace(no_such_setting=1)
