"""The metric interface: every closed-loop metric is one function of one rollout record, registered
with its role in the score.

    @register_metric("drivable_area_compliance", role="multiplier")
    def drivable_area_compliance(record: RolloutRecord) -> float: ...

Roles, as nuPlan's CLS combines them: ``multiplier`` metrics multiply the score,
``weighted`` ones enter its weighted mean with their ``weight``, ``reported`` ones
(CommonRoad's DIST / JERK / FCT / SCT, the progress in metres) are reported only.
``closed_loop_score`` iterates the registry in registration order, so adding a
metric is adding one function. Work that several metrics share (the collisions
found, the lanes under the ego) is computed once per record with ``record.memo``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from ..geometry import Array, Polyline
from ..roadmap import RoadMap
from ..state import AgentStates, EgoStates, as_agent_states, as_ego_states

Role = Literal["multiplier", "weighted", "reported"]
ROLES = ("multiplier", "weighted", "reported")


@dataclass
class RolloutRecord:
    """What every metric reads of one rollout: states at the world's DT from the scenario's start.

    ego              EgoStates (N,)
    agents           AgentStates (N, A)
    kind             (A,) VEHICLE / PEDESTRIAN / STATIC / PARKED
    size             (A, 2) length, width (m)
    roadmap, route   the scenario's map and route lanes
    baseline         the route's centreline (progress is measured along it), None without a route
    expert_progress  the expert's progress along the baseline over the same time (m), None without a route
    goal             a CommonRoad planning problem's goal (stplug.sim.commonroad.Goal), None otherwise
    plans            (K, T, 3) the planner's plans, world frame [x, y, heading] (m, rad), in the order made;
                     None when not known
    plan_times       (K,) s since the scenario's start at which each plan was made; None when not known
    choices          (K,) what the planner reported choosing for each plan (stplug.sim.choices.Choice, or None
                     for a plan it said nothing of); None when not known
    lights           the scenario's traffic lights (stplug.sim.traffic_lights.TrafficLights; state k is at
                     k DT s), None where it has none
    """

    ego: EgoStates
    agents: AgentStates
    kind: Array
    size: Array
    roadmap: RoadMap
    route: tuple[int, ...] = ()
    baseline: Polyline | None = None
    expert_progress: float | None = None
    goal: Any = None
    plans: Array | None = None
    plan_times: Array | None = None
    choices: tuple[Any, ...] | None = None
    lights: Any = None
    _memo: dict[Callable[..., Any], Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.ego = as_ego_states(self.ego)
        self.agents = as_agent_states(self.agents)
        self.route = tuple(self.route)

    def memo(self, compute: Callable[["RolloutRecord"], Any]) -> Any:
        """compute(self), computed once per record."""
        if compute not in self._memo:
            self._memo[compute] = compute(self)
        return self._memo[compute]


Metric = Callable[[RolloutRecord], "float | None"]  # None: a reported metric that does not apply (left out)


@dataclass(frozen=True)
class MetricSpec:
    name: str
    compute: Metric
    role: Role
    weight: float = 0.0


METRICS: dict[str, MetricSpec] = {}


def scored_metrics(role: Role) -> dict[str, float]:
    """{name: weight} of the registered metrics of ``role`` ("multiplier" or "weighted"), in registration order:
    what the CLS combines (stplug.sim.metrics.score) and what its points split names (stplug.sim.report)."""
    return {name: spec.weight for name, spec in METRICS.items() if spec.role == role}


def register_metric(name: str, role: Role, weight: float = 0.0) -> Callable[[Metric], Metric]:
    """Decorator: register ``compute(record) -> float`` under ``name`` (a ``weighted`` role needs a weight > 0)."""
    if role not in ROLES:
        raise ValueError(f"metric {name!r}: role must be one of {ROLES}, got {role!r}")
    if (role == "weighted") != (weight > 0):
        raise ValueError(f"metric {name!r}: a weight > 0 goes with the 'weighted' role only (got {role!r}, {weight})")

    def add(compute: Metric) -> Metric:
        if name in METRICS:
            raise ValueError(f"a metric named {name!r} is registered already")
        METRICS[name] = MetricSpec(name, compute, role, weight)
        return compute

    return add


def unregister_metric(name: str) -> None:
    """Remove a registered metric (for tests and experiments)."""
    METRICS.pop(name)
