"""Losses for fine-tuning the adapter: imitation, comfort, and their sum.

``PlanningLoss`` is what ``stplug.finetune`` uses by default: imitation
(smooth-L1 on the target candidate + cross-entropy on the scores) plus the
comfort hinge on that same candidate, each weighted 1.0 as in the paper.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor

from ..tap import Tap, TapError
from .comfort import (
    DEFAULT_DT,
    NUPLAN_LIMITS,
    ComfortLimits,
    Smoothing,
    comfort_excess,
    comfort_loss,
    filtered_kinematics,
    heading_from_channels,
    kinematics,
    unwrap,
    wrap_angle,
)
from .imitation import TargetSelector, average_displacement, imitation_loss, winner_takes_all

__all__ = [
    "ComfortLimits", "NUPLAN_LIMITS", "PlanningLoss", "TargetSelector", "average_displacement",
    "comfort_excess", "comfort_loss", "filtered_kinematics", "heading_from_channels", "imitation_loss", "kinematics",
    "unwrap", "winner_takes_all", "wrap_angle",
]


class PlanningLoss:
    """imitation_weight * imitation + comfort_weight * comfort, for ``finetune``.

    Called as loss(output, captured, batch) with ``captured`` the model's
    Captured (or any object with trajectory (b,K,T,C), score (b,K) and
    mode_padding (b,K), such as stplug.candidates.Candidates) and ``batch`` a mapping with
    "target" (b, T, C) and optionally "target_mask" (b, T). Channels are named
    by the tap's ``trajectory_channels``; the comfort term reads x, y and the
    heading ("heading"/"yaw" or "cos"+"sin") of the supervised candidate.
    prepend_origin adds the current pose (0, 0, heading 0) in front of the
    trajectory, for planners that plan in the ego frame. comfort_smoothing "nuplan"
    (default) filters the plan as nuPlan's comfort metric does before the hinge;
    "none" is the paper's raw finite differences (see stplug.losses.comfort).
    """

    def __init__(
        self,
        channels: tuple[str, ...] | str = ("x", "y"),
        selector: TargetSelector = winner_takes_all,
        imitation_weight: float = 1.0,
        comfort_weight: float = 1.0,
        dt: float = DEFAULT_DT,
        limits: ComfortLimits = NUPLAN_LIMITS,
        prepend_origin: bool = False,
        comfort_smoothing: Smoothing = "nuplan",
    ) -> None:
        self.channels = tuple(channels.split()) if isinstance(channels, str) else tuple(channels)
        if "x" not in self.channels or "y" not in self.channels:
            raise ValueError(f"PlanningLoss needs 'x' and 'y' among the channels, got {self.channels}")
        self.selector = selector
        self.imitation_weight = imitation_weight
        self.comfort_weight = comfort_weight
        self.dt = dt
        self.limits = limits
        self.prepend_origin = prepend_origin
        self.comfort_smoothing = comfort_smoothing

    @classmethod
    def for_tap(cls, tap: Tap, **kwargs: Any) -> "PlanningLoss":
        return cls(tap.channels, **kwargs)

    def target_index(self, captured: Any, batch: Mapping[str, Any]) -> torch.Tensor | None:
        """The candidate to supervise per row (b,), or None to use ``selector``. Backbones whose
        target depends on more than the trajectories (Pluto: the reference lines) override this."""
        return None

    def __call__(self, output: Any, captured: Any, batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
        if captured is None or captured.trajectory is None:
            raise TapError("PlanningLoss needs the tap's trajectory site (and score for the classification term)")
        if "target" not in batch:
            raise KeyError(f"PlanningLoss needs batch['target'] (b, T, C); the batch has keys {sorted(batch)}")
        trajectory = captured.trajectory
        target = batch["target"].to(trajectory.device, trajectory.dtype)
        mask = batch.get("target_mask")
        fixed = self.target_index(captured, batch)
        selector = self.selector if fixed is None else (lambda *_: fixed.to(trajectory.device))
        imitation, terms = imitation_loss(
            trajectory, captured.score, target, mask.to(trajectory.device) if mask is not None else None,
            captured.mode_padding, selector,
        )
        total = self.imitation_weight * imitation
        logs = {"imitation": float(imitation.detach()), "reg": float(terms["reg"].detach())}
        if "cls" in terms:
            logs["cls"] = float(terms["cls"].detach())
        if self.comfort_weight:
            rows = torch.arange(trajectory.shape[0], device=trajectory.device)
            chosen = trajectory[rows, terms["index"]]  # (b, T, C)
            xy = chosen[..., [self.channels.index("x"), self.channels.index("y")]]
            heading = heading_from_channels(chosen, self.channels)
            if self.prepend_origin:
                xy = torch.cat([xy.new_zeros(xy.shape[0], 1, 2), xy], dim=1)
                heading = torch.cat([heading.new_zeros(heading.shape[0], 1), heading], 1) if heading is not None else None
            comfort = comfort_loss(xy, heading, self.dt, self.limits, self.comfort_smoothing).mean()
            total = total + self.comfort_weight * comfort
            logs["comfort"] = float(comfort.detach())
        logs["loss"] = float(total.detach())
        return total, logs
