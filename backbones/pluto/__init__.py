"""A Pluto-like planner for stplug.sim (installed as stplug.backbones.pluto).

features.py turns simulator observations into Pluto's ego-frame tensors; model.py is
the planner (presets "tiny", "small", "full"). Its tap lives in stplug.adapters.pluto.
"""

from .features import FeatureConfig, build_features, future_target, reference_lanes
from .model import FULL, PRESETS, SMALL, TINY, PlutoConfig, PlutoPlanner

__all__ = [
    "FULL",
    "FeatureConfig",
    "PRESETS",
    "PlutoConfig",
    "PlutoPlanner",
    "SMALL",
    "TINY",
    "build_features",
    "future_target",
    "reference_lanes",
]
