"""Phase 1: every weight of the PlanTF-like planner trained on expert logs, with PlanTF's losses.

loss = smooth-L1(trajectory of the mode nearest the target (ADE), target) + CE(scores, that mode)
     + smooth-L1(agents' predicted futures, their logged ones)
in stplug.training.phase1's loop (AdamW, warm-up then cosine, clipping, the same seed the same weights).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch.nn.functional as F
from torch import Tensor

from stplug.losses import imitation_loss
from stplug.training.phase1 import train_planner

from .model import PlanTFPlanner

WEIGHT_DECAY = 1e-4


def _masked_smooth_l1(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    per = F.smooth_l1_loss(pred, target, reduction="none").mean(-1)
    weight = mask.to(per.dtype)
    return (per * weight).sum() / weight.sum().clamp(min=1.0)


def plantf_loss(out: Mapping[str, Tensor], batch: Mapping[str, Any]) -> tuple[Tensor, dict[str, float]]:
    """Phase 1's loss of one batch and its terms."""
    planning, terms = imitation_loss(out["trajectory"], out["probability"], batch["target"], batch["target_mask"])
    agents = batch["agent_future_mask"] & ~batch["inputs"]["agents_mask"][..., None]
    prediction = _masked_smooth_l1(out["prediction"], batch["agent_future"], agents)
    total = planning + prediction
    logs = {"loss": total, "reg": terms["reg"], "cls": terms["cls"], "prediction": prediction}
    return total, {k: float(v.detach()) for k, v in logs.items()}


def train(
    planner: PlanTFPlanner, examples: Sequence[Mapping[str, Any]], epochs: int, batch_size: int, lr: float, seed: int
) -> list[dict[str, float]]:
    """The Backbone record's ``train``: per-epoch mean logs; leaves the planner in eval mode."""
    return train_planner(
        planner, examples, plantf_loss, epochs=epochs, batch_size=batch_size, lr=lr, weight_decay=WEIGHT_DECAY,
        seed=seed,
    )  # fmt: skip
