"""Where tensors and modules are: moving nested batches to a device, a module's device."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor


def move_to(value: Any, device: torch.device) -> Any:
    """Tensors inside nested dicts, lists and tuples moved to ``device``."""
    if isinstance(value, Tensor):
        return value.to(device)
    if isinstance(value, Mapping):
        return {k: move_to(v, device) for k, v in value.items()}
    if isinstance(value, tuple) and hasattr(value, "_fields"):
        return type(value)(*(move_to(v, device) for v in value))
    if isinstance(value, (list, tuple)):
        return type(value)(move_to(v, device) for v in value)
    return value


def module_device(module: torch.nn.Module) -> torch.device:
    """Where a module's parameters are (the CPU for one without parameters)."""
    first = next(module.parameters(), None)
    return torch.device("cpu") if first is None else first.device


__all__ = ["module_device", "move_to"]
