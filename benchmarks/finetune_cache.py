"""One fine-tuning epoch with cached encodings vs one backbone training epoch, same samples.

The small Pluto-like backbone on CPU; samples from one expert log per scenario type,
history by replay (frame -10). Prints seconds per epoch and the ratios
(target: cached fine-tuning epoch <= 0.2 x backbone epoch).
Run: python benchmarks/finetune_cache.py [--types TYPE ...]
"""

from __future__ import annotations

import argparse
import time

import torch
from stplug.adapters.pluto import PlutoLoss
from stplug.backbones.pluto import SMALL, PlutoPlanner
from stplug.backbones.pluto.data import collate_logs
from stplug.backbones.pluto.encoder_cache import with_encodings
from stplug.backbones.pluto.train import train_backbone

import stplug
from stplug.recipes.frozen_frames import with_past_frames
from stplug.sim import SCENARIO_TYPES, cached_log


def seconds(fn) -> float:  # type: ignore[no-untyped-def]
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--types",
        nargs="+",
        default=list(SCENARIO_TYPES),
        choices=SCENARIO_TYPES,
        metavar="TYPE",
        help="the scenario types whose seed-300 log gives the samples (default: every type)",
    )
    args = parser.parse_args()
    logs = [cached_log(t, 300) for t in args.types]
    samples = collate_logs(logs)
    torch.manual_seed(0)
    backbone = PlutoPlanner(SMALL)
    t_backbone = seconds(lambda: train_backbone(backbone, samples, epochs=1, progress=False))
    backbone.eval()

    def finetune(data) -> None:  # type: ignore[no-untyped-def]
        model = stplug.attach(backbone)
        stplug.finetune(model, data, PlutoLoss(SMALL.modes), epochs=1, progress=False)
        model.unload()

    t_plain = seconds(lambda: finetune(samples))
    cached: list = []
    t_encode = seconds(lambda: cached.extend(with_encodings(backbone, samples, use_disk=False)))
    t_cached = seconds(lambda: finetune(cached))
    frames: list = []
    probe = stplug.attach(backbone)
    t_frames = seconds(lambda: frames.extend(with_past_frames(probe, cached)))
    probe.unload()
    t_frames_epoch = seconds(lambda: finetune(frames))
    print(f"{len(samples)} samples, small backbone, batch 32, CPU ({torch.get_num_threads()} threads)")
    print(f"backbone training epoch           {t_backbone:6.1f} s")
    print(f"adapter epoch, no cache           {t_plain:6.1f} s  = {t_plain / t_backbone:.2f} x backbone epoch")
    print(f"encoding once (current + past)    {t_encode:6.1f} s")
    print(f"adapter epoch, cached encodings   {t_cached:6.1f} s  = {t_cached / t_backbone:.2f} x backbone epoch")
    print(f"past planning frames once         {t_frames:6.1f} s")
    print(
        f"adapter epoch, + cached past frames {t_frames_epoch:4.1f} s  = {t_frames_epoch / t_backbone:.2f} x backbone epoch"
        "  (what stplug finetune runs)"
    )


if __name__ == "__main__":
    main()
