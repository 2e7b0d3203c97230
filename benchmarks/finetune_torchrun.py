"""`stplug finetune` in one process against the same under torchrun with N one-thread processes.

Both on warm caches (a first, untimed run writes the logs and the encodings), no adapter dropout, so
the N processes' adapter must equal the one process's up to float rounding (printed). Prints the wall
seconds of each command, the seconds of their training epochs (training.json) and the ratios.
Run: python benchmarks/finetune_torchrun.py [--nproc 2] [--types TYPE ...] [--finetune-seeds 100-111] [--epochs 5]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from safetensors.torch import load_file

from stplug.sim import SCENARIO_TYPES


def fine_tune(launcher: list[str], out: Path, options: list[str], threads: int | None) -> float:
    """Wall seconds of one `stplug finetune` into ``out`` (with ``threads`` OMP threads a process, or torch's own)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    start = time.perf_counter()
    done = subprocess.run(
        [*launcher, "-m", "stplug", "finetune", *options, "--out", str(out)], env=env, capture_output=True, text=True
    )
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(launcher)} failed:\n{done.stderr[-3000:]}")
    return time.perf_counter() - start


def epoch_seconds(out: Path) -> float:
    return sum(epoch["seconds"] for epoch in json.loads((out / "training.json").read_text()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nproc", type=int, default=2, help="torchrun's processes (default 2)")
    parser.add_argument("--types", nargs="+", default=list(SCENARIO_TYPES), choices=SCENARIO_TYPES, metavar="TYPE")
    parser.add_argument("--finetune-seeds", default="100-111")
    parser.add_argument("--epochs", default="5")
    args = parser.parse_args()
    options = [
        "--set",
        f"finetune_types={','.join(args.types)}",
        "--set",
        f"finetune_seeds={args.finetune_seeds}",
        "--epochs",
        args.epochs,
        "--set",
        "adapter_dropout=0",
    ]
    one_process = [sys.executable]
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={args.nproc}"]
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        fine_tune(one_process, root / "warm", options, None)  # fills the caches both timed runs read
        t_one = fine_tune(one_process, root / "one", options, None)
        t_many = fine_tune(torchrun, root / "many", options, 1)
        e_one, e_many = epoch_seconds(root / "one"), epoch_seconds(root / "many")
        a = load_file(str(root / "one" / "adapter" / "adapter.safetensors"))
        b = load_file(str(root / "many" / "adapter" / "adapter.safetensors"))
        gap = max(float((a[k] - b[k]).abs().max()) for k in a)
    print(
        f"stplug finetune, {len(args.types)} types x seeds {args.finetune_seeds}, {args.epochs} epochs, "
        f"{os.cpu_count()} CPUs, warm caches"
    )
    print(f"one process (torch's threads)       {t_one:7.1f} s wall, epochs {e_one:6.1f} s")
    print(
        f"torchrun, {args.nproc} one-thread processes   {t_many:7.1f} s wall = {t_many / t_one:.2f} x, "
        f"epochs {e_many:6.1f} s = {e_many / e_one:.2f} x"
    )
    print(f"adapters differ by at most {gap:.2e}")


if __name__ == "__main__":
    main()
