"""Consistency loss: the present plan against the plan made at a past slot, over their common future.

LHPF's claim is temporal consistency: a planner that remembers what it intended re-plans less
erratically. Imitation alone does not ask for it (the expert's future is the target whatever the
planner planned a second ago). This term does: with the plan P made at the past slot's frame
(o frames ago; the frozen backbone's best candidate there) expressed in the present ego frame,

    present step k (time (k + 1) dt from now)  <->  past step k + |o|

and the loss per sample is the mean over the overlap (k < T - |o|, where both exist) of
smooth-L1 between the present plan's (x, y) and P's, as the imitation term compares positions.
The adapter sees the past plan only through its past slot (the backbone's planning embedding of
that frame), so lowering this term is a reason to read the slot.

``shift_past_plan`` puts a past plan into the present frame and on the present's time grid.
"""

from __future__ import annotations

import numpy as np
import torch.nn.functional as F
from torch import Tensor

from .steps import mean_over_valid_steps


def shift_past_plan(plan_xy: np.ndarray, past_pose: np.ndarray, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """A plan made ``offset`` frames ago (offset < 0), on the present ego frame's time grid.

    plan_xy (T, 2): the past plan in the past ego frame (step j at (j + 1) dt after that frame);
    past_pose (3,): the past ego's (x, y, heading) in the present ego frame.
    Returns xy (T, 2) and valid (T,): step k holds the past plan's step k + |offset| in the present
    frame, valid for k < T - |offset| (later steps are zeros, not valid).
    """
    plan_xy = np.asarray(plan_xy, dtype=np.float64)
    if plan_xy.ndim != 2 or plan_xy.shape[1] != 2:
        raise ValueError(f"shift_past_plan: plan_xy must be (T, 2), got {plan_xy.shape}")
    pose = np.asarray(past_pose, dtype=np.float64)
    if pose.shape != (3,):
        raise ValueError(f"shift_past_plan: past_pose must be (x, y, heading), got shape {pose.shape}")
    if offset >= 0:
        raise ValueError(f"shift_past_plan: offset is a negative number of frames, got {offset}")
    steps, lag = len(plan_xy), -int(offset)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    present = plan_xy @ np.array([[c, s], [-s, c]]) + pose[:2]  # rotate by the past heading, then move
    out = np.zeros((steps, 2), np.float32)
    valid = np.zeros(steps, bool)
    overlap = max(steps - lag, 0)
    out[:overlap] = present[lag:]
    valid[:overlap] = True
    return out, valid


def consistency_loss(xy: Tensor, past_xy: Tensor, valid: Tensor) -> Tensor:
    """Mean smooth-L1 (over x, y and the valid steps) between plans xy (b, T, 2) and past plans (b, T, 2): (b,).

    valid (b, T) marks the steps both plans cover; a row without any gives 0.
    """
    if xy.shape != past_xy.shape or xy.shape[-1] != 2:
        raise ValueError(f"consistency_loss: plan {tuple(xy.shape)} and past plan {tuple(past_xy.shape)} must both be "
                         "(b, T, 2)")
    if valid.shape != xy.shape[:-1]:
        raise ValueError(f"consistency_loss: valid must be {tuple(xy.shape[:-1])}, got {tuple(valid.shape)}")
    mask = valid.bool()
    past_xy = past_xy.masked_fill(~mask[..., None], 0.0)  # steps outside the overlap never reach the loss
    per_step = F.smooth_l1_loss(xy, past_xy, reduction="none").mean(-1)  # (b, T)
    return mean_over_valid_steps(per_step, mask, "consistency_loss")


__all__ = ["consistency_loss", "shift_past_plan"]
