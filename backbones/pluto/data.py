"""Training samples for the Pluto-like planner from stplug.sim expert logs, and target selection.

A sample is the planner's features at one log frame plus what the log knows about
the next 8 s (the ego's trajectory and the other agents' positions), and, for
history by replay, the features of the frame PAST_OFFSET steps earlier.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from stplug.sim.geometry import to_frame
from stplug.sim.world import Log

from .features import FeatureConfig, build_features, future_target

SAMPLE_STRIDE = 5  # log frames between samples (0.5 s)
PAST_OFFSET = -10  # frames: the slot 1 s ago (the adapter's interval)
MAX_PROGRESS = 120.0  # m of progress the longitudinal modes cover together
TARGET_HORIZON_STEPS = 80


def _tensors(features: dict[str, np.ndarray]) -> dict[str, Tensor]:
    return {k: torch.as_tensor(v) for k, v in features.items()}


def agent_futures(log: Log, frame: int, index: np.ndarray, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The chosen agents' next ``steps`` positions in the ego frame at ``frame``: (A, T, 2), valid (A, T)."""
    x, y, heading = log.ego[frame, :3]
    future = log.agents[frame + 1 : frame + 1 + steps]  # (<=T, N, 5)
    out = np.zeros((len(index), steps, 2), np.float32)
    valid = np.zeros((len(index), steps), bool)
    for row, i in enumerate(index):
        if i < 0:
            continue
        xy, _ = to_frame(future[:, i, :2], future[:, i, 2], np.array([x, y]), float(heading))
        out[row, : len(xy)] = xy
        valid[row, : len(xy)] = future[:, i, 4] > 0.5
    return out, valid


def log_samples(log: Log, cfg: FeatureConfig = FeatureConfig(), stride: int = SAMPLE_STRIDE,
                past_offset: int | None = PAST_OFFSET) -> list[dict[str, object]]:
    """Samples every ``stride`` frames of the scenario (see the module docstring)."""
    samples = []
    end = log.start + int(round(log.scenario.duration * 10))
    for frame in range(log.start, end + 1, stride):
        obs = log.observation(frame)
        features = build_features(obs, cfg)
        sample: dict[str, object] = {"inputs": _tensors(features)}
        target = future_target(log.ego[frame + 1 : frame + 1 + cfg.future_steps], obs, cfg)
        sample["target"] = torch.as_tensor(target["target"])
        sample["target_mask"] = torch.as_tensor(target["target_mask"])
        futures, valid = agent_futures(log, frame, features["agents_index"], cfg.future_steps)
        sample["agent_future"], sample["agent_future_mask"] = torch.as_tensor(futures), torch.as_tensor(valid)
        if past_offset is not None:
            past_frame = frame + past_offset
            have = past_frame >= log.start  # an observation needs its full 2 s of history
            past_obs = log.observation(max(past_frame, log.start))
            sample["past"] = {past_offset: _tensors(build_features(past_obs, cfg))}
            sample["past_valid"] = {past_offset: torch.tensor(bool(have))}
        samples.append(sample)
    return samples


def select_targets(refs: Tensor, refs_mask: Tensor, target: Tensor, target_mask: Tensor, modes: int) -> tuple[Tensor, Tensor]:
    """Pluto's target: the reference line closest to the ground truth's last valid 1 s step, and the
    progress bin of the ground truth along it. refs (b, R, Q, 3), target (b, T, C) -> r* (b,), m* (b,)."""
    valid_steps = target_mask.sum(-1)
    k = (torch.clamp(valid_steps // 10, 1, TARGET_HORIZON_STEPS // 10) * 10 - 1).long()  # index of the last full second
    point = target[torch.arange(len(k)), k, :2]  # (b, 2)
    d = torch.linalg.vector_norm(refs[..., :2] - point[:, None, None], dim=-1)  # (b, R, Q)
    nearest, q = d.min(dim=-1)  # (b, R)
    nearest = nearest.masked_fill(refs_mask, float("inf"))
    r = nearest.argmin(dim=-1)
    s = q[torch.arange(len(r)), r].to(target.dtype)  # metres along the line (1 m spacing)
    bin_size = MAX_PROGRESS / modes
    m = torch.clamp((s / bin_size).floor().long(), 0, modes - 1)
    return r, m


def collate_logs(logs: Sequence[Log], cfg: FeatureConfig = FeatureConfig(), stride: int = SAMPLE_STRIDE,
                 past_offset: int | None = PAST_OFFSET) -> list[dict[str, object]]:
    out: list[dict[str, object]] = []
    for log in logs:
        out += log_samples(log, cfg, stride, past_offset)
    return out
