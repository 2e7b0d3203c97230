"""`stplug demo --quick` end to end with the shipped backbone, and the shipped weights themselves."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from stplug.backbones.pluto.checkpoint import SHIPPED_SMALL, load_planner

MAX_SHIPPED_BYTES = 5 * 2**20


def test_shipped_weights_load_and_plan_a_valid_trajectory() -> None:
    assert SHIPPED_SMALL.is_file() and SHIPPED_SMALL.stat().st_size < MAX_SHIPPED_BYTES
    from stplug.backbones.pluto import SMALL
    from stplug.backbones.pluto.planner import PlutoSimPlanner

    from stplug.sim import generate_log, make_scenario

    planner = load_planner(SHIPPED_SMALL)
    assert planner.cfg.d == 64 and not planner.training
    # the shipped file is the small preset as `stplug train-backbone` trains it: plans along each reference line
    assert planner.cfg == SMALL and planner.cfg.trajectory_frame == "reference"
    log = generate_log(make_scenario("following_lane_with_lead", 0, duration=1.0))
    plan = PlutoSimPlanner(planner).plan([log.observation(log.start)], ["x"])[0]
    assert plan.shape == (80, 3) and np.isfinite(plan).all()
    speed = np.linalg.norm(np.diff(plan[:, :2], axis=0), axis=1) / 0.1
    assert plan[-1, 0] > 10.0 and speed.max() < 40.0  # drives forward at a road speed


def test_demo_quick_writes_its_report(tmp_path: Path) -> None:
    env = dict(os.environ, STPLUG_CACHE=str(tmp_path / "cache"), PYTHONUNBUFFERED="1")
    out = tmp_path / "report"
    done = subprocess.run(
        [sys.executable, "-m", "stplug", "demo", "--quick", "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    table = (out / "closed_loop.md").read_text()
    planners = (
        "log_replay",
        "idm",
        "expert",
        "backbone",
        "backbone+adapter",
        "adapter_no_history",
        "backbone_no_acceleration",
    )  # the default adapters do not see the acceleration: the backbone so, too
    for planner in planners:
        assert f"| {planner} | NR |" in table and f"| {planner} | R |" in table
    assert "adapter - backbone" in table and "adapter - adapter without history" in table
    assert "adapter - backbone shown no acceleration" in table
    assert "paired bootstrap interval" in table
    assert "| SCT | Switches/10s | Disagreement m | Red-light runs | errors |" in table  # beside the score
    assert "consistency (not in the score): Switches/10s " in table  # with paired intervals
    points = table.split("## Where the points go")[1].split("## Per scenario type")[0]
    assert "| Score | Collisions |" in points and all(f"| {planner} | R |" in points for planner in planners)
    assert (out / "closed_loop.csv").read_text().count("\n") == 1 + len(planners) * 2 * 3
    control = json.loads((out / "no_history" / "adapter" / "adapter_config.json").read_text())
    assert control["config"]["interval"] == 20
    assert control["config"]["observation_views"] == ["ego-acceleration-hidden"]  # driven so wherever it goes
    assert (out / "adapter" / "adapter_config.json").is_file()
    assert (out / "training.png").is_file() and (out / "backbone_vs_adapter.gif").is_file()
    assert f"{out}: trainable params:" in done.stdout and f"{out / 'no_history'}: trainable params:" in done.stdout
    printed = done.stdout.splitlines()  # the headline, not the full tables: those are in the report
    assert printed[-1] == f"report: {out / 'closed_loop.md'} (full tables; every scenario in closed_loop.csv)"
    assert any(line.startswith("backbone+adapter ") for line in printed)
    assert any(line.startswith("reactive: adapter - backbone = ") for line in printed)
    assert "## Per scenario type" not in done.stdout and len(printed) < 40


def test_finetune_stage_writes_an_adapter_that_loads_and_differs_from_the_backbone(tmp_path: Path) -> None:
    import json

    import torch
    from stplug.backbones.pluto.planner import PlutoSimPlanner

    import stplug
    from stplug.sim import generate_log, make_scenario

    env = dict(os.environ, STPLUG_CACHE=str(tmp_path / "cache"))
    out = tmp_path / "tuned"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "stplug",
            "finetune",
            "--set",
            "finetune_types=following_lane_with_lead",
            "--set",
            "finetune_seeds=200",
            "--epochs",
            "1",
            "--out",
            str(out),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    assert len(json.loads((out / "training.json").read_text())) == 1
    model = stplug.load_adapter(load_planner(SHIPPED_SMALL), out / "adapter")
    log = generate_log(make_scenario("following_lane_with_lead", 3, duration=1.0))
    obs = [log.observation(log.start + 10)]
    torch.manual_seed(0)
    adapted = PlutoSimPlanner(model).plan(obs, ["a"])
    alone = PlutoSimPlanner(load_planner(SHIPPED_SMALL)).plan(obs, ["a"])
    assert np.isfinite(adapted).all() and np.abs(adapted - alone).max() > 1e-4


def test_shipped_pgp_weights_load_and_plan() -> None:
    from stplug.backbones.pgp.checkpoint import SHIPPED_SMALL as PGP_WEIGHTS
    from stplug.backbones.pgp.checkpoint import load_planner as load_pgp
    from stplug.backbones.pgp.planner import PGPSimPlanner

    from stplug.sim import generate_log, make_scenario

    assert PGP_WEIGHTS.is_file() and PGP_WEIGHTS.stat().st_size < MAX_SHIPPED_BYTES
    planner = load_pgp(PGP_WEIGHTS)
    assert planner.cfg.samples == 1000 and not planner.training
    log = generate_log(make_scenario("starting_straight_intersection_traversal", 0, duration=1.0))
    plan = PGPSimPlanner(planner).plan([log.observation(log.start)], ["x"])[0]
    assert plan.shape == (80, 3) and np.isfinite(plan).all() and plan[-1, 0] > 5.0  # drives forward


def test_pgp_demo_quick_writes_the_commonroad_table(tmp_path: Path) -> None:
    env = dict(os.environ, STPLUG_CACHE=str(tmp_path / "cache"), PYTHONUNBUFFERED="1")
    out = tmp_path / "report"
    from stplug.sim.commonroad import bundled_files

    files = [str(f) for f in bundled_files()]
    assert len(files) == 4  # shipped with the package
    done = subprocess.run(
        [sys.executable, "-m", "stplug", "demo", "--backbone", "pgp", "--quick", "--out", str(out)],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    table = (out / "closed_loop.md").read_text()
    for planner in ("CA", "N-CA", "PGP", "L-PGP"):
        assert f"| {planner} | R | 3 |" in table
    assert "DIST: L-PGP - PGP" in table and "JERK: L-PGP - PGP" in table and "exact two-sided binomial" in table
    assert "mode_switches_per_10s: L-PGP - PGP" in table and "plan_disagreement_m: L-PGP - PGP" in table
    assert (out / "closed_loop.csv").read_text().count("\n") == 1 + 4 * (3 + 1)  # --quick: the first shipped file
    assert done.stdout.splitlines()[-1] == f"report: {out / 'closed_loop.md'} (every scene in closed_loop.csv)"
    config = json.loads((out / "adapter" / "adapter_config.json").read_text())
    assert config["config"]["train_modules"] == ["decoder"]
    assert (out / "backbone_vs_adapter.gif").is_file()
