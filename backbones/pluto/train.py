"""Phase 1: training the Pluto-like planner itself on expert logs (Pluto's losses).

loss = smooth-L1(trajectory[r*, m*], target) + CE(scores, (r*, m*))
     + smooth-L1(reference-free trajectory, target[x, y, cos, sin])
     + smooth-L1(agent prediction, agents' logged futures)
AdamW, warm-up then cosine, gradient clipping, a progress bar and a checkpoint
(safetensors, atomic) per epoch, in stplug.training.phase1 (on the loop that
fine-tunes adapters); the same seed gives the same weights.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from stplug.training.phase1 import train_planner

from .checkpoint import save_planner
from .data import select_targets
from .model import PlutoPlanner


def _masked_smooth_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    per = F.smooth_l1_loss(pred, target, reduction="none").mean(-1)
    weight = mask.to(per.dtype)
    return (per * weight).sum() / weight.sum().clamp(min=1.0)


def pluto_loss(out: Mapping[str, Tensor], batch: Mapping[str, Any], modes: int) -> tuple[Tensor, dict[str, float]]:
    inputs = batch["inputs"]
    target, mask = batch["target"], batch["target_mask"]
    r, m = select_targets(inputs["refs"], inputs["refs_mask"], target, mask, modes)
    rows = torch.arange(len(r), device=r.device)
    reg = _masked_smooth_l1(out["trajectory"][rows, r, m], target, mask)
    logits = out["score"].masked_fill(inputs["refs_mask"][:, :, None], float("-inf")).flatten(1)
    cls = F.cross_entropy(logits, r * modes + m)
    ref_free = _masked_smooth_l1(out["ref_free"], target[..., :4], mask)
    agent_mask = batch["agent_future_mask"] & ~inputs["agents_mask"][..., None]
    prediction = _masked_smooth_l1(out["prediction"], batch["agent_future"], agent_mask)
    total = reg + cls + ref_free + prediction
    logs = {"loss": total, "reg": reg, "cls": cls, "ref_free": ref_free, "prediction": prediction}
    return total, {k: float(v.detach()) for k, v in logs.items()}


def train_backbone(
    planner: PlutoPlanner,
    samples: Sequence[Mapping[str, Any]],
    epochs: int = 10,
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
        lambda out, batch: pluto_loss(out, batch, planner.cfg.modes),
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        weight_decay=weight_decay,
        seed=seed,
        progress=progress,
        save=save,
    )
