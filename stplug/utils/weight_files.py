"""Reading safetensors weight files with errors that name the file (the bundled backbones' files)."""

from __future__ import annotations

from pathlib import Path

from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file
from torch import Tensor


def read_metadata(path: str | Path) -> dict[str, str]:
    """The metadata of a safetensors file; an unreadable file is a ValueError naming it."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            return handle.metadata() or {}
    except (SafetensorError, OSError) as err:
        raise ValueError(f"{path} is not a readable safetensors file ({err})") from err


def read_state(path: str | Path) -> dict[str, Tensor]:
    """The tensors of a safetensors file; an unreadable file is a ValueError naming it."""
    try:
        return load_file(str(path))
    except (SafetensorError, OSError) as err:
        raise ValueError(f"{path} is not a readable safetensors file ({err})") from err
