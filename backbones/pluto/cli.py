"""Command-line stages for the Pluto-like backbone: ``stplug train-backbone`` and ``stplug eval``.

    stplug train-backbone --seeds 100-111 --epochs 15 --perturbed 2 --out pluto_small.safetensors   # the shipped weights
    stplug eval --weights pluto_small.safetensors --seeds 0-1

Training seeds and evaluation seeds are disjoint by default (100+ vs 0+).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from stplug.sim import SCENARIO_TYPES
from stplug.utils import Progress

from .files import SHIPPED_SMALL
from .model import PRESETS, PlutoPlanner

DEFAULT_TRAIN_SEEDS = "100-111"
DEFAULT_EVAL_SEEDS = "0-1"
DEFAULT_PERTURBED = 2


def parse_seeds(text: str) -> list[int]:
    """'0-9' or '0,3,5' or '7' -> seeds."""
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            lo, hi = part.split("-")
            out += list(range(int(lo), int(hi) + 1))
        else:
            out.append(int(part))
    return out


LOG_WORKERS = 2  # processes that write missing expert logs (this machine has 2 cores)


def logs_for(types: list[str], seeds: list[int], label: str, duration: float | None = None,
             workers: int = LOG_WORKERS) -> list:
    """Expert logs of every (type, seed), from the cache or written by ``workers`` processes."""
    from stplug.sim.world import cached_logs

    jobs = [(t, s) for t in types for s in seeds]
    with Progress(len(jobs), label) as bar:
        return cached_logs(jobs, duration, workers, on_done=bar.update)


def train_backbone_main(argv: list[str]) -> None:
    from .data import collate_logs
    from .files import save_planner
    from .train import train_backbone

    parser = argparse.ArgumentParser(prog="stplug train-backbone", description="phase-1 training on expert logs")
    parser.add_argument("--preset", choices=sorted(PRESETS), default="small")
    parser.add_argument("--seeds", default=DEFAULT_TRAIN_SEEDS, help=f"log seeds per type (default {DEFAULT_TRAIN_SEEDS})")
    parser.add_argument("--types", nargs="+", default=list(SCENARIO_TYPES), choices=SCENARIO_TYPES, metavar="TYPE")
    parser.add_argument("--epochs", type=int, default=15)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--perturbed", type=int, default=DEFAULT_PERTURBED,
                        help=f"perturbed copies of each sample, ego-state augmentation (default {DEFAULT_PERTURBED})")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("pluto_small.safetensors"))
    args = parser.parse_args(argv)
    started = time.perf_counter()
    logs = logs_for(args.types, parse_seeds(args.seeds), "expert logs")
    samples = collate_logs(logs, past_offset=None, perturbed=args.perturbed)
    torch.manual_seed(args.seed)
    planner = PlutoPlanner(PRESETS[args.preset])
    history = train_backbone(planner, samples, args.epochs, args.batch_size, args.lr, seed=args.seed)
    command = "stplug train-backbone " + " ".join(argv)
    save_planner(planner, args.out, {"command": command, "samples": len(samples), "history": history,
                                     "seconds": time.perf_counter() - started})
    print(f"{len(samples)} samples from {len(logs)} logs; loss {history[0]['loss']:.3f} -> {history[-1]['loss']:.3f}; "
          f"wrote {args.out} in {time.perf_counter() - started:.0f} s")


def eval_main(argv: list[str]) -> None:
    from stplug.sim.expert import ExpertPlanner
    from stplug.sim.report import evaluate, markdown_table

    from .planner import PlutoSimPlanner
    from .files import load_planner

    parser = argparse.ArgumentParser(prog="stplug eval", description="the backbone (and an adapter) in closed loop")
    parser.add_argument("--weights", type=Path, default=SHIPPED_SMALL)
    parser.add_argument("--adapter", type=Path, default=None, help="an adapter folder to evaluate as well")
    parser.add_argument("--seeds", default=DEFAULT_EVAL_SEEDS)
    parser.add_argument("--types", nargs="+", default=list(SCENARIO_TYPES), choices=SCENARIO_TYPES, metavar="TYPE")
    args = parser.parse_args(argv)
    logs = logs_for(args.types, parse_seeds(args.seeds), "expert logs")
    planners = {"expert": ExpertPlanner, "backbone": lambda: PlutoSimPlanner(load_planner(args.weights))}
    if args.adapter is not None:
        import stplug

        planners["backbone+adapter"] = lambda: PlutoSimPlanner(stplug.load_adapter(load_planner(args.weights), args.adapter))
    rows = evaluate(planners, logs)
    print(markdown_table(rows))
    print()
    print(markdown_table(rows, by_type=True))


if __name__ == "__main__":
    train_backbone_main(sys.argv[1:])
