"""--backbone takes a registered name or ``package.module:attribute``: a Backbone record from a package of one's
own, found again by the same text in every worker process; anything else is refused, naming what was found."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
from stplug.adapters.pluto import BACKBONE as PLUTO
from stplug.adapters.pluto import TAP

from stplug.recipes.backbone import backbone_names, get_backbone
from stplug.recipes.settings import FinetuneSettings

USER_MODULE = """
import dataclasses

from stplug.adapters.pluto import BACKBONE

MINE = dataclasses.replace(BACKBONE, name="mine", recipes={"default": {"speed_weight": 0.5}})
NOT_A_RECORD = 42
"""


@pytest.fixture
def user_package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    (tmp_path / "my_planners.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    return tmp_path


def test_a_record_is_imported_by_module_and_attribute_and_named_by_that_text(user_package: Path) -> None:
    record = get_backbone("my_planners:MINE")
    assert record.name == "my_planners:MINE" and record.load is PLUTO.load and record.weights == PLUTO.weights
    assert get_backbone("my_planners:MINE") is record  # imported once
    settings = FinetuneSettings(backbone="my_planners:MINE")
    assert settings.speed_weight == 0.5 and settings.clearance_weight == 0.0  # its own part of the recipe
    assert get_backbone("stplug.adapters.pluto:BACKBONE").drive is PLUTO.drive


def test_unknown_or_wrong_backbones_are_refused_naming_what_was_found(user_package: Path) -> None:
    registered = ", ".join(backbone_names())  # the bundled ones, and any a package installed here announces
    assert {"pgp", "pluto"} <= set(registered.split(", "))
    with pytest.raises(ValueError, match=rf"no backbone 'nope' is registered \(registered: {registered}; or name"):
        get_backbone("nope")
    with pytest.raises(ValueError, match="module 'no_such_module' cannot be imported"):
        get_backbone("no_such_module:X")
    with pytest.raises(ValueError, match="module 'my_planners' has no attribute 'OTHER'"):
        get_backbone("my_planners:OTHER")
    with pytest.raises(ValueError, match="expected a stplug.recipes.backbone.Backbone record, found int"):
        get_backbone("my_planners:NOT_A_RECORD")
    with pytest.raises(ValueError, match="expected a registered name or package.module:attribute"):
        get_backbone("my_planners:")
    with pytest.raises(ValueError, match="its drive must be callable, got str"):
        dataclasses.replace(PLUTO, drive="PlutoSimPlanner")


def test_a_backbone_of_ones_own_drives_in_worker_processes(
    user_package: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Worker processes find the record again by its text (spawned: they import the module themselves)."""
    from stplug.recipes.backbone import DrivenPlanner
    from stplug.recipes.cli import main
    from stplug.recipes.workers import evaluate_in_workers
    from stplug.sim import generate_log, make_scenario

    logs = [generate_log(make_scenario("following_lane_with_lead", seed, duration=1.0)) for seed in (0, 1)]
    rows = evaluate_in_workers({"mine": DrivenPlanner("my_planners:MINE", PLUTO.weights)}, logs, 2)
    assert [(r.planner, r.scenario) for r in rows if r.reactive] == [
        ("mine", "following_lane_with_lead-0"),
        ("mine", "following_lane_with_lead-1"),
    ]
    assert all(r.error is None for r in rows)
    with pytest.raises(SystemExit):
        main(["finetune", "--backbone", "my_planners:NOT_A_RECORD"])
    assert capsys.readouterr().err.strip().endswith("found int (see stplug finetune --help)")


def test_a_minimal_record_fine_tunes_with_the_registered_tap_and_the_default_loss(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """load, samples and drive (and a weight file) are all a backbone must supply: the tap is the registered one,
    the loss PlanningLoss with the settings' terms; phase 1 is refused, naming the parts it would need."""
    from stplug.losses import PlanningLoss
    from stplug.recipes.backbone import Backbone, register_backbone
    from stplug.recipes.finetune import finetune_adapter, resolve
    from stplug.recipes.train_backbone import build_parser

    minimal = Backbone(name="minimal", load=PLUTO.load, samples=PLUTO.samples, drive=PLUTO.drive)
    register_backbone(minimal)
    with pytest.raises(ValueError, match="backbone 'minimal' ships no weights: give its weight file"):
        resolve(FinetuneSettings(backbone="minimal"))
    register_backbone(dataclasses.replace(minimal, weights=PLUTO.weights))
    settings = FinetuneSettings(backbone="minimal", epochs=1, finetune_seeds="100", clearance_weight=0.0,
                                finetune_types="following_lane_with_lead")  # fmt: skip
    backbone, weights, _ = resolve(settings)
    loss = backbone.fine_tuning_loss(backbone.load(weights), settings)
    assert type(loss) is PlanningLoss and loss.comfort_weight == 0.0 and loss.channels == TAP.channels
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    done = finetune_adapter(settings, tmp_path / "out", duration=1.0, progress=False)
    assert done.samples > 0 and (tmp_path / "out" / "adapter" / "adapter_config.json").is_file()
    assert "imitation" in done.result.history[0] and "clearance" not in done.result.history[0]
    with pytest.raises(ValueError, match="has no phase-1 training: its record lacks new, train, save, default_preset"):
        build_parser("minimal")
