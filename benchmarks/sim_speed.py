"""Speed of stplug.sim, as ratios against highway-env measured in the same run.

Same traffic: a straight 4-lane road with 50 IDM/MOBIL vehicles at 10 Hz (highway-env's
"highway-v0" with vehicles_count 50, simulation and policy frequency 10, the ego on
IDLE; stplug.sim's ego tracks a constant-speed plan along its lane). Prints

  steps/s of one scenario, and per scenario with 64 scenarios stepped together,
  both against highway-env's steps/s (targets: >= 10x and >= 20x);
  seconds to generate expert logs of 15 s (measured on one per scenario type,
  extrapolated to 1,000) and closed-loop seconds per scenario for the expert.

Run: python benchmarks/sim_speed.py [--steps N] [--batch B] [--types TYPE ...]   (highway-env: pip install "stplug[bench]")
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from stplug.conventions import DT
from stplug.sim import SCENARIO_TYPES, ExpertPlanner, generate_log, make_scenario, maps, run_closed_loop
from stplug.sim import agents as ag
from stplug.sim.ego import PLAN_DT, PLAN_STEPS, plans_to_world, track_many
from stplug.sim.geometry import Array
from stplug.sim.scenarios import CAR, AgentSpec, lane_path
from stplug.sim.state import EgoStates
from stplug.sim.world import blockers, build_agents

VEHICLES = 50
LANES = 4
SPACING = 18.0  # m between vehicles in a lane at the start


def highway_env_rate(steps: int) -> float | None:
    try:
        import gymnasium
        import highway_env  # noqa: F401
    except ImportError:
        return None
    env = gymnasium.make("highway-v0", render_mode=None)
    env.unwrapped.configure(
        {
            "vehicles_count": VEHICLES,
            "simulation_frequency": 10,
            "policy_frequency": 10,
            "duration": 10_000,
            "lanes_count": LANES,
        }
    )
    env.reset(seed=0)
    idle = 1
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(idle)
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def highway_scenario(seed: int) -> tuple[ag.Agents, Array, Array]:
    """stplug.sim's agents on a 4-lane road with 50 vehicles; the ego (a record of shape ()) and its
    constant-speed plan (T, 3)."""
    rng = np.random.default_rng(seed)
    roadmap = maps.straight_road(3000.0, LANES, 30.0)
    specs = []
    for k in range(VEHICLES):
        lane = k % LANES
        s = 60.0 + SPACING * (k // LANES) + rng.uniform(0, 5)
        road_lane = roadmap.lanes[lane]
        neighbours = tuple(
            lane_path(roadmap, [n]) if n is not None else None for n in (road_lane.left, road_lane.right)
        )
        specs.append(
            AgentSpec(
                ag.VEHICLE,
                CAR,
                lane_path(roadmap, [lane]),
                s,
                rng.uniform(20, 25),
                v0=rng.uniform(22, 28),
                neighbours=neighbours,
            )
        )
    t = np.arange(1, PLAN_STEPS + 1) * PLAN_DT
    plan = np.stack([25.0 * t, np.zeros_like(t), np.zeros_like(t)], -1)
    return (
        build_agents(specs, lane_changes=True),
        EgoStates.from_fields(x=40.0, y=-3.5, heading=0.0, v=25.0, acc=0.0, steer=0.0),
        plan,
    )


def stplug_rate(steps: int, scenarios: int, mobil_period: int) -> float:
    """Scenario-steps per second with ``scenarios`` highway scenarios stepped as one batch."""
    parts = [highway_scenario(seed) for seed in range(scenarios)]
    roadmaps = [maps.straight_road(3000.0, LANES, 30.0)] * scenarios
    agents = ag.Agents.concat([p[0] for p in parts])
    egos = EgoStates.stack([p[1] for p in parts])
    plans = np.stack([p[2] for p in parts])
    start = time.perf_counter()
    for k in range(steps):
        boxes = blockers(agents, egos)
        if k % mobil_period == 0:
            agents = ag.mobil(agents, boxes)
        agents = ag.step(agents, DT, boxes, roadmaps, k * DT)
        egos = track_many(egos, plans_to_world(plans, egos), DT)
    return steps * scenarios / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument(
        "--types",
        nargs="+",
        default=list(SCENARIO_TYPES),
        choices=SCENARIO_TYPES,
        metavar="TYPE",
        help="the scenario types whose expert log is generated and driven (default: every type)",
    )
    args = parser.parse_args()
    reference = highway_env_rate(args.steps)
    print(
        f"highway-env highway-v0, {VEHICLES} vehicles: "
        + (f"{reference:.1f} steps/s" if reference else "not installed (pip install 'stplug[bench]')")
    )
    for period, label in (
        (ag.MOBIL_PERIOD, "lane changes decided every 1 s (as in the logs)"),
        (1, "decided every step"),
    ):
        one = stplug_rate(args.steps, 1, period)
        many = stplug_rate(max(args.steps // 10, 10), args.batch, period)
        ratio = (lambda r: f" = {r / reference:.1f}x highway-env") if reference else (lambda r: "")
        print(
            f"stplug.sim, {label}: one scenario {one:.0f} steps/s{ratio(one)}; "
            f"{args.batch} together {many:.0f} scenario-steps/s{ratio(many)}"
        )
    start = time.perf_counter()
    logs = [generate_log(make_scenario(t, 0)) for t in args.types]
    per_log = (time.perf_counter() - start) / len(logs)
    print(
        f"expert logs of 15 s: {per_log:.2f} s each (one per scenario type, {len(logs)} types), so about {1000 * per_log / 60:.0f} min "
        "for 1,000 on one core"
    )
    start = time.perf_counter()
    run_closed_loop(logs, ExpertPlanner(), reactive=True)
    print(f"expert in reactive closed loop: {(time.perf_counter() - start) / len(logs):.2f} s per 15 s scenario")


if __name__ == "__main__":
    main()
