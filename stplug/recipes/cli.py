"""The ``stplug`` command line: ``stplug demo`` and its stages (train-backbone, finetune, eval), sim-eval, quickstart, info."""

from __future__ import annotations

import argparse
import sys


def _info(_: list[str]) -> None:
    import torch

    import stplug
    from stplug.fusion import FUSIONS

    from .registry import backbone_names

    print(f"stplug {stplug.__version__} (torch {torch.__version__})")
    print(f"fusions: {', '.join(sorted(FUSIONS))}")
    print(f"backbones: {', '.join(backbone_names())}")


def _quickstart(argv: list[str]) -> None:
    from stplug.quickstart import main

    main(argv)


def _sim_eval(argv: list[str]) -> None:
    from stplug.sim.evaluate import main

    main(argv)


def _train_backbone(argv: list[str]) -> None:
    from .train_backbone import main

    main(argv)


def _eval(argv: list[str]) -> None:
    from .evaluate import main

    main(argv)


def _finetune(argv: list[str]) -> None:
    from .finetune import main

    main(argv)


def _demo(argv: list[str]) -> None:
    from .demo import main

    main(argv)


COMMANDS = {
    "demo": (_demo, "the paper's experiment: frozen bundled backbone, 5-epoch adapter, closed-loop table"),
    "train-backbone": (_train_backbone, "phase-1 training of a bundled backbone on expert logs"),
    "finetune": (_finetune, "fine-tune an adapter on a frozen bundled backbone (5 epochs, sum, comfort)"),
    "eval": (_eval, "a bundled backbone (and an adapter) in closed loop against the expert"),
    "sim-eval": (_sim_eval, "log replay, IDM and the expert in the embedded closed-loop world"),
    "quickstart": (_quickstart, "attach to a toy planner, fine-tune 5 epochs, plan in closed loop"),
    "info": (_info, "version, registered fusions and backbones"),
}


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="stplug", description="historical-intention adapters for planners")
    parser.add_argument("command", choices=sorted(COMMANDS), help="; ".join(f"{k}: {v[1]}" for k, v in COMMANDS.items()))
    args, rest = parser.parse_known_args(argv[:1])
    COMMANDS[args.command][0](rest + argv[1:])


if __name__ == "__main__":
    main()
