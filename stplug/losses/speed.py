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

The start-speed term (``start_speed_loss``, ``--speed-start-weight``) is the same comparison over the plan's
first START_HORIZON only, added beside the whole-plan term: the embedded world's tracker takes its speed
command from the plan's first 0.5 s, which the whole-plan term weighs as 5 of its 79 steps. Measured on the
validation scenarios beside the default (3 fine-tuning seeds, docs/ablation-test-reference.md): weight 1 R +0.43,
weight 3 R -0.05, below the +0.5 a variant needs to be tested; off by default.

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
# s of the plan the start-speed term compares: the embedded world's tracker sets its speed command from the plan's
# first 0.5 s (stplug.sim.ego.PREVIEW_STEPS), and nuPlan's acceleration filter spans 0.8 s
START_HORIZON = 1.0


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


def start_speed_loss(xy: Tensor, target_xy: Tensor, valid: Tensor | None = None, dt: float = DEFAULT_DT,
                     horizon: float = START_HORIZON) -> Tensor:
    """The speed-profile loss over the first ``horizon`` seconds of both plans (..., T, 2) only: (...,).

    With the present pose in front (p_0 = origin), that is the first round(horizon / dt) steps, the one from
    the present included: the part of a plan a tracker drives before the next plan replaces it.
    """
    steps = round(horizon / dt)
    if steps < 1:
        raise ValueError(f"start_speed_loss needs a horizon of at least one step ({dt} s), got {horizon} s")
    points = steps + 1
    return speed_profile_loss(xy[..., :points, :], target_xy[..., :points, :],
                              None if valid is None else valid[..., :points], dt)
