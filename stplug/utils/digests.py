"""Content digests of nested values: tensors by dtype, shape and bytes, mappings by sorted key.

One scheme for every fingerprint that must notice a changed value: a fine-tuning run's data (what a
resume must match) and the frozen weights an adapter was fine-tuned on. Like ``weight_files``, it needs
torch and is not imported by ``stplug.utils`` itself.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor


def update_digest(digest: Any, value: Any) -> None:
    """Feed ``value`` into the hashlib object ``digest``: a tensor as its dtype, shape and raw bytes (0-dim and
    empty tensors too), a mapping key by key in sorted order, a list or tuple item by item, anything else by repr."""
    if isinstance(value, Tensor):
        t = value.detach().cpu().contiguous()
        digest.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        digest.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, Mapping):
        for k in sorted(value, key=str):
            digest.update(f"K{k!r}".encode())
            update_digest(digest, value[k])
    elif isinstance(value, (list, tuple)):
        digest.update(f"L{len(value)}".encode())
        for v in value:
            update_digest(digest, v)
    else:
        digest.update(repr(value).encode())
