"""Toy planners shaped like real ones (Pluto, upstream Pluto, PlanTF, a single-embedding MLP).

Used by the tests and the benchmarks; see planners.py.
"""

from .planners import PLUTO_SIZED, TINY, PlanTFShaped, PlutoShaped, SingleEmbedding, ToySize, UpstreamPlutoShaped
from .toy_data import DT, TOYS, Toy, examples, expert_trajectory, stream_inputs, unbatch

__all__ = [
    "DT",
    "PLUTO_SIZED",
    "TINY",
    "TOYS",
    "PlanTFShaped",
    "PlutoShaped",
    "SingleEmbedding",
    "Toy",
    "ToySize",
    "UpstreamPlutoShaped",
    "examples",
    "expert_trajectory",
    "stream_inputs",
    "unbatch",
]
