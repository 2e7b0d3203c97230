"""A planner whose plans never start faster than the ego drives: the plan's path, re-timed.

A learned planner's plan does not always start at the speed the ego drives: the Pluto-like
backbone, trained with Pluto's state dropout, plans the speed it expects at a place more than the
speed it has (docs/ablation-validation-format3.md), and the tracker then accelerates hard to catch
up with the first points, which breaks nuPlan's comfort bounds. ``StartSpeedAligned`` keeps every
plan's path and re-times a plan that starts faster than the ego: the plan's own step speeds plus
the offset (present speed - the plan's first step speed, < 0), the offset fading linearly to 0
over ``blend_s``; after that the plan's speed profile is its own. A plan that starts at or below
the present speed is driven as it is: it brakes, and braking is never delayed. (Re-timing those
too, the offset > 0, was tried first: it turns a plan's wish to slow down into a plan to keep the
present speed, at every replanning anew, so the ego accelerated into queues the plans braked for;
docs/ablation-validation-format3.md, its last section.) So the re-timed drive is never further
along the path than the plan's own at any step. Points are placed by arc length along the plan's
path (from the present pose), so the path is never left. A post-processing step of the driver,
like Pluto's rule-based one (which LHPF's "pure learning" rows leave out): it changes the
planner, not the world or its scoring.

    planner = StartSpeedAligned(backbone.drive(model), blend_s=START_SPEED_BLEND_S)
    rollouts = run_closed_loop(logs, planner, reactive=True)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from stplug.conventions import DT

from .geometry import Array
from .observation import Observation, Planner, end_streams

START_SPEED_BLEND_S = 2.0  # s: how long the start-speed offset takes to fade out
START_SPEED_RULE = "slower-only"  # what a run record names the re-timing by (plans are only ever slowed)


def _check_blend(blend_s: float) -> None:
    if blend_s <= 0 or not np.isfinite(blend_s):
        raise ValueError(f"blend_s must be a positive number of seconds, got {blend_s}")


def retimed_plan(plan: Array, speed: float, blend_s: float, dt: float = DT) -> Array:
    """One plan (T, 3) [x, y, heading] in the ego frame, its first step driven at no more than ``speed`` (m/s).

    Step k (1-based) is driven at max(0, v_k + min(0, speed - v_1) * max(0, 1 - (k - 1) * dt / blend_s)),
    v_k the plan's own step speeds (so never faster than the plan's own); positions and headings are
    the path's at the distances so driven. Returns a new (T, 3) array."""
    _check_blend(blend_s)
    plan = np.asarray(plan, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] != 3:
        raise ValueError(f"a plan is (T, 3) [x, y, heading], got shape {plan.shape}")
    path = np.concatenate([np.zeros((1, 3)), plan])  # from the present pose, the ego frame's origin
    steps = np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1)  # (T,) m
    along = np.concatenate([[0.0], np.cumsum(steps)])  # (T+1,) arc length at each point
    own = steps / dt  # (T,) the plan's step speeds
    fade = np.clip(1.0 - dt * np.arange(len(own)) / blend_s, 0.0, None)
    speeds = np.maximum(own + min(float(speed) - own[0], 0.0) * fade, 0.0) if len(own) else own
    driven = np.cumsum(speeds * dt)  # (T,) arc length reached, <= the plan's own (np.interp holds the path's end)
    keep = np.concatenate([[True], np.diff(along) > 0])  # interpolation needs increasing distances
    heading = np.unwrap(path[:, 2])
    return np.stack([np.interp(driven, along[keep], path[keep, 0]), np.interp(driven, along[keep], path[keep, 1]),
                     np.interp(driven, along[keep], heading[keep])], axis=1)


class StartSpeedAligned:
    """``planner``'s plans re-timed never to start faster than each ego's present speed (``retimed_plan``)."""

    def __init__(self, planner: Planner, blend_s: float = START_SPEED_BLEND_S) -> None:
        _check_blend(blend_s)
        self.planner, self.blend_s = planner, float(blend_s)

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        """Every usable plan re-timed; output the closed loop's own check refuses (not numeric, another shape,
        a plan with NaN) is handed on as it is, so that the check names the scenario and the fault."""
        raw = self.planner.plan(observations, stream_ids)
        try:
            plans = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            return raw
        if plans.ndim != 3 or plans.shape[0] != len(observations) or plans.shape[2] != 3:
            return plans
        out = plans.copy()
        for i, (plan, obs) in enumerate(zip(plans, observations)):
            if np.isfinite(plan).all():  # one scenario's broken plan leaves the others' re-timed
                out[i] = retimed_plan(plan, float(obs.ego_now.v), self.blend_s)
        return out

    def end(self, stream_ids: Sequence[str]) -> None:
        end_streams(self.planner, stream_ids)


def start_speed_aligned(planner: Planner, blend_s: float | None) -> Planner:
    """``planner`` re-timed by ``StartSpeedAligned`` over ``blend_s`` seconds; None: ``planner`` itself."""
    return planner if blend_s is None else StartSpeedAligned(planner, blend_s)
