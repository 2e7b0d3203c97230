"""Plane geometry on numpy arrays: polylines, projections, oriented boxes, polygons.

Conventions: positions in m, headings in rad (counter-clockwise from +x), arrays
batched over leading dims "...". A box is (x, y, heading, length, width) about
its centre.
"""

from __future__ import annotations

import numpy as np

Array = np.ndarray
_PARALLEL = 1e-12  # m: a segment's step along a box axis below this runs parallel to it
_SEGMENT_TOLERANCE = 1e-9  # share of a segment: an end point on a box's surface is not inside it


def wrap_angle(angle: Array | float) -> Array:
    """Angles wrapped into [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def arc_length(points: Array) -> Array:
    """Cumulative length along a polyline (P, 2) -> (P,), starting at 0."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def resample(points: Array, spacing: float) -> Array:
    """A polyline (P, 2) resampled at equal arc-length spacing (m), keeping both ends."""
    s = arc_length(points)
    n = max(int(np.ceil(s[-1] / spacing)), 1)
    targets = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])], axis=1)


def headings(points: Array) -> Array:
    """Heading of a polyline at each point (P,), from its neighbouring segments."""
    d = np.gradient(points, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


class Polyline:
    """A resampled polyline with arc length, headings and (s, d) projection."""

    def __init__(self, points: Array) -> None:
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
            raise ValueError(f"a polyline needs (P >= 2, 2) points, got shape {points.shape}")
        self.points = points
        self.s = arc_length(points)
        self.heading = headings(points)
        self.unwrapped_heading = np.unwrap(self.heading)  # continuous, for interpolation
        self.length = float(self.s[-1])
        self._start, self._segment = points[:-1], points[1:] - points[:-1]  # (P-1, 2) each, for project
        self._segment_len2 = np.maximum((self._segment**2).sum(-1), 1e-12)

    def interpolate(self, s: Array | float) -> tuple[Array, Array]:
        """Positions (..., 2) and headings (...) at arc lengths s (clamped to the ends, then extrapolated)."""
        s = np.asarray(s, dtype=np.float64)
        inside = np.clip(s, 0.0, self.length)
        x = np.interp(inside, self.s, self.points[:, 0])
        y = np.interp(inside, self.s, self.points[:, 1])
        heading = np.interp(inside, self.s, self.unwrapped_heading)
        beyond = s - inside  # straight extrapolation past either end
        x = x + beyond * np.cos(heading)
        y = y + beyond * np.sin(heading)
        return np.stack([x, y], axis=-1), heading

    def heading_at(self, s: Array | float) -> Array:
        """Headings (...) at arc lengths s, clamped to the ends: ``interpolate(s)[1]`` without the positions."""
        inside = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        return np.interp(inside, self.s, self.unwrapped_heading)

    def project(self, xy: Array) -> tuple[Array, Array]:
        """(s, d) of points (..., 2): arc length of the nearest point and signed lateral offset (left +)."""
        xy = np.asarray(xy, dtype=np.float64)
        flat = xy.reshape(-1, 2)
        a, ab, seg_len2 = self._start, self._segment, self._segment_len2
        rel = flat[:, None, :] - a[None]
        rx, ry = rel[..., 0], rel[..., 1]  # (N, S): sums over x, y written out (the same numbers, fewer temporaries)
        t = np.clip((rx * ab[:, 0] + ry * ab[:, 1]) / seg_len2, 0.0, 1.0)
        ex = flat[:, 0, None] - (a[:, 0] + t * ab[:, 0])
        ey = flat[:, 1, None] - (a[:, 1] + t * ab[:, 1])
        k = (ex * ex + ey * ey).argmin(axis=1)
        rows = np.arange(len(flat))
        seg_len = np.sqrt(seg_len2[k])
        t_k = t[rows, k]
        s = self.s[k] + t_k * seg_len
        # Beyond the ends, keep the along-track coordinate linear.
        rel_k = rel[rows, k]
        along = (rel_k * ab[k]).sum(-1) / seg_len
        s = np.where((k == 0) & (along < 0), along, s)
        last = len(a) - 1
        s = np.where((k == last) & (along > seg_len), self.s[last] + along, s)
        cross = (ab[k, 0] * rel_k[:, 1] - ab[k, 1] * rel_k[:, 0]) / seg_len
        return s.reshape(xy.shape[:-1]), cross.reshape(xy.shape[:-1])


def box_corners(x: Array, y: Array, heading: Array, length: Array, width: Array) -> Array:
    """Corners (..., 4, 2) of oriented boxes: front-left, front-right, rear-right, rear-left."""
    x, y, heading, length, width = np.broadcast_arrays(*map(np.asarray, (x, y, heading, length, width)))
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = length / 2, width / 2
    local = np.stack(
        [np.stack([hl, hw], -1), np.stack([hl, -hw], -1), np.stack([-hl, -hw], -1), np.stack([-hl, hw], -1)], axis=-2
    )  # (..., 4, 2)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=-2)  # (..., 2, 2)
    return np.einsum("...ij,...kj->...ki", rot, local) + np.stack([x, y], -1)[..., None, :]


def boxes_overlap(a: Array, b: Array) -> Array:
    """Separating-axis test for convex quads a, b (..., 4, 2), broadcast together: True where they intersect.

    Pairs whose bounding circles are apart are decided without the test.
    """
    shape = np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
    centre_a, centre_b = a.mean(-2), b.mean(-2)
    reach = np.linalg.norm(a - centre_a[..., None, :], axis=-1).max(-1) + np.linalg.norm(
        b - centre_b[..., None, :], axis=-1
    ).max(-1)
    near = np.broadcast_to(np.linalg.norm(centre_a - centre_b, axis=-1) <= reach, shape)
    overlap = np.zeros(shape, dtype=bool)
    if not near.any():
        return overlap
    a_near = np.broadcast_to(a, shape + a.shape[-2:])[near]  # (M, 4, 2)
    b_near = np.broadcast_to(b, shape + b.shape[-2:])[near]
    touching = np.ones(len(a_near), dtype=bool)
    for poly in (a_near, b_near):
        edges = np.roll(poly, -1, axis=-2) - poly
        normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # (M, 4, 2)
        for k in range(4):
            n = normals[:, k, None, :]
            pa = (a_near * n).sum(-1)
            pb = (b_near * n).sum(-1)
            touching &= ~((pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1)))
    overlap[near] = touching
    return overlap


def segments_cross_boxes(
    start: Array, ends: Array, centre: Array, heading: Array, length: Array, width: Array
) -> Array:
    """Which segments from one point cross which oriented boxes: (P,) ends -> (P, K) bool.

    start (2,) the segments' common first point; ends (P, 2) their last points; the K boxes by their
    centres (K, 2), headings (K,) and lengths and widths (K,) in metres. A segment crosses a box when
    some part of it lies inside (the slab clip of Liang and Barsky in the box's own frame); touching an
    edge only at one of the segment's two end points does not count, so a segment ending on a box's
    surface is not blocked by that box.
    """
    start, ends = np.asarray(start, dtype=np.float64), np.asarray(ends, dtype=np.float64)
    centre, heading = np.asarray(centre, dtype=np.float64), np.asarray(heading, dtype=np.float64)
    c, s = np.cos(heading), np.sin(heading)  # (K,)
    rel = start[None, :] - centre  # (K, 2): the start seen from each box's centre
    origin = (rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c)  # (K,) each, box frame
    step = ends - start  # (P, 2)
    direction = (step[:, 0, None] * c + step[:, 1, None] * s, -step[:, 0, None] * s + step[:, 1, None] * c)  # (P, K)
    enter = np.zeros(direction[0].shape)
    leave = np.ones(direction[0].shape)
    for o, d, half in zip(origin, direction, (np.asarray(length) / 2, np.asarray(width) / 2)):
        parallel = np.abs(d) < _PARALLEL
        safe = np.where(parallel, 1.0, d)
        near, far = (-half - o) / safe, (half - o) / safe
        lo, hi = np.minimum(near, far), np.maximum(near, far)
        outside = np.abs(o) > half  # a parallel segment stays inside the slab or outside it
        lo = np.where(parallel, np.where(outside, np.inf, -np.inf), lo)
        hi = np.where(parallel, np.where(outside, -np.inf, np.inf), hi)
        enter, leave = np.maximum(enter, lo), np.minimum(leave, hi)
    return (leave - enter > _SEGMENT_TOLERANCE) & (leave > _SEGMENT_TOLERANCE) & (enter < 1 - _SEGMENT_TOLERANCE)


def point_in_polygon(points: Array, polygon: Array) -> Array:
    """Even-odd rule: points (..., 2) inside a simple polygon (V, 2)."""
    x, y = points[..., 0, None], points[..., 1, None]
    xa, ya = polygon[:, 0], polygon[:, 1]
    xb, yb = np.roll(xa, -1), np.roll(ya, -1)
    crosses = (ya > y) != (yb > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = xa + (y - ya) * (xb - xa) / (yb - ya)
    return (crosses & (x < x_at)).sum(-1) % 2 == 1


def points_to_frame(xy: Array, origin_xy: Array, origin_heading: float) -> Array:
    """World points (..., 2) expressed in a frame at origin (x forward, y left)."""
    c, s = np.cos(origin_heading), np.sin(origin_heading)
    rel = np.asarray(xy) - origin_xy
    return np.stack([rel[..., 0] * c + rel[..., 1] * s, -rel[..., 0] * s + rel[..., 1] * c], axis=-1)


def to_frame(xy: Array, heading: Array, origin_xy: Array, origin_heading: float) -> tuple[Array, Array]:
    """World points and headings expressed in a frame at origin (x forward, y left)."""
    return points_to_frame(xy, origin_xy, origin_heading), wrap_angle(np.asarray(heading) - origin_heading)


def extrapolated_back(x: float, y: float, heading: float, speed: float, steps: int, dt: float) -> Array:
    """Positions (steps, 2) at times -steps*dt .. -dt of a body now at (x, y) that moved at constant speed
    and heading: the history a recording that starts now does not have."""
    back = np.arange(-steps, 0) * dt
    return np.stack([x + back * speed * np.cos(heading), y + back * speed * np.sin(heading)], -1)
