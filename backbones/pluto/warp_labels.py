"""Expert labels for speed-warped samples: what the embedded expert drives from the warped state.

A speed-warped copy (.speed_warp) shows a logged place at another ego speed, with a past that agrees
with it. Its own future (SpeedWarp.future) is the logged path re-timed back to the logged speed, which
no longer answers the traffic (a lead car, a crossing agent) once it runs a few metres off the log. Here
the copy's target is instead what the expert drives from the warped state: a branch of the closed loop
that follows the warped ego up to the sample's frame, then lets the expert drive ``PLAN_STEPS`` steps,
replanning every EXPERT_REPLAN_STEPS as it does when it writes the logs, with the other agents replaying
the log (they are as logged at the frame, which is what the copy's features show). So the target starts
from the speed the ego has and answers the traffic that is there (our world's expert can drive from any
state, which nuPlan's logs cannot).

    futures = expert_warp_futures(log, warps)   # (len(warps), PLAN_STEPS) world frame, rear axle; cached

The labels are a function of the scenario, the frames and the scales only, so they are cached under
``STPLUG_CACHE/warp_labels`` (one file per scenario and warp set); every fine-tuning seed reuses them.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from stplug.sim import ExpertPlanner
from stplug.sim.ego import PLAN_STEPS
from stplug.sim.replanning import Replanning
from stplug.sim.state import EgoStates
from stplug.sim.world import EXPERT_REPLAN_STEPS, LOG_FORMAT, Branch, Log, drive_branches
from stplug.utils import cache_dir, write_file_atomic

from .speed_warp import SpeedWarp

FORMAT = 1  # bump when what is cached changes
CACHE_FOLDER = "warp_labels"


def warp_branch(warp: SpeedWarp) -> Branch:
    """The closed loop that follows the warped ego from the log's start to the warp's frame (the agents replay the log)."""
    log = warp.log
    script = warp.past_ego(np.arange(log.start - warp.frame, 1))  # (frame - start + 1,) the warped past, then now
    return Branch(log, script)


def _key(log: Log, warps: Sequence[SpeedWarp]) -> str:
    scenario = log.scenario
    described = {"type": scenario.type, "seed": int(scenario.seed), "duration": float(scenario.duration),
                 "frames": [int(w.frame) for w in warps], "scales": [repr(float(w.scale)) for w in warps],
                 "steps": PLAN_STEPS, "format": FORMAT, "log_format": LOG_FORMAT}
    if any(w.acc is not None for w in warps):  # entries without redrawn accelerations keep their names
        described["accs"] = [None if w.acc is None else repr(float(w.acc)) for w in warps]
    return hashlib.sha256(json.dumps(described, sort_keys=True).encode()).hexdigest()[:20]


def _read(path: Path, count: int) -> EgoStates | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            futures = EgoStates(data["futures"])
    except (OSError, ValueError, KeyError, EOFError) as err:  # a damaged entry is recomputed
        warnings.warn(f"warp-label cache {path} is not usable ({err}); recomputing it", stacklevel=3)
        return None
    if futures.shape != (count, PLAN_STEPS):
        warnings.warn(f"warp-label cache {path} holds {futures.shape}, expected ({count}, {PLAN_STEPS}); "
                      "recomputing it", stacklevel=3)
        return None
    return futures


def expert_warp_futures(log: Log, warps: Sequence[SpeedWarp], use_cache: bool = True) -> EgoStates:
    """What the expert drives from each warped state of ``log`` (non-reactive): (len(warps), PLAN_STEPS) EgoStates,
    world frame, rear axle, one step apart after each warp's frame."""
    if not warps:
        return EgoStates.zeros(0, PLAN_STEPS)
    foreign = [w for w in warps if w.log is not log]
    if foreign:
        raise ValueError(f"every warp must be of the log {log.scenario.name!r}; {len(foreign)} are of other logs")
    path = cache_dir(CACHE_FOLDER) / f"{_key(log, warps)}.npz"
    if use_cache and path.is_file():
        cached = _read(path, len(warps))
        if cached is not None:
            return cached
    driven = drive_branches([warp_branch(w) for w in warps], Replanning(ExpertPlanner(), EXPERT_REPLAN_STEPS),
                            reactive=False, steps=PLAN_STEPS)
    futures = EgoStates.stack(driven)
    buffer = io.BytesIO()
    np.savez(buffer, futures=futures.array)
    write_file_atomic(path, buffer.getvalue())
    return futures


__all__ = ["expert_warp_futures", "warp_branch"]
