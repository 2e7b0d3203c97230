"""The Pluto-like planner's weight files: safetensors with the config in the metadata.

Metadata: ``format`` "stplug-pluto", ``layout`` (the parameter naming, LAYOUT),
``config`` (PlutoConfig as JSON) and ``extra`` (JSON: the command that made the
file, its training history). Files of the older layout 1 name the planning
decoder layer's parameters (layers.py) after those of the adapter's decoder
(stplug.decoder); they are renamed on load (LAYOUT_1_NAMES).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safetensors.torch import save as save_safetensors
from torch import Tensor

from stplug.utils import write_file_atomic
from stplug.utils.weight_files import read_metadata, read_state

from .model import PlutoConfig, PlutoPlanner

FORMAT = "stplug-pluto"
LAYOUT = 2
WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED_SMALL = WEIGHTS_DIR / "pluto_small.safetensors"
# layout 1 name piece inside planning_decoder.layers.N -> layout 2
LAYOUT_1_NAMES = {
    ".self_attention.r.": ".lateral_attention.",
    ".self_attention.m.": ".longitudinal_attention.",
    ".self_norm.r.": ".lateral_norm.",
    ".self_norm.m.": ".longitudinal_norm.",
    ".cross_attention.": ".scene_attention.",
    ".cross_norm.": ".scene_norm.",
}


def save_planner(planner: PlutoPlanner, path: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
    """Weights as safetensors with the config in the metadata (atomic)."""
    state = {k: v.detach().contiguous().cpu() for k, v in planner.state_dict().items()}
    metadata = {
        "format": FORMAT,
        "layout": str(LAYOUT),
        "config": json.dumps(planner.cfg.to_dict()),
        "extra": json.dumps(dict(extra or {})),
    }
    return write_file_atomic(path, save_safetensors(state, metadata=metadata))


def rename_layout_1(state: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """A layout-1 state dict with the planning decoder's parameters renamed to layout 2."""
    out = {}
    for name, value in state.items():
        if name.startswith("planning_decoder.layers."):
            for old, new in LAYOUT_1_NAMES.items():
                name = name.replace(old, new)
        out[name] = value
    return out


def load_planner(path: str | Path) -> PlutoPlanner:
    """A planner from save_planner's file; a wrong or corrupt file is an error that says so."""
    path = Path(path)
    metadata = read_metadata(path)
    state = read_state(path)
    if metadata.get("format") != FORMAT:
        raise ValueError(f"{path} holds no stplug Pluto weights (format {metadata.get('format')!r})")
    layout = int(metadata.get("layout", "1"))
    if layout == 1:
        state = rename_layout_1(state)
    elif layout != LAYOUT:
        raise ValueError(f"{path} has weight layout {layout}; this stplug reads layouts 1 and {LAYOUT}")
    planner = PlutoPlanner(PlutoConfig(**json.loads(metadata["config"])))
    missing, unexpected = planner.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ValueError(f"{path} does not fit PlutoPlanner: missing {missing[:5]}, unexpected {unexpected[:5]}")
    return planner.eval()
