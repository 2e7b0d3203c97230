"""What a planner sees at one step, and the planner interface of the closed loop.

A planner is any object with

    plan(observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray  # (B, 80, 3)

returning, for each observation, 8 s of [x, y, heading] at 0.1 s steps in the
**ego frame at planning time** (origin at the rear axle, x forward, y left,
heading relative to the ego's). It is called once per simulation step with
every active scenario; ``stream_ids`` name the episodes (this is how
stplug's intention pool follows each one). ``end(stream_ids)``, if the
planner has it, is called when episodes finish. ``choices(stream_ids)``, if the
planner has it, says which candidate each stream's latest plan is
(stplug.sim.choices); the temporal-consistency metrics read it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from .geometry import Array
from .roadmap import RoadMap
from .state import AgentStates, EgoStates

HISTORY_STEPS = 20  # 2 s of history at 10 Hz, plus the present frame


@dataclass(frozen=True)
class Observation:
    """One scenario at one step, world frame (stplug.sim.state names the fields).

    ego        EgoStates (H+1,)      the rear axle's x, y, heading, v, acc, steer; the last frame is now
    agents     AgentStates (H+1, A)  every agent's box-centre x, y, heading, v, valid per frame
    kind       (A,)                  0 vehicle, 1 pedestrian, 2 static object, 3 parked vehicle
    size       (A, 2)                length, width (m)
    traffic_lights  {lane id: state}  each controlled lane's light now: 0 green, 1 amber, 2 red
                                     (stplug.sim.traffic_lights); the lane with the stop line and the
                                     connectors leaving it; {} where the scenario has no lights

    Plain arrays (H+1, 6) and (H+1, A, 5) given for ego and agents are wrapped in their records.
    """

    scenario: str
    t: float  # s since the scenario's start
    ego: EgoStates
    agents: AgentStates
    kind: Array
    size: Array
    roadmap: RoadMap
    route: tuple[int, ...]
    traffic_lights: Mapping[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.ego, EgoStates):
            object.__setattr__(self, "ego", EgoStates(self.ego))
        if not isinstance(self.agents, AgentStates):
            object.__setattr__(self, "agents", AgentStates(self.agents))

    @property
    def ego_now(self) -> EgoStates:
        """The ego's state now (a record of shape ())."""
        return self.ego[-1]

    @property
    def agents_now(self) -> AgentStates:
        """Every agent's state now (A,)."""
        return self.agents[-1]


class Planner(Protocol):
    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray: ...


def end_streams(planner: object, stream_ids: Sequence[str]) -> None:
    """Tell ``planner`` that these streams are over, if it keeps per-stream state (an ``end`` method)."""
    end = getattr(planner, "end", None)
    if callable(end):
        end(stream_ids)


class PlannerError(RuntimeError):
    """A planner's output that the simulator cannot use (wrong shape, NaN), naming the scenario."""


def check_plans(plans: object, observations: Sequence[Observation], steps: int) -> list[Array | PlannerError]:
    """Each plan as a (steps, 3) float array, or the error for that scenario."""
    out: list[Array | PlannerError] = []
    try:
        array = np.asarray(plans, dtype=np.float64)
    except (TypeError, ValueError) as err:
        return [PlannerError(f"scenario {o.scenario}: planner output is not numeric ({err})") for o in observations]
    if array.ndim != 3 or array.shape[0] != len(observations) or array.shape[1:] != (steps, 3):
        return [
            PlannerError(
                f"scenario {o.scenario}: planner returned shape {array.shape}, expected "
                f"({len(observations)}, {steps}, 3) [x, y, heading] in the ego frame"
            )
            for o in observations
        ]
    for plan, obs in zip(array, observations):
        if not np.isfinite(plan).all():
            out.append(PlannerError(f"scenario {obs.scenario}: planner returned NaN or inf at t={obs.t:.1f} s"))
        else:
            out.append(plan)
    return out
