"""What a planner chose for a plan: the optional report the temporal-consistency metrics read.

A planner returns only plans (B, T, 3) from ``plan(observations, stream_ids)``. One that picks its plan among
candidates may also say which one it picked, with an optional method

    choices(stream_ids: Sequence[str]) -> Sequence[Choice | None]

giving, for each stream, the choice behind the plan that its latest ``plan`` call returned for that stream
(None: nothing to report for that stream). The closed loop calls it right after every ``plan`` call and keeps
one choice per step in ``Rollout.choices``; a planner without the method reports nothing, and its
``mode_switches_per_10s`` is not applicable ("n/a"), not 0 (stplug.sim.metrics.consistency). Wrappers that
stand for a planner (stplug.sim.perception.Occluded, stplug.sim.replanning.Replanning) pass it on.

A ``Choice`` names a decision so that it means the same thing at every step, whatever index the candidate had
among that step's candidates:

mode   the candidate's own identity where it is stable from step to step (the Pluto-like planner's mode: one
       of its learned mode queries, the same query every step); None where the planner has no such identity
       (the PGP-like planner's modes are K-means clusters re-sorted by probability at every call: their index
       names no decision from one call to the next)
lanes  the lane sequence (lane ids, from the ego's lane on) that the chosen plan follows: for the Pluto-like
       planner the reference line it chose, whose lanes are re-extracted every frame, so the line is named by
       the lanes it follows, not by its row; () when the plan follows no lane (a reference-free plan)

Two consecutive choices are one decision (``same_decision``) when their modes are equal and their lanes are
one path: one sequence starts on a lane of the other, from there on both list the same lanes up to the end of
the shorter, and where the longer goes on, its next lane is a successor of the last lane they share (given the
map's successors). Driving from a lane into its successor keeps the decision; taking the neighbour lane's line,
moving into the neighbour lane where the other stays, or another turn at a junction, switches it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .ego import plans_to_world
from .observation import Observation
from .roadmap import LANE_REACH, RoadMap

LANE_STRIDE = 5  # plan steps between the points whose lanes lanes_followed reads (0.5 s at 10 Hz)


@dataclass(frozen=True)
class Choice:
    """One plan's decision: its stable candidate identity ``mode`` and the lane ids ``lanes`` it follows."""

    mode: int | None = None
    lanes: tuple[int, ...] = ()


Successors = Callable[[int], Sequence[int]]  # a lane id -> the ids of the lanes that follow it


def one_path(a: Sequence[int], b: Sequence[int], successors: Successors | None = None) -> bool:
    """Whether lane sequences ``a`` and ``b`` are one path: one starts on a lane of the other, from there on they
    list the same lanes up to the end of the shorter, and (with ``successors``) where the longer goes on, its
    next lane follows the last lane they share; two empty sequences are one (no lane either way)."""
    if not a or not b:
        return not a and not b
    for first, second in ((list(a), list(b)), (list(b), list(a))):
        if second[0] in first:
            rest = first[first.index(second[0]) :]
            n = min(len(rest), len(second))
            if rest[:n] != second[:n]:
                return False
            longer = rest if len(rest) > n else second
            return successors is None or len(longer) == n or longer[n] in successors(longer[n - 1])
    return False


def same_decision(a: Choice, b: Choice, successors: Successors | None = None) -> bool:
    """Whether consecutive choices ``a`` and ``b`` are one decision (see the module docstring)."""
    return a.mode == b.mode and one_path(a.lanes, b.lanes, successors)


def lane_successors(roadmap: RoadMap) -> Successors:
    """``successors`` for ``one_path`` from ``roadmap``'s lanes: a lane not on the map has none."""
    lanes = roadmap.lanes

    def following(lane: int) -> Sequence[int]:
        return lanes[lane].successors if lane in lanes else ()

    return following


def planner_choices(planner: object, stream_ids: Sequence[str]) -> list[Choice | None]:
    """``planner.choices(stream_ids)`` as a list of one Choice or None per stream; Nones when it has no such
    method. A report of the wrong length or type is a ValueError naming the planner."""
    report = getattr(planner, "choices", None)
    if not callable(report):
        return [None] * len(stream_ids)
    out = list(report(stream_ids))
    if len(out) != len(stream_ids) or not all(c is None or isinstance(c, Choice) for c in out):
        raise ValueError(
            f"{type(planner).__name__}.choices must give one stplug.sim.choices.Choice or None per stream "
            f"({len(stream_ids)}), got {out!r}"
        )
    return out


__all__ = ["Choice", "Successors", "lane_successors", "one_path", "planner_choices", "same_decision"]


def lanes_followed(obs: Observation, plan: np.ndarray, stride: int = LANE_STRIDE) -> tuple[int, ...]:
    """The lanes an ego-frame plan (T, 3) of ``obs`` follows, read from its geometry: the lane nearest the ego now
    and then nearest every ``stride``-th plan point (heading-aware, the route's lanes preferred, as
    ``RoadMap.nearest_lane``), in order, each lane once. For a planner whose candidates carry no lanes of their own."""
    now = obs.ego_now
    points = np.concatenate([np.zeros((1, 3)), plan[stride - 1 :: stride]])  # (1 + T / stride, 3), ego frame
    world = plans_to_world(points[None], now[None])[0]
    s, d, ids = obs.roadmap.lane_offsets(world[:, :2], LANE_REACH)
    lanes: list[int] = []
    for row, heading in enumerate(world[:, 2]):
        lane = obs.roadmap.nearest_of(s[row], d[row], ids, float(heading), prefer=obs.route)
        if lane not in lanes:
            lanes.append(lane)
    return tuple(lanes)
