"""Other road users, vectorised over the agents of one scenario.

Vehicles and pedestrians move along paths (polylines resampled every
PATH_SPACING m), at arc length ``s`` with a lateral offset ``d``; static
objects stand still. Vehicles follow the Intelligent Driver Model with a
leader found among all other boxes (ego included) near their path ahead,
stop for pedestrians on crosswalks their path crosses, and (log agents only)
change lanes MOBIL-style. Pedestrians walk at constant speed after a delay.

Shapes: A agents, P path points.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .geometry import Array, point_in_polygon
from .roadmap import RoadMap

VEHICLE, PEDESTRIAN, STATIC = 0, 1, 2
PATH_SPACING = 1.0  # m between path points
LOOKAHEAD = 80.0  # m of path searched for a leader
LOOKBEHIND = 40.0  # m of path searched for a follower
WINDOW_STRIDE = 4  # path points between samples of the search window (exact along-track offsets in between)
LATERAL_MARGIN = 0.3  # m added to half widths when deciding that two boxes share a path
LANE_CHANGE_SETTLED = 0.5  # m: a vehicle still further off its lane's centre is mid-change
LANE_CHANGE_TIME = 1.2  # s, time constant of the lateral offset's decay
MOBIL_PERIOD = 10  # steps between lane-change decisions
MOBIL_GAIN = 0.3  # m/s^2, advantage needed to change lanes
MOBIL_SAFE_BRAKE = 3.0  # m/s^2, the most a lane change may make the new follower brake
CROSSWALK_MARGIN = 1.0  # m around a crosswalk where a pedestrian makes vehicles stop
STOP_GAP = 2.0  # m, distance kept to a crosswalk entry when stopping
DELTA = 4.0  # IDM exponent


@dataclass(frozen=True)
class IDMParams:
    """Per-agent IDM parameters (arrays over agents)."""

    v0: Array  # m/s desired speed
    headway: Array  # s
    min_gap: Array  # m
    a_max: Array  # m/s^2
    b_comfort: Array  # m/s^2

    @classmethod
    def nuplan(cls, n: int, v0: Array) -> "IDMParams":
        """nuPlan's reactive-agent settings: gap 1 m, headway 1.5 s, a 1.0, b 2.0 (exponent 4)."""
        return cls(np.asarray(v0, float), np.full(n, 1.5), np.full(n, 1.0), np.full(n, 1.0), np.full(n, 2.0))

    def take(self, index: Array) -> "IDMParams":
        return IDMParams(*(getattr(self, f)[index] for f in ("v0", "headway", "min_gap", "a_max", "b_comfort")))


def idm_acceleration(v: Array, gap: Array, leader_v: Array, p: IDMParams) -> Array:
    """IDM: a (1 - (v/v0)^4 - (s*/s)^2), s* = s0 + v T + v dv / (2 sqrt(a b))."""
    v0 = np.maximum(p.v0, 0.1)
    desired = p.min_gap + np.maximum(v * p.headway + v * (v - leader_v) / (2 * np.sqrt(p.a_max * p.b_comfort)), 0.0)
    interaction = (desired / np.maximum(gap, 0.1)) ** 2
    return p.a_max * (1 - (v / v0) ** DELTA - np.where(np.isfinite(gap), interaction, 0.0))


@dataclass
class Agents:
    """State of every other agent in one scenario (arrays over A)."""

    kind: Array  # (A,) VEHICLE / PEDESTRIAN / STATIC
    length: Array  # (A,) m
    width: Array  # (A,) m
    paths: Array  # (A, P, 2) points every PATH_SPACING m
    s: Array  # (A,) m along the path
    d: Array  # (A,) m lateral offset (left +)
    v: Array  # (A,) m/s
    idm: IDMParams
    start_delay: Array  # (A,) s a pedestrian waits before walking
    side_paths: Array | None = None  # (2, A, P, 2) left and right neighbour-lane paths
    has_side: Array | None = None  # (2, A) whether that neighbour exists
    lane_changes: bool = True

    def __len__(self) -> int:
        return len(self.kind)

    def copy(self) -> "Agents":
        return replace(self, s=self.s.copy(), d=self.d.copy(), v=self.v.copy(), paths=self.paths.copy(),
                       side_paths=None if self.side_paths is None else self.side_paths.copy(),
                       has_side=None if self.has_side is None else self.has_side.copy())

    # ----------------------------------------------------------- geometry
    def _point(self, s: Array) -> tuple[Array, Array]:
        """Path positions (A, 2) and headings (A,) at arc lengths s (extrapolated past the end)."""
        n = self.paths.shape[1]
        f = np.minimum(np.maximum(s / PATH_SPACING, 0), n - 1.000001)
        i = np.floor(f).astype(int)
        frac = (f - i)[:, None]
        rows = np.arange(len(s))
        a, b = self.paths[rows, i], self.paths[rows, np.minimum(i + 1, n - 1)]
        seg = b - a
        heading = np.arctan2(seg[:, 1], seg[:, 0])
        beyond = (s - np.minimum(np.maximum(s, 0), (n - 1) * PATH_SPACING))[:, None]
        direction = np.stack([np.cos(heading), np.sin(heading)], -1)
        return a + frac * seg + beyond * direction, heading

    def poses(self) -> tuple[Array, Array]:
        """World positions (A, 2) and headings (A,)."""
        xy, heading = self._point(self.s)
        normal = np.stack([-np.sin(heading), np.cos(heading)], -1)
        # While a lateral offset decays, the body turns towards the path.
        slope = -self.d / (LANE_CHANGE_TIME * np.maximum(self.v, 1.0))
        return xy + self.d[:, None] * normal, heading + np.arctan(slope)

    def velocities(self) -> Array:
        """World velocity vectors (A, 2)."""
        _, heading = self.poses()
        return self.v[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)


def _window(paths: Array, s: Array, behind: float, ahead: float) -> tuple[Array, Array, Array]:
    """Samples of each path around arc length s, every WINDOW_STRIDE points: pts (A, L, 2), heading (A, L), s (A, L)."""
    n = paths.shape[1]
    offsets = np.arange(-int(behind / PATH_SPACING), int(ahead / PATH_SPACING) + 1, WINDOW_STRIDE)
    base = np.floor(s / PATH_SPACING).astype(int)
    idx = np.minimum(np.maximum(base[:, None] + offsets[None], 0), n - 2)
    rows = np.arange(len(s))[:, None]
    pts = paths[rows, idx]
    seg = paths[rows, idx + 1] - pts
    return pts, np.arctan2(seg[..., 1], seg[..., 0]), idx * PATH_SPACING


def locate(paths: Array, s: Array, xy: Array, behind: float = LOOKBEHIND, ahead: float = LOOKAHEAD) -> tuple[Array, Array, Array]:
    """Where points xy (O, 2) lie along each path near s: arc length (A, O), lateral offset (A, O), in-window (A, O).

    Only pairs closer than the search reach are projected (sparse); the others are out of the window.
    """
    n_a, n_o = len(s), len(xy)
    s_out = np.zeros((n_a, n_o))
    lat_out = np.full((n_a, n_o), np.inf)
    inside = np.zeros((n_a, n_o), dtype=bool)
    if n_a == 0 or n_o == 0:
        return s_out, lat_out, inside
    pts, heading, s_pts = _window(paths, s, behind, ahead)
    centre = pts[:, int(behind / PATH_SPACING) // WINDOW_STRIDE]
    reach = max(behind, ahead) + WINDOW_STRIDE * PATH_SPACING
    dx = xy[None, :, 0] - centre[:, None, 0]
    dy = xy[None, :, 1] - centre[:, None, 1]
    a_idx, o_idx = np.nonzero(dx * dx + dy * dy < reach**2)
    if len(a_idx) == 0:
        return s_out, lat_out, inside
    rel = xy[o_idx][:, None, :] - pts[a_idx]  # (pairs, L, 2)
    k = np.einsum("plc,plc->pl", rel, rel).argmin(axis=1)
    pair = np.arange(len(a_idx))
    h = heading[a_idx, k]
    rel_k = rel[pair, k]
    c, sn = np.cos(h), np.sin(h)
    along = rel_k[:, 0] * c + rel_k[:, 1] * sn
    last = pts.shape[1] - 1
    s_out[a_idx, o_idx] = s_pts[a_idx, k] + along
    lat_out[a_idx, o_idx] = -rel_k[:, 0] * sn + rel_k[:, 1] * c
    inside[a_idx, o_idx] = ((k > 0) | (along >= 0)) & ((k < last) | (along <= WINDOW_STRIDE * PATH_SPACING))
    return s_out, lat_out, inside


def nearest_along(paths: Array, s: Array, d: Array, length: Array, width: Array, others_xy: Array,
                  others_half_width: Array, others_half_length: Array, self_index: Array,
                  ahead: bool = True) -> tuple[Array, Array]:
    """Bumper gap (m, inf if none) and index of the nearest box ahead of (or behind) each agent on its path."""
    s_o, lat_o, inside = locate(paths, s, others_xy)
    delta = s_o - s[:, None] if ahead else s[:, None] - s_o
    overlap = np.abs(lat_o - d[:, None]) < width[:, None] / 2 + others_half_width[None] + LATERAL_MARGIN
    candidate = overlap & inside & (delta > 0)
    rows = np.arange(len(s))
    has_self = self_index >= 0
    candidate[rows[has_self], self_index[has_self]] = False
    gap = np.where(candidate, delta - length[:, None] / 2 - others_half_length[None], np.inf)
    j = gap.argmin(axis=1) if gap.shape[1] else np.zeros(len(s), int)
    best = gap[rows, j] if gap.shape[1] else np.full(len(s), np.inf)
    return best, j


def leaders(agents: Agents, others_xy: Array, others_v: Array, others_half_width: Array,
            others_half_length: Array, self_index: Array) -> tuple[Array, Array]:
    """Gap (m, bumper to bumper; inf if none) and speed of the nearest box on each vehicle's path ahead.

    others_* describe every box that can block (agents, ego, static objects), (O,);
    self_index (A,) gives each agent's own row among the others (-1 if absent).
    """
    gap, j = nearest_along(agents.paths, agents.s, agents.d, agents.length, agents.width, others_xy,
                           others_half_width, others_half_length, self_index)
    return np.maximum(gap, 0.0), np.where(np.isfinite(gap), others_v[j], 0.0)


def crosswalk_stops(agents: Agents, roadmap: RoadMap, pedestrians_xy: Array) -> Array:
    """Distance (m) from each vehicle to the entry of a crosswalk ahead that a pedestrian occupies; inf if none."""
    result = np.full(len(agents), np.inf)
    if not roadmap.crosswalks or len(pedestrians_xy) == 0:
        return result
    pts, _, s_pts = _window(agents.paths, agents.s, 0.0, LOOKAHEAD)
    for walk in roadmap.crosswalks:
        centre = walk.polygon.mean(0)
        grown = centre + (walk.polygon - centre) * (1 + CROSSWALK_MARGIN / max(np.ptp(walk.polygon, 0).min(), 1.0))
        if not point_in_polygon(pedestrians_xy, grown).any():
            continue
        inside = point_in_polygon(pts.reshape(-1, 2), walk.polygon).reshape(pts.shape[:2])
        first = np.where(inside.any(1), inside.argmax(1), -1)
        has = first >= 0
        entry = s_pts[np.arange(len(agents)), np.maximum(first, 0)] - agents.s
        result = np.where(has & (entry > -1.0), np.minimum(result, np.maximum(entry - STOP_GAP, 0.0)), result)
    return result


def step(agents: Agents, dt: float, blocking_xy: Array, blocking_v: Array, blocking_half_width: Array,
         blocking_half_length: Array, self_index: Array, roadmap: RoadMap, t: float,
         rng: np.random.Generator | None = None, speed_noise: float = 0.0) -> Agents:
    """Advance every agent by dt (s); returns a new Agents (paths are shared, they do not change here)."""
    out = replace(agents, s=agents.s.copy(), d=agents.d.copy(), v=agents.v.copy())
    vehicle = agents.kind == VEHICLE
    pedestrian = agents.kind == PEDESTRIAN
    if vehicle.any():
        gap, leader_v = leaders(agents, blocking_xy, blocking_v, blocking_half_width, blocking_half_length, self_index)
        ped_xy = blocking_xy[: len(agents)][pedestrian] if pedestrian.any() else np.zeros((0, 2))
        stop = crosswalk_stops(agents, roadmap, ped_xy)
        use_stop = stop < gap
        gap = np.where(use_stop, stop, gap)
        leader_v = np.where(use_stop, 0.0, leader_v)
        acc = idm_acceleration(agents.v, gap, leader_v, agents.idm)
        if rng is not None and speed_noise > 0:
            acc = acc + rng.normal(0.0, speed_noise, len(agents))
        acc = np.clip(acc, -9.0, agents.idm.a_max * 1.5)
        v_new = np.maximum(agents.v + acc * dt, 0.0)
        ds = (agents.v + v_new) / 2 * dt
        out.v = np.where(vehicle, v_new, out.v)
        out.s = np.where(vehicle, agents.s + ds, out.s)
        out.d = np.where(vehicle, agents.d * np.exp(-dt / LANE_CHANGE_TIME), out.d)
    walking = pedestrian & (t >= agents.start_delay)
    out.s = np.where(walking, out.s + agents.v * dt, out.s)
    return out


def mobil(agents: Agents, others_xy: Array, others_v: Array, others_half_width: Array,
          others_half_length: Array, self_index: Array) -> Agents:
    """MOBIL-style lane changes, all vehicles at once: move to a neighbour lane that is faster by
    MOBIL_GAIN and where the new follower need not brake harder than MOBIL_SAFE_BRAKE.

    After a change the lane left behind becomes the neighbour on that side; the far side is
    unknown and not used until the next decision that has it.
    """
    if not agents.lane_changes or agents.side_paths is None or agents.has_side is None:
        return agents
    vehicle = (agents.kind == VEHICLE) & (np.abs(agents.d) <= LANE_CHANGE_SETTLED)
    if not vehicle.any():
        return agents
    gap, leader_v = leaders(agents, others_xy, others_v, others_half_width, others_half_length, self_index)
    here = idm_acceleration(agents.v, gap, leader_v, agents.idm)
    rows = np.arange(len(agents))
    best_gain = np.full(len(agents), -np.inf)
    choice = np.full(len(agents), -1)
    targets: list[tuple[Array, Array]] = []
    for side in (0, 1):
        paths = agents.side_paths[side]
        s_self, d_self, _ = locate(paths, agents.s, others_xy[self_index.clip(0)])
        s_new, d_new = s_self[rows, self_index.clip(0)], d_self[rows, self_index.clip(0)]
        zeros = np.zeros(len(agents))
        g, j = nearest_along(paths, s_new, zeros, agents.length, agents.width, others_xy, others_half_width,
                             others_half_length, self_index)
        there = idm_acceleration(agents.v, np.maximum(g, 0.0), np.where(np.isfinite(g), others_v[j], 0.0), agents.idm)
        g_back, f = nearest_along(paths, s_new, zeros, agents.length, agents.width, others_xy, others_half_width,
                                  others_half_length, self_index, ahead=False)
        follower_v = others_v[f]
        follower_params = IDMParams.nuplan(len(agents), np.maximum(follower_v, 1.0))  # a generic follower
        follower_acc = np.where(np.isfinite(g_back),
                                idm_acceleration(follower_v, np.maximum(g_back, 0.1), agents.v, follower_params), 0.0)
        gain = there - here
        ok = vehicle & agents.has_side[side] & (gain > MOBIL_GAIN) & (follower_acc > -MOBIL_SAFE_BRAKE)
        better = ok & (gain > best_gain)
        best_gain = np.where(better, gain, best_gain)
        choice = np.where(better, side, choice)
        targets.append((s_new, d_new))
    if not (choice >= 0).any():
        return agents
    out = agents.copy()
    for side in (0, 1):
        move = choice == side
        if not move.any():
            continue
        s_new, d_new = targets[side]
        old = agents.paths[move].copy()
        out.paths[move] = agents.side_paths[side][move]
        out.s[move], out.d[move] = s_new[move], d_new[move]
        out.side_paths[1 - side][move] = old  # type: ignore[index]
        out.has_side[1 - side][move] = True  # type: ignore[index]
        out.has_side[side][move] = False  # type: ignore[index]
    return out
