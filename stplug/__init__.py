"""stplug: give a learned driving planner a memory of its own recent intentions.

The LHPF method (CVPR 2025) as a plug-in: a pool of the planner's past
planning embeddings, fused with its current queries, decoded by a
spatio-temporal decoder, fine-tuned while the planner stays frozen.

    import stplug
    model = stplug.attach(planner, tap, stplug.STConfig(fusion="sum", interval=10))
    out = model(batch)

Layout: model.py (STModel, attach, save_adapter / load_adapter), config.py (STConfig),
tap.py / tap_registry.py (where a planner's tensors live, per planner class), access.py /
capture.py (reading and replacing them during a call), st_adapter.py (the trainable part),
fusion.py, decoder.py, motion.py, pool.py / history.py (the intention pool and its slots),
candidates.py, adapter_files.py (adapter folders), losses/, training/ (stplug.finetune),
conventions.py and savgol.py (nuPlan's numbers and filters), toys/ and testing.py (for tests),
utils/, recipes/ (the ``stplug`` command line), sim/ (the embedded world); the bundled
backbones and their glue are ``stplug.backbones`` and ``stplug.adapters``.

The names below load their modules on first use, so ``import stplug.sim`` (the
embedded world, numpy only) does not pay for torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .version import __version__  # noqa: F401 - re-exported (named in __all__)

# public name -> the module that defines it
_EXPORTS = {
    "AdapterFileError": "stplug.adapter_files",
    "Captured": "stplug.model",
    "ConfigError": "stplug.config",
    "FinetuneResult": "stplug.training.finetuning",
    "Fusion": "stplug.fusion",
    "IntentionPool": "stplug.pool",
    "PlannerWeightsWarning": "stplug.adapter_files",
    "STConfig": "stplug.config",
    "STModel": "stplug.model",
    "Site": "stplug.tap",
    "Tap": "stplug.tap",
    "TapError": "stplug.tap",
    "attach": "stplug.model",
    "finetune": "stplug.training.finetuning",
    "load_adapter": "stplug.model",
    "register_fusion": "stplug.fusion",
    "register_tap": "stplug.tap_registry",
    "save_adapter": "stplug.model",
}
_SUBMODULES = ("losses",)

__all__ = sorted([*_EXPORTS, *_SUBMODULES, "__version__"])

if TYPE_CHECKING:  # for type checkers: the names are loaded lazily by __getattr__
    from . import losses  # noqa: F401
    from .adapter_files import AdapterFileError, PlannerWeightsWarning  # noqa: F401
    from .config import ConfigError, STConfig  # noqa: F401
    from .fusion import Fusion, register_fusion  # noqa: F401
    from .model import Captured, STModel, attach, load_adapter, save_adapter  # noqa: F401
    from .pool import IntentionPool  # noqa: F401
    from .tap import Site, Tap, TapError  # noqa: F401
    from .tap_registry import register_tap  # noqa: F401
    from .training import FinetuneResult, finetune  # noqa: F401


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
