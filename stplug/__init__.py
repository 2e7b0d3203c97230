"""stplug: give a learned driving planner a memory of its own recent intentions.

The LHPF method (CVPR 2025) as a plug-in: a pool of the planner's past
planning embeddings, fused with its current queries, decoded by a
spatio-temporal decoder, fine-tuned while the planner stays frozen.

    import stplug
    model = stplug.attach(planner, tap, stplug.STConfig(fusion="sum", interval=10))
    out = model(batch)
"""

from . import losses
from .config import ConfigError, STConfig
from .files import AdapterFileError, load_adapter, save_adapter
from .fusion import Fusion, register_fusion
from .model import Captured, STModel, attach
from .pool import IntentionPool
from .registry import register_tap
from .tap import Site, Tap, TapError
from .training import FinetuneResult, finetune
from .version import __version__


__all__ = [
    "AdapterFileError", "Captured", "ConfigError", "FinetuneResult", "Fusion", "IntentionPool", "STConfig",
    "STModel", "Site", "Tap", "TapError", "__version__", "attach", "finetune", "load_adapter", "losses",
    "register_fusion", "register_tap", "save_adapter",
]
