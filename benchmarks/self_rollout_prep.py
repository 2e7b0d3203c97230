"""Building one self-rollout data set: once, dealt to the workers (what `stplug ablate` does now), vs once per worker.

Before `stplug ablate` prepared self-rollout data (2026-12-22), each of its worker processes whose fine-tuning found
the cache empty drove and labelled the whole set itself, side by side. This times both ways on the same scenarios
in one run, each from an empty self-rollout cache (the logs written first and shared), and prints the wall-clock
ratio and that both leave one cache entry per scenario.
Run: python benchmarks/self_rollout_prep.py [--types TYPE ...] [--seeds 100] [--duration 15] [--labels driven]
"""

from __future__ import annotations

import argparse
import shutil
import time

from stplug.recipes.finetune import FinetuneSettings, cache_driven_data, resolve, self_rollout_share
from stplug.recipes.logs import logs_for
from stplug.recipes.self_rollout import LABELS
from stplug.recipes.workers import worker_pool
from stplug.sim import SCENARIO_TYPES
from stplug.utils import cache_dir
from stplug.utils.arguments import positive_float, positive_int, seeds_text


def _entries() -> int:
    return len(list(cache_dir("self_rollout").glob("*.npz")))


def _emptied() -> None:
    shutil.rmtree(cache_dir("self_rollout"), ignore_errors=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--types", nargs="+", default=list(SCENARIO_TYPES), choices=SCENARIO_TYPES, metavar="TYPE")
    parser.add_argument("--seeds", type=seeds_text, default="100", help="log seeds per type (default %(default)s)")
    parser.add_argument("--duration", type=positive_float, default=None,
                        help="s of each scenario (default: the backbone's fine-tuning log length)")
    parser.add_argument("--labels", choices=LABELS, default="driven")
    parser.add_argument("--workers", type=positive_int, default=2)
    args = parser.parse_args()
    settings = FinetuneSettings(history="self-rollout", finetune_seeds=args.seeds, rollout_labels=args.labels)
    backbone, _, seeds = resolve(settings)
    duration = args.duration if args.duration is not None else backbone.log_duration
    scenarios = len(logs_for(args.types, seeds, "logs", duration, progress=False))  # written once, shared by both

    _emptied()
    started = time.perf_counter()
    with worker_pool(args.workers) as pool:  # as before: every worker builds the whole set
        for job in [pool.submit(self_rollout_share, settings, tuple(args.types), 0, 1, duration)
                    for _ in range(args.workers)]:
            job.result()
    each_whole = time.perf_counter() - started
    entries_before = _entries()

    _emptied()
    started = time.perf_counter()
    cache_driven_data([settings], args.types, args.workers, duration)
    once = time.perf_counter() - started
    entries_now = _entries()

    length = "their logged length" if duration is None else f"{duration:g} s"
    print(f"{scenarios} scenarios ({length}), {args.labels} labels, {args.workers} worker processes")
    print(f"every worker builds the whole set (before)  {each_whole:7.1f} s  cache entries {entries_before}")
    print(f"built once, scenarios dealt to the workers  {once:7.1f} s  cache entries {entries_now}"
          f"  = {once / each_whole:.2f} x before")


if __name__ == "__main__":
    main()
