"""Toy planners shaped like real ones (Pluto, upstream Pluto, PlanTF, a single-embedding MLP).

Used by the tests, the quick-start example and the benchmarks; see planners.py.
"""

from .data import DT, TOYS, Toy, examples, expert_trajectory, stream_inputs, unbatch
from .planners import PLUTO_SIZED, TINY, PlanTFShaped, PlutoShaped, SingleEmbedding, ToySize, UpstreamPlutoShaped

__all__ = [
    "DT", "PLUTO_SIZED", "TINY", "TOYS", "PlanTFShaped", "PlutoShaped", "SingleEmbedding", "Toy", "ToySize",
    "UpstreamPlutoShaped", "examples", "expert_trajectory", "stream_inputs", "unbatch",
]
