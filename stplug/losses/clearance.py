"""Clearance loss: how much closer than the ground truth the plan's ego box comes to the other road users.

Imitation weighs a metre of the plan ahead of the expert's timing the same whether that metre is open road
or the box of a car crossing in front; in closed loop the second is an at-fault collision, a multiplier that
makes the whole scenario 0 (nuPlan's). This term reads the other road users along the plan's time steps
(their logged futures in the sample's ego frame, parked objects where they stand) and, like LHPF's relative
comfort term, counts only what the expert does not do:

    gap_t(P)  the distance (m) between the ego box at pose P_t and the nearest obstacle's box at step t,
              each box covered by CIRCLES circles along its length (the circles cover the box, so the gap is
              never larger than the boxes' true distance, and it is negative where they overlap)
    loss      the mean over the target's valid steps of
              relu( relu(margin - gap_t(plan)) - relu(margin - gap_t(target)) )

so a plan costs only where it comes within ``margin`` of an obstacle, and closer than the expert came at the
same step: a gradient that holds the plan back (or aside) where it would run into a crossing car, and none
where the expert itself passes close (a queue, a narrow gap). The ego box is nuPlan's Pacifica
(stplug.conventions), its centre REAR_AXLE_TO_CENTER ahead of the plan's rear-axle point; an obstacle's
position is its box centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..conventions import EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER
from .steps import mean_over_valid_steps

CIRCLES = 3  # circles per box, along its length
CLEARANCE_MARGIN = 0.5  # m: gaps under this count (where the expert's gap is larger)
_NO_OBSTACLE = 1e6  # m: the gap of a step with no valid obstacle (never within the margin)


@dataclass(frozen=True)
class Obstacles:
    """The other road users of a batch along the plan's T steps, in each sample's ego frame.

    xy       (b, N, T, 2) box centres, m
    heading  (b, N, T)    rad
    size     (b, N, 2)    length, width, m
    valid    (b, N, T)    bool, True where the obstacle is there (padding and unknown steps False)
    """

    xy: Tensor
    heading: Tensor
    size: Tensor
    valid: Tensor

    def __post_init__(self) -> None:
        if self.xy.ndim != 4 or self.xy.shape[-1] != 2:
            raise ValueError(f"Obstacles: xy must be (b, N, T, 2), got {tuple(self.xy.shape)}")
        b, n, t, _ = self.xy.shape
        expected = {
            "heading": ((b, n, t), self.heading),
            "size": ((b, n, 2), self.size),
            "valid": ((b, n, t), self.valid),
        }
        for name, (shape, value) in expected.items():
            if tuple(value.shape) != shape:
                raise ValueError(
                    f"Obstacles: {name} must be {shape} for xy {tuple(self.xy.shape)}, got {tuple(value.shape)}"
                )
        if self.valid.dtype != torch.bool:
            raise ValueError(f"Obstacles: valid must be a bool tensor, got {self.valid.dtype}")
        for name in ("xy", "heading", "size"):
            value = getattr(self, name)
            if not torch.isfinite(value[self.valid] if name != "size" else value).all():
                raise ValueError(f"Obstacles: {name} holds NaN or inf" + (" at valid steps" if name != "size" else ""))


def circle_cover(centre: Tensor, heading: Tensor, length: Tensor, width: Tensor) -> tuple[Tensor, Tensor]:
    """CIRCLES circles covering boxes with centres (..., 2), headings (...), lengths and widths (broadcast to
    heading's shape): their centres (..., CIRCLES, 2) along the box's length and radii (..., 1)."""
    length = torch.as_tensor(length, dtype=centre.dtype, device=centre.device).expand_as(heading)
    width = torch.as_tensor(width, dtype=centre.dtype, device=centre.device).expand_as(heading)
    fractions = (torch.arange(CIRCLES, dtype=centre.dtype, device=centre.device) + 0.5) / CIRCLES - 0.5  # (C,)
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], -1)  # (..., 2)
    centres = centre[..., None, :] + (fractions * length[..., None])[..., None] * direction[..., None, :]
    return centres, _radius(length, width)[..., None]


def _radius(length: Tensor, width: Tensor) -> Tensor:
    """The radius (m) of each of a box's CIRCLES covering circles: half the diagonal of its share of the length."""
    return torch.sqrt((length / (2 * CIRCLES)) ** 2 + (width / 2) ** 2)


def _reach(length: Tensor, width: Tensor) -> Tensor:
    """How far (m) from a box's centre its circle cover reaches: the farthest circle's offset plus its radius."""
    return length * (0.5 - 0.5 / CIRCLES) + _radius(length, width)


def ego_gaps(xy: Tensor, heading: Tensor, obstacles: Obstacles, within: float | None = None) -> Tensor:
    """The gap (m) between the ego box at rear-axle poses xy (b, T, 2), heading (b, T) and the nearest valid
    obstacle at each step: (b, T); _NO_OBSTACLE where none is valid. Negative where the covers overlap.

    ``within`` (m): the circles are compared only for the obstacle steps whose centres are close enough for a gap
    under ``within`` (the centres' distance less both covers' reach); a step whose nearest gap is ``within`` or more
    may then read any value of at least ``within`` (a lower bound of its gap), every smaller gap is exact. None:
    every gap exact. ``clearance_loss`` passes its margin: it reads only gaps under it."""
    if xy.ndim != 3 or xy.shape[-1] != 2 or heading.shape != xy.shape[:-1]:
        raise ValueError(
            f"clearance: xy must be (b, T, 2) and heading (b, T), got {tuple(xy.shape)} and {tuple(heading.shape)}"
        )
    if obstacles.xy.shape[0] != xy.shape[0] or obstacles.xy.shape[2] != xy.shape[1]:
        raise ValueError(
            f"clearance: obstacles (b, N, T) = {tuple(obstacles.valid.shape)} must share b and T with "
            f"the plans {tuple(xy.shape[:2])}"
        )
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    ego_centre = xy + REAR_AXLE_TO_CENTER * direction  # (b, T, 2)
    known = obstacles.valid
    # unknown steps may hold anything (NaN included): read as 0, so that no NaN reaches a gradient
    obs_xy = torch.where(known[..., None], obstacles.xy.to(xy.dtype), 0.0)
    obs_heading = torch.where(known, obstacles.heading.to(xy.dtype), 0.0)
    size = obstacles.size.to(xy.dtype)[:, :, None].expand(*obs_heading.shape, 2)  # (b, N, T, 2)
    ego_length, ego_width = xy.new_tensor(EGO_LENGTH), xy.new_tensor(EGO_WIDTH)
    if within is None:
        rows = known  # (b, N, T): every valid obstacle step
    else:  # a lower bound of each obstacle step's gap: the centres' distance less both covers' reach
        centre_distance = (ego_centre[:, None] - obs_xy).norm(dim=-1)  # (b, N, T)
        bound = centre_distance - _reach(ego_length, ego_width) - _reach(size[..., 0], size[..., 1])
        rows = known & (bound < within)
    b, n, t = rows.nonzero(as_tuple=True)  # the obstacle steps compared circle by circle
    ego_c, ego_r = circle_cover(ego_centre[b, t], heading[b, t], ego_length, ego_width)  # (M, C, 2), (M, 1)
    obs_c, obs_r = circle_cover(obs_xy[b, n, t], obs_heading[b, n, t], size[b, n, t, 0], size[b, n, t, 1])
    between = ego_c[:, :, None] - obs_c[:, None]  # (M, C, C, 2)
    distance = torch.sqrt((between**2).sum(-1) + 1e-9)  # (M, C, C)
    near = (distance - ego_r[:, :, None] - obs_r[:, None]).flatten(1).min(-1).values  # (M,)
    fill = _NO_OBSTACLE if within is None else max(float(within), 0.0) + _NO_OBSTACLE
    gap = torch.full(rows.shape, fill, dtype=xy.dtype, device=xy.device).index_put((b, n, t), near)
    if within is not None:  # the steps left out read at least ``within`` (their bound, or _NO_OBSTACLE if invalid)
        gap = torch.where(known & ~rows, bound.clamp(min=float(within)), gap)
    return gap.min(1).values


def clearance_loss(
    xy: Tensor,
    heading: Tensor,
    target_xy: Tensor,
    target_heading: Tensor,
    obstacles: Obstacles,
    valid: Tensor | None = None,
    margin: float = CLEARANCE_MARGIN,
) -> Tensor:
    """How much closer (m) than the target the plan comes to the obstacles, within ``margin``: (b,).

    Plans xy (b, T, 2) with headings (b, T) and targets target_xy, target_heading on the same steps, valid (b, T)
    the target's valid steps (None: all). Per row: the mean over valid steps of
    relu(relu(margin - gap(plan)) - relu(margin - gap(target))); a row without valid steps gives 0."""
    if target_xy.shape != xy.shape or target_heading.shape != heading.shape:
        raise ValueError(
            f"clearance_loss: the target {tuple(target_xy.shape)}, {tuple(target_heading.shape)} must "
            f"match the plan {tuple(xy.shape)}, {tuple(heading.shape)}"
        )
    if not margin > 0:
        raise ValueError(f"clearance_loss: margin must be > 0 m, got {margin!r}")
    plan = torch.relu(margin - ego_gaps(xy, heading, obstacles, within=margin))
    with torch.no_grad():
        expert = torch.relu(margin - ego_gaps(target_xy, target_heading, obstacles, within=margin))
    excess = torch.relu(plan - expert)  # (b, T)
    return mean_over_valid_steps(excess, valid, "clearance_loss")


__all__ = ["CIRCLES", "CLEARANCE_MARGIN", "Obstacles", "circle_cover", "clearance_loss", "ego_gaps"]
