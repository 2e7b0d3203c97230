"""Speed-warped samples: the logged drive replayed at another speed around one frame (an augmentation).

The earlier shipped ("ego") backbone planned nearly the same start speed whatever ego speed it was given (its
state dropout, Pluto's 0.75, taught it to read the speed off the scene, and in the logs the scene fixes the
expert's speed), so in closed loop, where the ego is slower or faster than the log at that place, its
plan asks for a jump in speed. A speed-warped copy of a sample shows the same place at another speed,
with a past and a future that agree with it: the ego moves along its logged path, but its progress
along the log's time runs at ``scale`` times the real rate up to the present frame f, so at a real
frame f + o it was where the log had it at f + scale * o, at ``scale`` times the logged speed; after f
the rate blends back to 1 (a smoothstep over at least MIN_RECOVERY_STEPS, longer where the way back to
the logged speed would otherwise need more than MAX_RECOVERY_ACC of extra acceleration), so the target
accelerates or brakes back to the logged speed profile along the logged path, a few metres behind or
ahead of the log (``held``: the rate stays at ``scale``, no return, for copies supervised over their first
second only, whose catch-up would otherwise ask for up to MAX_RECOVERY_ACC on top of the log's acceleration
there). The other agents are as logged. Positions are the log's own (interpolated between
its frames), so the warped drive stays on the lanes and stops where the expert stopped.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from stplug.conventions import DT
from stplug.sim.geometry import wrap_angle
from stplug.sim.observation import HISTORY_STEPS, Observation
from stplug.sim.state import EgoStates
from stplug.sim.world import Log

SPEED_SCALE_RANGE = (0.6, 1.2)  # warped speed / logged speed, drawn uniformly per copy
ACC_RANGE = (-3.0, 3.0)  # m/s^2: a copy's redrawn present acceleration (the tracker's comfortable braking to MAX_ACCEL)
MIN_RECOVERY_STEPS = 30  # frames (3 s) over which the warped rate blends back to the log's
MAX_RECOVERY_ACC = 1.5  # m/s^2: the blend's largest extra acceleration (it lasts longer at high speed)
SMOOTHSTEP_PEAK_SLOPE = 1.5  # max of d/du of 3u^2 - 2u^3
RECOVERY_SPEED_HORIZON = 100  # frames of logged speeds the recovery is sized for (8 s at the fastest rate, 1.2)


def logged_ego_at(ego: EgoStates, frames: np.ndarray) -> EgoStates:
    """The logged ego (N,) interpolated at fractional frames (...,) inside [0, N - 1]: fields linearly,
    the heading along the shorter way round."""
    frames = np.asarray(frames, float)
    if np.any(frames < 0) or np.any(frames > len(ego) - 1):
        raise ValueError(f"frames must lie inside the log's 0 .. {len(ego) - 1}, got {frames.min():.2f} .. {frames.max():.2f}")
    lo = np.minimum(np.floor(frames).astype(int), len(ego) - 2)
    w = (frames - lo)[..., None]
    a, b = ego.array[lo], ego.array[lo + 1]
    out = a + w * (b - a)
    heading = EgoStates.FIELDS.index("heading")
    out[..., heading] = wrap_angle(a[..., heading] + w[..., 0] * wrap_angle(b[..., heading] - a[..., heading]))
    return EgoStates(out)


@dataclass(frozen=True)
class SpeedWarp:
    """The warp of one sample at log frame ``frame``: ``scale`` times the log's rate up to it, then back to 1."""

    log: Log
    frame: int
    scale: float
    held: bool = False  # the rate stays at ``scale`` over the future too: no return to the logged speed
    acc: float | None = None  # m/s^2: the present acceleration instead of scale^2 times the logged one (None: that)

    def __post_init__(self) -> None:
        if not self.scale > 0:
            raise ValueError(f"a speed warp's scale must be > 0, got {self.scale}")

    # ------------------------------------------------------------------ past
    def past_frame(self, offset: float) -> float:
        """The (fractional) log frame where the warped ego was ``offset`` <= 0 real frames from the present."""
        return self.frame + self.scale * offset

    def past_ego(self, offsets: np.ndarray) -> EgoStates:
        """The warped ego (...,) at real frame offsets <= 0: the logged state at past_frame(offset), at ``scale``
        times its speed and ``scale``^2 times its acceleration (frames before the log's first are clamped to it); at
        offset 0 the acceleration is ``acc`` where that is given."""
        offsets = np.asarray(offsets, float)
        at = np.clip(self.past_frame(offsets), 0, len(self.log.ego) - 1)
        ego = logged_ego_at(self.log.ego, at)
        acc = self.scale**2 * ego.acc
        if self.acc is not None:
            acc = np.where(offsets == 0, self.acc, acc)
        return ego.replace(v=self.scale * ego.v, acc=acc)

    def reaches_back(self, offset: int) -> bool:
        """Whether the warped ego at ``offset`` and the agents then are inside the logged scenario."""
        return self.frame + offset >= self.log.start and self.past_frame(offset) >= self.log.start

    def observation(self, offset: int = 0) -> Observation:
        """What the planner sees at real frame ``frame + offset`` (<= 0): the logged agents, the warped ego, seen
        once through the log's perception where it has one (stplug.sim.perception.OccludedLog: the objects it loses,
        and the ego's acceleration hidden, stplug.sim.ego_view, on the warped ego too)."""
        obs = Log.observation(self.log, self.frame + offset)  # the log's own view: its perception comes after
        view = replace(obs, ego=self.past_ego(offset + np.arange(-HISTORY_STEPS, 1)))
        perception = getattr(self.log, "perception", None)
        return view if perception is None else perception.observe(view)

    def past_observation(self, offset: int) -> Observation | None:
        """observation(offset), or None where it lies before the logged scenario (add_past's ``observe``)."""
        return self.observation(offset) if self.reaches_back(offset) else None

    # ---------------------------------------------------------------- future
    def recovery_steps(self) -> int:
        """Frames over which the rate blends back to 1: MIN_RECOVERY_STEPS, or more where the speed gap (at the
        highest logged speed of the next RECOVERY_SPEED_HORIZON frames) is large."""
        ahead = self.log.ego.v[self.frame : self.frame + RECOVERY_SPEED_HORIZON + 1]
        gap = abs(1.0 - self.scale) * float(np.max(ahead))  # m/s
        needed = SMOOTHSTEP_PEAK_SLOPE * gap / (MAX_RECOVERY_ACC * DT)
        return max(MIN_RECOVERY_STEPS, int(np.ceil(needed)))

    def rates(self, steps: int) -> np.ndarray:
        """(steps + 1,) the warped rate at the future frames 0 .. steps: scale, blending to 1 by a smoothstep (held:
        scale throughout, the logged drive at ``scale`` times its speed and ``scale``^2 times its acceleration)."""
        if self.held:
            return np.full(steps + 1, self.scale)
        u = np.clip(np.arange(steps + 1) / self.recovery_steps(), 0.0, 1.0)
        return self.scale + (1.0 - self.scale) * u * u * (3 - 2 * u)

    def future(self, steps: int) -> EgoStates:
        """The warped ego at the next ``steps`` real frames (<= steps,: it ends where the log ends)."""
        r = self.rates(steps)
        logged = self.frame + np.cumsum((r[1:] + r[:-1]) / 2)  # (steps,) the log frame reached at each step
        n = int(np.searchsorted(logged, len(self.log.ego) - 1, side="right"))
        logged, rate = logged[:n], r[1 : n + 1]
        ego = logged_ego_at(self.log.ego, logged)
        slope = np.gradient(r, DT)[1 : n + 1]  # (n,) d rate / d s
        acc = rate**2 * ego.acc + ego.v * slope  # d/dt (rate * v(logged frame)) with dv/dframe = acc * DT
        return ego.replace(v=rate * ego.v, acc=acc)


def draw_scale(rng: np.random.Generator) -> float:
    """One warp's speed scale, uniform over SPEED_SCALE_RANGE."""
    return float(rng.uniform(*SPEED_SCALE_RANGE))


def draw_acc(rng: np.random.Generator) -> float:
    """One warp's present acceleration (m/s^2), uniform over ACC_RANGE."""
    return float(rng.uniform(*ACC_RANGE))


__all__ = ["ACC_RANGE", "MAX_RECOVERY_ACC", "MIN_RECOVERY_STEPS", "SPEED_SCALE_RANGE", "SpeedWarp", "draw_acc", "draw_scale",
           "logged_ego_at"]
