"""Learning-rate schedules: linear warm-up then cosine decay to a floor, or a constant rate."""

from __future__ import annotations

import math

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR


def warmup_cosine(optimizer: Optimizer, total_steps: int, warmup_steps: int, min_lr: float) -> LambdaLR:
    """Per-step schedule: lr rises linearly over ``warmup_steps``, then follows a cosine to ``min_lr``."""
    if total_steps < 1:
        raise ValueError(f"total_steps must be >= 1, got {total_steps}")
    if not 0 <= warmup_steps < total_steps:
        raise ValueError(f"warmup_steps must be in [0, {total_steps}), got {warmup_steps}")
    base = optimizer.param_groups[0]["lr"]
    floor = min(min_lr / base, 1.0) if base > 0 else 0.0

    def factor(step: int) -> float:
        if step < warmup_steps:
            return (step + 1) / (warmup_steps + 1)
        progress = (step - warmup_steps) / max(total_steps - warmup_steps, 1)
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))

    return LambdaLR(optimizer, factor)


def constant_rate(optimizer: Optimizer) -> LambdaLR:
    """The optimizer's own learning rate at every step."""
    return LambdaLR(optimizer, lambda step: 1.0)
