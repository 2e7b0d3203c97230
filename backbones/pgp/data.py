"""Training samples for the PGP-like planner from stplug.sim expert logs (the ego is the target agent).

A sample is the features at one log frame, the ego's next 6 s at 0.5 s in the ego frame (the
target, with a mask where the log ends) and the ground-truth traversal: the lane-graph edges the
ego's logged future drives along (features.node_sequence / traversal_targets). For history by
replay it also holds the features of the frames at the past slot offsets
(stplug.backbones.past_frames).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from stplug.backbones.past_frames import PastOffsets, add_past, as_offsets
from torch import Tensor

from stplug.conventions import DT
from stplug.sim.geometry import to_frame
from stplug.sim.observation import Observation
from stplug.sim.state import as_ego_states
from stplug.sim.world import Log

from .features import FeatureConfig, build_features, node_sequence, traversal_targets

SAMPLE_STRIDE = 5  # log frames between samples (0.5 s)
FUTURE_STRIDE = 5  # world steps between target points (0.5 s)
FUTURE_STEPS = 12  # target points: 6 s
TRAVERSAL_MATCH = 2.5  # m: a future point belongs to a node whose poses are this near


def _tensors(features: dict[str, np.ndarray]) -> dict[str, Tensor]:
    return {k: torch.as_tensor(v) for k, v in features.items()}


def future_target(future: np.ndarray, obs: Observation, features: dict[str, np.ndarray]) -> dict[str, Tensor]:
    """From the ego's logged future (<= 60, 6) world-frame states after ``obs``: the target (12, 2) at 0.5 s,
    its mask (12,) and the ground-truth traversal's edges (N, E + 1)."""
    now = obs.ego_now
    n = len(future)
    xy = np.zeros((n, 2))
    heading = np.zeros(n)
    if n:
        states = as_ego_states(future)
        xy, heading = to_frame(states.xy, states.heading, now.xy.copy(), float(now.heading))
    picks = np.arange(FUTURE_STRIDE - 1, FUTURE_STEPS * FUTURE_STRIDE, FUTURE_STRIDE)
    target = np.zeros((FUTURE_STEPS, 2), np.float32)
    mask = picks < n
    target[mask] = xy[picks[mask]]
    sequence = node_sequence(
        np.concatenate([[[0.0, 0.0]], xy]), np.concatenate([[0.0], heading]), features, TRAVERSAL_MATCH
    )
    return {
        "target": torch.as_tensor(target),
        "target_mask": torch.as_tensor(mask),
        "traversal": torch.as_tensor(traversal_targets(sequence, features)),
    }


def log_samples(
    log: Log, cfg: FeatureConfig = FeatureConfig(), stride: int = SAMPLE_STRIDE, past_offsets: PastOffsets = None
) -> list[dict[str, object]]:
    """Samples every ``stride`` frames of the scenario (the last one at its end)."""
    samples: list[dict[str, object]] = []
    end = log.start + int(round(log.scenario.duration / DT))
    for frame in range(log.start, end + 1, stride):
        samples.append(
            frame_sample(
                log, frame, np.asarray(log.ego[frame + 1 : frame + 1 + FUTURE_STEPS * FUTURE_STRIDE]), cfg, past_offsets
            )
        )
    return samples


def frame_sample(
    log: Log, frame: int, future: np.ndarray, cfg: FeatureConfig, past_offsets: PastOffsets
) -> dict[str, object]:
    """One sample at ``frame`` of ``log`` with the ego's ``future`` (T, 6) world-frame states."""
    obs = log.observation(frame)
    features = build_features(obs, cfg)
    sample: dict[str, object] = {"inputs": _tensors(features), **future_target(future, obs, features)}
    add_past(sample, log, frame, as_offsets(past_offsets), lambda past: build_features(past, cfg))
    return sample


def collate_logs(
    logs: Sequence[Log],
    cfg: FeatureConfig = FeatureConfig(),
    stride: int = SAMPLE_STRIDE,
    past_offsets: PastOffsets = None,
) -> list[dict[str, object]]:
    out: list[dict[str, object]] = []
    for log in logs:
        out += log_samples(log, cfg, stride, past_offsets)
    return out
