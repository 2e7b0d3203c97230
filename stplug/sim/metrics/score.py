"""The per-scenario score: every registered metric of one rollout, combined as nuPlan's CLS.

score = (product of the ``multiplier`` metrics) x (weighted mean of the ``weighted`` ones)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...conventions import DT
from ..ego import plans_to_world
from ..scenarios import route_baseline
from ..world import Rollout
from . import commonroad_scores, consistency, nuplan, rules  # noqa: F401  (register their metrics)
from .base import METRICS, RolloutRecord, scored_metrics
from .nuplan import Collision, found_collisions, progress_along


@dataclass
class ScenarioScore:
    metrics: dict[str, float] = field(default_factory=dict)
    collisions: list[Collision] = field(default_factory=list)

    @property
    def score(self) -> float:
        return self.metrics["score"]


def closed_loop_score(record: RolloutRecord) -> ScenarioScore:
    """Every registered metric of ``record`` (in registration order) and the CLS "score" (in [0, 1]).

    A reported metric that does not apply to the record returns None and is left out."""
    metrics = {}
    for name, spec in METRICS.items():
        value = spec.compute(record)
        if value is None and spec.role != "reported":
            raise ValueError(f"metric {name!r} ({spec.role}) returned None; only reported metrics may not apply")
        if value is not None:
            metrics[name] = value
    multiplier, weighted = 1.0, 0.0
    for name in scored_metrics("multiplier"):
        multiplier *= metrics[name]
    weights = scored_metrics("weighted")
    for name, weight in weights.items():
        weighted += weight * metrics[name]
    total_weight = sum(weights.values())
    metrics["score"] = multiplier * (weighted / total_weight if total_weight else 1.0)
    return ScenarioScore(metrics, record.memo(found_collisions))


def rollout_record(rollout: Rollout) -> RolloutRecord:
    """A rollout as the metrics read it; progress is compared with the expert's log over the same time. Its plans
    go to the world frame of the ego state each was made from (plan k at step k, time k DT)."""
    log, scenario = rollout.log, rollout.scenario
    k = len(rollout.plans)
    plans = plans_to_world(np.stack(rollout.plans), rollout.ego[:k]) if k else np.zeros((0, 0, 3))
    choices = tuple(rollout.choices[:k]) + (None,) * (k - len(rollout.choices))
    baseline = route_baseline(scenario) if scenario.route else None
    expert = log.ego[log.start : log.start + len(rollout.ego)]
    expert_progress = progress_along(baseline, expert) if baseline is not None else None
    return RolloutRecord(
        rollout.ego,
        rollout.agents,
        log.kind,
        log.size,
        scenario.roadmap,
        scenario.route,
        baseline,
        expert_progress,
        scenario.goal,
        plans,
        np.arange(k) * DT,
        choices,
        scenario.lights,
    )


def score_rollout(rollout: Rollout) -> ScenarioScore:
    """Every metric of one rollout; a planner failure scores nothing, like a crashed nuPlan run."""
    result = closed_loop_score(rollout_record(rollout))
    if rollout.error is not None:
        result.metrics["score"] = 0.0
    return result
