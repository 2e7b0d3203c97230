"""PlanTF-style features from stplug.sim observations, in the ego frame.

Everything is expressed in the ego's rear-axle frame at planning time (x forward, y left) and padded to
the sizes of a FeatureConfig, so samples collate by stacking. ``build_features(obs, cfg, frame=...)``
expresses the same view in another frame (a re-centred past view: the observation of 1 s ago seen from
the ego's pose now); what it selects (nearest agents, nearest lane pieces) is still what the observation's
own ego sees. Per sample (numpy float32 unless noted):

    ego_state      (3,)           v (m/s), acceleration (m/s^2), steering angle (rad)
    ego_anchor     (4,)           x, y, cos, sin of the ego in the frame ((0, 0, 1, 0) in its own)
    ego_pose       (3,)   float64 x, y, heading of the ego in the world (read only by adapters with
                                  STConfig.slot_motion, through the tap's ego_pose site; the planner ignores it)
    agents         (A, H+1, 7)    x, y, cos, sin, vx, vy, valid per history step (zeros where not valid)
    agents_size    (A, 2)         length, width (m)
    agents_kind    (A,)   int64   stplug.sim's kind: 0 vehicle, 1 pedestrian, 2 static object, 3 parked vehicle
    agents_mask    (A,)   bool    True = padding (nearest first)
    agents_index   (A,)   int64   the agent's column in the observation (-1 for padding)
    lanes          (P, L, 4)      lane pieces: x, y and the unit direction (dx, dy) at L points
    lanes_attr     (P, 3)         on the route (0/1), speed limit (m/s), is a connector (0/1)
    lanes_mask     (P,)   bool    True = padding (nearest first)

PlanTF has no reference lines: the route reaches the planner only through the lane pieces' on-route flag.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stplug.sim.geometry import points_to_frame, to_frame
from stplug.sim.observation import Observation
from stplug.sim.roadmap import RoadMap
from stplug.sim.state import EgoStates, as_ego_states

Frame = tuple[np.ndarray, float]  # a frame's origin (2,) in world coordinates (m) and its heading (rad)


@dataclass(frozen=True)
class FeatureConfig:
    radius: float = 60.0  # m around the ego in which agents and lane pieces are seen
    max_agents: int = 16
    max_lanes: int = 32
    lane_points: int = 10
    piece_length: float = 20.0  # m of lane per piece
    future_steps: int = 80  # 8 s at 10 Hz


def ego_frame(obs: Observation) -> Frame:
    """The observation's own ego frame: the rear axle now (world frame) and its heading."""
    now = obs.ego_now
    return now.xy.copy(), float(now.heading)


def lane_pieces(roadmap: RoadMap, cfg: FeatureConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every lane cut into pieces of cfg.piece_length m (the last one shorter), each resampled at cfg.lane_points
    points (computed once per map): points (N, L, 2) and directions (N, L, 2), world frame; attributes (N, 3)
    lane id, speed limit (m/s), is a connector."""
    key = ("plantf_pieces", cfg.lane_points, cfg.piece_length)
    if key not in roadmap.derived:
        points, directions, attrs = [], [], []
        for lane in roadmap.lanes.values():
            line = lane.centerline
            starts = np.arange(0.0, max(line.length, 1e-6), cfg.piece_length)
            for start in starts:
                s = np.linspace(start, min(start + cfg.piece_length, line.length), cfg.lane_points)
                xy, heading = line.interpolate(s)
                points.append(xy)
                directions.append(np.stack([np.cos(heading), np.sin(heading)], -1))
                attrs.append((lane.id, lane.speed_limit, float(lane.is_connector)))
        roadmap.derived[key] = (np.asarray(points), np.asarray(directions), np.asarray(attrs, np.float64))
    return roadmap.derived[key]


def _lanes(obs: Observation, cfg: FeatureConfig, origin: np.ndarray, heading: float) -> dict[str, np.ndarray]:
    points, directions, attrs = lane_pieces(obs.roadmap, cfg)
    distance = np.linalg.norm(points - obs.ego_now.xy, axis=-1).min(axis=1)  # (N,) nearest point of each piece
    order = np.argsort(distance, kind="stable")
    chosen = order[distance[order] <= cfg.radius][: cfg.max_lanes]
    n = len(chosen)
    lanes = np.zeros((cfg.max_lanes, cfg.lane_points, 4), np.float32)
    attr = np.zeros((cfg.max_lanes, 3), np.float32)
    mask = np.ones(cfg.max_lanes, bool)
    if n:
        xy = points_to_frame(points[chosen].reshape(-1, 2), origin, heading).reshape(n, cfg.lane_points, 2)
        c, s = np.cos(heading), np.sin(heading)
        d = directions[chosen]
        rotated = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
        lanes[:n] = np.concatenate([xy, rotated], -1)
        on_route = np.isin(attrs[chosen, 0].astype(np.int64), list(obs.route))
        attr[:n] = np.column_stack([on_route, attrs[chosen, 1], attrs[chosen, 2]])
        mask[:n] = False
    return {"lanes": lanes, "lanes_attr": attr, "lanes_mask": mask}


def _agents(obs: Observation, cfg: FeatureConfig, origin: np.ndarray, heading: float) -> dict[str, np.ndarray]:
    now = obs.agents_now
    distance = np.linalg.norm(now.xy - obs.ego_now.xy, axis=1)
    order = [i for i in np.argsort(distance, kind="stable") if now.valid[i] and distance[i] <= cfg.radius]
    chosen = np.asarray(order[: cfg.max_agents], np.int64)
    steps = obs.agents.shape[0]
    agents = np.zeros((cfg.max_agents, steps, 7), np.float32)
    size = np.zeros((cfg.max_agents, 2), np.float32)
    kind = np.zeros(cfg.max_agents, np.int64)
    mask = np.ones(cfg.max_agents, bool)
    index = np.full(cfg.max_agents, -1, np.int64)
    n = len(chosen)
    if n:
        track = obs.agents[:, chosen]  # (H+1, n)
        xy, hd = to_frame(track.xy, track.heading, origin, heading)  # (H+1, n, 2), (H+1, n)
        valid = track.valid.astype(np.float64)
        rows = np.stack(
            [xy[..., 0], xy[..., 1], np.cos(hd), np.sin(hd), track.v * np.cos(hd), track.v * np.sin(hd), valid], -1
        )
        agents[:n] = (rows * valid[..., None]).transpose(1, 0, 2)
        size[:n] = obs.size[chosen]
        kind[:n] = obs.kind[chosen]
        mask[:n] = False
        index[:n] = chosen
    return {"agents": agents, "agents_size": size, "agents_kind": kind, "agents_mask": mask, "agents_index": index}


def build_features(obs: Observation, cfg: FeatureConfig = FeatureConfig(), frame: Frame | None = None) -> dict:
    """The planner's inputs for one observation (the module docstring names them), in ``frame`` (default: the
    observation's own ego frame)."""
    origin, heading = ego_frame(obs) if frame is None else (np.asarray(frame[0], np.float64), float(frame[1]))
    now = obs.ego_now
    xy, hd = to_frame(now.xy[None], np.array([now.heading]), origin, heading)
    return {
        "ego_state": np.array([now.v, now.acc, now.steer], np.float32),
        "ego_anchor": np.array([xy[0, 0], xy[0, 1], np.cos(hd[0]), np.sin(hd[0])], np.float32),
        "ego_pose": np.array([now.x, now.y, now.heading], np.float64),
        **_agents(obs, cfg, origin, heading),
        **_lanes(obs, cfg, origin, heading),
    }


def features_in_present_frame(past: Observation, cfg: FeatureConfig, present: Observation) -> dict:
    """A past observation's features re-centred in ``present``'s ego frame (STConfig.past_view "current")."""
    return build_features(past, cfg, ego_frame(present))


def future_target(
    ego_future: EgoStates | np.ndarray, obs: Observation, cfg: FeatureConfig = FeatureConfig()
) -> dict[str, np.ndarray]:
    """The ego's logged future (<= T states) as targets [x, y, cos, sin] in the ego frame: (T, 4), (T,) valid."""
    ego_future = as_ego_states(ego_future)
    origin, heading = ego_frame(obs)
    n = min(len(ego_future), cfg.future_steps)
    target = np.zeros((cfg.future_steps, 4), np.float32)
    valid = np.zeros(cfg.future_steps, bool)
    if n:
        head = ego_future[:n]
        xy, hd = to_frame(head.xy, head.heading, origin, heading)
        target[:n] = np.stack([xy[:, 0], xy[:, 1], np.cos(hd), np.sin(hd)], -1)
        valid[:n] = True
    return {"target": target, "target_mask": valid}
