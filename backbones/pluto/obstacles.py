"""The other road users of a Pluto-like batch along the plan's steps, for the clearance term.

``batch_obstacles(batch)`` gives them as the four tensors of stplug.losses.Obstacles (xy, heading, size,
valid: what PlutoLoss.obstacles wraps). It reads what a fine-tuning sample already carries (stplug.backbones.pluto.data):
the chosen agents' logged futures, "agent_future" (b, A, T, 2) with "agent_future_mask" (b, A, T), their
present boxes from the features' "agents" (b, A, H+1, 9: x, y, cos, sin, vx, vy, length, width, valid),
and the static objects of "static" (b, S, 5: x, y, heading, length, width), which stand where they are over
every step. An agent's heading along its future is its direction of travel from one step to the next, and
its present heading while it moves less than MOVING_STEP a step (standing, or the first step of a start).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

MOVING_STEP = 0.05  # m per 0.1 s step (0.5 m/s): shorter steps keep the agent's present heading
AGENT_X, AGENT_Y, AGENT_COS, AGENT_SIN, AGENT_LENGTH, AGENT_WIDTH = 0, 1, 2, 3, 6, 7  # channels of "agents"
STATIC_XY, STATIC_HEADING, STATIC_SIZE = slice(0, 2), 2, slice(3, 5)  # channels of "static"


def _required(mapping: Mapping[str, Any], key: str, where: str) -> Tensor:
    if key not in mapping:
        raise KeyError(
            f"the clearance term needs {where}[{key!r}] (stplug.backbones.pluto.data's samples); "
            f"{where} has keys {sorted(mapping)}"
        )
    return torch.as_tensor(mapping[key])


def future_headings(present_xy: Tensor, present_heading: Tensor, future_xy: Tensor) -> Tensor:
    """Headings (b, A, T) along futures (b, A, T, 2) from present positions (b, A, 2) and headings (b, A)."""
    previous = torch.cat([present_xy[:, :, None], future_xy[:, :, :-1]], 2)
    step = future_xy - previous
    moving = step.norm(dim=-1) > MOVING_STEP
    travel = torch.atan2(step[..., 1], step[..., 0])
    return torch.where(moving, travel, present_heading[:, :, None].expand_as(travel))


def batch_obstacles(batch: Mapping[str, Any]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The batch's agents (along their logged futures) and static objects, N = A + S of them: xy (b, N, T, 2),
    heading (b, N, T), size (b, N, 2) and valid (b, N, T)."""
    inputs = batch.get("inputs")
    if not isinstance(inputs, Mapping):
        raise KeyError(
            f"the clearance term needs the batch's 'inputs' (the planner's features); the batch has keys "
            f"{sorted(batch)}"
        )
    agents, padding = _required(inputs, "agents", "inputs"), _required(inputs, "agents_mask", "inputs").bool()
    future, known = _required(batch, "agent_future", "batch"), _required(batch, "agent_future_mask", "batch").bool()
    static, static_padding = _required(inputs, "static", "inputs"), _required(inputs, "static_mask", "inputs").bool()
    b, a, t, _ = future.shape
    if agents.shape[:2] != (b, a) or known.shape != (b, a, t) or padding.shape != (b, a):
        raise ValueError(
            f"the clearance term: agents {tuple(agents.shape)}, agents_mask {tuple(padding.shape)} and "
            f"agent_future_mask {tuple(known.shape)} do not match agent_future {tuple(future.shape)}"
        )
    now = agents[:, :, -1]  # (b, A, 9)
    heading_now = torch.atan2(now[..., AGENT_SIN], now[..., AGENT_COS])
    future = future.to(now.dtype)
    agent_heading = future_headings(now[..., [AGENT_X, AGENT_Y]], heading_now, future)
    agent_size = now[..., [AGENT_LENGTH, AGENT_WIDTH]]
    agent_valid = known & ~padding[..., None]
    s = static.shape[1]
    static_xy = static[..., STATIC_XY].to(now.dtype)[:, :, None].expand(b, s, t, 2)
    static_heading = static[..., STATIC_HEADING].to(now.dtype)[:, :, None].expand(b, s, t)
    static_valid = (~static_padding)[..., None].expand(b, s, t)
    return (
        torch.cat([future, static_xy], 1),
        torch.cat([agent_heading, static_heading], 1),
        torch.cat([agent_size, static[..., STATIC_SIZE].to(now.dtype)], 1),
        torch.cat([agent_valid, static_valid], 1),
    )


__all__ = ["MOVING_STEP", "batch_obstacles", "future_headings"]
