"""The Intelligent Driver Model, one formula for every user (log agents, reactive agents, the rule planners).

    a = a_max (1 - (v / v0)^exponent - (s* / s)^2),   s* = s0 + max(0, v T + v dv / (2 sqrt(a_max b)))

with dv = v - leader speed, s the bumper gap (inf: no leader; the interaction term vanishes).
Parameters are floats or arrays over agents (broadcast against v).
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .geometry import Array

MIN_DESIRED_SPEED = 0.1  # m/s: v0 floor, so that a stopped target does not divide by zero
MIN_GAP = 0.1  # m: gap floor of the interaction term


@dataclass(frozen=True)
class IDMParams:
    """IDM parameters (floats, or arrays over agents)."""

    min_gap: Any  # m, s0
    headway: Any  # s, T
    a_max: Any  # m/s^2
    b_comfort: Any  # m/s^2, comfortable deceleration
    exponent: float = 4.0  # acceleration exponent (delta)

    def per_agent(self, n: int) -> "IDMParams":
        """The same settings as arrays over n agents."""
        return IDMParams(*(np.full(n, getattr(self, f), dtype=float) for f in _ARRAY_FIELDS), self.exponent)

    def take(self, index: Array) -> "IDMParams":
        """Per-agent settings at ``index``."""
        return IDMParams(*(np.asarray(getattr(self, f))[index] for f in _ARRAY_FIELDS), self.exponent)

    @staticmethod
    def concat(parts: list["IDMParams"]) -> "IDMParams":
        """Per-agent settings of several groups, one after another (one exponent for all)."""
        exponents = {p.exponent for p in parts}
        if len(exponents) > 1:
            raise ValueError(f"IDM groups with different exponents {sorted(exponents)} cannot be joined")
        return IDMParams(
            *(np.concatenate([np.asarray(getattr(p, f), dtype=float) for p in parts]) for f in _ARRAY_FIELDS),
            parts[0].exponent if parts else 4.0,
        )


_ARRAY_FIELDS = tuple(f.name for f in fields(IDMParams) if f.name != "exponent")

# nuPlan's reactive agents and IDM planner: gap 1 m, headway 1.5 s, a 1.0, b 2.0, exponent 4
NUPLAN_IDM = IDMParams(min_gap=1.0, headway=1.5, a_max=1.0, b_comfort=2.0, exponent=4.0)
# tuplan_garage's PDM-Closed proposals: a 1.5, b 3.0, exponent 10
PDM_IDM = IDMParams(min_gap=1.0, headway=1.5, a_max=1.5, b_comfort=3.0, exponent=10.0)


def idm_acceleration(v: Array, v0: Array, gap: Array, leader_v: Array, p: IDMParams) -> Array:
    """IDM acceleration (m/s^2) at speed v with desired speed v0, gap (m, inf if none) and the leader's speed."""
    desired = p.min_gap + np.maximum(v * p.headway + v * (v - leader_v) / (2 * np.sqrt(p.a_max * p.b_comfort)), 0.0)
    interaction = np.where(np.isfinite(gap), (desired / np.maximum(gap, MIN_GAP)) ** 2, 0.0)
    return p.a_max * (1 - (v / np.maximum(v0, MIN_DESIRED_SPEED)) ** p.exponent - interaction)
