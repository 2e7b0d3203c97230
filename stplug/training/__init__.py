"""Training: the one loop (loop.py), adapter fine-tuning on it (finetuning.py), phase 1 of the bundled backbones
(phase1.py), schedules (schedule.py), torch.distributed glue (distributed.py), batches moved to a device (devices.py).

Names load their modules on first use, so a backbone's phase-1 training can use the
loop (``stplug.training.loop``) without loading the adapter.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "FinetuneResult": "stplug.training.finetuning",
    "finetune": "stplug.training.finetuning",
    "move_to": "stplug.training.devices",
    "epoch_batches": "stplug.training.loop",
    "run_epochs": "stplug.training.loop",
}
__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:  # for type checkers: the names are loaded lazily by __getattr__
    from .devices import move_to  # noqa: F401
    from .finetuning import FinetuneResult, finetune  # noqa: F401
    from .loop import epoch_batches, run_epochs  # noqa: F401


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'stplug.training' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value
    return value
