"""Losses for fine-tuning the adapter: imitation, comfort, and the terms on the supervised plan.

``PlanningLoss`` is what ``stplug.finetune`` uses when no ``loss_fn`` is given: imitation
(smooth-L1 on the target candidate + cross-entropy on the scores) plus the comfort hinge on
that same candidate, each weighted 1.0, the paper's two terms. The recipes of ``stplug.recipes``
build their own loss from a recipe's settings (``stplug finetune --list-settings``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

import torch
from torch import Tensor

from ..tap import Tap, TapError
from .clearance import CLEARANCE_MARGIN, Obstacles, clearance_loss, ego_gaps
from .comfort import (
    DEFAULT_DT,
    NUPLAN_LIMITS,
    ComfortLimits,
    Smoothing,
    comfort_excess,
    comfort_loss,
    excess_series,
    filtered_kinematics,
    heading_from_channels,
    kinematics,
    relative_comfort_loss,
    unwrap,
    wrap_angle,
)
from .imitation import TargetSelector, average_displacement, imitation_loss, winner_takes_all
from .speed import speed_profile_loss, step_speeds

__all__ = [
    "CLEARANCE_MARGIN",
    "ComfortLimits",
    "NUPLAN_LIMITS",
    "Obstacles",
    "PlanningLoss",
    "TargetSelector",
    "average_displacement",
    "clearance_loss",
    "comfort_excess",
    "comfort_loss",
    "ego_gaps",
    "excess_series",
    "filtered_kinematics",
    "heading_from_channels",
    "imitation_loss",
    "kinematics",
    "relative_comfort_loss",
    "speed_profile_loss",
    "step_speeds",
    "unwrap",
    "winner_takes_all",
    "wrap_angle",
]
ComfortMode = Literal["hinge", "relative"]
COMFORT_MODES = ("hinge", "relative")


class PlanningLoss:
    """imitation_weight * imitation + comfort_weight * comfort (+ speed_weight * speed-profile
    + clearance_weight * clearance), for ``finetune``.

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
    comfort "hinge" (default) penalises any excess over nuPlan's limits; "relative" is the
    term of LHPF's code: smooth-L1 between the plan's and the ground truth's squared excess,
    so only discomfort the expert does not show costs (relative_comfort_loss).
    comfort_heading False derives headings from the positions instead of the heading channels.
    speed_weight > 0 adds the speed-profile term on the same candidate: smooth-L1 between its step speeds
    and the ground truth's, the step from the present pose included with prepend_origin
    (stplug.losses.speed: what ties a plan's start to the ego's present speed).
    clearance_weight > 0 adds the clearance term on the same candidate: how much closer (m) than the ground truth
    its ego box comes to the other road users within CLEARANCE_MARGIN, over the target's valid steps
    (stplug.losses.clearance), the road users read by ``obstacles(batch)`` (by default batch["obstacles"], an
    Obstacles; backbones whose samples carry them in their own layout override it).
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
        comfort: ComfortMode = "hinge",
        comfort_heading: bool = True,
        speed_weight: float = 0.0,
        clearance_weight: float = 0.0,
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
        if comfort not in COMFORT_MODES:
            raise ValueError(f"comfort must be one of {COMFORT_MODES}, got {comfort!r}")
        if comfort_smoothing not in ("nuplan", "none"):
            raise ValueError(f"comfort_smoothing must be 'nuplan' or 'none', got {comfort_smoothing!r}")
        self.comfort = comfort
        self.comfort_heading = comfort_heading
        extra = {"speed_weight": speed_weight, "clearance_weight": clearance_weight}
        for name, weight in extra.items():  # the terms on the supervised candidate beside imitation and comfort
            if not weight >= 0:
                raise ValueError(f"{name} must be a number >= 0, got {weight!r}")
        self.speed_weight = speed_weight
        self.clearance_weight = clearance_weight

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
        if mask is not None:  # masked steps never reach the loss, whatever they hold (NaN included)
            mask = torch.as_tensor(mask, device=target.device).bool()
            if mask.shape == target.shape[:-1]:
                target = target.masked_fill(~mask[..., None], 0.0)
                batch = {**batch, "target": target}
        fixed = self.target_index(captured, batch)
        steps = (
            mask if mask is not None and mask.shape == target.shape[:-1] else None
        )  # the target's valid steps (b, T)
        selector = self.selector if fixed is None else (lambda *_: fixed.to(trajectory.device))
        imitation, terms = imitation_loss(
            trajectory,
            captured.score,
            target,
            mask.to(trajectory.device) if mask is not None else None,
            captured.mode_padding,
            selector,
        )
        total = self.imitation_weight * imitation
        logs = {"imitation": float(imitation.detach()), "reg": float(terms["reg"].detach())}
        if "cls" in terms:
            logs["cls"] = float(terms["cls"].detach())
        if self.comfort_weight or self.speed_weight or self.clearance_weight:
            rows = torch.arange(trajectory.shape[0], device=trajectory.device)
            chosen = trajectory[rows, terms["index"]]  # the supervised candidate (b, T, C)
        if self.comfort_weight or self.speed_weight:
            xy, heading = self._poses(chosen)  # (b, T', 2)
            target_xy, target_heading = self._poses(target)
            valid = self._pose_mask(mask, trajectory.device)
        if self.comfort_weight:
            if self.comfort == "relative":
                comfort = relative_comfort_loss(
                    xy, target_xy, heading, target_heading, valid, self.dt, self.limits, self.comfort_smoothing
                ).mean()
            else:
                comfort = comfort_loss(xy, heading, self.dt, self.limits, self.comfort_smoothing).mean()
            total = total + self.comfort_weight * comfort
            logs["comfort"] = float(comfort.detach())
        if self.speed_weight:
            speed = speed_profile_loss(xy, target_xy, valid, self.dt).mean()
            total = total + self.speed_weight * speed
            logs["speed"] = float(speed.detach())
        if self.clearance_weight:
            clearance = clearance_loss(
                *self._heading_poses(chosen), *self._heading_poses(target), self.obstacles(batch), steps
            ).mean()
            total = total + self.clearance_weight * clearance
            logs["clearance"] = float(clearance.detach())
        logs["loss"] = float(total.detach())
        return total, logs

    def obstacles(self, batch: Mapping[str, Any]) -> Obstacles:
        """The other road users along the plan's steps for the clearance term: batch["obstacles"] (an Obstacles,
        b, N, T). Backbones whose samples carry them in their own layout override this."""
        found = batch.get("obstacles")
        if not isinstance(found, Obstacles):
            raise KeyError(
                "PlanningLoss(clearance_weight > 0) needs batch['obstacles'], a stplug.losses.Obstacles of "
                "the other road users along the plan's steps (or a loss whose obstacles() reads them); got "
                + (f"{type(found).__name__}" if found is not None else f"a batch with keys {sorted(batch)}")
            )
        return found

    def _heading_poses(self, trajectory: Tensor) -> tuple[Tensor, Tensor]:
        """Positions (b, T, 2) and headings (b, T) of trajectories (b, T, C): the heading channels, or where there
        are none the direction of travel (from the origin to the first point, then step to step)."""
        xy = self._xy(trajectory)
        heading = heading_from_channels(trajectory, self.channels)
        if heading is None:
            previous = torch.cat([xy.new_zeros(xy.shape[0], 1, 2), xy[:, :-1]], 1)
            step = xy - previous
            heading = torch.atan2(step[..., 1], step[..., 0])
        return xy, heading

    def _pose_mask(self, mask: Tensor | None, device: torch.device) -> Tensor | None:
        """The target mask (b, T) on the poses' grid (b, T'): the prepended origin always valid."""
        if mask is None:
            return None
        valid = mask.to(device).bool()
        return torch.cat([valid.new_ones(valid.shape[0], 1), valid], 1) if self.prepend_origin else valid

    def _xy(self, trajectory: Tensor) -> Tensor:
        """The (x, y) channels (..., T, 2) of trajectories (..., T, C) in the tap's channels."""
        return trajectory[..., [self.channels.index("x"), self.channels.index("y")]]

    def _poses(self, trajectory: Tensor) -> tuple[Tensor, Tensor | None]:
        """Positions (b, T', 2) and headings (b, T') or None of trajectories (b, T, C) in the tap's channels;
        T' = T + 1 with the origin in front (prepend_origin). Headings are read from the heading channels
        when ``comfort_heading`` and the channels have them, else derived from the positions."""
        xy = self._xy(trajectory)
        heading = heading_from_channels(trajectory, self.channels) if self.comfort_heading else None
        if self.prepend_origin:
            xy = torch.cat([xy.new_zeros(xy.shape[0], 1, 2), xy], dim=1)
            heading = torch.cat([heading.new_zeros(heading.shape[0], 1), heading], 1) if heading is not None else None
        return xy, heading
