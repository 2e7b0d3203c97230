"""Named recipes are the one source of fine-tuning defaults: FinetuneSettings, the command line, --set,
--list-settings and the grid axes all resolve through stplug.recipes.settings."""

from __future__ import annotations

import argparse
import dataclasses

import pytest
import stplug.adapters.pgp  # noqa: F401  (registers the PGP-like backbone)
from stplug.adapters.pluto import BACKBONE
from stplug.adapters.pluto import RECIPES as PLUTO_RECIPES
from stplug.backbones.pluto.model import TINY, PlutoPlanner

from stplug.recipes.finetune import add_arguments, resolve, settings_or_exit
from stplug.recipes.settings import BASE, RECIPES, SETTINGS, FinetuneSettings, parse_set, recipe_values, settings_table


def _settings(argv: list[str]) -> FinetuneSettings:
    parser = argparse.ArgumentParser(prog="stplug finetune")
    add_arguments(parser)
    return settings_or_exit(parser, parser.parse_args(argv))


def test_a_setting_comes_from_the_recipe_then_the_backbone_part_then_base() -> None:
    assert PLUTO_RECIPES == {"default": {"speed_weight": 1.0, "hide_ego_acceleration": True, "clearance_weight": 3.0}}
    pluto = FinetuneSettings()
    assert (pluto.recipe, pluto.speed_weight, pluto.clearance_weight, pluto.hide_ego_acceleration) == (
        "default",
        1.0,
        3.0,
        True,
    )
    assert pluto.epochs == BASE["epochs"] == 5 and pluto.interval == 10 and pluto.comfort_weight == 0.0
    pgp = FinetuneSettings(backbone="pgp")
    assert (pgp.speed_weight, pgp.clearance_weight, pgp.hide_ego_acceleration) == (0.0, 0.0, False)
    resolve(pgp)  # its own defaults pass its own checks
    paper = FinetuneSettings(recipe="paper")
    assert (
        paper.decoder_layers,
        paper.comfort,
        paper.comfort_weight,
        paper.comfort_smoothing,
        paper.train_heads,
        paper.history,
        paper.speed_weight,
        paper.clearance_weight,
        paper.hide_ego_acceleration,
    ) == (4, "relative", 1.0, "none", True, "recentred", 0.0, 0.0, False)
    assert paper.past_view == "current"
    pgp_paper = FinetuneSettings(backbone="pgp", recipe="paper")  # L-PGP: no comfort term, its own past frames
    assert (pgp_paper.comfort_weight, pgp_paper.history, pgp_paper.decoder_layers) == (0.0, "replay", 4)
    resolve(pgp_paper)


def test_an_explicit_value_wins_and_is_remembered_across_a_recipe_change() -> None:
    assert FinetuneSettings(clearance_weight=0.0).clearance_weight == 0.0
    mine = FinetuneSettings(epochs=2)
    assert mine.given == {"epochs"}
    paper = mine.replace(recipe="paper")
    assert paper.epochs == 2 and paper.decoder_layers == 4 and paper.speed_weight == 0.0
    back = paper.replace(recipe="default")
    assert back == mine
    assert FinetuneSettings().replace(backbone="pgp").speed_weight == 0.0  # the new backbone's part
    assert FinetuneSettings(speed_weight=0.3).replace(backbone="pgp").speed_weight == 0.3  # set by hand: kept
    same = FinetuneSettings().replace(interval=20)
    assert same == dataclasses.replace(FinetuneSettings(), interval=20) and same.speed_weight == 1.0
    with pytest.raises(ValueError, match="no setting 'no_such_setting'"):
        FinetuneSettings().replace(no_such_setting=1)


def test_bad_settings_are_refused_naming_them() -> None:
    with pytest.raises(ValueError, match="no recipe 'nonesuch'"):
        FinetuneSettings(recipe="nonesuch")
    with pytest.raises(ValueError, match="no backbone 'nonesuch' is registered"):
        FinetuneSettings(backbone="nonesuch")
    with pytest.raises(ValueError, match="speed_weight=-1"):
        FinetuneSettings(speed_weight=-1.0)
    with pytest.raises(ValueError, match=r"lr=nan"):
        FinetuneSettings(lr=float("nan"))
    with pytest.raises(ValueError, match="fusion='nope'.*registered fusions: attention, sum"):
        FinetuneSettings(fusion="nope")
    with pytest.raises(ValueError, match="clearance"):  # the PGP-like loss has no single plan for the term
        resolve(FinetuneSettings(backbone="pgp", clearance_weight=3.0))
    with pytest.raises(ValueError, match="slot_motion"):
        FinetuneSettings(recipe="paper", slot_motion=True)  # re-centred past frames already sit in the present frame


def test_set_and_the_options_reach_the_settings() -> None:
    assert parse_set(["lr=5e-4", "slot_motion=yes", "window=30"]) == {"lr": 5e-4, "slot_motion": True, "window": 30}
    assert parse_set(["comfort=hinge"]) == {"comfort": "hinge", "comfort_weight": 1.0}
    assert parse_set(["comfort_weight=0.5", "comfort=hinge"])["comfort_weight"] == 0.5  # the weight wins
    for bad, message in (
        (["nonesuch=1"], "'nonesuch' is not a fine-tuning setting"),
        (["epochs=two"], "'two' is not a int"),
        (["slot_motion=maybe"], "not a yes/no value"),
        (["lr"], "expected key=value"),
        (["comfort=loud"], "not one of off, hinge, relative"),
    ):
        with pytest.raises(ValueError, match=message):
            parse_set(bad)
    s = _settings(["--interval", "5", "--comfort", "hinge", "--set", "comfort_weight=0.25", "--set", "lr=2e-4"])
    assert (s.interval, s.comfort, s.comfort_weight, s.lr) == (5, "hinge", 0.25, 2e-4)
    assert _settings(["--recipe", "paper", "--no-train-heads"]).train_heads is False
    assert _settings(["--comfort", "off", "--recipe", "paper"]).comfort_weight == 0.0
    assert _settings(["--backbone", "pgp"]).speed_weight == 0.0
    with pytest.raises(SystemExit):  # the PGP-like backbone's loss has no supervised plan for the term
        _settings(["--backbone", "pgp", "--set", "speed_weight=1"])
    with pytest.raises(SystemExit):
        _settings(["--set", "epochs=0"])


def test_the_settings_table_lists_every_setting_with_each_recipes_value() -> None:
    table = settings_table("pluto")
    for name in SETTINGS:
        assert name in table
    row = next(line for line in table.splitlines() if line.startswith("decoder_layers"))
    assert row.split()[1:3] == ["1", "4"]  # default, paper
    row = next(line for line in table.splitlines() if line.startswith("clearance_weight"))
    assert row.split()[1:3] == ["3", "0"]
    assert set(recipe_values("default", "pluto")) == set(SETTINGS)
    assert list(RECIPES) == ["default", "paper"]


def test_the_fine_tuning_loss_takes_the_recipes_terms() -> None:
    planner = PlutoPlanner(TINY)
    loss = BACKBONE.loss(planner, FinetuneSettings())
    assert (loss.speed_weight, loss.clearance_weight, loss.comfort_weight) == (1.0, 3.0, 0.0)
    paper = BACKBONE.loss(planner, FinetuneSettings(recipe="paper"))
    assert (paper.speed_weight, paper.comfort, paper.comfort_weight, paper.comfort_smoothing) == (
        0.0,
        "relative",
        1.0,
        "none",
    )


def test_a_backbone_may_only_name_recipes_and_settings_that_exist() -> None:
    with pytest.raises(ValueError, match="recipes names 'fast'"):
        dataclasses.replace(BACKBONE, recipes={"fast": {"epochs": 1}})
    with pytest.raises(ValueError, match=r"names \['nonesuch'\]"):
        dataclasses.replace(BACKBONE, recipes={"default": {"nonesuch": 1}})
