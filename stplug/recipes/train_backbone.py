"""``stplug train-backbone``: phase-1 training of a bundled backbone on expert logs.

    stplug train-backbone --seed 1 --out pluto_small.safetensors                         # the shipped weights
    stplug train-backbone --set ref_features=relative --out pluto_relative.safetensors   # a preset's field changed

Training seeds and evaluation seeds are disjoint by default (100+ vs 0+). The
defaults of --seeds, --epochs and --perturbed are the backbone's own (its Backbone record).
"""

from __future__ import annotations

import argparse
import time

import torch

from stplug.sim.scenarios import ALL_TYPES
from stplug.utils.arguments import (
    CommandParser,
    command_line,
    epoch_count,
    field_assignment,
    new_file,
    non_negative_int,
    positive_float,
    positive_int,
    seeds_text,
    with_fields,
)

from .backbone import get_backbone
from .logs import logs_for, parse_seeds

DEFAULT_BACKBONE = "pluto"


def backbone_spec(text: str) -> str:
    """--backbone: a registered backbone's name or ``package.module:attribute`` (checked by importing it)."""
    try:
        get_backbone(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return text


def add_backbone_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backbone",
        type=backbone_spec,
        default=DEFAULT_BACKBONE,
        metavar="NAME",
        help=f"the planner: a registered backbone (default {DEFAULT_BACKBONE}; bundled: pluto, pgp; `stplug info` "
        "lists every one installed) or package.module:attribute naming a Backbone record",
    )


def build_parser(backbone_name: str = DEFAULT_BACKBONE) -> argparse.ArgumentParser:
    """The options of ``stplug train-backbone``, their defaults the backbone's own (a ValueError naming the
    phase-1 parts a backbone lacks)."""
    backbone = get_backbone(backbone_name)
    missing = backbone.phase_one_missing()
    if missing:
        raise ValueError(
            f"backbone {backbone.name!r} has no phase-1 training: its record lacks {', '.join(missing)} "
            "(stplug train-backbone needs them; finetune, eval, ablate and openloop do not)"
        )
    parser = CommandParser(prog="stplug train-backbone", description="phase-1 training of a backbone on expert logs")
    add_backbone_argument(parser)
    parser.add_argument(
        "--preset",
        choices=sorted(backbone.presets),
        default=backbone.default_preset,
        help=f"the model size (default {backbone.default_preset})",
    )
    parser.add_argument(
        "--seeds",
        type=seeds_text,
        default=backbone.train_seeds,
        help=f"log seeds per type (default {backbone.train_seeds})",
    )
    parser.add_argument(
        "--types",
        nargs="+",
        default=list(backbone.log_types),
        choices=ALL_TYPES,
        metavar="TYPE",
        help="scenario types of the training logs (default: the backbone's)",
    )
    parser.add_argument(
        "--epochs",
        type=epoch_count,
        default=backbone.train_epochs,
        help=f"training epochs (default {backbone.train_epochs})",
    )
    parser.add_argument("--batch-size", type=positive_int, default=32, help="samples per batch (default 32)")
    parser.add_argument("--lr", type=positive_float, default=1e-3, help="AdamW's learning rate (default 1e-3)")
    parser.add_argument(
        "--perturbed",
        type=non_negative_int,
        default=backbone.perturbed,
        help=f"perturbed copies of each sample, ego-state augmentation (default {backbone.perturbed})",
    )
    parser.add_argument(
        "--set",
        type=field_assignment,
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="a field of the preset's config to change (repeatable), e.g. trajectory_frame=ego",
    )
    parser.add_argument("--seed", type=non_negative_int, default=0, help="the training seed (default 0)")
    parser.add_argument(
        "--out",
        type=new_file,
        default=None,
        help=f"the new weight file to write, never an existing one (default {backbone.name}_{backbone.default_preset}"
        ".safetensors)",
    )
    return parser


def main(argv: list[str] | None = None) -> None:
    argv = list(argv or [])
    pre = CommandParser(prog="stplug train-backbone", add_help=False)
    add_backbone_argument(pre)
    backbone = get_backbone(pre.parse_known_args(argv)[0].backbone)
    parser = build_parser(backbone.name)
    args = parser.parse_args(argv)
    if args.out is None:  # the default, checked as --out is: an existing file is never replaced
        try:
            args.out = new_file(f"{backbone.name}_{backbone.default_preset}.safetensors")
        except argparse.ArgumentTypeError as err:
            parser.error(f"argument --out: {err}")
    try:
        config = with_fields(backbone.presets[args.preset], args.set)
    except ValueError as error:
        parser.error(f"argument --set: {error}")
    started = time.perf_counter()
    logs = logs_for(args.types, parse_seeds(args.seeds), "expert logs", backbone.log_duration)
    samples = backbone.samples(logs, (), args.perturbed, "own")
    torch.manual_seed(args.seed)
    planner = backbone.new(config)
    history = backbone.train(planner, samples, args.epochs, args.batch_size, args.lr, args.seed)
    command = command_line("stplug train-backbone", argv)
    backbone.save(
        planner,
        args.out,
        {"command": command, "samples": len(samples), "history": history, "seconds": time.perf_counter() - started},
    )
    print(
        f"{len(samples)} samples from {len(logs)} logs; loss {history[0]['loss']:.3f} (epoch 1) -> "
        f"{history[-1]['loss']:.3f} (epoch {len(history)}); "
        f"wrote {args.out} in {time.perf_counter() - started:.0f} s"
    )
