"""Perception dropout: objects the planner's perception loses for whole windows of time.

The embedded world hands a planner every object around it at every step, so what the planner saw a
second ago tells it nothing that the present frame does not (docs/ablation-validation-format3.md:
the logged past improves the prediction of the expert's next 8 s by 0.3 %). A deployed planner's
perception loses objects now and then (occlusion, a missed detection, a track that breaks), and then
its own past is the only place where a lost object still is: the setting LHPF's memory of past
planning embeddings is for. ``PerceptionDropout`` hides each object from the planner, with
probability ``rate``, for each whole window of ``window_s`` seconds of the scenario's time; a hidden
object is missing from the whole observation (a lost track has no history either). The draws are a
function of the scenario's name, the window and the object's index alone, so a log sample at time t
(fine-tuning) and a closed-loop step at time t (evaluation) hide the same objects, and a past frame
one window back hides others, drawn anew. The world itself, its scoring and the other agents are not
changed: only what the planner is shown.

    dropout = PerceptionDropout(rate=0.3, window_s=1.0)
    planner = Occluded(backbone.drive(model), dropout)    # the planner sees dropout.observe(obs)
    rollouts = run_closed_loop(logs, planner, reactive=True)
    samples = backbone.samples(occluded_logs(logs, dropout), ...)  # fine-tuning data seen the same way
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace

import numpy as np

from stplug.conventions import DT

from .observation import Observation, Planner, end_streams
from .state import AgentStates
from .world import Log

DROPOUT_WINDOW_S = 1.0  # s: an object is hidden (or shown) for a whole window of this length
DROPOUT_STREAM = 0x0CC1  # keeps these draws apart from every other random stream of a scenario
_TIME_TOLERANCE = 1e-6  # s: a step's time sits on the 0.1 s grid up to float error


@dataclass(frozen=True)
class PerceptionDropout:
    """Each object hidden with probability ``rate`` in each ``window_s``-second window of a scenario."""

    rate: float
    window_s: float = DROPOUT_WINDOW_S

    def __post_init__(self) -> None:
        if not (0.0 <= self.rate < 1.0):
            raise ValueError(f"PerceptionDropout: rate is a probability in [0, 1), got {self.rate!r}")
        if not (np.isfinite(self.window_s) and self.window_s >= DT):
            raise ValueError(f"PerceptionDropout: window_s must be at least one step ({DT} s), got {self.window_s!r}")

    def window(self, t: float) -> int:
        """The window (0, 1, ...) holding the time ``t`` s since the scenario's start (negative t: before it)."""
        return int(np.floor((t + _TIME_TOLERANCE) / self.window_s))

    def hidden(self, scenario: str, t: float, agents: int) -> np.ndarray:
        """Which of ``agents`` objects (by index) ``scenario``'s perception loses at time ``t`` (agents,) bool."""
        key = [zlib.crc32(scenario.encode()), self.window(t) % (1 << 32), DROPOUT_STREAM]
        return np.random.default_rng(key).random(agents) < self.rate

    def observe(self, obs: Observation) -> Observation:
        """``obs`` with the objects lost at its time marked invalid in every frame; the same object when none is."""
        if self.rate == 0.0:
            return obs
        lost = self.hidden(obs.scenario, obs.t, obs.agents.array.shape[1])
        if not lost.any():
            return obs
        agents = obs.agents.array.copy()
        agents[:, lost, AgentStates.FIELDS.index("valid")] = 0.0
        return replace(obs, agents=AgentStates(agents))


class Occluded:
    """``planner`` shown every observation through ``dropout`` (``PerceptionDropout.observe``)."""

    def __init__(self, planner: Planner, dropout: PerceptionDropout) -> None:
        self.planner, self.dropout = planner, dropout

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        return self.planner.plan([self.dropout.observe(o) for o in observations], stream_ids)

    def end(self, stream_ids: Sequence[str]) -> None:
        end_streams(self.planner, stream_ids)


def dropout_at(rate: float | None) -> PerceptionDropout | None:
    """The dropout of ``rate``; None for None or 0 (every object shown), as the drivers' options give it."""
    return None if rate is None or rate == 0.0 else PerceptionDropout(rate)


def occluded(planner: Planner, dropout: PerceptionDropout | None) -> Planner:
    """``planner`` behind ``dropout``; None (or rate 0): ``planner`` itself."""
    return planner if dropout is None or dropout.rate == 0.0 else Occluded(planner, dropout)


@dataclass
class OccludedLog(Log):
    """A log as the planner's perception shows it: ``observation(frame)`` through ``dropout`` (the log's
    own states, which the world, the targets and the scoring read, are the log's)."""

    dropout: PerceptionDropout = PerceptionDropout(0.0)

    def observation(self, frame: int) -> Observation:
        return self.dropout.observe(super().observation(frame))


def occluded_logs(logs: Sequence[Log], dropout: PerceptionDropout | None) -> list[Log]:
    """Every log seen through ``dropout`` (``OccludedLog``); None (or rate 0): the logs themselves."""
    if dropout is None or dropout.rate == 0.0:
        return list(logs)
    return [OccludedLog(**{f.name: getattr(log, f.name) for f in fields(Log)}, dropout=dropout) for log in logs]


@dataclass(frozen=True)
class Perceiving:
    """A picklable planner factory: ``factory()`` seen through perception dropout of ``rate`` (None or 0: none)."""

    factory: Callable[[], Planner]
    rate: float | None = None

    def __call__(self) -> Planner:
        return occluded(self.factory(), dropout_at(self.rate))
