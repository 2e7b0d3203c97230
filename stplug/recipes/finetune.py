"""``stplug finetune``: the paper's fine-tuning of the adapter on a frozen backbone.

    stplug finetune --weights pluto_small.safetensors --finetune-seeds 200-203 --out my-adapter

Sum fusion, interval 10 over a 20-frame window, comfort loss, 5 epochs, AdamW 1e-3 /
1e-4 with warm-up + cosine and clipping 5.0 (stplug.finetune's defaults). History by
replay of the logged frame ``interval`` steps earlier (default) or by duplication of the
present (the paper's code). What the frozen backbone computes per sample is computed
once (its Backbone record's frozen_cache, then the past frames' planning frames).
Writes the adapter folder, per-epoch checkpoints and training.json under --out.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import torch

import stplug
from stplug.sim import SCENARIO_TYPES
from stplug.training.finetuning import FinetuneResult
from stplug.utils import write_file_atomic

from .logs import logs_for, parse_seeds
from .past_frames import with_past_frames
from .registry import Backbone, get_backbone
from .train_backbone import add_backbone_argument

FINETUNE_SEEDS = "200-203"  # disjoint from the backbone's training seeds (100+) and evaluation seeds (0+)
WINDOW = 20  # frames of history the pool spans (2 s at 10 Hz)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The fine-tuning options, shared by ``stplug finetune`` and ``stplug demo``."""
    add_backbone_argument(parser)
    parser.add_argument("--weights", type=Path, default=None,
                        help="the frozen backbone's weight file (default: the shipped weights)")
    parser.add_argument("--finetune-seeds", default=FINETUNE_SEEDS, help=f"log seeds per type (default {FINETUNE_SEEDS})")
    parser.add_argument("--epochs", type=int, default=5)
    parser.add_argument("--fusion", default="sum")
    parser.add_argument("--interval", type=int, default=10, help="frames between pool slots")
    parser.add_argument("--comfort-weight", type=float, default=1.0, help="0 turns the comfort loss off")
    parser.add_argument("--comfort-smoothing", choices=("nuplan", "none"), default="nuplan",
                        help="filter the plan like nuPlan's comfort metric before the hinge (default), or not (the paper)")
    parser.add_argument("--history", choices=("replay", "duplicate"), default="replay")
    parser.add_argument("--train-heads", action="store_true",
                        help="also train (copies of) the backbone's output heads, as the paper does")
    parser.add_argument("--seed", type=int, default=0)


def resolve(args: argparse.Namespace) -> Backbone:
    """The chosen backbone; fills in its shipped weights where --weights was not given."""
    backbone = get_backbone(args.backbone)
    if args.weights is None:
        args.weights = backbone.weights
    if not Path(args.weights).is_file():
        raise SystemExit(f"no backbone weights at {args.weights}; train some with `stplug train-backbone`")
    return backbone


@dataclass
class Finetuned:
    model: stplug.STModel
    result: FinetuneResult
    samples: int
    logs: int


def finetune_adapter(backbone: Backbone, args: argparse.Namespace, out: Path, types: list[str], seeds: list[int],
                     epochs: int, duration: float | None = None) -> Finetuned:
    """Fine-tune an adapter on the frozen backbone ``args.weights``; writes out/adapter, checkpoints, training.json."""
    logs = logs_for(types, seeds, "fine-tuning logs", duration)
    samples = backbone.samples(logs, -args.interval if args.history == "replay" else None, 0)
    torch.manual_seed(args.seed)
    config = stplug.STConfig(fusion=args.fusion, interval=args.interval, window=WINDOW,
                             history="duplicate" if args.history == "duplicate" else "current",
                             train_modules=backbone.heads if args.train_heads else ())
    model = stplug.attach(backbone.load(args.weights), config=config)
    model.print_trainable_parameters()
    samples = backbone.frozen_cache(model.planner, samples)  # the frozen part runs once per sample,
    samples = with_past_frames(model, samples)  # and the past frames' planning decoder once per past frame
    loss = backbone.loss(model.planner, args.comfort_weight, args.comfort_smoothing)
    result = stplug.finetune(model, samples, loss, epochs=epochs, seed=args.seed,
                             checkpoint_dir=out / "checkpoints", resume=False)
    model.save_adapter(out / "adapter")
    write_file_atomic(out / "training.json", json.dumps(result.history, indent=2).encode())
    return Finetuned(model, result, len(samples), len(logs))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="stplug finetune", description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--types", nargs="+", default=list(SCENARIO_TYPES), choices=SCENARIO_TYPES, metavar="TYPE")
    parser.add_argument("--out", type=Path, default=Path("stplug-adapter"))
    args = parser.parse_args(argv)
    backbone = resolve(args)
    done = finetune_adapter(backbone, args, args.out, args.types, parse_seeds(args.finetune_seeds), args.epochs)
    last = done.result.history[-1]
    print(f"{done.samples} samples from {done.logs} logs, {args.epochs} epochs: loss {last['loss']:.3f}; "
          f"adapter in {args.out / 'adapter'} (evaluate it: stplug eval --adapter {args.out / 'adapter'})")
