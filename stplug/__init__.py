"""stplug: give a learned driving planner a memory of its own recent intentions.

The LHPF method (CVPR 2025) as a plug-in: a pool of the planner's past
planning embeddings, fused with its current queries, decoded by a
spatio-temporal decoder, fine-tuned while the planner stays frozen.

    import stplug
    model = stplug.attach(planner, tap, stplug.STConfig(fusion="sum", interval=10))
    out = model(batch)

The names below load their modules on first use, so ``import stplug.sim`` (the
embedded world, numpy only) does not pay for torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .version import __version__

# public name -> the module that defines it
_EXPORTS = {
    "AdapterFileError": "stplug.files",
    "Captured": "stplug.model",
    "ConfigError": "stplug.config",
    "FinetuneResult": "stplug.training.finetuning",
    "Fusion": "stplug.fusion",
    "IntentionPool": "stplug.pool",
    "PlannerWeightsWarning": "stplug.files",
    "STConfig": "stplug.config",
    "STModel": "stplug.model",
    "Site": "stplug.tap",
    "Tap": "stplug.tap",
    "TapError": "stplug.tap",
    "attach": "stplug.model",
    "finetune": "stplug.training.finetuning",
    "load_adapter": "stplug.model",
    "register_fusion": "stplug.fusion",
    "register_tap": "stplug.registry",
    "save_adapter": "stplug.model",
}
_SUBMODULES = ("losses",)

__all__ = sorted([*_EXPORTS, *_SUBMODULES, "__version__"])

if TYPE_CHECKING:
    from . import losses
    from .config import ConfigError, STConfig
    from .files import AdapterFileError, PlannerWeightsWarning
    from .fusion import Fusion, register_fusion
    from .model import Captured, STModel, attach, load_adapter, save_adapter
    from .pool import IntentionPool
    from .registry import register_tap
    from .tap import Site, Tap, TapError
    from .training import FinetuneResult, finetune


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
    elif name in _SUBMODULES:
        value = importlib.import_module(f"{__name__}.{name}")
    else:
        raise AttributeError(f"module 'stplug' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
