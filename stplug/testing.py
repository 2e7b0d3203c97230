"""Helpers for testing a planner wrapped by stplug (used by stplug's own tests).

from stplug.testing import max_abs_diff
assert max_abs_diff(model(batch), planner(batch)) <= 1e-5
"""

from __future__ import annotations

from typing import Any

import torch
import torch.utils._pytree as pytree

from .model import STModel


def tensor_leaves(output: Any) -> list[torch.Tensor]:
    """Every tensor inside a nested output (dicts, tuples, lists), in a stable order."""
    return [x for x in pytree.tree_leaves(output) if isinstance(x, torch.Tensor)]


def max_abs_diff(a: Any, b: Any) -> float:
    """Largest absolute difference between two outputs of the same structure."""
    la, lb = tensor_leaves(a), tensor_leaves(b)
    if len(la) != len(lb) or not la:
        raise ValueError(f"outputs differ in structure: {len(la)} vs {len(lb)} tensors")
    for x, y in zip(la, lb):
        if x.shape != y.shape:
            raise ValueError(f"outputs differ in shape: {tuple(x.shape)} vs {tuple(y.shape)}")
    return max(float((x.detach() - y.detach()).abs().max()) for x, y in zip(la, lb))


def randomise_adapter(model: STModel, seed: int = 123, scale: float = 0.3) -> None:
    """Add noise to every trainable weight, so the adapter is far from an identity."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.trainable_parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
