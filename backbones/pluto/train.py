"""Phase 1: training the Pluto-like planner itself on expert logs (Pluto's losses).

loss = smooth-L1(trajectory[r*, m*], target) + CE(scores, (r*, m*))
     + smooth-L1(reference-free trajectory, target[x, y, cos, sin])
     + smooth-L1(agent prediction, agents' logged futures)
AdamW, warm-up then cosine, gradient clipping, a progress bar and a checkpoint
(safetensors, atomic) per epoch, in stplug.training's one loop (the one that
fine-tunes adapters); the same seed gives the same weights.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import default_collate

from stplug.training.loop import epoch_batches, run_epochs
from stplug.training.schedule import warmup_cosine

from .data import select_targets
from .files import save_planner
from .model import PlutoPlanner

WARMUP_FRACTION = 0.1  # of all steps
MIN_LR_FRACTION = 1e-3  # the cosine ends at this fraction of the peak learning rate
CLIP_NORM = 5.0


def _masked_smooth_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    per = F.smooth_l1_loss(pred, target, reduction="none").mean(-1)
    weight = mask.to(per.dtype)
    return (per * weight).sum() / weight.sum().clamp(min=1.0)


def pluto_loss(out: Mapping[str, Tensor], batch: Mapping[str, Any], modes: int) -> tuple[Tensor, dict[str, float]]:
    inputs = batch["inputs"]
    target, mask = batch["target"], batch["target_mask"]
    r, m = select_targets(inputs["refs"], inputs["refs_mask"], target, mask, modes)
    rows = torch.arange(len(r))
    reg = _masked_smooth_l1(out["trajectory"][rows, r, m], target, mask)
    logits = out["score"].masked_fill(inputs["refs_mask"][:, :, None], float("-inf")).flatten(1)
    cls = F.cross_entropy(logits, r * modes + m)
    ref_free = _masked_smooth_l1(out["ref_free"], target[..., :4], mask)
    agent_mask = batch["agent_future_mask"] & ~inputs["agents_mask"][..., None]
    prediction = _masked_smooth_l1(out["prediction"], batch["agent_future"], agent_mask)
    total = reg + cls + ref_free + prediction
    logs = {"loss": total, "reg": reg, "cls": cls, "ref_free": ref_free, "prediction": prediction}
    return total, {k: float(v.detach()) for k, v in logs.items()}


def train_backbone(planner: PlutoPlanner, samples: Sequence[Mapping[str, Any]], epochs: int = 10,
                   batch_size: int = 32, lr: float = 1e-3, weight_decay: float = 1e-4, seed: int = 0,
                   checkpoint: str | Path | None = None, progress: bool = True) -> list[dict[str, float]]:
    """Train every planner weight (stplug.training's loop); returns per-epoch mean logs and leaves eval mode."""
    torch.manual_seed(seed)
    optimizer = torch.optim.AdamW(planner.parameters(), lr=lr, weight_decay=weight_decay)
    steps = len(epoch_batches(len(samples), batch_size, seed, 0, 1)) * epochs
    schedule = warmup_cosine(optimizer, steps, int(WARMUP_FRACTION * steps), lr * MIN_LR_FRACTION)

    def step(indices: list[int]) -> tuple[Tensor, dict[str, float]]:
        batch = default_collate([{k: v for k, v in samples[i].items() if k not in ("past", "past_valid")}
                                 for i in indices])
        return pluto_loss(planner(batch["inputs"]), batch, planner.cfg.modes)

    def save(history: list[dict[str, float]]) -> None:
        if checkpoint is not None:
            save_planner(planner, checkpoint, {"history": history})

    return run_epochs(planner, list(planner.parameters()), len(samples), step, optimizer, schedule, epochs=epochs,
                      batch_size=batch_size, seed=seed, clip_norm=CLIP_NORM, label="backbone epoch",
                      progress=progress, on_epoch_end=save)
