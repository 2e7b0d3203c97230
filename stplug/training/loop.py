"""The one training loop: phase-1 training of a backbone and fine-tuning of an adapter both run it.

Per epoch: the global batches of ``epoch_batches`` (a function of seed and epoch
only), and per batch ``step(indices)`` -> (loss to back-propagate, logs), then
gradient clipping, the optimizer and scheduler steps. The caller owns the model,
the optimizer, the schedule and what a step computes (collation, devices, a DDP
wrapper, how a rank's share of the loss is weighted); the loop owns the order of
the steps, the progress bar, the per-epoch means and the epoch callback.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LRScheduler

from ..utils import Progress

Step = Callable[[list[int]], "tuple[Tensor, dict[str, float]]"]


def epoch_batches(n: int, batch_size: int, seed: int, epoch: int, world_size: int) -> list[list[int]]:
    """Global batches of example indices for one epoch, a function of (seed, epoch) only.

    A last batch too small to give every rank a sample is dropped.
    """
    generator = torch.Generator().manual_seed(seed * 100_003 + epoch)
    order = torch.randperm(n, generator=generator).tolist()
    batches = [order[i : i + batch_size] for i in range(0, n, batch_size)]
    return [b for b in batches if len(b) >= world_size]


def run_epochs(
    module: nn.Module,
    params: Sequence[nn.Parameter],
    n_examples: int,
    step: Step,
    optimizer: Optimizer,
    scheduler: LRScheduler,
    *,
    epochs: int,
    batch_size: int,
    seed: int,
    clip_norm: float,
    start_epoch: int = 0,
    world_size: int = 1,
    label: str = "epoch",
    progress: bool = True,
    history: list[dict[str, float]] | None = None,
    reduce: Callable[[dict[str, float]], dict[str, float]] = lambda means: means,
    on_epoch_end: Callable[[list[dict[str, float]]], None] | None = None,
) -> list[dict[str, float]]:
    """Train from ``start_epoch`` to ``epochs``; returns the history (one dict of mean logs per epoch,
    plus grad_norm, epoch, lr and seconds). ``reduce`` averages an epoch's means across processes;
    ``on_epoch_end(history)`` runs after each epoch (checkpoints). The module is left in eval mode."""
    history = list(history or [])
    for epoch in range(start_epoch, epochs):
        module.train()
        started = time.perf_counter()
        sums: dict[str, float] = {}
        batches = epoch_batches(n_examples, batch_size, seed, epoch, world_size)
        with Progress(len(batches), f"{label} {epoch + 1}/{epochs}", progress) as bar:
            for indices in batches:
                loss, logs = step(indices)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(params, clip_norm)
                optimizer.step()
                scheduler.step()
                optimizer.zero_grad(set_to_none=True)
                logs = dict(logs, grad_norm=float(grad_norm))
                for k, v in logs.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                bar.update(loss=float(logs["loss"]), lr=scheduler.get_last_lr()[0])
        means = reduce({k: v / len(batches) for k, v in sums.items()})
        means.update(epoch=epoch + 1, lr=scheduler.get_last_lr()[0], seconds=time.perf_counter() - started)
        history.append(means)
        if on_epoch_end is not None:
            on_epoch_end(history)
    module.eval()
    return history
