"""A planner called every few steps per stream, its plan followed in between.

The logging expert drives so (``world.EXPERT_REPLAN_STEPS``): it plans every 0.5 s and the
tracker follows that plan for the steps between. ``Replanning`` gives any planner that
rhythm inside ``run_closed_loop`` (which asks for a plan at every step): between calls it
returns the plan it holds, moved on by the steps since and expressed in the present ego
frame, so the tracker sees the same points as the log's ``track(..., elapsed=since)``. What the
planner reported choosing for the held plan (stplug.sim.choices) is reported for every step it is held.

    expert = Replanning(ExpertPlanner(), every=EXPERT_REPLAN_STEPS)
    rollouts = run_closed_loop(logs, expert, reactive=True)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .choices import Choice, planner_choices
from .ego import PLAN_STEPS, plans_to_world
from .geometry import Array, to_frame
from .observation import Observation, Planner, end_streams
from .state import EgoStates


class Replanning:
    """``planner`` asked once per ``every`` steps of each stream; the held plan (world frame) in between."""

    def __init__(self, planner: Planner, every: int) -> None:
        if not 1 <= every < PLAN_STEPS:
            raise ValueError(f"Replanning needs 1 <= every < {PLAN_STEPS} steps (a plan's length), got {every}")
        self.planner, self.every = planner, every
        self.held: dict[str, tuple[Array, int]] = {}  # stream -> (world-frame plan (T, 3), steps since it was made)
        self.chosen: dict[str, Choice | None] = {}  # stream -> the planner's report for the held plan

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        fresh = [j for j, sid in enumerate(stream_ids) if sid not in self.held or self.held[sid][1] >= self.every]
        if fresh:
            asked = [stream_ids[j] for j in fresh]
            plans = np.asarray(self.planner.plan([observations[j] for j in fresh], asked))
            now = EgoStates.stack([observations[j].ego_now for j in fresh])
            for j, world in zip(fresh, plans_to_world(plans, now)):
                self.held[stream_ids[j]] = (world, 0)
            self.chosen.update(zip(asked, planner_choices(self.planner, asked)))
        out = []
        for obs, sid in zip(observations, stream_ids):
            world, since = self.held[sid]
            ahead = world[since:]
            ahead = np.concatenate([ahead, np.repeat(ahead[-1:], PLAN_STEPS - len(ahead), 0)])  # (PLAN_STEPS, 3)
            now = obs.ego_now
            local, heading = to_frame(ahead[:, :2], ahead[:, 2], now.xy, float(now.heading))
            out.append(np.concatenate([local, heading[:, None]], 1))
            self.held[sid] = (world, since + 1)
        return np.stack(out)

    def choices(self, stream_ids: Sequence[str]) -> list[Choice | None]:
        """What the planner chose for each stream's held plan (stplug.sim.choices)."""
        return [self.chosen.get(sid) for sid in stream_ids]

    def end(self, stream_ids: Sequence[str]) -> None:
        for sid in stream_ids:
            self.held.pop(sid, None)
            self.chosen.pop(sid, None)
        end_streams(self.planner, stream_ids)
