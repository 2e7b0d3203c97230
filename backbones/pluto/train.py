"""Phase 1: training the Pluto-like planner itself on expert logs (Pluto's losses).

loss = smooth-L1(trajectory[r*, m*], target) + CE(scores, (r*, m*))
     + smooth-L1(reference-free trajectory, target[x, y, cos, sin])
     + smooth-L1(agent prediction, agents' logged futures)
AdamW, warm-up then cosine, gradient clipping, a progress bar and a checkpoint
(safetensors, atomic) per epoch; the same seed gives the same weights.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.utils.data import default_collate

from stplug.training.finetune import epoch_batches
from stplug.utils import Progress
from stplug.training.schedule import warmup_cosine

from .data import select_targets
from .files import save_planner
from .model import PlutoPlanner

WARMUP_FRACTION = 0.1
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
    """Train every planner weight; returns per-epoch mean logs and leaves the planner in eval mode."""
    torch.manual_seed(seed)
    optimizer = torch.optim.AdamW(planner.parameters(), lr=lr, weight_decay=weight_decay)
    steps = len(epoch_batches(len(samples), batch_size, seed, 0, 1)) * epochs
    schedule = warmup_cosine(optimizer, steps, int(WARMUP_FRACTION * steps), lr * 1e-3)
    history = []
    for epoch in range(epochs):
        planner.train()
        sums: dict[str, float] = {}
        batches = epoch_batches(len(samples), batch_size, seed, epoch, 1)
        with Progress(len(batches), f"backbone epoch {epoch + 1}/{epochs}", progress) as bar:
            for indices in batches:
                batch = default_collate([{k: v for k, v in samples[i].items() if k not in ("past", "past_valid")}
                                         for i in indices])
                loss, logs = pluto_loss(planner(batch["inputs"]), batch, planner.cfg.modes)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(planner.parameters(), CLIP_NORM)
                optimizer.step()
                schedule.step()
                for k, v in logs.items():
                    sums[k] = sums.get(k, 0.0) + v
                bar.update(loss=logs["loss"])
        history.append({k: v / len(batches) for k, v in sums.items()} | {"epoch": epoch + 1})
        if checkpoint is not None:
            save_planner(planner, checkpoint, {"history": history})
    planner.eval()
    return history
