"""``stplug demo``: the paper's central experiment on a laptop.

1. load the shipped Pluto-like backbone (frozen);
2. write fine-tuning logs in stplug.sim (seeds disjoint from the evaluation's);
3. fine-tune the adapter for 5 epochs (sum fusion, interval 10 over 20 frames, comfort
   loss, history by replay of the frame 1 s earlier, or --history duplicate); the backbone
   stays frozen, and with --train-heads copies of its trajectory and score heads train too
   (the paper's choice; measured worse here, see the README);
4. evaluate log replay, IDM, the expert, the backbone and backbone + adapter in closed
   loop, non-reactive and reactive, on held-out scenarios of every type;
5. print and write the table, the paired bootstrap 95 % interval of the adapter's score
   difference from the backbone, the training curves, and a GIF of one scenario driven
   by both side by side.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

import stplug
from stplug.files import write_file_atomic
from stplug.sim import SCENARIO_TYPES, ExpertPlanner, IDMPlanner, LogReplayPlanner, run_closed_loop
from stplug.sim.report import Row, evaluate, markdown_table, write_csv

from .cli import SHIPPED_SMALL, logs_for, parse_seeds
from .cache import with_encodings
from .data import collate_logs
from .planner import PlutoSimPlanner
from .train import load_planner

FINETUNE_SEEDS = "200-203"
EVAL_SEEDS = "0-9"
QUICK_TYPES = ("following_lane_with_lead", "starting_left_turn", "waiting_for_pedestrian_to_cross")
QUICK_DURATION = 6.0  # s of closed loop in --quick
HEADS = ("trajectory_head", "score_head")  # --train-heads: trained with the adapter, as copies (the paper's STD + MLP heads)
BOOTSTRAP_SAMPLES = 2000
CONFIDENCE = 0.95


def paired_bootstrap(a: np.ndarray, b: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a - b over paired scenarios and its bootstrap CONFIDENCE interval (x100)."""
    diff = 100 * (np.asarray(a) - np.asarray(b))
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, len(diff), (BOOTSTRAP_SAMPLES, len(diff)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - CONFIDENCE) / 2, 1 - (1 - CONFIDENCE) / 2])
    return float(diff.mean()), float(lo), float(hi)


def _scores(rows: list[Row], planner: str, reactive: bool) -> dict[str, float]:
    return {r.scenario: r.metrics["score"] for r in rows if r.planner == planner and r.reactive == reactive}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="stplug demo", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 scenario types, 1 seed each, 1 epoch (a smoke run)")
    parser.add_argument("--weights", type=Path, default=SHIPPED_SMALL)
    parser.add_argument("--finetune-seeds", default=FINETUNE_SEEDS)
    parser.add_argument("--eval-seeds", default=EVAL_SEEDS, help=f"per type (default {EVAL_SEEDS})")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--fusion", default="sum")
    parser.add_argument("--interval", type=int, default=10)
    parser.add_argument("--comfort-weight", type=float, default=1.0)
    parser.add_argument("--history", choices=("replay", "duplicate"), default="replay")
    parser.add_argument("--train-heads", action="store_true",
                        help="also train (copies of) the trajectory and score heads, as the paper does")
    parser.add_argument("--out", type=Path, default=Path("stplug-demo"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from stplug.adapters.pluto import PlutoLoss

    started = time.perf_counter()
    types = list(QUICK_TYPES) if args.quick else list(SCENARIO_TYPES)
    ft_seeds = parse_seeds("200" if args.quick else args.finetune_seeds)
    eval_seeds = parse_seeds("0" if args.quick else args.eval_seeds)
    epochs = 1 if args.quick else args.epochs
    duration = QUICK_DURATION if args.quick else None
    if not Path(args.weights).is_file():
        raise SystemExit(f"no backbone weights at {args.weights}; train some with `stplug train-backbone`")
    backbone = load_planner(args.weights)

    logs = logs_for(types, ft_seeds, "fine-tuning logs", duration)
    samples = collate_logs(logs, past_offset=-args.interval if args.history == "replay" else None)
    torch.manual_seed(args.seed)
    config = stplug.STConfig(fusion=args.fusion, interval=args.interval, window=20,
                             history="duplicate" if args.history == "duplicate" else "current",
                             train_modules=HEADS if args.train_heads else ())
    model = stplug.attach(load_planner(args.weights), config=config)
    model.print_trainable_parameters()
    samples = with_encodings(model.planner, samples)  # the frozen encoder runs once per sample
    result = stplug.finetune(model, samples, PlutoLoss(backbone.cfg.modes, comfort_weight=args.comfort_weight),
                             epochs=epochs, seed=args.seed, checkpoint_dir=args.out / "checkpoints", resume=False)
    model.save_adapter(args.out / "adapter")

    held_out = logs_for(types, eval_seeds, "evaluation logs", duration)
    planners = {
        "log_replay": lambda: LogReplayPlanner(held_out), "idm": IDMPlanner, "expert": ExpertPlanner,
        "backbone": lambda: PlutoSimPlanner(backbone), "backbone+adapter": lambda: PlutoSimPlanner(model),
    }
    rows = evaluate(planners, held_out)
    lines = []
    for reactive in (False, True):
        a, b = _scores(rows, "backbone+adapter", reactive), _scores(rows, "backbone", reactive)
        keys = sorted(a)
        mean, lo, hi = paired_bootstrap(np.array([a[k] for k in keys]), np.array([b[k] for k in keys]))
        lines.append(f"{'reactive' if reactive else 'non-reactive'}: adapter - backbone = {mean:+.2f} "
                     f"(95% paired bootstrap interval {lo:+.2f} .. {hi:+.2f}, {len(keys)} scenarios)")
    command = "stplug demo " + " ".join(sys.argv[2:] if argv is None else argv)
    text = (f"# stplug demo\n\n`{command}`: {len(held_out)} held-out scenarios (seeds {eval_seeds[0]}..{eval_seeds[-1]} "
            f"per type), fine-tuned on {len(samples)} samples from {len(logs)} logs, {epochs} epochs, "
            f"{time.perf_counter() - started:.0f} s.\n\n{markdown_table(rows)}\n\n" + "\n".join(f"- {l}" for l in lines)
            + f"\n\n## Per scenario type\n\n{markdown_table(rows, by_type=True)}\n")
    print(text)
    write_file_atomic(args.out / "closed_loop.md", text.encode())
    write_csv(rows, args.out / "closed_loop.csv")
    write_file_atomic(args.out / "training.json", json.dumps(result.history, indent=2).encode())
    _plots(args.out, result.history, held_out[0], backbone, model)


def _plots(out: Path, history: list[dict[str, float]], log: object, backbone: object, model: object) -> None:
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
    pair = [run_closed_loop([log], PlutoSimPlanner(m), reactive=True)[0] for m in (backbone, model)]  # type: ignore[list-item]
    render_gif(pair, ["backbone", "backbone + adapter"], out / "backbone_vs_adapter.gif", stride=5)


if __name__ == "__main__":
    main()
