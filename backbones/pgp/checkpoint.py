"""The PGP-like planner's weight files: safetensors with the config in the metadata.

Metadata: ``format`` "stplug-pgp", ``layout`` (LAYOUT), ``config`` (PGPConfig as JSON) and ``extra``
(JSON: the command that made the file, its training history).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safetensors.torch import save as save_safetensors

from stplug.utils import write_file_atomic
from stplug.utils.weight_files import read_metadata, read_state

from .model import PGPConfig, PGPPlanner

FORMAT = "stplug-pgp"
LAYOUT = 1
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED_SMALL = WEIGHTS_DIR / "pgp_small.safetensors"


def save_planner(planner: PGPPlanner, path: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
    """Weights as safetensors with the config in the metadata (atomic)."""
    state = {k: v.detach().contiguous().cpu() for k, v in planner.state_dict().items()}
    metadata = {
        "format": FORMAT,
        "layout": str(LAYOUT),
        "config": planner.cfg.to_json(),
        "extra": json.dumps(dict(extra or {})),
    }
    return write_file_atomic(path, save_safetensors(state, metadata=metadata))


def load_planner(path: str | Path) -> PGPPlanner:
    """A frozen-ready planner (eval mode) from save_planner's file; a wrong or corrupt file is an error that says so."""
    path = Path(path)
    metadata = read_metadata(path)
    if metadata.get("format") != FORMAT:
        raise ValueError(
            f"{path} holds no stplug PGP weights (format {metadata.get('format')!r}; "
            f"expected {FORMAT!r}: is it another backbone's file?)"
        )
    if int(metadata.get("layout", "0")) != LAYOUT:
        raise ValueError(f"{path} has weight layout {metadata.get('layout')}; this stplug reads layout {LAYOUT}")
    state = read_state(path)
    try:
        planner = PGPPlanner(PGPConfig(**json.loads(metadata["config"])))
    except (KeyError, TypeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: its config metadata does not describe a PGPConfig ({err})") from err
    missing, unexpected = planner.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{path} does not fit PGPPlanner: missing {missing[:5]}, unexpected {unexpected[:5]}")
    return planner.eval()
