"""Losses for fine-tuning the adapter: imitation, comfort, and their sum.

``PlanningLoss`` is what ``stplug.finetune`` uses by default: imitation
(smooth-L1 on the target candidate + cross-entropy on the scores) plus the
comfort hinge on that same candidate, each weighted 1.0 as in the paper.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal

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
    excess_series,
    filtered_kinematics,
    heading_from_channels,
    kinematics,
    relative_comfort_loss,
    unwrap,
    wrap_angle,
)
from .clearance import CLEARANCE_MARGIN, Obstacles, clearance_loss, ego_gaps
from .consistency import consistency_loss, shift_past_plan
from .cross_track import cross_track_loss, path_distances
from .drivable import drivable_loss, ego_corners, outside_at_corners, sample_map
from .imitation import TargetSelector, average_displacement, imitation_loss, winner_takes_all
from .speed import speed_profile_loss, start_speed_loss, step_speeds

__all__ = [
    "CLEARANCE_MARGIN", "ComfortLimits", "NUPLAN_LIMITS", "Obstacles", "PlanningLoss", "clearance_loss", "ego_gaps", "TargetSelector", "average_displacement",
    "comfort_excess", "comfort_loss", "consistency_loss", "cross_track_loss", "path_distances", "drivable_loss", "ego_corners", "outside_at_corners", "sample_map", "excess_series", "filtered_kinematics", "heading_from_channels", "imitation_loss",
    "kinematics", "relative_comfort_loss", "shift_past_plan", "speed_profile_loss", "start_speed_loss", "step_speeds", "unwrap", "winner_takes_all",
    "wrap_angle",
]
ComfortMode = Literal["hinge", "relative"]
COMFORT_MODES = ("hinge", "relative")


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
    comfort "hinge" (default) penalises any excess over nuPlan's limits; "relative" is the
    term of LHPF's code: smooth-L1 between the plan's and the ground truth's squared excess,
    so only discomfort the expert does not show costs (relative_comfort_loss).
    comfort_heading False derives headings from the positions instead of the heading channels.
    speed_weight > 0 adds the speed-profile term on the same candidate: smooth-L1 between its step speeds
    and the ground truth's, the step from the present pose included with prepend_origin
    (stplug.losses.speed: what ties a plan's start to the ego's present speed).
    speed_start_weight > 0 adds the same comparison over the plan's first second only (start_speed_loss),
    on top: the part of the plan a tracker drives before the next plan replaces it.
    consistency_weight > 0 adds the consistency term on the same candidate: smooth-L1 between its positions
    and the plan made at the past slot, batch["past_plan"] (b, T, 2) on the present's time grid with
    batch["past_plan_mask"] (b, T) over their overlap (stplug.losses.consistency), averaged over the rows
    that have one.
    drivable_weight > 0 adds the drivable-area term on the same candidate: how much further (m) than the
    ground truth's its ego box corners lie outside the drivable area, over the target's valid steps, read from
    batch["drivable_map"] (b, H, W), each sample's outside-distance map on stplug.conventions.DRIVABLE_GRID
    (stplug.losses.drivable; after Pluto's collision term on the drivable area). Headings come from the
    heading channels, or from the positions where there are none.
    batch["loss_mask"] (b, T) bool, optional: the steps every term may supervise (within the target mask),
    e.g. only the first second of speed-warped copies; the supervised candidate is still chosen by
    ``target_index`` from the whole target (for the selector, from the supervised steps). The terms that read no
    target (the comfort hinge, consistency) still see the whole plan.
    cross_track_weight > 0 adds the cross-track term on the same candidate: the mean distance (m) of its positions
    to the ground truth's path (the present pose and the target's valid points), over the target's valid steps
    (stplug.losses.cross_track): a restoring force towards the expert's path, whatever the plan's timing, that
    the quadratic part of smooth-L1 lacks.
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
        speed_start_weight: float = 0.0,
        consistency_weight: float = 0.0,
        drivable_weight: float = 0.0,
        cross_track_weight: float = 0.0,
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
        extra = {"speed_weight": speed_weight, "speed_start_weight": speed_start_weight,
                 "consistency_weight": consistency_weight, "drivable_weight": drivable_weight,
                 "cross_track_weight": cross_track_weight, "clearance_weight": clearance_weight}
        for name, weight in extra.items():  # the terms on the supervised candidate beside imitation and comfort
            if not weight >= 0:
                raise ValueError(f"{name} must be a number >= 0, got {weight!r}")
        self.speed_weight = speed_weight
        self.speed_start_weight = speed_start_weight
        self.consistency_weight = consistency_weight
        self.drivable_weight = drivable_weight
        self.cross_track_weight = cross_track_weight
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
        fixed = self.target_index(captured, batch)  # chosen from the whole target, before any loss mask
        if "loss_mask" in batch:  # the steps every term may supervise, within the target's valid ones
            mask = self._supervised_steps(mask, batch["loss_mask"], target)
        steps = mask if mask is not None and mask.shape == target.shape[:-1] else None  # the target's valid steps (b, T)
        selector = self.selector if fixed is None else (lambda *_: fixed.to(trajectory.device))
        imitation, terms = imitation_loss(
            trajectory, captured.score, target, mask.to(trajectory.device) if mask is not None else None,
            captured.mode_padding, selector,
        )
        total = self.imitation_weight * imitation
        logs = {"imitation": float(imitation.detach()), "reg": float(terms["reg"].detach())}
        if "cls" in terms:
            logs["cls"] = float(terms["cls"].detach())
        if self.comfort_weight or self.speed_weight or self.speed_start_weight or self.consistency_weight \
                or self.drivable_weight or self.cross_track_weight or self.clearance_weight:
            rows = torch.arange(trajectory.shape[0], device=trajectory.device)
            chosen = trajectory[rows, terms["index"]]  # the supervised candidate (b, T, C)
        if self.comfort_weight or self.speed_weight or self.speed_start_weight:
            xy, heading = self._poses(chosen)  # (b, T', 2)
            target_xy, target_heading = self._poses(target)
            valid = self._pose_mask(mask, trajectory.device)
        if self.comfort_weight:
            if self.comfort == "relative":
                comfort = relative_comfort_loss(xy, target_xy, heading, target_heading, valid, self.dt, self.limits,
                                                self.comfort_smoothing).mean()
            else:
                comfort = comfort_loss(xy, heading, self.dt, self.limits, self.comfort_smoothing).mean()
            total = total + self.comfort_weight * comfort
            logs["comfort"] = float(comfort.detach())
        if self.speed_weight:
            speed = speed_profile_loss(xy, target_xy, valid, self.dt).mean()
            total = total + self.speed_weight * speed
            logs["speed"] = float(speed.detach())
        if self.speed_start_weight:
            start = start_speed_loss(xy, target_xy, valid, self.dt).mean()
            total = total + self.speed_start_weight * start
            logs["speed_start"] = float(start.detach())
        if self.consistency_weight:
            consistency = self._consistency(chosen, batch)
            total = total + self.consistency_weight * consistency
            logs["consistency"] = float(consistency.detach())
        if self.drivable_weight:
            drivable = self._drivable(chosen, target, steps, batch)
            total = total + self.drivable_weight * drivable
            logs["drivable"] = float(drivable.detach())
        if self.cross_track_weight:
            cross_track = cross_track_loss(self._xy(chosen), self._xy(target), steps).mean()
            total = total + self.cross_track_weight * cross_track
            logs["cross_track"] = float(cross_track.detach())
        if self.clearance_weight:
            clearance = clearance_loss(*self._heading_poses(chosen), *self._heading_poses(target),
                                       self.obstacles(batch), steps).mean()
            total = total + self.clearance_weight * clearance
            logs["clearance"] = float(clearance.detach())
        logs["loss"] = float(total.detach())
        return total, logs

    @staticmethod
    def _supervised_steps(mask: Tensor | None, loss_mask: Any, target: Tensor) -> Tensor:
        """The target mask (b, T) (None: every step) narrowed to batch["loss_mask"] (b, T)."""
        narrowed = torch.as_tensor(loss_mask, device=target.device)
        if narrowed.shape != target.shape[:-1] or narrowed.dtype != torch.bool:
            raise ValueError(f"batch['loss_mask'] must be a bool tensor (b, T) = {tuple(target.shape[:-1])}, got "
                             f"{narrowed.dtype} {tuple(narrowed.shape)}")
        if mask is None:
            return narrowed
        if mask.shape != narrowed.shape:
            raise ValueError(f"batch['loss_mask'] {tuple(narrowed.shape)} needs a target_mask of the same shape, got "
                             f"{tuple(mask.shape)}")
        return mask & narrowed

    def _consistency(self, chosen: Tensor, batch: Mapping[str, Any]) -> Tensor:
        """The consistency term of the supervised candidates (b, T, C): a scalar over the rows with a past plan."""
        missing = [k for k in ("past_plan", "past_plan_mask") if k not in batch]
        if missing:
            raise KeyError(f"PlanningLoss(consistency_weight > 0) needs batch[{missing[0]!r}] (the plan made at the past "
                           f"slot, stplug.recipes.past_frames.with_past_plans); the batch has keys {sorted(batch)}")
        xy = self._xy(chosen)
        past = batch["past_plan"].to(xy.device, xy.dtype)
        valid = torch.as_tensor(batch["past_plan_mask"], device=xy.device).bool()
        if past.shape != xy.shape:
            raise ValueError(f"batch['past_plan'] must be (b, T, 2) = {tuple(xy.shape)}, got {tuple(past.shape)}")
        per_row = consistency_loss(xy, past, valid)
        have = valid.any(-1).to(per_row.dtype)  # rows whose past plan overlaps the present one
        return (per_row * have).sum() / have.sum().clamp(min=1.0)

    def _drivable(self, chosen: Tensor, target: Tensor, steps: Tensor | None, batch: Mapping[str, Any]) -> Tensor:
        """The drivable-area term of the supervised candidates (b, T, C) against the targets (b, T, C) over their
        valid steps (b, T) or all: a scalar, m."""
        if "drivable_map" not in batch:
            raise KeyError("PlanningLoss(drivable_weight > 0) needs batch['drivable_map'] (b, H, W), the outside-distance "
                           "map around each sample (stplug.recipes.drivable_maps.with_drivable_maps); the batch has "
                           f"keys {sorted(batch)}")
        maps = torch.as_tensor(batch["drivable_map"], device=chosen.device)
        return drivable_loss(*self._heading_poses(chosen), *self._heading_poses(target), maps, steps).mean()

    def obstacles(self, batch: Mapping[str, Any]) -> Obstacles:
        """The other road users along the plan's steps for the clearance term: batch["obstacles"] (an Obstacles,
        b, N, T). Backbones whose samples carry them in their own layout override this."""
        found = batch.get("obstacles")
        if not isinstance(found, Obstacles):
            raise KeyError("PlanningLoss(clearance_weight > 0) needs batch['obstacles'], a stplug.losses.Obstacles of "
                           "the other road users along the plan's steps (or a loss whose obstacles() reads them); got "
                           + (f"{type(found).__name__}" if found is not None else f"a batch with keys {sorted(batch)}"))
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
