"""Trajectories read in a reference line's own frame, mapped into the ego frame by the line's geometry.

A trajectory in a line's frame has, per step, the channels

    s        m      distance along the line from its first point (arc length of its polyline)
    d        m      offset across it, positive to the left of its tangent
    cos, sin        heading relative to the line's tangent at s
    v_s, v_d m/s    velocity along and across the tangent

and ``to_ego_frame`` maps it to the planner's ego-frame channels [x, y, cos, sin, vx, vy]:
the point of the line at s (linear between its points; before the first and past the last
point along the first and last segment), moved d along the left normal, with heading and
velocity rotated by the line's tangent there. Following a line then costs the head nothing but
its progress, however the line curves. The map is differentiable in every channel (piecewise
linear in s).
"""

from __future__ import annotations

import torch
from einops import rearrange
from torch import Tensor

MIN_SEGMENT = 1e-6  # m: a shorter segment (padding: every point at the origin) is treated as this long
MIN_TANGENT = 1e-6  # a smaller interpolated tangent (opposite headings at both ends) is not normalised by


def _rotate(cos: Tensor, sin: Tensor, a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """The vector (a, b) of a frame at heading (cos, sin), in the outer frame."""
    return cos * a - sin * b, sin * a + cos * b


def _between(values: Tensor, lower: Tensor, upper: Tensor, w: Tensor) -> Tensor:
    """values (b, r, Q, 2) per line point, indices and weights (b, r, n) -> (b, r, n, 2) linear between them."""

    def at(index: Tensor) -> Tensor:
        return values.gather(-2, index[..., None].expand(*index.shape, values.shape[-1]))

    v0 = at(lower)
    return v0 + w[..., None] * (at(upper) - v0)


def to_ego_frame(refs: Tensor, local: Tensor) -> Tensor:
    """refs (b, r, Q, 3) ego-frame line points (x, y, heading), local (b, r, m, T, 6) in each
    line's frame (module docstring) -> (b, r, m, T, 6) [x, y, cos, sin, vx, vy] in the ego frame."""
    if refs.shape[:2] != local.shape[:2] or refs.shape[-1] != 3 or local.shape[-1] != 6 or refs.shape[2] < 2:
        raise ValueError(
            f"expected refs (b, r, Q>=2, 3) and local (b, r, m, T, 6) with the same b, r; "
            f"got {tuple(refs.shape)} and {tuple(local.shape)}"
        )
    modes = local.shape[2]
    points, heading = refs[..., :2], refs[..., 2]
    segment = torch.linalg.vector_norm(points.diff(dim=-2), dim=-1)  # (b, r, Q-1)
    arc = torch.cat([torch.zeros_like(segment[..., :1]), segment.cumsum(-1)], -1)  # (b, r, Q)
    s = rearrange(local[..., 0], "b r m t -> b r (m t)")
    last = refs.shape[2] - 1
    upper = torch.searchsorted(arc.contiguous(), s.detach().contiguous()).clamp(1, last)  # (b, r, mt)
    lower = upper - 1
    start, end = arc.gather(-1, lower), arc.gather(-1, upper)
    w = (s - start) / (end - start).clamp(min=MIN_SEGMENT)  # outside [0, 1] on the first / last segment
    centre = _between(points, lower, upper, w)  # (b, r, mt, 2)
    tangents = torch.stack([heading.cos(), heading.sin()], -1)  # (b, r, Q, 2): once per point, not per step
    turn = w.clamp(0.0, 1.0)  # the tangent is not extrapolated: past the ends it is the end's
    cos, sin = _between(tangents, lower, upper, turn).unbind(-1)
    norm = torch.sqrt(cos * cos + sin * sin).clamp(min=MIN_TANGENT)
    cos, sin = (rearrange(v / norm, "b r (m t) -> b r m t", m=modes) for v in (cos, sin))
    centre = rearrange(centre, "b r (m t) c -> b r m t c", m=modes)
    _, d, rel_cos, rel_sin, v_s, v_d = local.unbind(-1)
    x = centre[..., 0] - sin * d
    y = centre[..., 1] + cos * d
    out_cos, out_sin = _rotate(cos, sin, rel_cos, rel_sin)
    vx, vy = _rotate(cos, sin, v_s, v_d)
    return torch.stack([x, y, out_cos, out_sin, vx, vy], -1)
