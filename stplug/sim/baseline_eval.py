"""``stplug sim-eval``: the rule-based baselines in closed loop, tables per planner and per scenario type.

    stplug sim-eval --seeds 0-2 --out report/sim

Log replay (the expert's own log), nuPlan's IDM planner and the PDM-like expert, each
non-reactive and reactive, on every scenario type (or --types ...). Logs are cached.
"""

from __future__ import annotations

import argparse
import sys
import time

from ..utils import Progress, write_file_atomic
from ..utils.arguments import (
    CommandParser,
    command_line,
    duration_s,
    existing_file,
    output_folder,
    parse_seeds,
    seeds_text,
)
from .expert import ExpertPlanner, IDMPlanner
from .report import commonroad_table, evaluate, markdown_table, write_csv
from .scenarios import ALL_TYPES, DURATION, SCENARIO_TYPES
from .stv_search import CAPlanner, NCAPlanner
from .world import PROTOCOLS, LogReplayPlanner, cached_log, cached_logs

DEFAULT_SEEDS = (0, 1)


def build_parser() -> argparse.ArgumentParser:
    parser = CommandParser(prog="stplug sim-eval", description=__doc__.splitlines()[0].split(": ", 1)[-1])
    parser.add_argument(
        "--types",
        nargs="+",
        default=list(SCENARIO_TYPES),
        choices=ALL_TYPES,
        metavar="TYPE",
        help="scenario types, the 14 Val14 ones or commitment scenes (default: all 14 Val14 types)",
    )
    parser.add_argument(
        "--seeds",
        type=seeds_text,
        default=None,
        help="scenario seeds per type, e.g. 0-9 (default 0-1; the CommonRoad protocol's generated intersections: 0-17)",
    )
    parser.add_argument("--duration", type=duration_s, default=DURATION, help="seconds of closed loop (default 15)")
    parser.add_argument(
        "--files",
        nargs="+",
        type=existing_file,
        default=None,
        metavar="XML",
        help="CommonRoad scenario files instead of the generated types (stplug[commonroad]); each "
        "runs for its recording's length",
    )
    parser.add_argument(
        "--protocol",
        choices=PROTOCOLS,
        default="nuplan",
        help="nuplan (default): a tracker, CLS; commonroad: the ego placed on its plan, 20 s, "
        "failures brake, DIST / JERK / FCT / SCT, on --files or the generated intersections",
    )
    parser.add_argument(
        "--out",
        type=output_folder({"closed_loop.md", "closed_loop.csv"}),
        default=None,
        help="folder for closed_loop.md and closed_loop.csv",
    )
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)

    started = time.perf_counter()
    logs = []
    if args.files:
        from .commonroad import COMMONROAD_PROTOCOL_DURATION, load_commonroad
        from .world import generate_log

        length = COMMONROAD_PROTOCOL_DURATION if args.protocol == "commonroad" else None
        scenarios = [s for path in args.files for s in load_commonroad(path, length)]  # all checked before driving
        logs = [generate_log(s) for s in scenarios]
    elif args.protocol == "commonroad":  # the generated intersection set (the paper's 54 scenes by default)
        from .commonroad import COMMONROAD_PROTOCOL_DURATION, INTERSECTION_SEEDS, INTERSECTION_TYPES

        jobs = [
            (t, s)
            for t in INTERSECTION_TYPES
            for s in (parse_seeds(args.seeds) if args.seeds else range(INTERSECTION_SEEDS))
        ]
        logs = cached_logs(jobs, COMMONROAD_PROTOCOL_DURATION, workers=2)
    else:
        jobs = [(t, s) for t in args.types for s in (parse_seeds(args.seeds) if args.seeds else DEFAULT_SEEDS)]
        with Progress(len(jobs), "logs", enabled=True) as bar:
            for scenario_type, seed in jobs:
                logs.append(cached_log(scenario_type, seed, args.duration))
                bar.update()
    planners = {"log_replay": lambda: LogReplayPlanner(logs), "idm": IDMPlanner, "expert": ExpertPlanner}
    if args.protocol == "commonroad":  # the baselines of LHPF's CommonRoad table
        planners.update({"CA": CAPlanner, "N-CA": NCAPlanner})
    rows = evaluate(planners, logs, protocol=args.protocol)
    if args.protocol == "commonroad":
        overall, per_type = commonroad_table(rows), commonroad_table(rows, by_type=True)
    else:
        overall, per_type = markdown_table(rows), markdown_table(rows, by_type=True)
    command = command_line("stplug sim-eval", sys.argv[2:] if argv is None else argv)
    text = (
        f"# Closed loop in stplug.sim\n\n`{command}` ({len(logs)} scenarios, "
        f"{time.perf_counter() - started:.0f} s)\n\n{overall}\n\n## Per scenario type\n\n{per_type}\n"
    )
    print(text)
    if args.out is not None:
        write_file_atomic(args.out / "closed_loop.md", text.encode())
        write_csv(rows, args.out / "closed_loop.csv")


if __name__ == "__main__":
    main()
