"""Phase-1 training of a toy planner (all its weights) on expert examples.

Gives the tests a backbone that plans something sensible
before the adapter is attached. Candidates are read through the toy's tap,
so the same loss (stplug.losses.PlanningLoss) serves every toy shape.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import default_collate

from ..candidates import candidates
from ..capture import CaptureSession
from ..losses import PlanningLoss
from ..tap import Tap
from ..training.loop import run_epochs
from ..training.schedule import constant_rate

PHASE1_LR = 3e-3  # toy planners are small: a larger step than the adapter's 1e-3
CLIP_NORM = 5.0


def pretrain(
    planner: nn.Module,
    tap: Tap,
    data: Sequence[Mapping[str, Any]],
    epochs: int = 10,
    batch_size: int = 32,
    lr: float = PHASE1_LR,
    seed: int = 0,
) -> list[float]:
    """Train every planner weight with PlanningLoss at a constant rate (stplug.training's loop); returns
    the mean loss per epoch. Leaves eval mode."""
    torch.manual_seed(seed)
    loss_fn = PlanningLoss.for_tap(tap)
    optimiser = torch.optim.AdamW(planner.parameters(), lr=lr, weight_decay=1e-4)
    roles = tuple(r for r in ("trajectory", "score", "query_mask") if r in tap.bindings())

    def step(indices: list[int]) -> tuple[Tensor, dict[str, float]]:
        batch = default_collate([data[i] for i in indices])
        session = CaptureSession(planner, tap, roles, check_finite=True)
        session.run(batch["inputs"])
        session.require(roles)
        return loss_fn(None, candidates(tap, session.values, session.axis_sizes()), batch)

    history = run_epochs(
        planner,
        list(planner.parameters()),
        len(data),
        step,
        optimiser,
        constant_rate(optimiser),
        epochs=epochs,
        batch_size=batch_size,
        seed=seed,
        clip_norm=CLIP_NORM,
        progress=False,
    )
    return [h["loss"] for h in history]
