"""The lane graph: lanes, connectors, crosswalks, stop lines, drivable area, routes.

Lanes carry a centreline resampled at LANE_SPACING, a width, a speed limit,
successors / predecessors, and left / right neighbours (same direction).
Lane connectors are lanes inside an intersection (``is_connector``). The
drivable area is the union of the lanes and of extra drivable polygons (the
intersection boxes). ``RoadMap.validate`` raises on a dangling link or a
successor that does not start where its predecessor ends.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .geometry import Array, Polyline, point_in_polygon, resample

LANE_SPACING = 1.0  # m between centreline points
CONNECTION_TOLERANCE = 0.5  # m between a lane's end and its successor's start
PREFERENCE_MARGIN = 1.0  # m by which a preferred lane may be further than another and still win
OFFSET_CHUNK = 128  # points projected onto all lanes at once (bounds the (N, S, 2) temporaries)
LANE_REACH = 25.0  # m: queries about the lanes at a point (containing, nearest, outside distance) look this far


class MapError(ValueError):
    """A road map that is not a consistent lane graph."""


@dataclass
class Lane:
    id: int
    centerline: Polyline
    width: float  # m
    speed_limit: float  # m/s
    successors: list[int] = field(default_factory=list)
    predecessors: list[int] = field(default_factory=list)
    left: int | None = None  # the neighbour of the same direction (lane changes go there)
    right: int | None = None
    is_connector: bool = False
    left_oncoming: int | None = None  # a neighbour driven the other way (CommonRoad's opposite-direction adjacency)
    right_oncoming: int | None = None
    yield_to: tuple[int, ...] = ()  # a connector: the approach lanes whose traffic it gives way to (right of way)

    @classmethod
    def from_points(cls, id: int, points: Array, width: float, speed_limit: float, **kwargs: object) -> "Lane":
        return cls(id, Polyline(resample(np.asarray(points, float), LANE_SPACING)), width, speed_limit, **kwargs)  # type: ignore[arg-type]

    def boundaries(self) -> tuple[Array, Array]:
        """Left and right boundary polylines (P, 2)."""
        normal = np.stack([-np.sin(self.centerline.heading), np.cos(self.centerline.heading)], -1)
        half = self.width / 2
        return self.centerline.points + half * normal, self.centerline.points - half * normal


@dataclass
class Crosswalk:
    polygon: Array  # (V, 2)


@dataclass
class StopLine:
    lane: int
    s: float  # m along the lane where vehicles stop


def _distance_to_polygon(points: Array, polygon: Array) -> Array:
    """Distance (m) from points (N, 2) to a polygon: 0 inside."""
    a, b = polygon, np.roll(polygon, -1, axis=0)
    ab = b - a
    rel = points[:, None, :] - a[None]
    t = np.clip((rel * ab).sum(-1) / np.maximum((ab**2).sum(-1), 1e-12), 0, 1)
    d = np.linalg.norm(rel - t[..., None] * ab, axis=-1).min(axis=1)
    return np.where(point_in_polygon(points, polygon), 0.0, d)


@dataclass(frozen=True)
class _Segments:
    """Lanes' centreline segments, lane after lane in id order (S segments, L lanes)."""

    version: tuple  # (lane id, centreline object id) per lane: what the stack was built from
    ids: Array  # (L,)
    a: Array  # (S, 2) segment starts
    ab: Array  # (S, 2) segment vectors
    length2: Array  # (S,) squared lengths (>= 1e-12)
    s_start: Array  # (S,) arc length of each start along its own lane
    first: Array  # (L,) index of each lane's first segment here
    count: Array  # (L,) segments per lane here (>= 1)
    opens: Array  # (S,) bool: the lane's own first segment (beyond it, s goes negative)
    closes: Array  # (S,) bool: the lane's own last segment (beyond it, s goes past the length)

    @cached_property
    def lane_of(self) -> Array:
        """(S,) index into ``ids`` of each segment's lane."""
        return np.repeat(np.arange(len(self.ids)), self.count)

    @cached_property
    def boxes(self) -> tuple[Array, Array]:
        """Each segment's bounding box: lower and upper corners, (S, 2) each."""
        end = self.a + self.ab
        return np.minimum(self.a, end), np.maximum(self.a, end)

    def subset(self, keep: Array) -> tuple["_Segments", Array]:
        """The kept segments (S,) bool, and the indices (L',) of the lanes that keep any."""
        counts = np.bincount(self.lane_of[keep], minlength=len(self.ids))
        lanes = np.flatnonzero(counts)
        counts = counts[lanes]
        return _Segments(
            self.version,
            self.ids[lanes],
            self.a[keep],
            self.ab[keep],
            self.length2[keep],
            self.s_start[keep],
            np.cumsum(counts) - counts,
            counts,
            self.opens[keep],
            self.closes[keep],
        ), lanes


def _project_all(seg: _Segments, flat: Array) -> tuple[Array, Array, Array]:
    """Polyline.project of points (N, 2) onto every lane of ``seg``: s, d and the squared distance, each (N, L)."""
    rel = flat[:, None, :] - seg.a[None]  # (N, S, 2)
    ax, ay = seg.ab[:, 0], seg.ab[:, 1]  # sums over x, y written out (the same numbers, fewer temporaries)
    t = np.clip((rel[..., 0] * ax + rel[..., 1] * ay) / seg.length2, 0.0, 1.0)
    ex = flat[:, 0, None] - (seg.a[:, 0] + t * ax)
    ey = flat[:, 1, None] - (seg.a[:, 1] + t * ay)
    dist2 = ex * ex + ey * ey  # (N, S)
    # The first segment of each lane that attains the lane's smallest distance (np.argmin's choice).
    lane_min = np.minimum.reduceat(dist2, seg.first, axis=1)  # (N, L)
    lane_of = seg.lane_of
    position = np.arange(dist2.shape[1])
    at_min = np.where(dist2 == lane_min[:, lane_of], dist2.shape[1] - position, 0)
    k = dist2.shape[1] - np.maximum.reduceat(at_min, seg.first, axis=1)  # (N, L) segment indices
    rows = np.arange(len(flat))[:, None]
    seg_len = np.sqrt(seg.length2[k])
    s = seg.s_start[k] + t[rows, k] * seg_len
    rel_k = rel[rows, k]  # (N, L, 2)
    ab_k = seg.ab[k]
    along = (rel_k * ab_k).sum(-1) / seg_len
    s = np.where(seg.opens[k] & (along < 0), along, s)
    s = np.where(seg.closes[k] & (along > seg_len), seg.s_start[k] + along, s)
    cross = (ab_k[..., 0] * rel_k[..., 1] - ab_k[..., 1] * rel_k[..., 0]) / seg_len
    return s, cross, lane_min


def _offsets_within(seg: _Segments, flat: Array, reach: float) -> tuple[Array, Array]:
    """s, d (N, L) exact for every (point, lane) closer than ``reach``; d = inf (s = 0) for farther pairs."""
    lo, hi = flat.min(0) - reach, flat.max(0) + reach
    low, high = seg.boxes
    keep = ((high >= lo) & (low <= hi)).all(axis=1)  # boxes within reach
    s = np.zeros((len(flat), len(seg.ids)))
    d = np.full((len(flat), len(seg.ids)), np.inf)
    if keep.any():
        near, lanes = seg.subset(keep)
        s_near, d_near, dist2 = _project_all(near, flat)
        close = dist2 <= reach**2
        s[:, lanes] = np.where(close, s_near, 0.0)
        d[:, lanes] = np.where(close, d_near, np.inf)
    return s, d


@dataclass
class RoadMap:
    lanes: dict[int, Lane]
    crosswalks: list[Crosswalk] = field(default_factory=list)
    stop_lines: list[StopLine] = field(default_factory=list)
    drivable_polygons: list[Array] = field(default_factory=list)
    name: str = "map"
    derived: dict = field(default_factory=dict, repr=False, compare=False)  # fixed per map, computed once by users

    def validate(self) -> "RoadMap":
        for lane in self.lanes.values():
            for kind, links in (("successor", lane.successors), ("predecessor", lane.predecessors)):
                for other in links:
                    if other not in self.lanes:
                        raise MapError(f"map {self.name!r}: lane {lane.id} has a dangling {kind} {other}")
            for kind, other in (("left", lane.left), ("right", lane.right)):
                if other is not None and other not in self.lanes:
                    raise MapError(f"map {self.name!r}: lane {lane.id} has a dangling {kind} neighbour {other}")
            for succ in lane.successors:
                gap = float(np.linalg.norm(lane.centerline.points[-1] - self.lanes[succ].centerline.points[0]))
                if gap > CONNECTION_TOLERANCE:
                    raise MapError(
                        f"map {self.name!r}: lane {lane.id} ends {gap:.2f} m from the start of its successor {succ}"
                    )
                if lane.id not in self.lanes[succ].predecessors:
                    self.lanes[succ].predecessors.append(lane.id)
        return self

    # ------------------------------------------------------------- queries
    def lane_lengths(self, ids: Array) -> Array:
        """Centreline lengths (L,) m of the lanes ``ids`` (those of ``lane_offsets``: looked up once per map)."""
        seg = self._segments()
        if ids is seg.ids:
            cached = self.derived.get("lane_lengths")
            if cached is None or cached[0] is not seg:
                cached = (seg, np.array([self.lanes[i].centerline.length for i in seg.ids]))
                self.derived["lane_lengths"] = cached
            return cached[1]
        return np.array([self.lanes[i].centerline.length for i in ids])

    def _segments(self) -> _Segments:
        """Every lane's centreline segments stacked, built once (rebuilt if lanes are replaced)."""
        ids = sorted(self.lanes)
        version = tuple((i, id(self.lanes[i].centerline)) for i in ids)
        cached = self.derived.get("lane_segments")
        if cached is not None and cached.version == version:
            return cached
        lines = [self.lanes[i].centerline for i in ids]
        a = np.concatenate([line.points[:-1] for line in lines])
        ab = np.concatenate([line.points[1:] for line in lines]) - a
        counts = np.array([len(line.points) - 1 for line in lines])
        first = np.cumsum(counts) - counts
        opens = np.zeros(len(a), dtype=bool)
        closes = np.zeros(len(a), dtype=bool)
        opens[first], closes[first + counts - 1] = True, True
        segments = _Segments(
            version,
            np.array(ids),
            a,
            ab,
            np.maximum((ab**2).sum(-1), 1e-12),
            np.concatenate([line.s[:-1] for line in lines]),
            first,
            counts,
            opens,
            closes,
        )
        self.derived["lane_segments"] = segments
        return segments

    def lane_offsets(self, xy: Array, reach: float | None = None) -> tuple[Array, Array, Array]:
        """For points (N, 2) and every lane: s (N, L), d (N, L), and lane ids (L,).

        The same numbers as each lane's ``centerline.project``, computed over all lanes' segments at
        once. With ``reach`` (m), only pairs closer than that are computed: farther ones get d = inf
        (s = 0), except that a point with no lane within reach gets its exact row.
        """
        seg = self._segments()
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        s = np.empty((len(xy), len(seg.ids)))
        d = np.empty((len(xy), len(seg.ids)))
        for lo in range(0, len(xy), OFFSET_CHUNK):
            chunk = xy[lo : lo + OFFSET_CHUNK]
            if reach is None:
                s_c, d_c, _ = _project_all(seg, chunk)
            else:
                s_c, d_c = _offsets_within(seg, chunk, reach)
                lost = np.isinf(d_c).all(axis=1)
                if lost.any():
                    s_c[lost], d_c[lost], _ = _project_all(seg, chunk[lost])
            s[lo : lo + OFFSET_CHUNK], d[lo : lo + OFFSET_CHUNK] = s_c, d_c
        return s, d, seg.ids

    def lanes_containing(self, xy: Array, margin: float = 0.0) -> list[list[int]]:
        """Ids of the lanes each point (N, 2) lies in (within ``margin`` m of the edge)."""
        s, d, ids = self.lane_offsets(np.atleast_2d(xy), LANE_REACH)
        widths = np.array([self.lanes[i].width for i in ids])
        lengths = self.lane_lengths(ids)
        inside = (np.abs(d) <= widths / 2 + margin) & (s >= -margin) & (s <= lengths + margin)
        return [list(ids[row]) for row in inside]

    def outside_distance(self, xy: Array) -> Array:
        """How far (m) each point (N, 2) lies outside the drivable area (0 inside); exact up to
        LANE_REACH minus half a lane width."""
        xy = np.atleast_2d(np.asarray(xy, float))
        s, d, ids = self.lane_offsets(xy, LANE_REACH)
        widths = np.array([self.lanes[i].width for i in ids])
        lengths = self.lane_lengths(ids)
        lateral = np.maximum(np.abs(d) - widths / 2, 0.0)
        longitudinal = np.maximum(np.maximum(-s, s - lengths), 0.0)
        distance = np.hypot(lateral, longitudinal).min(axis=1)
        for polygon in self.drivable_polygons:
            distance = np.minimum(distance, _distance_to_polygon(xy, polygon))
        return distance

    def nearest_lane(self, xy: Array, heading: float | None = None, prefer: Sequence[int] = ()) -> int:
        """The lane whose centreline is nearest to a point (ties broken by heading agreement).

        Lanes in ``prefer`` (e.g. the route) win over others within PREFERENCE_MARGIN m:
        connectors leaving one lane overlap where they start.
        """
        s, d, ids = self.lane_offsets(np.atleast_2d(xy), LANE_REACH)
        return self.nearest_of(s[0], d[0], ids, heading, prefer)

    def nearest_of(
        self, s: Array, d: Array, ids: Array, heading: float | None = None, prefer: Sequence[int] = ()
    ) -> int:
        """``nearest_lane`` from one point's row of ``lane_offsets(xy, LANE_REACH)``: s (L,), d (L,), ids (L,)."""
        s, d = s[None], d[None]
        lengths = self.lane_lengths(ids)
        cost = np.abs(d[0]) + np.maximum(np.maximum(-s[0], s[0] - lengths), 0.0)
        if heading is not None:  # only lanes within reach can win (the others cost inf whatever their heading)
            lane_heading = np.zeros(len(ids))
            for j in np.flatnonzero(np.isfinite(cost)):
                line = self.lanes[ids[j]].centerline  # heading_at, clamped here, for one arc length
                lane_heading[j] = np.interp(
                    min(max(float(s[0, j]), 0.0), float(lengths[j])), line.s, line.unwrapped_heading
                )
            cost = cost + 5.0 * (1 - np.cos(lane_heading - heading))
        if prefer:
            cost = cost + PREFERENCE_MARGIN * ~self._among(ids, prefer)
        return int(ids[int(np.argmin(cost))])

    def _among(self, ids: Array, chosen: Sequence[int]) -> Array:
        """np.isin(ids, chosen) (L,) bool, kept per lane set for the ids of ``lane_offsets``."""
        if ids is not self._segments().ids:
            return np.isin(ids, list(chosen))
        key = ("among", tuple(chosen))
        cached = self.derived.get(key)
        if cached is None or cached[0] is not ids:
            cached = (ids, np.isin(ids, list(chosen)))
            self.derived[key] = cached
        return cached[1]

    def speed_limit_at(self, lane_ids: Sequence[int]) -> float:
        """The limit on a set of lanes; on a connector, the larger of the incoming and outgoing lanes'."""
        limits = []
        for i in lane_ids:
            lane = self.lanes[i]
            if lane.is_connector:
                around = [self.lanes[j].speed_limit for j in lane.predecessors + lane.successors]
                limits.append(max(around + [lane.speed_limit]))
            else:
                limits.append(lane.speed_limit)
        return max(limits) if limits else float("inf")

    def path(self, lane_ids: Sequence[int]) -> Polyline:
        """One polyline through consecutive lanes (e.g. a route's baseline)."""
        if not lane_ids:
            raise MapError(f"map {self.name!r}: an empty lane sequence has no path")
        pieces = [self.lanes[lane_ids[0]].centerline.points]
        for prev, nxt in zip(lane_ids, lane_ids[1:]):
            if nxt not in self.lanes[prev].successors:
                raise MapError(f"map {self.name!r}: lane {nxt} does not follow lane {prev}")
            pieces.append(self.lanes[nxt].centerline.points[1:])
        return Polyline(np.concatenate(pieces))

    def extended_path(self, lane_ids: Sequence[int], extension: float, spacing: float = LANE_SPACING) -> Array:
        """The lanes' path resampled every ``spacing`` m and continued straight for ``extension`` m."""
        path = self.path(lane_ids)
        end, heading = path.points[-1], path.heading[-1]
        tail = end + np.outer(np.arange(1, int(extension) + 1), [np.cos(heading), np.sin(heading)])
        return resample(np.concatenate([path.points, tail]), spacing)
