"""Phase 1 for any bundled backbone: every planner weight trained on its samples in the one loop.

AdamW, a linear warm-up over WARMUP_FRACTION of the steps then a cosine to MIN_LR_FRACTION of
the peak, gradient clipping; each step collates the chosen samples (without their history
entries) and asks the backbone's ``loss(planner output, batch) -> (loss, logs)``; ``save(history)``
after each epoch writes a checkpoint. The same seed gives the same weights.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import default_collate

from .loop import epoch_batches, run_epochs
from .schedule import warmup_cosine

WARMUP_FRACTION = 0.1  # of all steps
MIN_LR_FRACTION = 1e-3  # the cosine ends at this fraction of the peak learning rate
CLIP_NORM = 5.0
HISTORY_KEYS = ("past", "past_valid")  # sample entries for fine-tuning only

Loss = Callable[[Any, Mapping[str, Any]], "tuple[Tensor, dict[str, float]]"]


def train_planner(
    planner: nn.Module,
    samples: Sequence[Mapping[str, Any]],
    loss: Loss,
    *,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    seed: int,
    progress: bool = True,
    save: Callable[[list[dict[str, float]]], None] | None = None,
) -> list[dict[str, float]]:
    """Train every weight of ``planner``; returns per-epoch mean logs and leaves eval mode."""
    torch.manual_seed(seed)
    optimizer = torch.optim.AdamW(planner.parameters(), lr=lr, weight_decay=weight_decay)
    steps = len(epoch_batches(len(samples), batch_size, seed, 0, 1)) * epochs
    schedule = warmup_cosine(optimizer, steps, int(WARMUP_FRACTION * steps), lr * MIN_LR_FRACTION)

    def step(indices: list[int]) -> tuple[Tensor, dict[str, float]]:
        batch = default_collate([{k: v for k, v in samples[i].items() if k not in HISTORY_KEYS} for i in indices])
        return loss(planner(batch["inputs"]), batch)

    return run_epochs(
        planner,
        list(planner.parameters()),
        len(samples),
        step,
        optimizer,
        schedule,
        epochs=epochs,
        batch_size=batch_size,
        seed=seed,
        clip_norm=CLIP_NORM,
        label="backbone epoch",
        progress=progress,
        on_epoch_end=save,
    )
