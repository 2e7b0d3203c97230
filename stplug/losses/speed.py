"""Speed-profile loss: the plan's speed along its points against the ground truth's.

From trajectory points p_t (..., T, 2) at spacing dt (with the present pose in
front, p_0 = origin, for planners that plan in the ego frame):

    v_t = |p_t - p_{t-1}| / dt          (..., T-1) m/s, one per step

and the loss per trajectory is the mean over valid steps of smooth-L1(v_pred, v_gt).

Why a term of its own: the imitation loss compares positions, so a plan whose
first step asks for 5.4 m/s from an ego driving 3.2 m/s costs 0.2 m at 0.1 s,
a rounding error beside the metres of error at 8 s. A tracker, though, follows
exactly that first step: on the Pluto-like backbones the ego then
accelerates at up to about 3 m/s^2 (nuPlan's comfort bound is 2.4) in more than
half of the validation scenarios, the commonest reason it fails nuPlan's comfort
metric. A logged future starts at the ego's present speed, so matching speeds
step by step ties the plan's start to the present motion and penalises the
step-to-step speed noise of the points.
The speed is a scalar along the path: the term does not pull a path's shape directly.

Measured on the earlier "ego" weights (docs/ablation-validation-format3.md): closed-loop driving was
worse at every weight tried (0.1, 0.3, 1: reactive -1.07, -3.59, -16.44 on the validation
scenarios, 3 fine-tuning seeds): the acceleration bound was kept more often, but turns left the
drivable area. On the shipped "reference" weights, whose head follows its line by construction, weight 1
is the best variant on validation (R +1.76 over the default adapter) and on test (once, 5 seeds) the
adapter gains R +1.32 (+0.57 .. +2.22) with it against +0.42 without (docs/ablation-test-reference.md).
So it is the Pluto-like backbone's fine-tuning default (``stplug finetune``, ``demo``, ``ablate``; its Backbone
record's finetune_defaults; ``--speed-weight 0`` switches it off); the PGP-like backbone's loss has no supervised
plan for it.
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
