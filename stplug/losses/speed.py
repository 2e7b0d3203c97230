"""Speed-profile loss: the plan's speed along its points against the ground truth's.

From trajectory points p_t (..., T, 2) at spacing dt (with the present pose in
front, p_0 = origin, for planners that plan in the ego frame):

    v_t = |p_t - p_{t-1}| / dt          (..., T-1) m/s, one per step

and the loss per trajectory is the mean over valid steps of smooth-L1(v_pred, v_gt).

Why a term of its own: the imitation loss compares positions, so a plan whose
first step asks for, say, 5.4 m/s from an ego driving 3.2 m/s costs 0.2 m at 0.1 s,
a rounding error beside the metres of error at 8 s. A tracker, though, follows
exactly that first step: the ego then accelerates past nuPlan's comfort bound
(2.4 m/s^2), a common reason a Pluto-like plan fails nuPlan's comfort
metric. A logged future starts at the ego's present speed, so matching speeds
step by step ties the plan's start to the present motion and penalises the
step-to-step speed noise of the points.
The speed is a scalar along the path: the term does not pull a path's shape directly.

It is the Pluto-like backbone's fine-tuning default (its recipe ``default``; ``--set speed_weight=0``
switches it off): it lifts the adapter's closed-loop score. The PGP-like backbone's loss has no
single supervised plan for it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .comfort import DEFAULT_DT

_EPS = 1e-9  # m^2: keeps the square root differentiable at standstill


def step_speeds(xy: Tensor, dt: float = DEFAULT_DT) -> Tensor:
    """Speeds (..., T-1) in m/s of the steps between consecutive points xy (..., T, 2) in m."""
    if xy.shape[-1] != 2 or xy.dim() < 2 or xy.shape[-2] < 2:
        raise ValueError(f"step_speeds needs positions (..., T >= 2, 2), got shape {tuple(xy.shape)}")
    step = xy.diff(dim=-2)
    return torch.sqrt((step**2).sum(-1) + _EPS) / dt


def speed_profile_loss(xy: Tensor, target_xy: Tensor, valid: Tensor | None = None, dt: float = DEFAULT_DT) -> Tensor:
    """Mean smooth-L1 between the step speeds of ``xy`` and of ``target_xy`` (both (..., T, 2)): (...,).

    ``valid`` (..., T) marks target points that exist; a step is compared when both its points are valid.
    """
    if xy.shape != target_xy.shape:
        raise ValueError(f"speed_profile_loss: prediction {tuple(xy.shape)} and target {tuple(target_xy.shape)} differ")
    per_step = F.smooth_l1_loss(step_speeds(xy, dt), step_speeds(target_xy, dt), reduction="none")  # (..., T-1)
    if valid is None:
        return per_step.mean(-1)
    if valid.shape != xy.shape[:-1]:
        raise ValueError(f"speed_profile_loss: valid must be {tuple(xy.shape[:-1])}, got {tuple(valid.shape)}")
    both = (valid[..., 1:].bool() & valid[..., :-1].bool()).to(per_step.dtype)
    return (per_step * both).sum(-1) / both.sum(-1).clamp(min=1.0)
