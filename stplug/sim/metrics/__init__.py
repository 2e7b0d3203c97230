"""Closed-loop metrics: nuPlan's CLS terms, the CommonRoad-style DIST / JERK / FCT / SCT, the temporal
consistency of the plans and red-light runs (reported beside the CLS, not scored into it).

base.py is the interface (a RolloutRecord and the metric registry), nuplan.py, commonroad_scores.py,
consistency.py and rules.py register their metrics, score.py combines them per scenario.
"""

from __future__ import annotations

from .base import METRICS, MetricSpec, RolloutRecord, register_metric, scored_metrics, unregister_metric
from .commonroad_scores import commonroad_metrics
from .score import ScenarioScore, closed_loop_score, rollout_record, score_rollout

__all__ = [
    "METRICS",
    "MetricSpec",
    "RolloutRecord",
    "ScenarioScore",
    "closed_loop_score",
    "commonroad_metrics",
    "register_metric",
    "rollout_record",
    "score_rollout",
    "scored_metrics",
    "unregister_metric",
]
