"""The mean of a per-step loss over each trajectory's valid steps, shared by the terms that read a target mask."""

from __future__ import annotations

from torch import Tensor


def mean_over_valid_steps(per_step: Tensor, valid: Tensor | None, who: str) -> Tensor:
    """The mean of ``per_step`` (b, T) over each row's valid steps ``valid`` (b, T) bool (None: every step): (b,);
    a row without a valid step gives 0. ``who`` names the caller in the error for a mask of another shape."""
    if valid is None:
        return per_step.mean(-1)
    if valid.shape != per_step.shape:
        raise ValueError(f"{who}: valid must be {tuple(per_step.shape)}, got {tuple(valid.shape)}")
    weight = valid.to(per_step.dtype)
    return (per_step * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)
