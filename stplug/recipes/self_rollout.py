"""Self-rollout history (DAgger-style fine-tuning data): the frozen backbone's own closed loop, labelled by the expert.

Replay from logs shows the adapter history that the expert made: in closed loop the history is the
planner's own, and its states drift off the log. Here the frozen backbone drives every fine-tuning
scenario (reactive by default, or with the other agents replaying the log), each visited state every
``stride`` steps is labelled by the embedded expert
from that state (our world's expert can plan from any state, which nuPlan's logs cannot), and
the past slots replay the visited states at the slot offsets (the backbone's own past).

Two labels (LABELS): ``plan``, the expert's 8 s plan from the state (what it intends, open loop),
or ``driven``, the 8 s the expert then drives from the state in the same closed loop,
replanning every 0.5 s as it does when it writes the logs (``stplug.sim.drive_branches``), so
the label is of the log's own kind. The two differ by 1.77 m (ADE over 8 s) on the shipped
backbone's 5,208 visited training states (docs/ablation-validation-format3.md). Non-reactive, a driven
label from a state on the log is the log's own future (the logs' agents replay what they did);
reactive, the agents drive with nuPlan's IDM and the expert's drive from the log's start state is
1.75 m (ADE over 8 s; median 0.63) from its log.

    visits = self_rollout_visits(backbone, planner, logs, sha, stride=5, labels="driven")   # cached
    samples = backbone.visited_samples(visits, (-10,), "own")

A Visit is one scenario's visited log (the log's history before the start, then the rollout's ego and
agent states) with the sampled frames and the expert's future from each, world frame (T,) per frame.
The rollouts and labels are a function of the weight file and the scenarios only, so they are cached
under ``STPLUG_CACHE/self_rollout``; every fine-tuning seed and configuration reuses them.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stplug.conventions import DT
from stplug.sim import ExpertPlanner, Log, run_closed_loop
from stplug.sim.ego import PLAN_STEPS, plans_to_world
from stplug.sim.replanning import Replanning
from stplug.sim.state import AgentStates, EgoStates
from stplug.sim.world import EXPERT_REPLAN_STEPS, LOG_FORMAT, Branch, Rollout, drive_branches
from stplug.utils import Progress, cache_dir, write_file_atomic

from .registry import Backbone

FORMAT = 1  # bump when what is cached changes
LABEL_BATCH = 64  # visited states the expert plans for in one batched call
LABELS = ("plan", "driven")


@dataclass(frozen=True)
class Visit:
    """One scenario as the frozen backbone drove it.

    log      the visited log: the expert log's frames before the start, then the rollout's (F,)
    frames   (V,) visited frames that are samples (log frame numbers, >= log.start)
    futures  (V, T) EgoStates: the expert's plan from each such frame, world frame, rear axle
    """

    log: Log
    frames: np.ndarray
    futures: EgoStates


def visited_log(log: Log, ego: EgoStates, agents: AgentStates) -> Log:
    """The expert log's history before its start followed by the closed-loop states (from the start)."""
    start = log.start
    return Log(log.scenario, EgoStates.concatenate([log.ego[:start], ego]),
               AgentStates.concatenate([log.agents[:start], agents]), log.kind, log.size, log.paths, log.s0, log.d0)


def expert_futures(observations: Sequence[Any], names: Sequence[str]) -> EgoStates:
    """The expert's plan from each observation as world-frame states (N, T): x, y, heading; speed from the steps."""
    expert = ExpertPlanner()
    plans = []
    for lo in range(0, len(observations), LABEL_BATCH):
        chunk, ids = list(observations[lo : lo + LABEL_BATCH]), [f"label/{n}" for n in names[lo : lo + LABEL_BATCH]]
        plans.append(expert.plan(chunk, ids))
        expert.end(ids)
    plan = np.concatenate(plans)  # (N, T, 3) ego frame
    now = EgoStates.stack([o.ego_now for o in observations])
    world = plans_to_world(plan, now)  # (N, T, 3)
    start = np.stack([now.x, now.y], -1)[:, None]
    steps = np.diff(np.concatenate([start, world[..., :2]], axis=1), axis=1)
    speed = np.linalg.norm(steps, axis=-1) / DT
    futures = EgoStates.zeros(*world.shape[:2])
    return futures.replace(x=world[..., 0], y=world[..., 1], heading=world[..., 2], v=speed)


def driven_futures(log: Log, rollout: Rollout, frames: np.ndarray) -> EgoStates:
    """What the expert drives from each visited frame (V,) of ``rollout``, 8 s each: (V, T) world frame.

    Each branch follows the rollout's ego up to its frame (reactive agents react to it as they did),
    then the expert drives, replanning every EXPERT_REPLAN_STEPS as in the logs, in the rollout's mode."""
    branches = [Branch(log, rollout.ego[: int(f) - log.start + 1]) for f in frames]
    driven = drive_branches(branches, Replanning(ExpertPlanner(), EXPERT_REPLAN_STEPS), reactive=rollout.reactive,
                            steps=PLAN_STEPS)
    return EgoStates.stack(driven)


def _key(weights_sha: str, log: Log, stride: int, labels: str, reactive: bool = True,
         hide_ego_acceleration: bool = False) -> str:
    scenario = log.scenario
    described = {"weights": weights_sha, "type": scenario.type, "seed": int(scenario.seed),
                 "duration": float(scenario.duration), "stride": stride, "format": FORMAT, "log_format": LOG_FORMAT}
    if labels != "plan":  # entries written before the driven labels keep their names
        described["labels"] = labels
    if not reactive:  # and those of reactive rollouts, written before non-reactive ones
        described["reactive"] = False
    if hide_ego_acceleration:  # and those driven with the acceleration shown, written before it could be hidden
        described["hide_ego_acceleration"] = True
    text = json.dumps(described, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:20]


def _read(path: Path, log: Log) -> Visit | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            ego, agents = EgoStates(data["ego"]), AgentStates(data["agents"])
            frames, futures = data["frames"], EgoStates(data["futures"])
    except (OSError, ValueError, KeyError, EOFError) as err:  # a damaged entry is recomputed
        warnings.warn(f"self-rollout cache {path} is not usable ({err}); recomputing it", stacklevel=3)
        return None
    return Visit(visited_log(log, ego, agents), frames, futures)


def self_rollout_visits(backbone: Backbone, planner: Any, logs: Sequence[Log], weights_sha: str, stride: int,
                        use_cache: bool = True, labels: str = "plan", reactive: bool = True,
                        hide_ego_acceleration: bool = False) -> list[Visit]:
    """Drive ``logs`` with the frozen ``planner`` (the other agents ``reactive`` or replaying the log; shown the
    ego's acceleration as 0 with ``hide_ego_acceleration``, stplug.sim.ego_view) and label every ``stride``-th
    visited state with the expert's plan from it or what the expert drives from it (``labels``, one of LABELS;
    the expert sees the world's own state)."""
    if labels not in LABELS:
        raise ValueError(f"self-rollout labels must be one of {LABELS}, got {labels!r}")
    folder = cache_dir("self_rollout")
    paths = [folder / f"{_key(weights_sha, log, stride, labels, reactive, hide_ego_acceleration)}.npz" for log in logs]
    visits: list[Visit | None] = [_read(p, log) if use_cache and p.is_file() else None for p, log in zip(paths, logs)]
    todo = [i for i, v in enumerate(visits) if v is None]
    if todo:
        driver = backbone.driven(planner, hide_ego_acceleration=hide_ego_acceleration)
        rollouts = run_closed_loop([logs[i] for i in todo], driver, reactive=reactive,
                                   label=f"self-rollout ({len(todo)} scenarios)")
        per_log: list[tuple[int, Log, np.ndarray]] = []
        for i, rollout in zip(todo, rollouts):
            log = visited_log(logs[i], rollout.ego, rollout.agents)
            frames = np.arange(log.start, log.start + len(rollout.ego), stride)  # as the log samples: the end too
            per_log.append((i, log, frames))
        if labels == "plan":
            states = [log.observation(int(f)) for _, log, frames in per_log for f in frames]
            names = [f"{log.scenario.name}@{int(f)}" for _, log, frames in per_log for f in frames]
            with Progress(1, "expert labels") as bar:
                futures = expert_futures(states, names)
                bar.update()
        else:
            with Progress(len(per_log), "expert drives from the visited states") as bar:
                driven = []
                for (i, _, frames), rollout in zip(per_log, rollouts):
                    driven.append(driven_futures(logs[i], rollout, frames))
                    bar.update()
            futures = EgoStates.concatenate(driven)
        at = 0
        for (i, log, frames), rollout in zip(per_log, rollouts):
            mine = futures[at : at + len(frames)]
            at += len(frames)
            visits[i] = Visit(log, frames, mine)
            buffer = io.BytesIO()
            np.savez(buffer, ego=rollout.ego.array, agents=rollout.agents.array, frames=frames, futures=mine.array)
            write_file_atomic(paths[i], buffer.getvalue())
    return [v for v in visits if v is not None]
