"""Closed-loop evaluation speed of a learned planner, as a ratio to the code before the speed-up.

The shipped Pluto-like backbone drives every held-out scenario (seeds 0-9 of each type, 140 by
default, 15 s, reactive) twice in this run: once encoding every agent slot, map piece and reference
line as the planner did before (padding included), once encoding only the valid ones (what it does
in eval mode now; the plans are the same to the bit, checked here). Prints seconds of each and the
ratio (issue 12's target: one planner over the 140 scenarios in <= 45 s on this machine, from about
120 s).

Run: python benchmarks/closed_loop_speed.py [--seeds 0-9] [--duration 15]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from stplug.backbones.pluto import model as pluto_model
from stplug.backbones.pluto.files import SHIPPED_SMALL, load_planner
from stplug.backbones.pluto.planner import PlutoSimPlanner
from stplug.recipes.logs import parse_seeds
from stplug.sim import SCENARIO_TYPES, cached_logs, run_closed_loop

WARM_UP = 0.2  # s of closed loop before timing


def drive(logs: list, every_token: bool, duration: float | None) -> tuple[float, list]:
    planner = load_planner(SHIPPED_SMALL)
    if every_token:
        planner._valid_only = lambda encode, x, padding: pluto_model.valid_only(  # type: ignore[method-assign]
            encode, x, padding, planner.cfg.d, enabled=False)
    start = time.perf_counter()
    rollouts = run_closed_loop(logs, PlutoSimPlanner(planner), reactive=True, duration=duration)
    return time.perf_counter() - start, rollouts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0-9")
    parser.add_argument("--duration", type=float, default=None, help="s of closed loop (default: 15)")
    args = parser.parse_args()
    logs = cached_logs([(t, s) for t in SCENARIO_TYPES for s in parse_seeds(args.seeds)], None, workers=2)
    drive(logs, False, WARM_UP)  # the per-map feature caches are built once, outside the timing
    before, slow = drive(logs, True, args.duration)
    after, fast = drive(logs, False, args.duration)
    same = all(np.array_equal(a.ego.array, b.ego.array) for a, b in zip(slow, fast))
    print(f"{len(logs)} scenarios, reactive: every token encoded {before:.1f} s; valid tokens only {after:.1f} s "
          f"= {after / before:.2f}x; same rollouts: {same}")


if __name__ == "__main__":
    main()
