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

from dataclasses import dataclass, field, replace

import numpy as np

from .geometry import Array, point_in_polygon
from .roadmap import RoadMap

VEHICLE, PEDESTRIAN, STATIC = 0, 1, 2
PATH_SPACING = 1.0  # m between path points
LOOKAHEAD_POINTS = 80  # path points searched for a leader (80 m)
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
    lane_paths: list[list[Array]] = field(default_factory=list)  # per agent: [left, right] path or None
    lane_changes: bool = True

    def __len__(self) -> int:
        return len(self.kind)

    def copy(self) -> "Agents":
        return replace(self, s=self.s.copy(), d=self.d.copy(), v=self.v.copy(), paths=self.paths.copy(),
                       lane_paths=[list(x) for x in self.lane_paths])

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


def _path_frames(agents: Agents) -> tuple[Array, Array, Array]:
    """Each agent's path ahead: points (A, L, 2), headings (A, L), arc lengths (A, L)."""
    n = agents.paths.shape[1]
    start = np.clip(np.floor(agents.s / PATH_SPACING).astype(int), 0, n - 2)
    idx = np.clip(start[:, None] + np.arange(LOOKAHEAD_POINTS + 1)[None], 0, n - 1)
    pts = np.take_along_axis(agents.paths, idx[..., None].repeat(2, -1), axis=1)
    seg = np.diff(pts, axis=1, append=pts[:, -1:] + (pts[:, -1:] - pts[:, -2:-1]))
    return pts, np.arctan2(seg[..., 1], seg[..., 0]), idx * PATH_SPACING


def leaders(agents: Agents, others_xy: Array, others_v: Array, others_half_width: Array,
            others_half_length: Array, self_index: Array) -> tuple[Array, Array]:
    """Gap (m, bumper to bumper; inf if none) and speed of the nearest box on each vehicle's path ahead.

    others_* describe every box that can block (agents, ego, static objects), (O,);
    self_index (A,) gives each agent's own row among the others (-1 if absent).
    """
    pts, heading, s_pts = _path_frames(agents)
    rel = others_xy[None, None, :, :] - pts[:, :, None, :]  # (A, L, O, 2)
    dist2 = (rel**2).sum(-1)
    k = dist2.argmin(axis=1)  # (A, O) nearest path point
    a_idx = np.arange(len(agents))[:, None]
    h = heading[a_idx, k]
    rel_k = rel[a_idx, k, np.arange(others_xy.shape[0])[None]]
    along = rel_k[..., 0] * np.cos(h) + rel_k[..., 1] * np.sin(h)
    lateral = -rel_k[..., 0] * np.sin(h) + rel_k[..., 1] * np.cos(h)
    s_other = s_pts[a_idx, k] + along  # (A, O)
    ahead = s_other - agents.s[:, None]
    blocking = (np.abs(lateral - agents.d[:, None]) < agents.width[:, None] / 2 + others_half_width[None] + 0.3)
    blocking &= ahead > 0
    blocking &= k < LOOKAHEAD_POINTS  # the nearest point is not just the window's end
    blocking[np.arange(len(agents)), np.maximum(self_index, 0)] &= self_index < 0
    gap = np.where(blocking, ahead - agents.length[:, None] / 2 - others_half_length[None], np.inf)
    j = gap.argmin(axis=1)
    rows = np.arange(len(agents))
    return np.maximum(gap[rows, j], 0.0), np.where(np.isfinite(gap[rows, j]), others_v[j], 0.0)


def crosswalk_stops(agents: Agents, roadmap: RoadMap, pedestrians_xy: Array) -> Array:
    """Distance (m) from each vehicle to the entry of a crosswalk ahead that a pedestrian occupies; inf if none."""
    result = np.full(len(agents), np.inf)
    if not roadmap.crosswalks or len(pedestrians_xy) == 0:
        return result
    pts, _, s_pts = _path_frames(agents)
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
    """Advance every agent by dt (s); returns a new Agents."""
    out = agents.copy()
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


def _project_onto(path: Array, xy: Array) -> tuple[float, float]:
    """(s, d) of one point on a path (P, 2)."""
    rel = xy - path[:-1]
    seg = np.diff(path, axis=0)
    t = np.clip((rel * seg).sum(-1) / np.maximum((seg**2).sum(-1), 1e-9), 0, 1)
    dist = np.linalg.norm(rel - t[:, None] * seg, axis=-1)
    k = int(dist.argmin())
    length = float(np.linalg.norm(seg[k]))
    cross = (seg[k, 0] * rel[k, 1] - seg[k, 1] * rel[k, 0]) / max(length, 1e-9)
    return k * PATH_SPACING + float(t[k]) * length, float(cross)


def mobil(agents: Agents, others_xy: Array, others_v: Array, others_half_width: Array,
          others_half_length: Array, self_index: Array) -> Agents:
    """MOBIL-style lane changes: move to a neighbour lane when it is faster and safe."""
    if not agents.lane_changes:
        return agents
    out = agents.copy()
    gap, leader_v = leaders(agents, others_xy, others_v, others_half_width, others_half_length, self_index)
    here = idm_acceleration(agents.v, gap, leader_v, agents.idm)
    xy, _ = agents.poses()
    for i in np.flatnonzero(agents.kind == VEHICLE):
        if abs(agents.d[i]) > 0.5:
            continue  # still changing lanes
        for target in agents.lane_paths[i] if i < len(agents.lane_paths) else []:
            if target is None:
                continue
            trial = agents.copy()
            s_new, d_new = _project_onto(target, xy[i])
            trial.paths[i] = target
            trial.s[i], trial.d[i] = s_new, 0.0
            g, lv = leaders(trial, others_xy, others_v, others_half_width, others_half_length, self_index)
            there = idm_acceleration(agents.v[i:i + 1], g[i:i + 1], lv[i:i + 1], agents.idm.take(np.array([i])))[0]
            # Safety: the vehicle behind in the target lane must not brake harder than MOBIL_SAFE_BRAKE.
            behind = _follower_brake(trial, i)
            if there - here[i] > MOBIL_GAIN and behind > -MOBIL_SAFE_BRAKE:
                out.paths[i] = target
                out.s[i], out.d[i] = s_new, d_new
                previous = agents.paths[i].copy()
                out.lane_paths[i] = [previous if p is target else p for p in agents.lane_paths[i]]
                break
    return out


def _follower_brake(trial: Agents, i: int) -> float:
    """Acceleration of the nearest vehicle behind agent i on i's new path, with i as its leader."""
    xy = trial.poses()[0]
    worst = 0.0
    for j in np.flatnonzero(trial.kind == VEHICLE):
        if j == i:
            continue
        s_j, d_j = _project_onto(trial.paths[i], xy[j])
        if abs(d_j) < trial.width[i] and s_j < trial.s[i]:
            gap = trial.s[i] - s_j - (trial.length[i] + trial.length[j]) / 2
            acc = idm_acceleration(trial.v[j:j + 1], np.array([max(gap, 0.1)]), trial.v[i:i + 1],
                                   trial.idm.take(np.array([j])))[0]
            worst = min(worst, acc)
    return worst
