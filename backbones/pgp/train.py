"""Phase 1: training the PGP-like planner on expert logs, with the CommonRoad variant's losses.

loss = minADE_5 + minADE_10 + MR_5 + MR_10 + 0.5 pi_bc
    minADE_k  the smallest average displacement of the k most probable modes to the ground truth
    MR_k      1 where every one of those modes misses: its largest pointwise error is over MISS_DISTANCE
              (a step function: it is reported in the loss as IR-STP weighs it, and carries no gradient)
    pi_bc     the policy's negative log-likelihood of the ground-truth traversal's edges
The modes are the K-means centres of the decoded samples (means of their members, so the decoder
learns through them). AdamW, warm-up then cosine, gradient clipping, a checkpoint per epoch
(stplug.training.phase1).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from stplug.training.phase1 import train_planner

from .checkpoint import save_planner
from .model import PGPPlanner

MISS_DISTANCE = 2.0  # m
TOP_K = (5, 10)
BC_WEIGHT = 0.5


def _errors(modes: Tensor, target: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """modes (b, K, T, 2), target (b, T, 2), mask (b, T) -> ADE (b, K) and the largest error (b, K) on valid steps."""
    error = torch.linalg.vector_norm(modes - target[:, None], dim=-1)  # (b, K, T)
    valid = mask[:, None].to(error.dtype)
    ade = (error * valid).sum(-1) / valid.sum(-1).clamp(min=1.0)
    worst = (error * valid).amax(-1)
    return ade, worst


def min_ade(modes: Tensor, target: Tensor, mask: Tensor, k: int) -> Tensor:
    """Mean over rows of the smallest ADE among the first k modes (most probable first): ()."""
    ade, _ = _errors(modes[:, :k], target, mask)
    return ade.min(dim=1).values.mean()


def miss_rate(modes: Tensor, target: Tensor, mask: Tensor, k: int, distance: float = MISS_DISTANCE) -> Tensor:
    """Share of rows where each of the first k modes is somewhere more than ``distance`` m off: ()."""
    _, worst = _errors(modes[:, :k], target, mask)
    return (worst.min(dim=1).values > distance).to(modes.dtype).mean()


def traversal_nll(log_pi: Tensor, traversal: Tensor) -> Tensor:
    """The policy's mean negative log-likelihood of the ground-truth edges: log_pi, traversal (b, N, E + 1)."""
    picked = torch.where(traversal > 0, log_pi, torch.zeros_like(log_pi))
    count = traversal.sum(dim=(1, 2)).clamp(min=1.0)
    return (-(picked * traversal).sum(dim=(1, 2)) / count).mean()


def pgp_loss(out: Mapping[str, Tensor], batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
    target, mask = batch["target"], batch["target_mask"]
    modes = out["trajectory"]
    terms = {f"min_ade_{k}": min_ade(modes, target, mask, k) for k in TOP_K}
    terms.update({f"mr_{k}": miss_rate(modes, target, mask, k) for k in TOP_K})
    terms["pi_bc"] = traversal_nll(out["log_pi"], batch["traversal"])
    total = sum(terms[f"min_ade_{k}"] + terms[f"mr_{k}"] for k in TOP_K) + BC_WEIGHT * terms["pi_bc"]
    logs = {"loss": total, **terms}
    return total, {k: float(v.detach()) for k, v in logs.items()}


def train_backbone(
    planner: PGPPlanner,
    samples: Sequence[Mapping[str, Any]],
    epochs: int = 20,
    batch_size: int = 32,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    seed: int = 0,
    checkpoint: str | Path | None = None,
    progress: bool = True,
) -> list[dict[str, float]]:
    """Train every planner weight (stplug.training.phase1); returns per-epoch mean logs and leaves eval mode."""
    save = None if checkpoint is None else lambda history: save_planner(planner, checkpoint, {"history": history})
    return train_planner(
        planner,
        samples,
        pgp_loss,
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        weight_decay=weight_decay,
        seed=seed,
        progress=progress,
        save=save,
    )
