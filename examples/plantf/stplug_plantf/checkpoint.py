"""The PlanTF-like planner's weight files: safetensors with its config in the metadata, written atomically."""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safetensors.torch import save as save_safetensors

from stplug.utils import write_file_atomic
from stplug.utils.weight_files import read_metadata, read_state

from .model import PlanTFConfig, PlanTFPlanner

FORMAT = "stplug-plantf"
SHIPPED = Path(__file__).resolve().parent / "weights" / "plantf_small.safetensors"


def save_planner(planner: PlanTFPlanner, path: str | Path, extra: Mapping[str, Any] | None = None) -> Path:
    """Weights with the config and ``extra`` (the command that made them, its history) in the metadata."""
    state = {k: v.detach().contiguous().cpu() for k, v in planner.state_dict().items()}
    metadata = {"format": FORMAT, "config": json.dumps(planner.cfg.to_dict()), "extra": json.dumps(dict(extra or {}))}
    return write_file_atomic(path, save_safetensors(state, metadata=metadata))


def load_planner(path: str | Path) -> PlanTFPlanner:
    """The frozen planner of a save_planner file, in eval mode; another file is a ValueError that says so."""
    path = Path(path)
    metadata = read_metadata(path)
    if metadata.get("format") != FORMAT:
        raise ValueError(
            f"{path} holds no PlanTF-like weights (format {metadata.get('format')!r}, expected {FORMAT!r})"
        )
    planner = PlanTFPlanner(PlanTFConfig(**json.loads(metadata["config"])))
    missing, unexpected = planner.load_state_dict(read_state(path), strict=False)
    if missing or unexpected:
        raise ValueError(f"{path} does not fit PlanTFPlanner: missing {missing[:5]}, unexpected {unexpected[:5]}")
    return planner.eval()
