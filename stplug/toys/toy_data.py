"""Inputs and fine-tuning examples for the toy planners.

Scenes are random but structured: the ego state (x, y, v, yaw rate) decides
the "expert" trajectory, a unicycle rollout at DT, so a planner can learn it.
A stream is a sequence of scenes whose ego state drifts slowly, like
consecutive planning steps of one episode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..conventions import DT
from ..tap import Tap
from .planners import (
    AGENT_CHANNELS,
    EGO_CHANNELS,
    TINY,
    PlanTFShaped,
    PlutoShaped,
    SingleEmbedding,
    ToySize,
    UpstreamPlutoShaped,
)

MAX_SPEED = 15.0  # m/s
MAX_YAW_RATE = 0.3  # rad/s
STEP_DRIFT = 0.05  # relative change of the ego state per planning step
REF_BEND = 0.05  # rad, spread of the reference lines' headings


def expert_trajectory(ego: Tensor, steps: int, channels: str) -> Tensor:
    """Unicycle rollout from ego (b, 4) = (x, y, v, yaw rate): (b, T, C) in the named channels."""
    v, omega = ego[:, 2:3], ego[:, 3:4]
    t = torch.arange(1, steps + 1, dtype=ego.dtype, device=ego.device) * DT
    heading = omega * t  # (b, T)
    x = torch.cumsum(v * torch.cos(heading) * DT, dim=1)
    y = torch.cumsum(v * torch.sin(heading) * DT, dim=1)
    columns = {
        "x": x,
        "y": y,
        "cos": torch.cos(heading),
        "sin": torch.sin(heading),
        "heading": heading,
        "vx": v * torch.cos(heading),
        "vy": v * torch.sin(heading),
    }
    return torch.stack([columns[c] for c in channels.split()], dim=-1)


def random_ego(b: int, generator: torch.Generator) -> Tensor:
    u = torch.rand(b, 2, generator=generator)
    return torch.cat([torch.zeros(b, 2), u[:, :1] * MAX_SPEED, (u[:, 1:] * 2 - 1) * MAX_YAW_RATE], dim=1)


def scene_inputs(size: ToySize, ego: Tensor, generator: torch.Generator) -> dict[str, Tensor]:
    """Pluto-style inputs around the given ego states (b, 4)."""
    b = ego.shape[0]
    g = generator
    agents = torch.randn(b, size.agents, size.history, AGENT_CHANNELS, generator=g)
    n_agents = torch.randint(1, size.agents + 1, (b, 1), generator=g)
    lanes = torch.cumsum(torch.randn(b, size.polylines, size.points, 2, generator=g), dim=2)
    n_lanes = torch.randint(1, size.polylines + 1, (b, 1), generator=g)
    offsets = torch.linspace(-3.5, 3.5, size.refs).view(1, size.refs, 1)
    along = torch.linspace(0, 30, size.points).view(1, 1, size.points)
    curve = ego[:, 3].view(b, 1, 1) * along**2 * 0.1
    curve = curve + torch.randn(b, size.refs, 1, generator=g) * along * REF_BEND
    refs = torch.stack([along.expand(b, size.refs, -1), offsets + curve], dim=-1)
    return {
        "ego": ego.clone(),
        "agents": agents,
        "agents_mask": torch.arange(size.agents).view(1, -1) >= n_agents,
        "map": lanes,
        "map_mask": torch.arange(size.polylines).view(1, -1) >= n_lanes,
        "refs": refs,
    }


def with_reference_lines(inputs: dict[str, Tensor], size: ToySize, generator: torch.Generator) -> dict[str, Any]:
    """Upstream-Pluto inputs: reference lines with padding and stable ids."""
    b = inputs["ego"].shape[0]
    n_refs = torch.randint(1, size.refs + 1, (b, 1), generator=generator)
    padding = torch.arange(size.refs).view(1, -1) >= n_refs
    ids = torch.arange(size.refs).view(1, -1).expand(b, -1).clone()
    out: dict[str, Any] = dict(inputs)
    out["reference_line"] = {"points": inputs["refs"], "padding": padding, "ids": ids}
    return out


@dataclass(frozen=True)
class Toy:
    """A toy planner kind: how to build it, its tap, and how to make its inputs."""

    name: str
    build: Callable[[ToySize], nn.Module]
    tap: Callable[[ToySize], Tap]
    channels: str
    make_inputs: Callable[[ToySize, Tensor, torch.Generator], Any]

    def inputs(self, size: ToySize, b: int, seed: int) -> Any:
        g = torch.Generator().manual_seed(seed)
        return self.make_inputs(size, random_ego(b, g), g)

    def target(self, size: ToySize, inputs: Any) -> Tensor:
        ego = inputs[:, :EGO_CHANNELS] if isinstance(inputs, Tensor) else inputs["ego"]
        return expert_trajectory(ego, size.steps, self.channels)


def _flat_inputs(size: ToySize, ego: Tensor, generator: torch.Generator) -> Tensor:
    noise = torch.randn(ego.shape[0], size.features - EGO_CHANNELS, generator=generator)
    return torch.cat([ego, noise], dim=1)


TOYS: dict[str, Toy] = {
    "pluto": Toy("pluto", PlutoShaped, lambda s: PlutoShaped.TAP, PlutoShaped.CHANNELS, scene_inputs),
    "upstream_pluto": Toy(
        "upstream_pluto",
        UpstreamPlutoShaped,
        UpstreamPlutoShaped.tap,
        UpstreamPlutoShaped.CHANNELS,
        lambda s, e, g: with_reference_lines(scene_inputs(s, e, g), s, g),
    ),
    "plantf": Toy("plantf", PlanTFShaped, lambda s: PlanTFShaped.TAP, PlanTFShaped.CHANNELS, scene_inputs),
    "single": Toy("single", SingleEmbedding, lambda s: SingleEmbedding.TAP, SingleEmbedding.CHANNELS, _flat_inputs),
}


def drift(ego: Tensor, generator: torch.Generator) -> Tensor:
    """The ego state one planning step later: a small random change of speed and yaw rate."""
    change = 1 + STEP_DRIFT * torch.randn(ego.shape[0], 2, generator=generator)
    return torch.cat([ego[:, :2], ego[:, 2:] * change], dim=1)


def stream_inputs(toy: Toy, size: ToySize, b: int, steps: int, seed: int) -> list[Any]:
    """``steps`` consecutive inputs for ``b`` streams (rows) of slowly drifting scenes."""
    g = torch.Generator().manual_seed(seed)
    ego = random_ego(b, g)
    frames = []
    for _ in range(steps):
        frames.append(toy.make_inputs(size, ego, g))
        ego = drift(ego, g)
    return frames


def unbatch(value: Any, i: int) -> Any:
    """Row ``i`` of a batched structure (tensors inside dicts)."""
    if isinstance(value, Tensor):
        return value[i]
    if isinstance(value, dict):
        return {k: unbatch(v, i) for k, v in value.items()}
    raise TypeError(f"cannot unbatch a {type(value).__name__}")


def examples(toy: Toy, size: ToySize, n: int, seed: int, past_offset: int | None = -10) -> list[dict[str, Any]]:
    """``n`` fine-tuning examples: inputs, expert target and (optionally) one past frame.

    The past frame is the scene ``-past_offset`` planning steps earlier.
    """
    g = torch.Generator().manual_seed(seed)
    ego_past = random_ego(n, g)
    ego = ego_past
    for _ in range(-past_offset if past_offset is not None else 0):
        ego = drift(ego, g)
    inputs = toy.make_inputs(size, ego, g)
    target = toy.target(size, inputs)
    past = toy.make_inputs(size, ego_past, g) if past_offset is not None else None
    out = []
    for i in range(n):
        example: dict[str, Any] = {"inputs": unbatch(inputs, i), "target": target[i]}
        if past is not None:
            example["past"] = {past_offset: unbatch(past, i)}
        out.append(example)
    return out


__all__ = ["DT", "TINY", "TOYS", "Toy", "examples", "expert_trajectory", "stream_inputs", "unbatch"]
