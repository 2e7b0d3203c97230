"""Save the expert logs of the Val14 scenario types to .npz files, or compare this install's logs with saved ones
bit for bit: a change to the world or the expert must leave the logs the shipped weights were trained on as
they were (the commitment scenes are not among these types).

    python scripts/expert_logs.py save DIR [--seeds 0-4,100-111]      # with the reference install
    python scripts/expert_logs.py compare DIR                          # with the changed one; exit 1 on a difference
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from stplug.sim import SCENARIO_TYPES, generate_log, make_scenario
from stplug.utils.arguments import parse_seeds

ARRAYS = ("ego", "agents", "kind", "size", "paths", "s0", "d0")  # what a cached log holds
DEFAULT_SEEDS = "0-4,100-111,300,500"  # development, training, one validation and one test seed
DURATION = 15.0  # s: the logs' own duration (the expert's decisions come late in some types)


def log_arrays(scenario_type: str, seed: int) -> dict[str, np.ndarray]:
    """The arrays of the expert log of (type, seed) at DURATION."""
    log = generate_log(make_scenario(scenario_type, seed, DURATION))
    return {
        name: np.asarray(getattr(log, name).array if name in ("ego", "agents") else getattr(log, name))
        for name in ARRAYS
    }


def save(folder: Path, seeds: list[int]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for scenario_type in SCENARIO_TYPES:
        for seed in seeds:
            np.savez(folder / f"{scenario_type}-{seed}.npz", **log_arrays(scenario_type, seed))
    print(f"saved {len(SCENARIO_TYPES) * len(seeds)} logs to {folder}")


def compare(folder: Path) -> int:
    """The number of saved logs this install does not reproduce exactly (each named on stdout)."""
    files = sorted(folder.glob("*.npz"))
    if not files:
        raise SystemExit(f"no saved logs (*.npz) in {folder}: run 'save' with the reference install first")
    different = 0
    for path in files:
        scenario_type, seed = path.stem.rsplit("-", 1)
        mine = log_arrays(scenario_type, int(seed))
        with np.load(path) as saved:
            names = [n for n in ARRAYS if not (mine[n].shape == saved[n].shape and np.array_equal(mine[n], saved[n]))]
        if names:
            different += 1
            print(f"{path.stem}: {', '.join(names)} differ")
    print(f"{different} of {len(files)} logs differ")
    return different


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("action", choices=("save", "compare"))
    parser.add_argument("folder", type=Path)
    parser.add_argument("--seeds", default=DEFAULT_SEEDS, help=f"seeds of every type to save (default {DEFAULT_SEEDS})")
    args = parser.parse_args(argv)
    if args.action == "save":
        save(args.folder, parse_seeds(args.seeds))
        return 0
    return 1 if compare(args.folder) else 0


if __name__ == "__main__":
    sys.exit(main())
