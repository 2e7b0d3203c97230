"""Speed of stplug.sim, as ratios against highway-env measured in the same run.

Same traffic: a straight 4-lane road with 50 IDM/MOBIL vehicles at 10 Hz (highway-env's
"highway-v0" with vehicles_count 50, simulation and policy frequency 10, the ego on
IDLE; stplug.sim's ego tracks a constant-speed plan along its lane). Prints

  steps/s of one scenario, and per scenario with 64 scenarios stepped together,
  both against highway-env's steps/s (targets: >= 10x and >= 20x);
  seconds to generate expert logs of 15 s (measured on one per scenario type,
  extrapolated to 1,000) and closed-loop seconds per scenario for the expert.

Run: python benchmarks/sim_speed.py [--steps N]   (highway-env: pip install "stplug[bench]")
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from stplug.sim import SCENARIO_TYPES, ExpertPlanner, generate_log, make_scenario, run_closed_loop
from stplug.sim import agents as ag
from stplug.sim import maps
from stplug.sim.ego import EgoState, PLAN_STEPS, PLAN_DT, plan_to_world, track
from stplug.sim.scenarios import CAR, AgentSpec, lane_path
from stplug.sim.world import DT, _blocking, build_agents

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
    env.unwrapped.configure({"vehicles_count": VEHICLES, "simulation_frequency": 10, "policy_frequency": 10,
                             "duration": 10_000, "lanes_count": LANES})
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


class HighwayWorld:
    """stplug.sim's agents on a 4-lane road with 50 vehicles, the ego tracking a straight plan."""

    def __init__(self, seed: int, mobil_period: int) -> None:
        rng = np.random.default_rng(seed)
        self.roadmap = maps.straight_road(3000.0, LANES, 30.0)
        specs = []
        for k in range(VEHICLES):
            lane = k % LANES
            s = 60.0 + SPACING * (k // LANES) + rng.uniform(0, 5)
            road_lane = self.roadmap.lanes[lane]
            neighbours = tuple(lane_path(self.roadmap, [n]) if n is not None else None for n in (road_lane.left, road_lane.right))
            specs.append(AgentSpec(ag.VEHICLE, CAR, lane_path(self.roadmap, [lane]), s, rng.uniform(20, 25),
                                   v0=rng.uniform(22, 28), neighbours=neighbours))
        self.agents = build_agents(specs, lane_changes=True)
        self.ego = EgoState(40.0, -3.5, 0.0, 25.0)
        t = np.arange(1, PLAN_STEPS + 1) * PLAN_DT
        self.plan = np.stack([25.0 * t, np.zeros_like(t), np.zeros_like(t)], -1)
        self.mobil_period, self.k = mobil_period, 0

    def step(self) -> None:
        blocking = _blocking(self.agents, self.ego)
        if self.k % self.mobil_period == 0:
            self.agents = ag.mobil(self.agents, *blocking)
        self.agents = ag.step(self.agents, DT, *blocking, self.roadmap, self.k * DT)
        self.ego = track(self.ego, plan_to_world(self.plan, self.ego), DT)
        self.k += 1


def stplug_rate(steps: int, scenarios: int, mobil_period: int) -> float:
    worlds = [HighwayWorld(seed, mobil_period) for seed in range(scenarios)]
    start = time.perf_counter()
    for _ in range(steps):
        for world in worlds:
            world.step()
    return steps * scenarios / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch", type=int, default=64)
    args = parser.parse_args()
    reference = highway_env_rate(args.steps)
    print(f"highway-env highway-v0, {VEHICLES} vehicles: "
          + (f"{reference:.1f} steps/s" if reference else "not installed (pip install 'stplug[bench]')"))
    for period, label in ((ag.MOBIL_PERIOD, "lane changes decided every 1 s (as in the logs)"), (1, "decided every step")):
        one = stplug_rate(args.steps, 1, period)
        many = stplug_rate(max(args.steps // 10, 10), args.batch, period)
        ratio = (lambda r: f" = {r / reference:.1f}x highway-env") if reference else (lambda r: "")
        print(f"stplug.sim, {label}: one scenario {one:.0f} steps/s{ratio(one)}; "
              f"{args.batch} together {many:.0f} scenario-steps/s{ratio(many)}")
    start = time.perf_counter()
    logs = [generate_log(make_scenario(t, 0)) for t in SCENARIO_TYPES]
    per_log = (time.perf_counter() - start) / len(logs)
    print(f"expert logs of 15 s: {per_log:.2f} s each (one per scenario type), so about {1000 * per_log / 60:.0f} min "
          "for 1,000 on one core")
    start = time.perf_counter()
    run_closed_loop(logs, ExpertPlanner(), reactive=True)
    print(f"expert in reactive closed loop: {(time.perf_counter() - start) / len(logs):.2f} s per 15 s scenario")


if __name__ == "__main__":
    main()
