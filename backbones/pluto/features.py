"""Pluto-style features from stplug.sim observations, in the ego frame.

Everything is expressed in the ego's rear-axle frame at planning time (x
forward, y left) and padded to the sizes of a FeatureConfig, so samples
collate by stacking. ``build_features(obs, cfg, frame=...)`` expresses the same
view in another frame (a re-centred past view: the observation of 1 s ago in the
ego frame of now); what it selects (nearest agents, lane pieces, reference lines)
is still what the observation's own ego sees. Per sample (numpy float32 unless noted):

    ego_state      (7,)           x, y, heading (0 in the ego's own frame), v, a, steer, yaw rate
    ego_pose       (3,)   float64 x, y, heading of the ego in the world (read only by adapters with
                                  STConfig.slot_motion, through the tap's ego_pose site; the planner ignores it)
    agents         (A, H+1, 9)    x, y, cos, sin, vx, vy, length, width, valid per history step
    agents_mask    (A,)   bool    True = padding (nearest first)
    agents_kind    (A,)   int64   0 vehicle, 1 pedestrian
    agents_index   (A,)   int64   the agent's column in the observation (-1 for padding)
    static         (S, 5)         x, y, heading, length, width
    static_mask    (S,)   bool
    polylines      (P, 3, L, 2)   centre, left and right line, L points each (lanes cut in pieces)
    polyline_attr  (P, 3)         is_connector, on_route, speed limit (m/s)
    polylines_mask (P,)   bool
    polylines_light (P,)  int64   the piece's lane's traffic light now (Observation.traffic_lights): 0 green,
                                  1 amber, 2 red, -1 none (and padding); not read by the shipped weights
    refs           (R, Q, 3)      reference lines: x, y, heading every REF_SPACING m
    refs_mask      (R,)   bool    True = no such line
    refs_ids       (R,)   int64   the first lane's id (stable across frames; -1 for padding)

Targets, when the future is known (from a log):

    target         (T, 6)         x, y, cos, sin, vx, vy of the ego's rear axle at 0.1 .. 8 s
    target_mask    (T,)   bool    True = valid step
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from stplug.sim.agents import PEDESTRIAN, STATIC
from stplug.sim.ego import WHEELBASE
from stplug.sim.expert import lane_sequence
from stplug.sim.geometry import Polyline, points_to_frame, to_frame
from stplug.sim.observation import Observation
from stplug.sim.roadmap import LANE_REACH, RoadMap
from stplug.sim.state import EgoStates, as_ego_states
from stplug.sim.traffic_lights import UNCONTROLLED

REF_SPACING = 1.0  # m between reference-line points
REF_EXTENSION = 150.0  # m a reference line is extended straight past its last lane


@dataclass(frozen=True)
class FeatureConfig:
    radius: float = 80.0  # m around the ego
    max_agents: int = 16
    max_static: int = 8
    max_polylines: int = 48
    polyline_points: int = 20
    polyline_length: float = 20.0  # m of lane per polyline piece
    max_refs: int = 4
    ref_points: int = 120  # 120 m at 1 m
    future_steps: int = 80


Frame = tuple[np.ndarray, float]  # a frame's origin (2,) in world coordinates, m, and its heading, rad


def ego_frame(obs: Observation) -> Frame:
    """The ego frame of the observation: its origin (the rear axle, world frame) and heading."""
    now = obs.ego_now
    return now.xy.copy(), float(now.heading)


def _agents(obs: Observation, cfg: FeatureConfig, origin: np.ndarray, heading: float) -> dict[str, np.ndarray]:
    now = obs.agents_now
    tracks = now.valid & (obs.kind != STATIC)  # vehicles (parked ones too) and pedestrians
    dist = np.linalg.norm(now.xy - obs.ego_now.xy, axis=1)
    order = [i for i in np.argsort(dist) if tracks[i] and dist[i] <= cfg.radius][: cfg.max_agents]
    h = obs.agents.shape[0]
    out = np.zeros((cfg.max_agents, h, 9), np.float32)
    mask = np.ones(cfg.max_agents, bool)
    kind = np.zeros(cfg.max_agents, np.int64)
    index = np.full(cfg.max_agents, -1, np.int64)
    n = len(order)
    if n:  # every chosen agent's history at once (elementwise, the same numbers as one agent at a time)
        chosen = np.asarray(order)
        hist = obs.agents[:, chosen]  # (H+1, n)
        xy, hd = to_frame(hist.xy, hist.heading, origin, heading)  # (H+1, n, 2), (H+1, n)
        v = hist.v
        valid = hist.valid.astype(np.float64)
        size = np.broadcast_to(obs.size[chosen], (h, n, 2))
        rows = (
            np.stack(
                [
                    xy[..., 0],
                    xy[..., 1],
                    np.cos(hd),
                    np.sin(hd),
                    v * np.cos(hd),
                    v * np.sin(hd),
                    size[..., 0],
                    size[..., 1],
                    valid,
                ],
                -1,
            )
            * valid[..., None]
        )  # (H+1, n, 9)
        out[:n] = rows.transpose(1, 0, 2)
        mask[:n] = False
        kind[:n] = np.where(obs.kind[chosen] == PEDESTRIAN, 1, 0)
        index[:n] = chosen
    return {"agents": out, "agents_mask": mask, "agents_kind": kind, "agents_index": index}


def _static(obs: Observation, cfg: FeatureConfig, origin: np.ndarray, heading: float) -> dict[str, np.ndarray]:
    now = obs.agents_now
    idx = [
        i for i in np.argsort(np.linalg.norm(now.xy - obs.ego_now.xy, axis=1)) if obs.kind[i] == STATIC and now.valid[i]
    ][: cfg.max_static]
    out = np.zeros((cfg.max_static, 5), np.float32)
    mask = np.ones(cfg.max_static, bool)
    for row, i in enumerate(idx):
        xy, hd = to_frame(now.xy[i], now.heading[i], origin, heading)
        out[row] = [xy[0], xy[1], hd, obs.size[i, 0], obs.size[i, 1]]
        mask[row] = False
    return {"static": out, "static_mask": mask}


def map_pieces(roadmap: RoadMap, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every lane cut in pieces of cfg.polyline_length, world frame, computed once per map:
    points (N, 3, L, 2) centre/left/right, attributes (N, 2) is_connector and speed limit, lane ids (N,)."""
    key = ("pluto_pieces", cfg.polyline_points, cfg.polyline_length)
    if key in roadmap.derived:
        return roadmap.derived[key]
    points, attrs, ids = [], [], []
    step = max(int(cfg.polyline_length / REF_SPACING), 2)
    for lane in roadmap.lanes.values():
        left, right = lane.boundaries()
        centre = lane.centerline.points
        n = len(centre)
        for start in range(0, n - 1, step):
            stop = min(start + step + 1, n)
            lines = []
            for line in (centre, left, right):
                chunk = line[start:stop]
                if len(chunk) < 2:
                    chunk = line[max(stop - 2, 0) : stop]
                samples = np.linspace(0, len(chunk) - 1, cfg.polyline_points)
                lines.append(np.stack([np.interp(samples, np.arange(len(chunk)), chunk[:, k]) for k in (0, 1)], -1))
            points.append(np.stack(lines))
            attrs.append([float(lane.is_connector), lane.speed_limit])
            ids.append(lane.id)
    pieces = (np.stack(points), np.array(attrs, float), np.array(ids))
    roadmap.derived[key] = pieces
    return pieces


def _polylines(
    roadmap: RoadMap,
    route: Sequence[int],
    cfg: FeatureConfig,
    centre: np.ndarray,
    origin: np.ndarray,
    heading: float,
    lights: Mapping[int, int] | None = None,
) -> dict[str, np.ndarray]:
    """The lane pieces nearest ``centre`` within cfg.radius (by their centre line's closest point), in the frame
    (origin, heading), with each piece's light state from ``lights`` (lane id -> state; none: UNCONTROLLED)."""
    points, attrs, ids = map_pieces(roadmap, cfg)
    key = ("pluto_on_route", cfg.polyline_points, cfg.polyline_length, tuple(route))
    if key not in roadmap.derived:  # which pieces lie on the route: fixed per map and route
        roadmap.derived[key] = np.isin(ids, list(route))
    on_route = roadmap.derived[key]
    distance = np.linalg.norm(points[:, 0] - centre, axis=-1).min(axis=1)  # (N,)
    order = np.argsort(distance, kind="stable")
    chosen = order[distance[order] <= cfg.radius][: cfg.max_polylines]
    n = len(chosen)
    out = np.zeros((cfg.max_polylines, 3, cfg.polyline_points, 2), np.float32)
    attr = np.zeros((cfg.max_polylines, 3), np.float32)
    mask = np.ones(cfg.max_polylines, bool)
    out[:n] = points_to_frame(points[chosen], origin, heading)
    attr[:n] = np.column_stack([attrs[chosen, 0], on_route[chosen], attrs[chosen, 1]])
    mask[:n] = False
    light = np.full(cfg.max_polylines, UNCONTROLLED, np.int64)
    if lights:
        light[:n] = [lights.get(int(lane), UNCONTROLLED) for lane in ids[chosen]]
    return {"polylines": out, "polyline_attr": attr, "polylines_mask": mask, "polylines_light": light}


def reference_lanes(obs: Observation) -> list[list[int]]:
    """Candidate lane sequences for the ego: its lane along the route, then its neighbours'."""

    heading = float(obs.ego_now.heading)
    centre = obs.ego_now.centre
    roadmap = obs.roadmap
    s_all, d_all, ids = roadmap.lane_offsets(centre[None], LANE_REACH)  # every lane's (s, d) once
    own = roadmap.nearest_of(s_all[0], d_all[0], ids, heading, prefer=obs.route)
    column = {int(lane): j for j, lane in enumerate(ids)}
    starts = [own] + [n for n in (roadmap.lanes[own].left, roadmap.lanes[own].right) if n is not None]
    out = []
    for lane in starts:
        j = column[lane]  # lane_offsets' s is the lane's own projection, to the bit, within reach
        s_on = s_all[0, j] if np.isfinite(d_all[0, j]) else roadmap.lanes[lane].centerline.project(centre)[0]
        out.append(lane_sequence(roadmap, lane, obs.route, float(s_on) + 130.0))
    return out


def _reference_path(roadmap: RoadMap, lanes: Sequence[int]) -> Polyline:
    """A lane sequence as a polyline every REF_SPACING m, extended REF_EXTENSION past its end (cached per map)."""
    key = ("pluto_reference", tuple(lanes))
    if key not in roadmap.derived:
        roadmap.derived[key] = Polyline(roadmap.extended_path(list(lanes), REF_EXTENSION, REF_SPACING))
    return roadmap.derived[key]


def _refs(
    obs: Observation, cfg: FeatureConfig, origin: np.ndarray, heading: float, lines: list[list[int]] | None = None
) -> dict[str, np.ndarray]:
    out = np.zeros((cfg.max_refs, cfg.ref_points, 3), np.float32)
    mask = np.ones(cfg.max_refs, bool)
    ids = np.full(cfg.max_refs, -1, np.int64)
    for row, lanes in enumerate((reference_lanes(obs) if lines is None else lines)[: cfg.max_refs]):
        path = _reference_path(obs.roadmap, lanes)
        s0, _ = path.project(obs.ego_now.xy)
        s = float(s0) + np.arange(cfg.ref_points) * REF_SPACING
        xy, hd = path.interpolate(s)
        local, local_h = to_frame(xy, hd, origin, heading)
        out[row] = np.concatenate([local, local_h[:, None]], -1)
        mask[row], ids[row] = False, lanes[0]
    return {"refs": out, "refs_mask": mask, "refs_ids": ids}


def ego_state(obs: Observation, frame: Frame | None = None) -> np.ndarray:
    """(7,) x, y, heading (in ``frame``; 0 in the ego's own), v, acc, steer, yaw rate."""
    now = obs.ego_now
    v, a, steer = float(now.v), float(now.acc), float(now.steer)
    pose = [0.0, 0.0, 0.0]
    if frame is not None:
        xy, hd = to_frame(now.xy, np.asarray(now.heading), frame[0], frame[1])
        pose = [float(xy[0]), float(xy[1]), float(hd)]
    return np.array([*pose, v, a, steer, v * np.tan(steer) / WHEELBASE], np.float32)


def world_pose(obs: Observation) -> np.ndarray:
    """(3,) float64: the ego's x, y (m) and heading (rad) in the world frame, whatever frame the features are in."""
    now = obs.ego_now
    return np.array([float(now.xy[0]), float(now.xy[1]), float(now.heading)], np.float64)


def build_features(
    obs: Observation,
    cfg: FeatureConfig = FeatureConfig(),
    frame: Frame | None = None,
    lines: list[list[int]] | None = None,
) -> dict[str, np.ndarray]:
    """One sample's inputs (see the module docstring), in the observation's ego frame or in ``frame``; ``lines``:
    the observation's ``reference_lanes`` when the caller has them already."""
    origin, heading = ego_frame(obs) if frame is None else (np.asarray(frame[0], float), float(frame[1]))
    features = {"ego_state": ego_state(obs, frame), "ego_pose": world_pose(obs)}
    features.update(_agents(obs, cfg, origin, heading))
    features.update(_static(obs, cfg, origin, heading))
    features.update(_polylines(obs.roadmap, obs.route, cfg, obs.ego_now.xy, origin, heading, obs.traffic_lights))
    features.update(_refs(obs, cfg, origin, heading, lines))
    return features


def features_in_present_frame(past: Observation, cfg: FeatureConfig, present: Observation) -> dict[str, np.ndarray]:
    """A past observation's features in the present observation's ego frame (a re-centred past view)."""
    return build_features(past, cfg, ego_frame(present))


def future_target(
    ego_future: EgoStates | np.ndarray, obs: Observation, cfg: FeatureConfig = FeatureConfig()
) -> dict[str, np.ndarray]:
    """The ego's logged future (<= T states) as targets [x, y, cos, sin, vx, vy] in the ego frame: (T, 6), (T,) valid."""
    ego_future = as_ego_states(ego_future)
    origin, heading = ego_frame(obs)
    n = min(len(ego_future), cfg.future_steps)
    target = np.zeros((cfg.future_steps, 6), np.float32)
    valid = np.zeros(cfg.future_steps, bool)
    if n:
        head = ego_future[:n]
        xy, hd = to_frame(head.xy, head.heading, origin, heading)
        v = head.v
        target[:n] = np.stack([xy[:, 0], xy[:, 1], np.cos(hd), np.sin(hd), v * np.cos(hd), v * np.sin(hd)], -1)
        valid[:n] = True
    return {"target": target, "target_mask": valid}


__all__ = [
    "FeatureConfig",
    "Frame",
    "build_features",
    "ego_frame",
    "features_in_present_frame",
    "future_target",
    "reference_lanes",
]
