"""The PGP-like planner's cost per planning step, and the adapter's, as ratios measured in the same run.

On one observation of a generated intersection scene (batch 1), eval mode, no grad, one torch
thread (the closed-loop workers' setting), it prints the median time per call of

  features           build_features (the lane graph of the map already built)
  backbone           the shipped PGP-like weights, cfg.samples traversals (1,000)
  wrapped            the same wrapped by stplug (the registered tap), inside model.streams, pool full

Run: python benchmarks/pgp_speed.py [--repeats N] [--samples S]
Targets: backbone <= 30 ms at 1,000 samples; wrapped / backbone <= 1.15.
"""

from __future__ import annotations

import argparse
import dataclasses

import torch
from overhead import round_robin  # this folder's timing helper (run as a script, the folder is on sys.path)
from stplug.backbones.pgp.checkpoint import SHIPPED_SMALL, load_planner
from stplug.backbones.pgp.features import build_features
from torch.utils.data import default_collate

import stplug
from stplug.sim import generate_log, make_scenario

STREAM_FILL_CALLS = 25  # calls that fill the pool's 2 s window before timing


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--samples", type=int, default=None, help="traversal samples (default: the weights' config)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    planner = load_planner(SHIPPED_SMALL)
    if args.samples is not None:
        planner.cfg = dataclasses.replace(planner.cfg, samples=args.samples)
    log = generate_log(make_scenario("starting_left_turn", 0, duration=6.0))
    obs = log.observation(log.start + 20)
    batch = default_collate([{k: torch.as_tensor(v) for k, v in build_features(obs).items()}])
    model = stplug.attach(load_planner(SHIPPED_SMALL))
    model.planner.cfg = planner.cfg
    with torch.no_grad(), model.streams(["bench"]):
        for _ in range(STREAM_FILL_CALLS):
            model(batch)

    def wrapped() -> None:
        with model.streams(["bench"]):
            model(batch)

    with torch.no_grad():
        t = round_robin(
            {"features": lambda: build_features(obs), "backbone": lambda: planner(batch), "wrapped": wrapped},
            args.repeats,
        )
    print(
        f"PGP-like planner, batch 1, {planner.cfg.samples} traversal samples, 1 torch thread, median of {args.repeats}:"
    )
    for name, seconds in t.items():
        print(f"  {name:<10} {seconds * 1e3:7.2f} ms")
    print(f"  wrapped / backbone = {t['wrapped'] / t['backbone']:.3f}   (target <= 1.15)")
    print(f"  backbone {'meets' if t['backbone'] <= 0.030 else 'misses'} the 30 ms target")


if __name__ == "__main__":
    main()
