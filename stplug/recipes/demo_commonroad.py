"""``stplug demo --backbone pgp``: LHPF's second experiment (L-PGP in the CommonRoad protocol) on a laptop.

1. write the 54 generated intersection scenes held out from the backbone's training (seeds 0-17
   of the three intersection types, 20 s; the shipped PGP-like weights train on seeds 100-139),
   and read the real CommonRoad files (by default the four shipped with stplug,
   stplug.sim.commonroad.bundled_files; ``--files A.xml B.xml`` for others, ``--files`` alone for none);
2. a worker process drives CA and N-CA (the s-t-v search with and without predictions) while
   this process fine-tunes the adapter on the frozen backbone (the paper's L-PGP: the adapter
   at the target context, the latent decoder retrained, no comfort term; the backbone's own
   training logs; stplug finetune's settings);
3. two workers drive PGP and L-PGP, reactive, in the CommonRoad protocol (the ego placed on its
   plan's next point; a failure brakes at -4 m/s^2);
4. print and write one table (CA, N-CA, PGP, L-PGP x DIST / JERK / FCT / SCT, failures, goal
   reached), the paired bootstrap intervals of L-PGP minus PGP on DIST and JERK, an exact test of
   the collision counts, a CSV of every scenario, and a GIF of one scene, PGP beside L-PGP.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from stplug.sim import Log, cached_logs, generate_log, run_closed_loop
from stplug.sim.report import Row, commonroad_table, evaluate, write_csv
from stplug.utils import write_file_atomic
from stplug.utils.arguments import command_line

from .backbone import Backbone, DrivenPlanner
from .finetune import FinetuneSettings, finetune_adapter
from .logs import logs_for, parse_seeds
from .stats import CONFIDENCE, exact_count_test, paired_bootstrap
from .workers import worker_pool

EVAL_SEEDS = "0-17"  # per intersection type: 3 x 18 = the paper's 54 scenes
QUICK_SEEDS = "0"
QUICK_DURATION = 6.0  # s of closed loop in --quick
QUICK_FINETUNE_SEEDS = 2  # fine-tuning log seeds per type in --quick
EVAL_WORKERS = 2
CA, NCA, BACKBONE_ROW, ADAPTER_ROW = "CA", "N-CA", "PGP", "L-PGP"


def scene_logs(jobs: list[tuple[str, int]], files: list[str], duration: float | None) -> list[Log]:
    """The generated scenes' logs (cached) and the logs of every planning problem in ``files``."""
    from stplug.sim.commonroad import load_commonroad

    logs = cached_logs(jobs, duration)
    return logs + [generate_log(s) for f in files for s in load_commonroad(f, duration=duration)]


def search_rows(jobs: list[tuple[str, int]], files: list[str], duration: float | None) -> list[Row]:
    """CA and N-CA, reactive, in the CommonRoad protocol: run in a worker process."""
    from stplug.sim.stv_search import CAPlanner, NCAPlanner

    started = time.perf_counter()
    logs = scene_logs(jobs, files, duration)
    rows = evaluate({CA: CAPlanner, NCA: NCAPlanner}, logs, modes=(True,), progress=False, protocol="commonroad")
    print(
        f"CA and N-CA on {len(logs)} scenes: {time.perf_counter() - started:.0f} s in a worker process", file=sys.stderr
    )
    return rows


def learned_rows(
    name: str,
    backbone: str,
    weights: str,
    adapter: str | None,
    jobs: list[tuple[str, int]],
    files: list[str],
    duration: float | None,
) -> list[Row]:
    """The frozen backbone (with the adapter folder if given), reactive, CommonRoad protocol: in a worker."""
    planner = DrivenPlanner(backbone, Path(weights), Path(adapter) if adapter else None)
    return evaluate(
        {name: planner}, scene_logs(jobs, files, duration), modes=(True,), progress=False, protocol="commonroad"
    )


CONSISTENCY_UNITS = {"mode_switches_per_10s": " per 10 s", "plan_disagreement_m": " m"}  # metric -> unit


def _per_scene(rows: list[Row], planner: str, metric: str, names: set[str]) -> dict[str, float]:
    return {
        r.scenario: r.metrics[metric]
        for r in rows
        if r.planner == planner and r.scenario in names and metric in r.metrics
    }


def comparison(rows: list[Row], names: set[str]) -> list[str]:
    """L-PGP minus PGP on the scenes ``names``: bootstrap intervals of DIST, JERK and the temporal consistency of the
    plans (stplug.sim.metrics.consistency, not part of any score), exact tests of FCT and SCT."""
    lines = []
    for metric, unit in (("DIST", " m"), ("JERK", ""), *CONSISTENCY_UNITS.items()):
        a, b = _per_scene(rows, ADAPTER_ROW, metric, names), _per_scene(rows, BACKBONE_ROW, metric, names)
        keys = sorted(set(a) & set(b))
        if not keys:
            continue
        mean, lo, hi = paired_bootstrap(np.array([a[k] for k in keys]), np.array([b[k] for k in keys]), scale=1.0)
        lines.append(
            f"{metric}: L-PGP - PGP = {mean:+.2f}{unit} ({CONFIDENCE:.0%} paired bootstrap interval "
            f"{lo:+.2f} .. {hi:+.2f}, {len(keys)} scenes)"
        )
    for metric in ("FCT", "SCT"):
        a = int(sum(_per_scene(rows, ADAPTER_ROW, metric, names).values()))
        b = int(sum(_per_scene(rows, BACKBONE_ROW, metric, names).values()))
        lines.append(
            f"{metric}: L-PGP {a} vs PGP {b} (exact two-sided binomial test of equal rates, "
            f"p = {exact_count_test(a, b):.3f})"
        )
    return lines


def default_files(files: list[Path] | None) -> list[str]:
    """The CommonRoad files to evaluate on: ``files`` when given, else the ones shipped with stplug."""
    if files is not None:
        return [str(f) for f in files]
    from stplug.sim.commonroad import bundled_files

    return [str(f) for f in bundled_files()]


def main(
    args: argparse.Namespace,
    settings: FinetuneSettings,
    backbone: Backbone,
    weights: Path,
    train_seeds: list[int],
    argv: list[str],
    files: list[Path] | None = None,
) -> str:
    """Run the CommonRoad demo; writes its report under args.out and returns its headline lines."""
    started = time.perf_counter()
    files = default_files(files)
    types = list(backbone.log_types)
    eval_seeds = parse_seeds(QUICK_SEEDS if args.quick else args.eval_seeds or EVAL_SEEDS)
    ft_seeds = train_seeds[:QUICK_FINETUNE_SEEDS] if args.quick else train_seeds
    epochs = 1 if args.quick else settings.epochs
    duration = QUICK_DURATION if args.quick else backbone.log_duration
    files = files[:1] if args.quick else files
    generated = logs_for(types, eval_seeds, "evaluation scenes", duration)
    jobs = [(t, s) for t in types for s in eval_seeds]
    with worker_pool(EVAL_WORKERS) as pool:
        searches = pool.submit(search_rows, jobs, files, duration)
        tuned = finetune_adapter(settings, args.out, types, ft_seeds, epochs, duration)
        learned = [
            pool.submit(learned_rows, name, backbone.name, str(weights), folder, jobs, files, duration)
            for name, folder in ((BACKBONE_ROW, None), (ADAPTER_ROW, str(args.out / "adapter")))
        ]
        rows = searches.result() + [row for job in learned for row in job.result()]
    generated_names = {log.scenario.name for log in generated}
    file_rows = [r for r in rows if r.scenario not in generated_names]
    command = command_line("stplug demo", argv)
    text = (
        f"# stplug demo --backbone {backbone.name}\n\n`{command}`: the CommonRoad protocol, reactive, "
        f"{duration:g} s; {len(generated)} generated intersection scenes held out from training (seeds "
        f"{eval_seeds[0]}..{eval_seeds[-1]} of {', '.join(types)}); L-PGP fine-tuned on {tuned.samples} "
        f"samples from {tuned.logs} logs, {epochs} epoch{'' if epochs == 1 else 's'} (the latent decoder retrained, no comfort term); "
        f"{time.perf_counter() - started:.0f} s.\n\n"
        f"## Generated intersection scenes\n\n"
        f"{commonroad_table([r for r in rows if r.scenario in generated_names])}\n\n"
        + "\n".join(f"- {line}" for line in comparison(rows, generated_names))
    )
    if file_rows:
        names = {r.scenario for r in file_rows}
        problems = f"{len(names)} planning problem{'' if len(names) == 1 else 's'}"
        text += (
            f"\n\n## CommonRoad files ({problems}: {', '.join(sorted(names))})\n\n"
            f"{commonroad_table(file_rows)}\n\n" + "\n".join(f"- {line}" for line in comparison(rows, names))
        )
    text += "\n"
    write_file_atomic(args.out / "closed_loop.md", text.encode())
    write_csv(rows, args.out / "closed_loop.csv")
    _gif(args.out, generated[0], backbone, weights, tuned.model)
    summary = commonroad_table([r for r in rows if r.scenario in generated_names])
    return summary + "\n" + "\n".join(comparison(rows, generated_names))


def _gif(out: Path, log: Log, backbone: Backbone, weights: Path, model: Any) -> None:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        print('matplotlib is not installed: no GIF (pip install "stplug[plot]")')
        return
    from stplug.sim.render import render_gif

    pair = [
        run_closed_loop([log], backbone.driven(m), reactive=True, protocol="commonroad")[0]
        for m in (backbone.load(weights), model)
    ]
    render_gif(pair, [BACKBONE_ROW, ADAPTER_ROW], out / "backbone_vs_adapter.gif", stride=5)
