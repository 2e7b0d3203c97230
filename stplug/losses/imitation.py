"""Imitation loss: smooth-L1 on the target candidate plus cross-entropy on the scores.

Shapes: b batch, K candidates (the mode axes flattened), T steps, C channels.
A *target selector* picks the candidate to supervise per row; the default is
winner-takes-all by ADE over (x, y). Backbones bring their own (Pluto picks
the reference line and the progress bin of the ground truth).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor

# selector(trajectory (b,K,T,C), target (b,T,C), target_mask (b,T), mode_padding (b,K)) -> (b,) long
TargetSelector = Callable[[Tensor, Tensor, Tensor, Tensor | None], Tensor]


def check_target(trajectory: Tensor, target: Tensor, target_mask: Tensor | None) -> Tensor:
    """Validate shapes; returns the mask (b, T) of valid target steps."""
    if trajectory.dim() != 4:
        raise ValueError(f"trajectory must be (b, K, T, C), got shape {tuple(trajectory.shape)}")
    b, _, t, c = trajectory.shape
    if target.shape != (b, t, c):
        raise ValueError(
            f"target must be (b, T, C) = {(b, t, c)} to match the trajectory {tuple(trajectory.shape)}, "
            f"got {tuple(target.shape)}"
        )
    if target_mask is None:
        return torch.ones((b, t), dtype=torch.bool, device=target.device)
    if target_mask.shape != (b, t):
        raise ValueError(f"target_mask must be (b, T) = {(b, t)}, got {tuple(target_mask.shape)}")
    return target_mask.bool()


def average_displacement(trajectory: Tensor, target: Tensor, target_mask: Tensor) -> Tensor:
    """ADE over (x, y) on valid steps: (b, K)."""
    error = torch.linalg.vector_norm(trajectory[..., :2] - target[:, None, :, :2], dim=-1)  # (b, K, T)
    valid = target_mask[:, None, :].to(error.dtype)
    return (error * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)


def winner_takes_all(
    trajectory: Tensor, target: Tensor, target_mask: Tensor, mode_padding: Tensor | None = None
) -> Tensor:
    """The candidate with the lowest ADE to the target (padded candidates excluded): (b,)."""
    ade = average_displacement(trajectory, target, target_mask)
    if mode_padding is not None:
        ade = ade.masked_fill(mode_padding, float("inf"))
    return ade.argmin(dim=1)


def imitation_loss(
    trajectory: Tensor,
    score: Tensor | None,
    target: Tensor,
    target_mask: Tensor | None = None,
    mode_padding: Tensor | None = None,
    selector: TargetSelector = winner_takes_all,
) -> tuple[Tensor, dict[str, Tensor]]:
    """(regression + classification, {"reg", "cls", "index"}).

    trajectory (b, K, T, C); score (b, K) or None; target (b, T, C);
    target_mask (b, T) True = valid step; mode_padding (b, K) True = padded.
    """
    mask = check_target(trajectory, target, target_mask)
    with torch.no_grad():
        index = selector(trajectory.detach(), target, mask, mode_padding)
    rows = torch.arange(trajectory.shape[0], device=trajectory.device)
    chosen = trajectory[rows, index]  # (b, T, C)
    per_step = F.smooth_l1_loss(chosen, target, reduction="none").mean(-1)  # (b, T)
    valid = mask.to(per_step.dtype)
    reg = ((per_step * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)).mean()
    terms = {"reg": reg, "index": index}
    total = reg
    if score is not None:
        if score.shape != trajectory.shape[:2]:
            raise ValueError(f"score must be (b, K) = {tuple(trajectory.shape[:2])}, got {tuple(score.shape)}")
        logits = score if mode_padding is None else score.masked_fill(mode_padding, float("-inf"))
        cls = F.cross_entropy(logits, index)
        terms["cls"] = cls
        total = total + cls
    return total, terms
