"""The installed package: sub-package mapping, package data, the CLI."""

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


def test_the_real_commonroad_files_ship_with_their_licence() -> None:
    from stplug.sim.commonroad import BUNDLED_FOLDER, bundled_files

    assert [f.name for f in bundled_files()] == [
        "DEU_A9-3_1_T-1.xml",
        "FRA_Anglet-1_1_T-1.xml",
        "USA_Peach-4_8_T-1.xml",
        "USA_US101-3_3_T-1.xml",
    ]
    assert "BSD 3-Clause" in (BUNDLED_FOLDER / "LICENSE-commonroad-io.txt").read_text()
    assert sum(f.stat().st_size for f in bundled_files()) < 2**20  # small enough to ship


def test_cli_lists_fusions(tmp_path: Path) -> None:
    done = subprocess.run(["stplug", "info"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "fusions: attention, sum" in done.stdout


def test_ci_runs_the_readme_test_command() -> None:
    root = Path(__file__).resolve().parents[1]
    readme = (root / "README.md").read_text()
    block = readme.split("## Test", 1)[1].split("```bash", 1)[1].split("```", 1)[0].strip()
    ci_lines = [line for line in (root / ".ci" / "run").read_text().splitlines() if line and not line.startswith("#")]
    assert ci_lines[-1] == block
