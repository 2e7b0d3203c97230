"""stplug.sim: a small, deterministic closed-loop driving world with nuPlan's scoring.

    from stplug.sim import make_scenario, generate_log, run_closed_loop, ExpertPlanner, score_rollout
"""

from .expert import ExpertPlanner, IDMPlanner
from .observation import Observation, Planner, PlannerError
from .roadmap import Lane, MapError, RoadMap
from .scenarios import SCENARIO_TYPES, Scenario, ScenarioError, make_scenario
from .world import Log, LogReplayPlanner, Rollout, generate_log, run_closed_loop

__all__ = [
    "ExpertPlanner", "IDMPlanner", "Lane", "Log", "LogReplayPlanner", "MapError", "Observation", "Planner",
    "PlannerError", "RoadMap", "Rollout", "SCENARIO_TYPES", "Scenario", "ScenarioError", "generate_log", "make_scenario",
    "run_closed_loop",
]
