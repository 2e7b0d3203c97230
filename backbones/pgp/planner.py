"""The PGP-like model (alone or wrapped by stplug) as a stplug.sim closed-loop planner.

Each step (stplug.backbones.sim_planner): features for every active scenario, one batched forward
pass, then per scenario the plan is chosen by the *route rule*: the most probable mode whose points all
lie on a lane of the scenario's route (within ROUTE_MARGIN of its edges); when no mode stays on the
route, the most probable mode. The mode's 0.5 s points are resampled to the world's 0.1 s steps
(linearly from the ego's position at t = 0), continued past the 6 s horizon at the last step's
velocity to the world's PLAN_STEPS, with headings along the path (the last one held where the
plan stands still). Plans are [x, y, heading] in the ego frame, as stplug.sim expects.

What each plan chose (``choose``, stplug.sim.choices): the lanes the plan follows, read from its geometry
(stplug.sim.choices.lanes_followed), and no mode: the modes are K-means clusters sorted by probability afresh at every
call, so a mode's index names no decision from one call to the next.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from stplug.backbones.sim_planner import BatchedSimPlanner

from stplug.sim.choices import Choice, lanes_followed
from stplug.sim.ego import PLAN_STEPS, plans_to_world
from stplug.sim.observation import Observation

from .data import FUTURE_STRIDE
from .features import FeatureConfig, build_features

ROUTE_MARGIN = 0.5  # m beyond a route lane's edges that still counts as on it
STANDING_STEP = 1e-3  # m: shorter steps keep the previous heading


def resample_plan(points: np.ndarray, stride: int = FUTURE_STRIDE, steps: int = PLAN_STEPS) -> np.ndarray:
    """Ego-frame points (T, 2) every ``stride`` world steps -> a plan (steps, 3) [x, y, heading] every step."""
    t_known = np.arange(len(points) + 1) * stride
    known = np.concatenate([np.zeros((1, 2)), points])
    t = np.arange(1, steps + 1)
    xy = np.stack([np.interp(t, t_known, known[:, i]) for i in range(2)], -1)
    beyond = t > t_known[-1]
    if beyond.any():
        velocity = (known[-1] - known[-2]) / stride
        xy[beyond] = known[-1] + (t[beyond] - t_known[-1])[:, None] * velocity
    step = np.diff(np.concatenate([np.zeros((1, 2)), xy]), axis=0)
    moving = np.linalg.norm(step, axis=1) > STANDING_STEP
    last_moving = np.maximum.accumulate(np.where(moving, np.arange(steps), -1))  # forward fill over standing steps
    tangent = np.arctan2(step[:, 1], step[:, 0])
    heading = np.where(last_moving >= 0, tangent[np.maximum(last_moving, 0)], 0.0)
    return np.concatenate([xy, heading[:, None]], -1)


def on_route(obs: Observation, modes: np.ndarray) -> np.ndarray:
    """Which modes (K, T, 2), ego frame, keep every point on a lane of the observation's route: (K,) bool."""
    points = np.concatenate([modes, np.zeros((*modes.shape[:2], 1))], -1)  # headings do not matter here
    world = plans_to_world(points, obs.ego_now[None])[..., :2].reshape(-1, 2)  # (K * T, 2)
    route = set(obs.route)
    holders = obs.roadmap.lanes_containing(world, margin=ROUTE_MARGIN)
    ok = np.array([bool(route.intersection(h)) for h in holders])
    return ok.reshape(modes.shape[:2]).all(axis=1)


class PGPSimPlanner(BatchedSimPlanner):
    build = staticmethod(build_features)
    default_features = FeatureConfig()

    def plans(
        self, batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor], observations: Sequence[Observation]
    ) -> np.ndarray:
        modes = out["trajectory"].double().numpy()  # (b, K, T, 2), most probable first
        plans = []
        for obs, own in zip(observations, modes):
            keep = on_route(obs, own)
            choice = int(np.argmax(keep)) if keep.any() else 0
            plans.append(resample_plan(own[choice]))
        return np.stack(plans)

    def choose(
        self,
        batch: dict[str, torch.Tensor],
        out: dict[str, torch.Tensor],
        observations: Sequence[Observation],
        plans: np.ndarray,
    ) -> list[Choice]:
        return [Choice(lanes=lanes_followed(obs, plan, FUTURE_STRIDE)) for obs, plan in zip(observations, plans)]
