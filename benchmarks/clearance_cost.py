"""What the clearance term costs a fine-tuning epoch: the default epoch with the term at its weight and without it.

The shipped Pluto-like weights, frozen, on CPU; samples from the training logs (seed 100 of each type by default),
history by replay, encodings and past frames cached as `stplug finetune` caches them, so the epochs differ only in
the loss. Each way is timed ``--repeats`` times, alternating, and the medians are compared.
Run: python benchmarks/clearance_cost.py [--types TYPE ...] [--seeds 100 101] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from stplug.adapters.pluto import BACKBONE, PlutoLoss
from stplug.backbones.pluto.data import PAST_OFFSET, collate_logs
from stplug.backbones.pluto.encoder_cache import with_encodings

import stplug
from stplug.recipes.finetune import FinetuneSettings
from stplug.recipes.frozen_frames import with_past_frames
from stplug.sim import SCENARIO_TYPES, cached_log


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--types", nargs="+", default=list(SCENARIO_TYPES), choices=SCENARIO_TYPES, metavar="TYPE")
    parser.add_argument("--seeds", nargs="+", type=int, default=[100], help="log seeds per type (default 100)")
    parser.add_argument("--repeats", type=int, default=3, help="epochs timed each way (default 3)")
    args = parser.parse_args()
    weight = FinetuneSettings().clearance_weight
    planner = BACKBONE.load(BACKBONE.weights).eval()
    samples = collate_logs([cached_log(t, s) for t in args.types for s in args.seeds], past_offsets=(PAST_OFFSET,))
    probe = stplug.attach(planner)
    data = with_past_frames(probe, with_encodings(planner, samples, use_disk=False))
    probe.unload()

    def epoch(clearance_weight: float) -> float:
        torch.manual_seed(0)
        model = stplug.attach(planner)
        loss = PlutoLoss(planner.cfg.modes, comfort_weight=0.0, speed_weight=1.0, clearance_weight=clearance_weight)
        start = time.perf_counter()
        result = stplug.finetune(model, data, loss, epochs=1, progress=False)
        seconds = time.perf_counter() - start
        model.unload()
        assert ("clearance" in result.history[0]) == (clearance_weight > 0)
        return seconds

    without, with_term = [], []
    for _ in range(args.repeats):
        without.append(epoch(0.0))
        with_term.append(epoch(weight))
    plain, clear = statistics.median(without), statistics.median(with_term)
    print(
        f"{len(data)} samples, the shipped weights, batch 32, CPU ({torch.get_num_threads()} threads), "
        f"median of {args.repeats}"
    )
    print(f"epoch without the clearance term   {plain:6.2f} s")
    print(f"epoch with it (weight {weight:g})         {clear:6.2f} s  = {clear / plain:.2f} x without")


if __name__ == "__main__":
    main()
