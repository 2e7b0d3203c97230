"""``stplug demo``: the paper's central experiment on a laptop.

1. write the held-out evaluation logs in stplug.sim (2 worker processes), and start a worker
   process that scores log replay, IDM and the expert on them;
2. meanwhile load the shipped backbone (frozen) and write fine-tuning logs
   (seeds disjoint from the evaluation's);
3. fine-tune the adapter for 5 epochs (stplug finetune's defaults: sum fusion, interval 10
   over 20 frames, comfort loss, history by replay of the frame 1 s earlier); the backbone
   stays frozen, and with --train-heads copies of its output heads train too
   (the paper's choice);
4. evaluate the backbone and backbone + adapter in closed loop, non-reactive and reactive,
   on the held-out scenarios of every type, next to the worker's rule-based rows;
5. print and write the table, the paired bootstrap 95 % interval of the adapter's score
   difference from the backbone, the training curves, and a GIF of one scenario driven
   by both side by side.
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from stplug.sim import SCENARIO_TYPES, ExpertPlanner, IDMPlanner, Log, LogReplayPlanner, cached_logs, run_closed_loop
from stplug.sim.report import Row, evaluate, markdown_table, write_csv
from stplug.utils import write_file_atomic

from .finetune import add_arguments, finetune_adapter, resolve
from .logs import logs_for, parse_seeds
from .registry import Backbone
from .stats import CONFIDENCE, paired_bootstrap

EVAL_SEEDS = "0-9"
QUICK_TYPES = ("following_lane_with_lead", "starting_left_turn", "waiting_for_pedestrian_to_cross")
QUICK_DURATION = 6.0  # s of closed loop in --quick


def rule_based_rows(jobs: list[tuple[str, int]], duration: float | None) -> list[Row]:
    """Log replay, IDM and the expert on the (cached) logs of ``jobs``: run in a worker process."""
    started = time.perf_counter()
    logs = cached_logs(jobs, duration)
    rows = evaluate({"log_replay": lambda: LogReplayPlanner(logs), "idm": IDMPlanner, "expert": ExpertPlanner},
                    logs, progress=False)
    print(f"rule-based baselines (log replay, IDM, expert) on {len(logs)} scenarios: "
          f"{time.perf_counter() - started:.0f} s in a worker process", file=sys.stderr)
    return rows


def _scores(rows: list[Row], planner: str, reactive: bool) -> dict[str, float]:
    return {r.scenario: r.metrics["score"] for r in rows if r.planner == planner and r.reactive == reactive}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="stplug demo", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 scenario types, 1 seed each, 1 epoch (a smoke run)")
    add_arguments(parser)
    parser.add_argument("--eval-seeds", default=EVAL_SEEDS, help=f"per type (default {EVAL_SEEDS})")
    parser.add_argument("--out", type=Path, default=Path("stplug-demo"))
    args = parser.parse_args(argv)
    backbone = resolve(args)

    started = time.perf_counter()
    types = list(QUICK_TYPES) if args.quick else list(SCENARIO_TYPES)
    ft_seeds = parse_seeds("200" if args.quick else args.finetune_seeds)
    eval_seeds = parse_seeds("0" if args.quick else args.eval_seeds)
    epochs = 1 if args.quick else args.epochs
    duration = QUICK_DURATION if args.quick else None
    held_out = logs_for(types, eval_seeds, "evaluation logs", duration)
    jobs = [(t, s) for t in types for s in eval_seeds]
    # The rule-based rows need no torch: one worker process scores them while this one trains and drives.
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        baselines = pool.submit(rule_based_rows, jobs, duration)
        tuned = finetune_adapter(backbone, args, args.out, types, ft_seeds, epochs, duration)
        model, result = tuned.model, tuned.result
        frozen = backbone.load(args.weights)
        learned = evaluate({"backbone": lambda: backbone.drive(frozen),
                            "backbone+adapter": lambda: backbone.drive(model)}, held_out)
        rows = baselines.result() + learned
    lines = []
    for reactive in (False, True):
        a, b = _scores(rows, "backbone+adapter", reactive), _scores(rows, "backbone", reactive)
        keys = sorted(a)
        mean, lo, hi = paired_bootstrap(np.array([a[k] for k in keys]), np.array([b[k] for k in keys]))
        lines.append(f"{'reactive' if reactive else 'non-reactive'}: adapter - backbone = {mean:+.2f} "
                     f"({CONFIDENCE:.0%} paired bootstrap interval {lo:+.2f} .. {hi:+.2f}, {len(keys)} scenarios)")
    command = "stplug demo " + " ".join(sys.argv[2:] if argv is None else argv)
    text = (f"# stplug demo\n\n`{command}`: {len(held_out)} held-out scenarios (seeds {eval_seeds[0]}..{eval_seeds[-1]} "
            f"per type), fine-tuned on {tuned.samples} samples from {tuned.logs} logs, {epochs} epochs, "
            f"{time.perf_counter() - started:.0f} s.\n\n{markdown_table(rows)}\n\n" + "\n".join(f"- {l}" for l in lines)
            + f"\n\n## Per scenario type\n\n{markdown_table(rows, by_type=True)}\n")
    print(text)
    write_file_atomic(args.out / "closed_loop.md", text.encode())
    write_csv(rows, args.out / "closed_loop.csv")
    _plots(args.out, result.history, held_out[0], backbone, frozen, model)


def _plots(out: Path, history: list[dict[str, float]], log: Log, backbone: Backbone, frozen: Any, model: Any) -> None:
    """Training curves (PNG) and a side-by-side GIF, when matplotlib is installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print('matplotlib is not installed: no training curves or GIF (pip install "stplug[plot]")')
        return
    from stplug.sim.render import render_gif

    fig, ax = plt.subplots(figsize=(5, 3))
    for key in ("loss", "imitation", "comfort"):
        ax.plot([h["epoch"] for h in history], [h[key] for h in history], marker="o", label=key)
    ax.set_xlabel("epoch")
    ax.legend()
    fig.savefig(out / "training.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    pair = [run_closed_loop([log], backbone.drive(m), reactive=True)[0] for m in (frozen, model)]
    render_gif(pair, ["backbone", "backbone + adapter"], out / "backbone_vs_adapter.gif", stride=5)
