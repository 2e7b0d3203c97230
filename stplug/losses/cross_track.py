"""Cross-track loss: how far the plan's points lie from the ground truth's *path*, in metres, L1.

Imitation (smooth-L1 on every channel at each time step) weighs a metre across the path like a metre
along it, and for errors under a metre it is quadratic, so a plan 0.1-0.3 m off to one side costs
almost nothing while in closed loop the ego, re-planning every step, integrates that offset into a
drift. This term measures only the path: for each plan point p_t (t a valid step of the target),
its distance to the polyline through the present pose (the origin) and the target's valid points,

    d_t = min over the path's segments [a_k, a_k+1] of |p_t - a_k - clamp(u, 0, 1) (a_k+1 - a_k)|

(u the projection parameter; the last valid segment extends past its end, so a plan further along
the same path costs nothing here), and the loss per trajectory is the mean of d_t over valid steps:
a constant restoring force towards the expert's path from either side, whatever the plan's timing.
Against the point of the same time step instead, timing errors in a turn read as errors across it;
measured so on a development set, the adapter lost every intersection turn (docs/drivable-area.md).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .steps import mean_over_valid_steps

_EPS = 1e-9  # m^2: a segment of a standing target (zero length) projects onto its start
_SQRT_EPS = 1e-12  # m^2: keeps the distance differentiable on the path (it reads 1e-6 m there)


def path_distances(xy: Tensor, target_xy: Tensor, valid: Tensor | None = None) -> Tensor:
    """Distances (b, T), m, of plan points xy (b, T, 2) to the path of the origin and target_xy (b, T, 2)'s valid points."""
    if xy.shape != target_xy.shape or xy.ndim != 3 or xy.shape[-1] != 2:
        raise ValueError(f"path_distances: plan {tuple(xy.shape)} and target {tuple(target_xy.shape)} must both be "
                         "(b, T, 2)")
    b, t, _ = xy.shape
    valid = torch.ones(b, t, dtype=torch.bool, device=xy.device) if valid is None else valid.bool()
    if valid.shape != (b, t):
        raise ValueError(f"path_distances: valid must be {(b, t)}, got {tuple(valid.shape)}")
    path = torch.cat([target_xy.new_zeros(b, 1, 2), target_xy], 1)  # (b, T+1, 2): the present pose first
    start, step = path[:, :-1], path[:, 1:] - path[:, :-1]  # (b, S=T, 2) segments
    seg_valid = valid  # segment k ends at target point k
    last = seg_valid & ~torch.cat([seg_valid[:, 1:], seg_valid.new_zeros(b, 1)], 1)  # the last valid segment
    upper = torch.where(last, torch.full_like(xy[..., 0], float("inf")), torch.ones_like(xy[..., 0]))  # (b, S)
    rel = xy[:, :, None] - start[:, None]  # (b, T, S, 2)
    u = (rel * step[:, None]).sum(-1) / ((step**2).sum(-1)[:, None] + _EPS)
    u = torch.minimum(u.clamp(min=0.0), upper[:, None])
    gap = rel - u[..., None] * step[:, None]
    dist = torch.sqrt((gap**2).sum(-1) + _SQRT_EPS)  # (b, T, S)
    dist = dist.masked_fill(~seg_valid[:, None], float("inf"))
    nearest = dist.min(-1).values
    return torch.where(torch.isfinite(nearest), nearest, torch.zeros_like(nearest))  # no valid segment: 0


def cross_track_loss(xy: Tensor, target_xy: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean distance (m) of plans xy (b, T, 2) to the targets' paths over the valid steps (b, T): (b,); 0 without any."""
    return mean_over_valid_steps(path_distances(xy, target_xy, valid), valid, "cross_track_loss")


__all__ = ["cross_track_loss", "path_distances"]
