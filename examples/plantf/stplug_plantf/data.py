"""Training examples for the PlanTF-like planner from stplug.sim expert logs.

An example is the planner's features at one log frame plus what the log knows of the next 8 s: the ego's
trajectory (the target) and the chosen agents' positions (for phase 1's prediction loss); for history by
replay also the features of the frames at the past slot offsets (stplug.backbones.past_frames.add_past), in
their own ego frame (``past_view="own"``) or re-centred in the present's (``"current"``).

Perturbed copies (PlanTF's ego-state augmentation, against the drift of closed loop): the ego's present pose is
moved by a random offset in its own frame, and the target leaves the moved pose and blends back into the logged
future within RECOVERY_STEPS (a smoothstep), so the planner sees off-centre states with their way back.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import torch
from stplug.backbones.past_frames import add_past, as_offsets, check_past_view

from stplug.conventions import DT
from stplug.sim.geometry import points_to_frame, wrap_angle
from stplug.sim.observation import Observation
from stplug.sim.state import EgoStates
from stplug.sim.world import Log

from .features import FeatureConfig, build_features, features_in_present_frame, future_target

SAMPLE_STRIDE = 5  # log frames between examples (0.5 s)
PERTURB_LONGITUDINAL = 0.5  # m, uniform +- along the ego's heading
PERTURB_LATERAL = 1.0  # m, uniform +- across it
PERTURB_HEADING = 0.1  # rad, uniform +-
RECOVERY_STEPS = 30  # 3 s at 10 Hz: the perturbed target is back on the logged future
PERTURB_STREAM = 7321  # the perturbations' random stream, apart from the scenario's others
MIN_STEP = 0.05  # m: shorter target steps keep the blended heading instead of the path's tangent


def perturbed(obs: Observation, future: EgoStates, rng: np.random.Generator) -> tuple[Observation, EgoStates]:
    """``obs`` with the ego's present pose moved at random, and its future (<= T,) blended back onto the log's."""
    now = obs.ego_now
    heading = float(now.heading)
    dx = rng.uniform(-PERTURB_LONGITUDINAL, PERTURB_LONGITUDINAL)
    dy = rng.uniform(-PERTURB_LATERAL, PERTURB_LATERAL)
    dh = rng.uniform(-PERTURB_HEADING, PERTURB_HEADING)
    shift = np.array([dx * np.cos(heading) - dy * np.sin(heading), dx * np.sin(heading) + dy * np.cos(heading)])
    moved = now.replace(x=now.x + shift[0], y=now.y + shift[1], heading=wrap_angle(heading + dh))
    u = np.clip(np.arange(1, len(future) + 1) / RECOVERY_STEPS, 0.0, 1.0)
    carried = 1.0 - u * u * (3 - 2 * u)  # (T,) the share of the offset the future still carries
    xy = future.xy + carried[:, None] * shift
    future_heading = wrap_angle(future.heading + carried * dh)
    step = np.diff(np.concatenate([moved.xy[None], xy]), axis=0)
    along = (np.linalg.norm(step, axis=1) > MIN_STEP) & (carried > 0)  # once recovered: the log's own headings
    future_heading[along] = np.arctan2(step[along, 1], step[along, 0])
    ego = EgoStates.concatenate([obs.ego[:-1], moved[None]])
    return replace(obs, ego=ego), future.replace(x=xy[:, 0], y=xy[:, 1], heading=future_heading)


def agent_futures(
    log: Log, frame: int, index: np.ndarray, cfg: FeatureConfig, ego: EgoStates
) -> tuple[np.ndarray, np.ndarray]:
    """The chosen agents' (index (A,), -1 padding) next cfg.future_steps positions after ``frame`` in the frame of
    the ego state ``ego``: (A, T, 2) and their validity (A, T)."""
    future = log.agents[frame + 1 : frame + 1 + cfg.future_steps]  # (<= T, N)
    out = np.zeros((len(index), cfg.future_steps, 2), np.float32)
    valid = np.zeros((len(index), cfg.future_steps), bool)
    rows = np.flatnonzero(index >= 0)
    if len(rows) and len(future):
        track = future[:, index[rows]]  # (<= T, n)
        xy = points_to_frame(track.xy.reshape(-1, 2), ego.xy.copy(), float(ego.heading)).reshape(*track.xy.shape)
        out[rows, : len(future)] = xy.transpose(1, 0, 2)
        valid[rows, : len(future)] = track.valid.T
    return out, valid


def log_examples(
    log: Log, cfg: FeatureConfig, past_offsets: Sequence[int] = (), past_view: str = "own", copies: int = 0
) -> list[dict[str, Any]]:
    """Examples every SAMPLE_STRIDE frames from the scenario's start to its end, each with ``copies`` perturbed
    copies (reproducible from the scenario's seed)."""
    examples = []
    rng = np.random.default_rng([log.scenario.seed, PERTURB_STREAM])
    end = log.start + int(round(log.scenario.duration / DT))
    for frame in range(log.start, end + 1, SAMPLE_STRIDE):
        logged = log.observation(frame)
        future = log.ego[frame + 1 : frame + 1 + cfg.future_steps]
        views = [(logged, future)] + [perturbed(logged, future, rng) for _ in range(copies)]
        examples += [example(log, frame, obs, view_future, cfg, past_offsets, past_view) for obs, view_future in views]
    return examples


def example(
    log: Log,
    frame: int,
    obs: Observation,
    future: EgoStates,
    cfg: FeatureConfig,
    past_offsets: Sequence[int],
    past_view: str,
) -> dict[str, Any]:
    """One example: the features of ``obs`` (the log's at ``frame``, or a perturbed copy) and its targets, and the
    features of the frames at ``past_offsets`` (seen from the present pose of ``obs`` with past_view "current")."""
    features = build_features(obs, cfg)
    target = future_target(future, obs, cfg)
    futures, valid = agent_futures(log, frame, features["agents_index"], cfg, obs.ego_now)
    out: dict[str, Any] = {
        "inputs": {k: torch.as_tensor(v) for k, v in features.items()},
        "target": torch.as_tensor(target["target"]),
        "target_mask": torch.as_tensor(target["target_mask"]),
        "agent_future": torch.as_tensor(futures),
        "agent_future_mask": torch.as_tensor(valid),
    }
    if past_view == "current":
        add_past(out, log, frame, past_offsets, lambda past: features_in_present_frame(past, cfg, obs), obs.ego_now)
    else:
        add_past(out, log, frame, past_offsets, lambda past: build_features(past, cfg), obs.ego_now)
    return out


def examples_of_logs(
    logs: Sequence[Log],
    past_offsets: Sequence[int] = (),
    perturbed: int = 0,
    past_view: str = "own",
    cfg: FeatureConfig = FeatureConfig(),
) -> list[dict[str, Any]]:
    """The Backbone record's ``samples``: every log's examples, each with ``perturbed`` perturbed copies."""
    if perturbed < 0:
        raise ValueError(f"perturbed copies per example must be >= 0, got {perturbed}")
    check_past_view(past_view)
    offsets = as_offsets(past_offsets)
    return [example for log in logs for example in log_examples(log, cfg, offsets, past_view, perturbed)]
