"""CommonRoad files: loading time per file, and the CommonRoad-protocol closed loop of CA on all of them.

Targets: loading a file <= 0.5 s; CA on the four bundled files, 20 s each,
<= 10 s; generated intersection scenes written as CommonRoad files at >= 5 per second. The figures
are wall seconds; the log-replay run in the same call is the reference the CA time is divided by
(the world's own cost without a planner that searches).

Run: python benchmarks/commonroad_speed.py [--folder FOLDER]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from stplug.sim import LogReplayPlanner, generate_log, run_closed_loop
from stplug.sim.commonroad import (
    BUNDLED_FOLDER,
    COMMONROAD_PROTOCOL_DURATION,
    intersection_scenarios,
    load_commonroad,
    to_commonroad,
)
from stplug.sim.stv_search import CAPlanner


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", type=Path, default=BUNDLED_FOLDER, help="CommonRoad files (default: the shipped)")
    args = parser.parse_args()
    files = sorted(args.folder.glob("*.xml"))
    if not files:
        raise SystemExit(f"no CommonRoad files in {args.folder}")
    load_commonroad(files[0])  # import commonroad-io once, outside the timing
    scenarios = []
    for path in files:
        start = time.perf_counter()
        scenarios += load_commonroad(path, COMMONROAD_PROTOCOL_DURATION)
        print(f"load {path.name}: {time.perf_counter() - start:.3f} s")
    logs = [generate_log(s) for s in scenarios]
    start = time.perf_counter()
    run_closed_loop(logs, LogReplayPlanner(logs), reactive=False, protocol="commonroad")
    replay = time.perf_counter() - start
    start = time.perf_counter()
    run_closed_loop(logs, CAPlanner(), reactive=False, protocol="commonroad")
    ca = time.perf_counter() - start
    print(
        f"CommonRoad protocol, {len(logs)} files x {COMMONROAD_PROTOCOL_DURATION:.0f} s: CA {ca:.2f} s, "
        f"log replay {replay:.2f} s (CA / replay = {ca / replay:.1f}x)"
    )
    generated = [generate_log(s) for s in intersection_scenarios(range(4))]
    with tempfile.TemporaryDirectory() as folder:
        start = time.perf_counter()
        for i, log in enumerate(generated):
            to_commonroad(log, Path(folder) / f"{i}.xml")
        rate = len(generated) / (time.perf_counter() - start)
    print(f"generated intersection scenes written: {rate:.1f} per second ({len(generated)} scenes of 20 s)")


if __name__ == "__main__":
    main()
