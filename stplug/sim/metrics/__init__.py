"""Closed-loop metrics: nuPlan's CLS terms and the CommonRoad-style DIST / JERK / FCT / SCT."""

from __future__ import annotations

from ..scenarios import route_baseline
from ..world import Rollout
from .commonroad import commonroad_metrics
from .nuplan import ScenarioScore, closed_loop_score, progress_along


def score_rollout(rollout: Rollout) -> ScenarioScore:
    """Every metric of one rollout; progress is compared with the expert's log over the same time."""
    log, scenario = rollout.log, rollout.scenario
    baseline = route_baseline(scenario) if scenario.route else None
    n = len(rollout.ego)
    expert = log.ego[log.start : log.start + n]
    expert_progress = progress_along(baseline, expert) if baseline is not None else None
    result = closed_loop_score(rollout.ego, rollout.agents, log.kind, log.size, scenario.roadmap, scenario.route,
                               baseline, expert_progress)
    result.metrics.update(commonroad_metrics(rollout.ego, rollout.agents, log.size))
    if rollout.error is not None:
        result.metrics["score"] = 0.0  # a planner failure scores nothing, like a crashed nuPlan run
    return result


__all__ = ["ScenarioScore", "closed_loop_score", "commonroad_metrics", "score_rollout"]
