"""The PlanTF-like planner of examples/plantf: a package that is not part of stplug, installed from its own folder,
registered by its entry point, and taken through train-backbone, finetune, eval, openloop and ablate unchanged."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from torch.utils.data import default_collate

import stplug
from stplug.recipes.backbone import get_backbone
from stplug.recipes.cli import main
from stplug.sim import generate_log, make_scenario
from stplug.tap_registry import load_entry_points

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "plantf"
GUIDE = ROOT / "docs" / "guide" / "backbones.md"
TESTED_BLOCK = "<!-- tested: tests/test_plantf_example.py"


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The example pip-installed from its own folder into a folder of its own, which is put on sys.path (worker
    processes inherit it); its entry point is then what registers "plantf"."""
    target = tmp_path_factory.mktemp("site-packages")
    done = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "--no-index", "--quiet",
         "--target", str(target), str(EXAMPLE)],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert list(target.glob("stplug_plantf-*.dist-info/entry_points.txt")), sorted(p.name for p in target.iterdir())
    sys.path.insert(0, str(target))
    try:
        assert "plantf" in load_entry_points()
        yield target
    finally:
        sys.path.remove(str(target))


def test_the_package_builds_on_the_interface_alone() -> None:
    """Nothing in it reaches into a bundled backbone: only the core, the world and the documented helpers."""
    sources = {p.name: p.read_text() for p in (EXAMPLE / "stplug_plantf").glob("*.py")}
    assert {"glue.py", "model.py", "features.py", "data.py", "planner.py", "train.py", "checkpoint.py"} <= set(sources)
    for name, text in sources.items():
        assert not re.search(r"^(from|import) stplug\.(backbones\.(pluto|pgp)|adapters)", text, re.MULTILINE), name


def test_its_tap_has_no_reference_line_axis_and_a_fresh_adapter_is_the_planner(installed: Path) -> None:
    record = get_backbone("plantf")
    assert record.tap.planning.layout.text == "b m d" and record.weights is not None and record.weights.exists()
    planner = record.load(record.weights)
    logs = [generate_log(make_scenario("following_lane_with_lead", 300, duration=2.0))]
    examples = record.samples(logs, (-10,), 0, "own")
    assert set(examples[0]) >= {"inputs", "target", "target_mask", "past", "past_valid"}
    assert examples[0]["target"].shape == (80, 4) and not examples[0]["past_valid"][-10]  # before the log's start
    batch = default_collate([e["inputs"] for e in examples[:4]])
    model = stplug.attach(planner)  # the tap registered by the package
    with torch.no_grad():
        wrapped, own = model(batch), planner(batch)
    assert torch.equal(wrapped["trajectory"], own["trajectory"]) and torch.equal(
        wrapped["probability"], own["probability"]
    )
    copies = record.samples(logs, (), 1, "own")  # each example and a perturbed copy, its target recovering
    assert len(copies) == 2 * len(examples) and torch.equal(copies[0]["target"], examples[0]["target"])
    moved, logged = copies[1]["target"], examples[0]["target"]
    assert not torch.equal(moved, logged) and float(moved[0, :2].norm()) < 3.0  # it leaves the moved pose
    with pytest.raises(ValueError, match="holds no PlanTF-like weights"):
        record.load(get_backbone("pluto").weights)


def test_the_guide_commands_run_as_written(
    installed: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    block = GUIDE.read_text().split(TESTED_BLOCK, 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    commands = [shlex.split(line) for line in block.splitlines() if line.startswith("stplug ")]
    assert [c[1] for c in commands] == ["train-backbone", "finetune", "eval", "openloop"]
    for command in commands:
        main(command[1:])
    out = capsys.readouterr().out
    assert (tmp_path / "plantf_tiny.safetensors").exists()
    config = json.loads((tmp_path / "plantf-adapter" / "adapter" / "adapter_config.json").read_text())
    assert "PlanTFPlanner" in json.dumps(config)
    assert re.search(r"adapter\b", out) and "following_lane_with_lead" in out, out[-3000:]


def test_ablate_quick_runs_on_it(installed: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    main(["ablate", "--backbone", "plantf", "--quick", "--versus", "interval=20", "--out", str(tmp_path / "grid")])
    records = [json.loads(p.read_text()) for p in sorted((tmp_path / "grid" / "runs").glob("*.json"))]
    assert sorted(r["kind"] for r in records) == ["adapter"] * 4 + ["backbone"]
    assert {r["settings"]["backbone"] for r in records if r["kind"] == "adapter"} == {"plantf"}
    table = (tmp_path / "grid" / "ablation.md").read_text()
    assert "| interval=10 | 2 |" in table and "| configuration - interval=20 |" in table
