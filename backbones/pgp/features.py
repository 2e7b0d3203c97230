"""PGP-like features from any stplug.sim observation (procedural or CommonRoad): the ego as the target agent.

Lane graph (PGP's): every lane's centreline at 1 m cut into nodes of at most NODE_POSES poses;
edges *successor* (the next node of the lane, or the first node of a successor lane) and
*proximal* (neither way a successor, the closest poses within PROXIMAL_DISTANCE and the mean
headings within PROXIMAL_ANGLE: lane changes and merges). The world-frame graph of a map is
built once and kept in ``roadmap.derived``; each observation takes the MAX_NODES nodes nearest to
the ego within cfg.radius, in the ego frame (x forward, y left, origin the rear axle).

Shapes (one observation; the planner collates a batch in front):
    target        (H, 5)      x, y, v, a, yaw rate of the ego, H = 5 steps at 0.5 s (2 s), oldest first
    agents        (A, H, 6)   the same of the A nearest other road users, + a pedestrian flag
    agents_mask   (A,)        True = padding
    nodes         (N, P, 6)   x, y, cos, sin, stop-line flag, crosswalk flag per pose
    poses_mask    (N, P)      True = padding (a node's poses come first)
    nodes_mask    (N,)        True = padding
    edges         (N, E)      index of each outgoing edge's node (-1: none), successors first
    edge_type     (N, E)      NONE / SUCCESSOR / PROXIMAL
    links         (N, 1 + A)  agent (0 = the target) within LINK_DISTANCE of the node's poses
    init_nodes    (N,)        nodes a traversal may start from (within INIT_DISTANCE and INIT_ANGLE of
                              the ego; else the nearest node of a matching heading, else the nearest)
    lane_ids      (N,)        the lane each node cuts (-1 padding); not read by the model (for inspection)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from stplug.sim.agents import PEDESTRIAN
from stplug.sim.geometry import point_in_polygon, resample, to_frame, wrap_angle
from stplug.sim.observation import Observation
from stplug.sim.roadmap import RoadMap

NODE_POSES = 20  # poses per node (at most)
POSE_SPACING = 1.0  # m between poses
HISTORY_STRIDE = 5  # world steps (0.1 s) between history steps: 2 Hz
HISTORY_LENGTH = 5  # steps: 2 s at 2 Hz
PROXIMAL_DISTANCE = 4.0  # m
PROXIMAL_ANGLE = np.pi / 4  # rad
LINK_DISTANCE = 10.0  # m: an agent this near a node's poses attends to it
INIT_DISTANCE = 3.0  # m
INIT_ANGLE = np.pi / 4  # rad
STOP_LINE_REACH = 2.0  # m along the lane either side of a stop line that carries its flag
NONE, SUCCESSOR, PROXIMAL = 0, 1, 2
TARGET_CHANNELS = 5
AGENT_CHANNELS = 6
POSE_CHANNELS = 6
GRAPH_KEY = "pgp_lane_graph"


@dataclass(frozen=True)
class FeatureConfig:
    max_nodes: int = 80
    max_edges: int = 8  # outgoing edges kept per node (successors first)
    max_agents: int = 16
    radius: float = 80.0  # m: nodes with a pose this near the ego may be kept
    agent_radius: float = 40.0  # m


@dataclass(frozen=True)
class LaneGraph:
    """One map's nodes in the world frame (M nodes) and their edges (lists of node indices)."""

    poses: np.ndarray  # (M, P, 3) x, y, heading
    poses_valid: np.ndarray  # (M, P) bool
    flags: np.ndarray  # (M, P, 2) stop line, crosswalk
    lane: np.ndarray  # (M,) lane id
    successors: tuple[tuple[int, ...], ...]
    proximal: tuple[tuple[int, ...], ...]


def _cut(roadmap: RoadMap, lane_id: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """A lane's nodes: (poses (p, 3), flags (p, 2)) per piece of at most NODE_POSES poses."""
    points = resample(roadmap.lanes[lane_id].centerline.points, POSE_SPACING)
    step = np.diff(points, axis=0)
    heading = np.arctan2(step[:, 1], step[:, 0])
    heading = np.concatenate([heading, heading[-1:]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(step, axis=1))])
    stop = np.zeros(len(points), bool)
    for line in roadmap.stop_lines:
        if line.lane == lane_id:
            stop |= np.abs(s - line.s) <= STOP_LINE_REACH
    crosswalk = np.zeros(len(points), bool)
    for c in roadmap.crosswalks:
        crosswalk |= point_in_polygon(points, c.polygon)
    flags = np.stack([stop, crosswalk], -1).astype(np.float64)
    poses = np.concatenate([points, heading[:, None]], -1)
    # pieces overlap by one pose: a node's last pose is the next node's first (the graph stays connected)
    starts = range(0, max(len(points) - 1, 1), NODE_POSES - 1)
    return [(poses[a : a + NODE_POSES], flags[a : a + NODE_POSES]) for a in starts]


def _mean_heading(poses: np.ndarray, valid: np.ndarray) -> float:
    h = poses[valid, 2]
    return float(np.arctan2(np.sin(h).mean(), np.cos(h).mean()))


def lane_graph(roadmap: RoadMap) -> LaneGraph:
    """The map's lane graph (built once per map, kept in ``roadmap.derived``)."""
    cached = roadmap.derived.get(GRAPH_KEY)
    if cached is not None:
        return cached
    pieces: list[tuple[np.ndarray, np.ndarray]] = []
    lane_of, first, last = [], {}, {}
    for lane_id in sorted(roadmap.lanes):
        cut = _cut(roadmap, lane_id)
        first[lane_id] = len(pieces)
        pieces += cut
        lane_of += [lane_id] * len(cut)
        last[lane_id] = len(pieces) - 1
    m = len(pieces)
    poses = np.zeros((m, NODE_POSES, 3))
    valid = np.zeros((m, NODE_POSES), bool)
    flags = np.zeros((m, NODE_POSES, 2))
    for i, (p, f) in enumerate(pieces):
        poses[i, : len(p)], valid[i, : len(p)], flags[i, : len(p)] = p, True, f
    successors: list[list[int]] = [[] for _ in range(m)]
    for i in range(m - 1):
        if lane_of[i + 1] == lane_of[i]:
            successors[i].append(i + 1)
    for lane_id, lane in roadmap.lanes.items():
        successors[last[lane_id]] += [first[s] for s in lane.successors if s in first]
    successor_pairs = {(i, j) for i in range(m) for j in successors[i]}
    mean_heading = np.array([_mean_heading(poses[i], valid[i]) for i in range(m)])
    centre = np.array([poses[i, valid[i], :2].mean(axis=0) for i in range(m)])
    reach = NODE_POSES * POSE_SPACING + PROXIMAL_DISTANCE
    proximal: list[list[int]] = [[] for _ in range(m)]
    for i in range(m):
        near = np.flatnonzero(
            (np.linalg.norm(centre - centre[i], axis=1) <= reach)
            & (np.abs(wrap_angle(mean_heading - mean_heading[i])) <= PROXIMAL_ANGLE)
        )
        for j in near:
            if j == i or (i, j) in successor_pairs or (j, i) in successor_pairs:
                continue
            a, b = poses[i, valid[i], :2], poses[j, valid[j], :2]
            if np.linalg.norm(a[:, None] - b[None], axis=-1).min() <= PROXIMAL_DISTANCE:
                proximal[i].append(int(j))
    graph = LaneGraph(
        poses,
        valid,
        flags,
        np.array(lane_of, dtype=np.int64),
        tuple(map(tuple, successors)),
        tuple(map(tuple, proximal)),
    )
    roadmap.derived[GRAPH_KEY] = graph
    return graph


def _motion(xy: np.ndarray, heading: np.ndarray, v: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per step (H, n): x, y, v, a, yaw rate (H, n, 5); a and yaw rate by backward differences at 2 Hz."""
    dt = HISTORY_STRIDE * 0.1
    a = np.zeros_like(v)
    yaw_rate = np.zeros_like(v)
    a[1:] = np.diff(v, axis=0) / dt
    yaw_rate[1:] = wrap_angle(np.diff(heading, axis=0)) / dt
    both = valid.copy()
    both[1:] &= valid[:-1]
    a, yaw_rate = np.where(both, a, 0.0), np.where(both, yaw_rate, 0.0)
    return np.stack([xy[..., 0], xy[..., 1], v, a, yaw_rate], -1) * valid[..., None]


def _history_rows(obs: Observation) -> np.ndarray:
    """Indices of the 2 Hz history steps in the observation's 0.1 s history, oldest first."""
    last = len(obs.ego) - 1
    return np.clip(last - HISTORY_STRIDE * np.arange(HISTORY_LENGTH - 1, -1, -1), 0, last)


def build_features(obs: Observation, cfg: FeatureConfig = FeatureConfig()) -> dict[str, np.ndarray]:
    """The PGP-like features of one observation (see the module docstring), float32 / int64 / bool."""
    now = obs.ego_now
    origin, heading = now.xy.copy(), float(now.heading)
    rows = _history_rows(obs)
    # the target (the ego)
    ego = obs.ego[rows]
    exy, eh = to_frame(ego.xy, ego.heading, origin, heading)
    target = _motion(exy[:, None], eh[:, None], ego.v[:, None], np.ones((len(rows), 1), bool))[:, 0]
    # other road users, nearest first
    agents_now = obs.agents_now
    dist = np.linalg.norm(agents_now.xy - origin, axis=1)
    chosen = [i for i in np.argsort(dist, kind="stable") if agents_now.valid[i] and dist[i] <= cfg.agent_radius]
    chosen = np.asarray(chosen[: cfg.max_agents], dtype=np.int64)
    agents = np.zeros((cfg.max_agents, HISTORY_LENGTH, AGENT_CHANNELS), np.float32)
    agents_mask = np.ones(cfg.max_agents, bool)
    agent_xy_now = np.zeros((len(chosen), 2))
    if len(chosen):
        hist = obs.agents[rows][:, chosen]
        axy, ah = to_frame(hist.xy, hist.heading, origin, heading)
        motion = _motion(axy, ah, hist.v, hist.valid > 0)
        flag = (obs.kind[chosen] == PEDESTRIAN).astype(np.float64)
        agents[: len(chosen)] = np.concatenate(
            [motion, np.broadcast_to(flag, motion.shape[:2])[..., None]], -1
        ).transpose(1, 0, 2)
        agents_mask[: len(chosen)] = False
        agent_xy_now = axy[-1]
    # the lane graph near the ego
    graph = lane_graph(obs.roadmap)
    pxy, ph = to_frame(graph.poses[..., :2], graph.poses[..., 2], origin, heading)  # (M, P, 2), (M, P)
    pose_dist = np.where(graph.poses_valid, np.linalg.norm(pxy, axis=-1), np.inf)  # (M, P)
    node_dist = pose_dist.min(axis=1)
    keep = [i for i in np.argsort(node_dist, kind="stable") if node_dist[i] <= cfg.radius][: cfg.max_nodes]
    keep_index = {int(g): k for k, g in enumerate(keep)}
    n = len(keep)
    nodes = np.zeros((cfg.max_nodes, NODE_POSES, POSE_CHANNELS), np.float32)
    poses_mask = np.ones((cfg.max_nodes, NODE_POSES), bool)
    nodes_mask = np.ones(cfg.max_nodes, bool)
    edges = np.full((cfg.max_nodes, cfg.max_edges), -1, np.int64)
    edge_type = np.zeros((cfg.max_nodes, cfg.max_edges), np.int64)
    links = np.zeros((cfg.max_nodes, 1 + cfg.max_agents), bool)
    init_nodes = np.zeros(cfg.max_nodes, bool)
    lane_ids = np.full(cfg.max_nodes, -1, np.int64)
    if n:
        k = np.asarray(keep)
        valid = graph.poses_valid[k]
        rows_ = (
            np.stack(
                [pxy[k, :, 0], pxy[k, :, 1], np.cos(ph[k]), np.sin(ph[k]), graph.flags[k, :, 0], graph.flags[k, :, 1]],
                -1,
            )
            * valid[..., None]
        )
        nodes[:n], poses_mask[:n], nodes_mask[:n] = rows_, ~valid, False
        lane_ids[:n] = graph.lane[k]
        for row, g in enumerate(keep):
            out = [(keep_index[j], SUCCESSOR) for j in graph.successors[g] if j in keep_index]
            out += [(keep_index[j], PROXIMAL) for j in graph.proximal[g] if j in keep_index]
            for e, (j, kind) in enumerate(out[: cfg.max_edges]):
                edges[row, e], edge_type[row, e] = j, kind
        links[:n, 0] = node_dist[k] <= LINK_DISTANCE
        if len(chosen):
            d = np.linalg.norm(pxy[k][:, :, None] - agent_xy_now[None, None], axis=-1)  # (n, P, a)
            d = np.where(valid[..., None], d, np.inf)
            links[:n, 1 : 1 + len(chosen)] = d.min(axis=1) <= LINK_DISTANCE
        angle_ok = np.abs(wrap_angle(ph[k])) <= INIT_ANGLE  # (n, P): heading within INIT_ANGLE of the ego's
        near = np.where(valid & angle_ok, pose_dist[k], np.inf).min(axis=1)  # (n,)
        start = near <= INIT_DISTANCE
        if not start.any():
            start = np.zeros(n, bool)
            start[int(np.argmin(near)) if np.isfinite(near).any() else 0] = True
        init_nodes[:n] = start
    return {
        "target": target.astype(np.float32),
        "agents": agents,
        "agents_mask": agents_mask,
        "nodes": nodes,
        "poses_mask": poses_mask,
        "nodes_mask": nodes_mask,
        "edges": edges,
        "edge_type": edge_type,
        "links": links,
        "init_nodes": init_nodes,
        "lane_ids": lane_ids,
    }


def node_sequence(
    points: np.ndarray, headings: np.ndarray, features: dict[str, np.ndarray], max_distance: float = 2.0
) -> list[int]:
    """The nodes a path visits, in order (consecutive repeats dropped): each point (T, 2) in the ego frame
    goes to the node whose poses are nearest (within ``max_distance`` m and INIT_ANGLE of the point's heading);
    points near no node are skipped."""
    nodes, mask = features["nodes"], features["poses_mask"]
    xy = nodes[..., :2]
    h = np.arctan2(nodes[..., 3], nodes[..., 2])
    d = np.linalg.norm(xy[None] - points[:, None, None], axis=-1)  # (T, N, P)
    ok = ~mask[None] & (np.abs(wrap_angle(h[None] - headings[:, None, None])) <= INIT_ANGLE)
    d = np.where(ok, d, np.inf).min(axis=2)  # (T, N)
    seq: list[int] = []
    for t in range(len(points)):
        j = int(np.argmin(d[t]))
        if np.isfinite(d[t, j]) and d[t, j] <= max_distance and (not seq or seq[-1] != j):
            seq.append(j)
    return seq


def traversal_targets(sequence: list[int], features: dict[str, np.ndarray]) -> np.ndarray:
    """The ground truth's edges (N, E + 1) as a 0/1 table: each visited node's edge to the next one, and the
    terminal edge (column E) of the last node; hops that are no edge of the graph are left out."""
    edges = features["edges"]
    out = np.zeros((edges.shape[0], edges.shape[1] + 1), np.float32)
    for u, v in zip(sequence[:-1], sequence[1:]):
        slot = np.flatnonzero(edges[u] == v)
        if len(slot):
            out[u, slot[0]] = 1.0
    if sequence:
        out[sequence[-1], -1] = 1.0
    return out
