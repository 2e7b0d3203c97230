"""Training samples for the Pluto-like planner from stplug.sim expert logs, and target selection.

A sample is the planner's features at one log frame plus what the log knows about
the next 8 s (the ego's trajectory and the other agents' positions), and, for
history by replay, the features of the frames at the past slot offsets (PAST_OFFSET, 1 s
earlier, for the default interval; every slot of the adapter's window for shorter ones): in that
frame's own ego frame (``past_view="own"``, what a streaming pool holds) or
re-centred in the present sample's ego frame (``past_view="current"``: the
observation of 1 s ago seen from where the ego is now, as LHPF's code re-runs
its past views).

Perturbed samples (Pluto's and PlanTF's ego-state augmentation, against the drift of
closed loop): the ego's present pose is moved by a random offset in its own frame,
and the target leaves the moved pose and blends smoothly back into the logged
future within RECOVERY_STEPS, so the planner sees off-centre states with their
way back.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
import torch
from stplug.backbones.past_frames import PastOffsets, add_past, as_offsets, check_past_view
from torch import Tensor

from stplug.conventions import DT
from stplug.sim.geometry import to_frame, wrap_angle
from stplug.sim.observation import Observation
from stplug.sim.state import EgoStates, as_ego_states
from stplug.sim.world import Log

from .features import FeatureConfig, build_features, features_in_present_frame, future_target

SAMPLE_STRIDE = 5  # log frames between samples (0.5 s)
PAST_OFFSET = -10  # frames: the slot 1 s ago (the adapter's interval)
MAX_PROGRESS = 120.0  # m of progress the longitudinal modes cover together
TARGET_HORIZON_STEPS = 80
PERTURB_LONGITUDINAL = 0.5  # m, uniform +- along the ego's heading
PERTURB_LATERAL = 1.0  # m, uniform +- across it
PERTURB_HEADING = 0.1  # rad, uniform +-
RECOVERY_STEPS = 30  # 3 s at 10 Hz: the perturbed target is back on the logged future
PERTURB_STREAM = 4241  # random stream of the perturbations, apart from the scenario's others
MIN_STEP = 0.05  # m: shorter target steps keep the blended heading instead of the path's tangent


def _tensors(features: dict[str, np.ndarray]) -> dict[str, Tensor]:
    return {k: torch.as_tensor(v) for k, v in features.items()}


def agent_futures(
    log: Log, frame: int, index: np.ndarray, steps: int, origin: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The chosen agents' next ``steps`` positions in the ego frame (6,) ``origin`` (default: the log's ego at
    ``frame``): (A, T, 2), valid (A, T)."""
    frame_ego = log.ego[frame] if origin is None else origin
    future = log.agents[frame + 1 : frame + 1 + steps]  # (<=T, N)
    out = np.zeros((len(index), steps, 2), np.float32)
    valid = np.zeros((len(index), steps), bool)
    for row, i in enumerate(index):
        if i < 0:
            continue
        track = future[:, i]
        xy, _ = to_frame(track.xy, track.heading, frame_ego.xy.copy(), float(frame_ego.heading))
        out[row, : len(xy)] = xy
        valid[row, : len(xy)] = track.valid
    return out, valid


def perturb(
    obs: Observation, ego_future: EgoStates | np.ndarray, rng: np.random.Generator
) -> tuple[Observation, EgoStates]:
    """The observation with the ego's present pose moved at random, and a future (<= T,) that recovers.

    The offset (dx, dy, dheading) is drawn in the ego's frame; the future's positions carry
    (1 - w) of the offset, w a smoothstep from 0 to 1 over RECOVERY_STEPS, and its headings
    follow the blended path.
    """
    ego_future = as_ego_states(ego_future)
    now = obs.ego_now
    heading = now.heading
    dx, dy = rng.uniform(-PERTURB_LONGITUDINAL, PERTURB_LONGITUDINAL), rng.uniform(-PERTURB_LATERAL, PERTURB_LATERAL)
    dh = rng.uniform(-PERTURB_HEADING, PERTURB_HEADING)
    shift = np.array([dx * np.cos(heading) - dy * np.sin(heading), dx * np.sin(heading) + dy * np.cos(heading)])
    moved = now.replace(x=now.x + shift[0], y=now.y + shift[1], heading=wrap_angle(heading + dh))
    ego = EgoStates.concatenate([obs.ego[:-1], moved[None]])
    u = np.clip(np.arange(1, len(ego_future) + 1) / RECOVERY_STEPS, 0.0, 1.0)
    keep = 1.0 - u * u * (3 - 2 * u)  # (T,) share of the offset still carried
    xy = ego_future.xy + keep[:, None] * shift
    future_heading = wrap_angle(ego_future.heading + keep * dh)
    step = np.diff(np.concatenate([moved.xy[None], xy]), axis=0)
    moving = (np.linalg.norm(step, axis=1) > MIN_STEP) & (keep > 0)  # after the recovery: the log's own headings
    future_heading[moving] = np.arctan2(step[moving, 1], step[moving, 0])
    return replace(obs, ego=ego), ego_future.replace(x=xy[:, 0], y=xy[:, 1], heading=future_heading)


def _sample(log: Log, frame: int, obs: Observation, ego_future: np.ndarray, cfg: FeatureConfig) -> dict[str, object]:
    features = build_features(obs, cfg)
    sample: dict[str, object] = {"inputs": _tensors(features)}
    target = future_target(ego_future, obs, cfg)
    sample["target"] = torch.as_tensor(target["target"])
    sample["target_mask"] = torch.as_tensor(target["target_mask"])
    futures, valid = agent_futures(log, frame, features["agents_index"], cfg.future_steps, obs.ego_now)
    sample["agent_future"], sample["agent_future_mask"] = torch.as_tensor(futures), torch.as_tensor(valid)
    return sample


def _past_builder(cfg: FeatureConfig, present: Observation, past_view: str) -> Callable[[Observation], dict]:
    """Features of a past observation: in its own ego frame, or in ``present``'s (past_view "current")."""
    if past_view == "current":
        return lambda past: features_in_present_frame(past, cfg, present)
    return lambda past: build_features(past, cfg)


def sample_frames(log: Log, stride: int = SAMPLE_STRIDE) -> range:
    """The log frames that are samples: every ``stride``-th from the start to the end of the scenario."""
    end = log.start + int(round(log.scenario.duration / DT))
    return range(log.start, end + 1, stride)


def log_samples(
    log: Log,
    cfg: FeatureConfig = FeatureConfig(),
    stride: int = SAMPLE_STRIDE,
    past_offsets: PastOffsets = PAST_OFFSET,
    perturbed: int = 0,
    past_view: str = "own",
) -> list[dict[str, object]]:
    """Samples every ``stride`` frames of the scenario, each with ``perturbed`` perturbed copies (reproducible
    from the scenario's seed; see the module docstring), and the frames at ``past_offsets``
    (stplug.backbones.past_frames)."""
    check_past_view(past_view)
    if perturbed < 0:
        raise ValueError(f"perturbed copies per sample must be >= 0, got {perturbed}")
    offsets = as_offsets(past_offsets)
    samples = []
    rng = np.random.default_rng([log.scenario.seed, PERTURB_STREAM])
    for frame in sample_frames(log, stride):
        obs = log.observation(frame)
        future = log.ego[frame + 1 : frame + 1 + cfg.future_steps]
        variants = [(obs, future)] + [perturb(obs, future, rng) for _ in range(perturbed)]
        for view, view_future in variants:
            sample = _sample(log, frame, view, view_future, cfg)
            add_past(sample, log, frame, offsets, _past_builder(cfg, view, past_view), view.ego_now)
            samples.append(sample)
    return samples


def select_targets(
    refs: Tensor, refs_mask: Tensor, target: Tensor, target_mask: Tensor, modes: int
) -> tuple[Tensor, Tensor]:
    """Pluto's target: the reference line closest to the ground truth's last valid 1 s step, and the
    progress bin of the ground truth along it. refs (b, R, Q, 3), target (b, T, C) -> r* (b,), m* (b,)."""
    valid_steps = target_mask.sum(-1)
    k = (torch.clamp(valid_steps // 10, 1, TARGET_HORIZON_STEPS // 10) * 10 - 1).long()  # index of the last full second
    point = target[torch.arange(len(k), device=k.device), k, :2]  # (b, 2)
    d = torch.linalg.vector_norm(refs[..., :2] - point[:, None, None], dim=-1)  # (b, R, Q)
    nearest, q = d.min(dim=-1)  # (b, R)
    nearest = nearest.masked_fill(refs_mask, float("inf"))
    r = nearest.argmin(dim=-1)
    s = q[torch.arange(len(r), device=r.device), r].to(target.dtype)  # metres along the line (1 m spacing)
    bin_size = MAX_PROGRESS / modes
    m = torch.clamp((s / bin_size).floor().long(), 0, modes - 1)
    return r, m


def collate_logs(
    logs: Sequence[Log],
    cfg: FeatureConfig = FeatureConfig(),
    stride: int = SAMPLE_STRIDE,
    past_offsets: PastOffsets = PAST_OFFSET,
    perturbed: int = 0,
    past_view: str = "own",
) -> list[dict[str, object]]:
    out: list[dict[str, object]] = []
    for log in logs:
        out += log_samples(log, cfg, stride, past_offsets, perturbed, past_view)
    return out
