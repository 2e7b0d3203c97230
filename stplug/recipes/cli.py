"""The ``stplug`` command line: ``stplug demo`` and its stages (train-backbone, finetune, eval), ablate, openloop,
headline, sim-eval, info. Each command's module has ``build_parser()`` (its options, which docs/reference/cli.md lists) and
``main(argv)``."""

from __future__ import annotations

import argparse
import importlib
import os
import select
import sys

from stplug.utils.arguments import USAGE_ERROR, CommandParser

DEBUG_VARIABLE = "STPLUG_DEBUG"  # =1: tracebacks instead of one-line errors
# What bad input raises (ConfigError, TapError and AdapterFileError are ValueErrors; a missing or foreign file an
# OSError): one line. Anything else is a bug and keeps its traceback.
USER_ERRORS = (ValueError, KeyError, OSError)
BROKEN_PIPE_STATUS = 128 + 13  # the exit status of a process that SIGPIPE ended: its reader went away (`| head`)


def stdout_reader_gone() -> bool:
    """Whether standard output is a pipe whose reading end was closed (``stplug info | head -1``)."""
    try:
        poll = select.poll()
        poll.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & select.POLLERR for _, events in poll.poll(0))
    except (AttributeError, OSError, ValueError):  # no real file descriptor (captured), or no poll here
        return False


def info(argv: list[str]) -> None:
    """``stplug info``: the version and what is registered (it takes no arguments)."""
    info_parser().parse_args(argv)
    import torch

    import stplug
    from stplug.fusion import FUSIONS

    from .backbone import backbone_names
    from .settings import RECIPES

    print(f"stplug {stplug.__version__} (torch {torch.__version__})")
    print(f"fusions: {', '.join(sorted(FUSIONS))}")
    print(f"backbones: {', '.join(backbone_names())}")
    print(f"recipes: {', '.join(RECIPES)}")


def info_parser() -> argparse.ArgumentParser:
    return CommandParser(prog="stplug info", description="the version, registered fusions, backbones and recipes")


# command -> (the module whose build_parser() and main(argv) it runs, what it does)
COMMANDS = {
    "demo": ("stplug.recipes.demo", "the paper's experiment: frozen backbone, fine-tuned adapter, closed-loop table"),
    "train-backbone": ("stplug.recipes.train_backbone", "phase-1 training of a backbone on expert logs"),
    "finetune": ("stplug.recipes.finetune", "fine-tune an adapter on a frozen backbone, by a named recipe"),
    "eval": ("stplug.recipes.evaluation", "a backbone (and an adapter) in closed loop against the expert"),
    "ablate": (
        "stplug.recipes.ablate",
        "a grid of fine-tuning configurations x seeds in closed loop, cached, resumable",
    ),
    "headline": (
        "stplug.recipes.headline",
        "the headline table: backbone, default and paper recipes beside their no-memory controls, every condition",
    ),
    "openloop": (
        "stplug.recipes.openloop",
        "open-loop loss, ADE and FDE on held-out logs, with and without past slots",
    ),
    "sim-eval": ("stplug.sim.baseline_eval", "log replay, IDM and the expert in the embedded closed-loop world"),
    "info": ("stplug.recipes.cli", "version, registered fusions, backbones and recipes"),
}
ENTRY = {"stplug.recipes.cli": ("info", "info_parser")}  # modules whose functions have other names
UNDER_TORCHRUN = ("finetune",)  # the commands that share their work among torchrun's processes


def command_parser(command: str) -> argparse.ArgumentParser:
    """The argument parser of ``stplug COMMAND`` (its defaults those of the default backbone)."""
    module = COMMANDS[command][0]
    return getattr(importlib.import_module(module), ENTRY.get(module, ("main", "build_parser"))[1])()


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = CommandParser(prog="stplug", description="historical-intention adapters for planners")
    parser.add_argument(
        "command", choices=sorted(COMMANDS), help="; ".join(f"{k}: {v[1]}" for k, v in COMMANDS.items())
    )
    args, rest = parser.parse_known_args(argv[:1])
    world = os.environ.get("WORLD_SIZE", "1")
    if args.command not in UNDER_TORCHRUN and world.isdigit() and int(world) > 1:
        print(
            f"stplug {args.command}: error: runs in one process, not under torchrun (WORLD_SIZE={world}): each "
            f"process would run the whole command and write the same files; of the commands, "
            f"{', '.join(UNDER_TORCHRUN)} runs under torchrun",
            file=sys.stderr,
        )
        raise SystemExit(USAGE_ERROR)
    module = COMMANDS[args.command][0]
    command = getattr(importlib.import_module(module), ENTRY.get(module, ("main", "build_parser"))[0])
    try:
        command(rest + argv[1:])
        sys.stdout.flush()  # a reader that went away is met here, not in the interpreter's exit
    except USER_ERRORS as err:
        if isinstance(err, BrokenPipeError) and stdout_reader_gone():
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nothing more can reach the reader
            raise SystemExit(BROKEN_PIPE_STATUS) from None
        if os.environ.get(DEBUG_VARIABLE) == "1":
            raise
        message = str(err.args[0]) if isinstance(err, KeyError) and err.args else str(err)
        print(
            f"stplug {args.command}: error: {' '.join(message.split())} (traceback: {DEBUG_VARIABLE}=1)",
            file=sys.stderr,
        )
        raise SystemExit(USAGE_ERROR) from None


if __name__ == "__main__":
    main()
