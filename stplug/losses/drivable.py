"""Drivable-area loss: how far the ego's box, driven along a plan, would leave the drivable area.

Imitation weighs a metre across the path like a metre along it, while in closed loop a box corner
0.3 m off the road makes the whole scenario 0 (nuPlan's drivable-area multiplier). Pluto's phase 1
has a term for it (a collision loss on a signed-distance map of the drivable area); this is such a
term for the adapter's fine-tuning, on a map of the *outside* distance:

    map[b, i, j] = how far (m) the point (x_i, y_j) of sample b's ego frame lies outside the
                   drivable area (0 inside), on the grid of a MapGrid (cell centres)

Like LHPF's relative comfort term, it counts only what the expert does not do: per plan step and
corner of the ego box, relu(map at the plan's corner - map at the target's corner), both read
bilinearly (a gradient wherever the plan's corner is further off the road than the expert's, and
within one cell of the edge), averaged over the target's valid steps and the four corners. A target
that itself reads off the road (as 18 % of the high_lateral_acceleration samples do somewhere in their
8 s) costs nothing where the plan follows it; measured against the absolute form (the plan's corners alone), which on
validation made the adapter drive 18 CLS worse (docs/drivable-area.md). Points beyond the grid read
0: the term looks only as far as the grid (by default the first 50 m ahead). The ego box is nuPlan's
Pacifica (stplug.conventions, as the world's metric), its centre REAR_AXLE_TO_CENTER ahead of the
plan's rear-axle point.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..conventions import DRIVABLE_GRID, EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER, MapGrid
from .steps import mean_over_valid_steps


CORNERS = ((0.5, 0.5), (0.5, -0.5), (-0.5, -0.5), (-0.5, 0.5))  # front-left .. rear-left, in box lengths/widths


def ego_corners(xy: Tensor, heading: Tensor) -> Tensor:
    """The ego box's corners (..., 4, 2) at rear-axle positions xy (..., 2) with headings (...)."""
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], -1)  # (..., 2)
    normal = torch.stack([-direction[..., 1], direction[..., 0]], -1)
    centre = xy + REAR_AXLE_TO_CENTER * direction
    local = xy.new_tensor(CORNERS) * xy.new_tensor([EGO_LENGTH, EGO_WIDTH])  # (4, 2)
    return (centre[..., None, :] + local[:, :1] * direction[..., None, :]
            + local[:, 1:] * normal[..., None, :])


def sample_map(maps: Tensor, points: Tensor, grid: MapGrid = DRIVABLE_GRID) -> Tensor:
    """maps (b, H, W) read bilinearly at ego-frame points (b, N, 2): (b, N); beyond the grid, 0."""
    if maps.ndim != 3 or maps.shape[1:] != grid.shape:
        raise ValueError(f"sample_map: maps must be (b, {grid.shape[0]}, {grid.shape[1]}) for {grid}, got "
                         f"{tuple(maps.shape)}")
    if points.ndim != 3 or points.shape[0] != maps.shape[0] or points.shape[-1] != 2:
        raise ValueError(f"sample_map: points must be ({maps.shape[0]}, N, 2), got {tuple(points.shape)}")
    # grid_sample's (u, v) in [-1, 1] span the outer edges of the cells (align_corners False):
    # u runs along the last dimension (y), v along the first (x)
    u = 2 * (points[..., 1] - grid.y_min) / (grid.y_max - grid.y_min) - 1
    v = 2 * (points[..., 0] - grid.x_min) / (grid.x_max - grid.x_min) - 1
    where = torch.stack([u, v], -1)[:, None]  # (b, 1, N, 2)
    read = F.grid_sample(maps[:, None].to(points.dtype), where, mode="bilinear", padding_mode="zeros",
                         align_corners=False)
    return read[:, 0, 0]


def outside_at_corners(xy: Tensor, heading: Tensor, maps: Tensor, grid: MapGrid = DRIVABLE_GRID) -> Tensor:
    """The map (b, H, W) read at the ego box's corners along plans xy (b, T, 2), headings (b, T): (b, T, 4), m."""
    if xy.ndim != 3 or xy.shape[-1] != 2 or heading.shape != xy.shape[:-1]:
        raise ValueError(f"drivable_loss: xy must be (b, T, 2) and heading (b, T), got {tuple(xy.shape)} and "
                         f"{tuple(heading.shape)}")
    b, t = heading.shape
    corners = ego_corners(xy, heading).reshape(b, t * len(CORNERS), 2)
    return sample_map(maps, corners, grid).reshape(b, t, len(CORNERS))


def drivable_loss(xy: Tensor, heading: Tensor, target_xy: Tensor, target_heading: Tensor, maps: Tensor,
                  valid: Tensor | None = None, grid: MapGrid = DRIVABLE_GRID) -> Tensor:
    """How much further (m) than the target's the plan's box corners lie outside the drivable area: (b,).

    Plans xy (b, T, 2) with headings (b, T), targets target_xy (b, T, 2), target_heading (b, T) on the same
    steps, valid (b, T) the target's valid steps (None: all); maps (b, H, W) the samples' outside-distance
    maps on ``grid`` (stplug.sim.drivable_map). Per row: the mean over valid steps and corners of
    relu(outside(plan corner) - outside(target corner)); a row without valid steps gives 0."""
    if target_xy.shape != xy.shape or target_heading.shape != heading.shape:
        raise ValueError(f"drivable_loss: the target {tuple(target_xy.shape)}, {tuple(target_heading.shape)} must match "
                         f"the plan {tuple(xy.shape)}, {tuple(heading.shape)}")
    if not torch.isfinite(maps).all():
        raise ValueError("drivable_loss: the drivable-area maps hold NaN or inf")
    plan = outside_at_corners(xy, heading, maps, grid)
    expert = outside_at_corners(target_xy, target_heading, maps, grid).detach()
    excess = torch.relu(plan - expert).mean(-1)  # (b, T)
    return mean_over_valid_steps(excess, valid, "drivable_loss")


__all__ = ["CORNERS", "DRIVABLE_GRID", "MapGrid", "drivable_loss", "ego_corners", "outside_at_corners", "sample_map"]
