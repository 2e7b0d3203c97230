"""The installed package: sub-package mapping, the example script, the CLI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def run(code: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_backbones_and_adapters_only_under_stplug(tmp_path: Path) -> None:
    assert run("import stplug.backbones, stplug.adapters", tmp_path).returncode == 0
    for name in ("backbones", "adapters"):
        done = run(f"import {name}; print({name}.__file__)", tmp_path)
        assert done.returncode != 0 or "stplug" not in done.stdout, f"'import {name}' reached our folder"
        assert "ModuleNotFoundError" in done.stderr or "site-packages" in done.stdout


def test_quickstart_example_runs(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "stplug.quickstart", "--examples", "32", "--epochs", "1", "--pretrain-epochs", "1"],
        cwd=tmp_path, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "trainable params:" in done.stdout
    assert "epoch 1: loss" in done.stdout and "max |wrapped - backbone| at init: 0\n" in done.stdout
    assert "reloaded adapter: max difference 0\n" in done.stdout


def test_cli_lists_fusions(tmp_path: Path) -> None:
    done = subprocess.run(["stplug", "info"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "fusions: attention, difference, sum" in done.stdout


def test_ci_runs_the_readme_test_command() -> None:
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    block = readme.split("## Test", 1)[1].split("```bash", 1)[1].split("```", 1)[0].strip()
    ci_lines = [l for l in (root / ".ci" / "run").read_text().splitlines() if l and not l.startswith("#")]
    assert ci_lines[-1] == block
