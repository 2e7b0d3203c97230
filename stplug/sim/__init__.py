"""stplug.sim: a small, deterministic closed-loop driving world with nuPlan's scoring.

    from stplug.sim import ExpertPlanner, cached_log, run_closed_loop
    from stplug.sim.metrics import score_rollout

    logs = [cached_log("starting_left_turn", seed) for seed in range(10)]
    rollouts = run_closed_loop(logs, ExpertPlanner(), reactive=True)
    scores = [score_rollout(r).score for r in rollouts]

Layout: roadmap.py / maps.py (lane graphs), scenarios.py (the 14 types), agents.py
(IDM, MOBIL, pedestrians), ego.py (bicycle and tracker), expert.py (PDM-like expert,
IDM planner), world.py (logs, closed loop, log replay), metrics/ (nuPlan CLS,
CommonRoad), report.py (tables), render.py (pictures, needs matplotlib).
"""

from .expert import ExpertPlanner, IDMPlanner
from .observation import Observation, Planner, PlannerError
from .roadmap import Lane, MapError, RoadMap
from .scenarios import SCENARIO_TYPES, Scenario, ScenarioError, make_scenario
from .world import Log, LogReplayPlanner, Rollout, cached_log, cached_logs, generate_log, run_closed_loop

__all__ = [
    "ExpertPlanner", "IDMPlanner", "Lane", "Log", "LogReplayPlanner", "MapError", "Observation", "Planner",
    "PlannerError", "RoadMap", "Rollout", "SCENARIO_TYPES", "Scenario", "ScenarioError", "cached_log", "cached_logs",
    "generate_log", "make_scenario", "run_closed_loop",
]
