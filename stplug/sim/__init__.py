"""stplug.sim: a small, deterministic closed-loop driving world with nuPlan's scoring.

    from stplug.sim import ExpertPlanner, cached_log, run_closed_loop
    from stplug.sim.metrics import score_rollout

    logs = [cached_log("starting_left_turn", seed) for seed in range(10)]
    rollouts = run_closed_loop(logs, ExpertPlanner(), reactive=True)
    scores = [score_rollout(r).score for r in rollouts]

Layout: roadmap.py / maps.py (lane graphs), scenarios.py (the 14 types), agents.py
(IDM, MOBIL, pedestrians), ego.py (bicycle and tracker), expert.py (PDM-like expert,
IDM planner), world.py (logs, closed loop and branches from a driven state, log replay),
replanning.py (a planner asked every few steps, as the logging expert is), metrics/ (nuPlan CLS,
CommonRoad), report.py (tables), render.py (pictures, needs matplotlib).
"""

from .expert import ExpertPlanner, IDMPlanner
from .observation import Observation, Planner, PlannerError
from .roadmap import Lane, MapError, RoadMap
from .scenarios import SCENARIO_TYPES, Scenario, ScenarioError, make_scenario
from .replanning import Replanning
from .world import (
    Branch, Log, LogReplayPlanner, Rollout, cached_log, cached_logs, drive_branches, generate_log, run_closed_loop,
)

__all__ = [
    "Branch", "ExpertPlanner", "IDMPlanner", "Lane", "Log", "LogReplayPlanner", "MapError", "Observation", "Planner",
    "PlannerError", "Replanning", "RoadMap", "Rollout", "SCENARIO_TYPES", "Scenario", "ScenarioError", "cached_log", "cached_logs",
    "drive_branches", "generate_log", "make_scenario", "run_closed_loop",
]
