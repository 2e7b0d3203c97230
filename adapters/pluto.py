"""stplug glue for the bundled Pluto-like planner (stplug.backbones.pluto).

Importing this module registers TAP for PlutoPlanner, so ``stplug.attach(planner)``
needs no tap argument.
"""

from __future__ import annotations

from stplug.registry import register_tap
from stplug.tap import Tap

from stplug.backbones.pluto.model import PlutoPlanner

TAP = Tap(
    planning=("planning_decoder", "b r m d"),
    queries=("planning_decoder@query", "b r m d"),
    scene=("encoder", "b n d"),
    scene_mask=("planning_decoder@enc_mask", "b n"),
    query_mask=("planning_decoder@ref_padding", "b r"),
    trajectory=("[trajectory]", "b r m t c"),
    score=("[score]", "b r m"),
    trajectory_channels="x y cos sin vx vy",
)

register_tap(PlutoPlanner, TAP)
