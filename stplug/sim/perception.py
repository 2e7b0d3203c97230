"""Perception dropout: objects the planner's perception loses for whole windows of time.

The embedded world hands a planner every object around it at every step, so what the planner saw a
second ago tells it little that the present frame does not. A deployed planner's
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

``LineOfSight`` is the geometric counterpart: an object is hidden while every line from the ego's
centre to it (its centre and its four corners) crosses another object's box, the occlusion a
roof sensor meets behind a truck or a queue. It has no parameter and no randomness; it hides what
lies behind the nearest objects, which bound the ego's behaviour already, so it costs a planner
less than random dropout does. ``perception_at(rate, occlusion, hide_ego_acceleration)`` gives the model the
drivers' options ask for (line of sight first, on every real object, then dropout of what is left, then the
ego's acceleration hidden: stplug.sim.ego_view).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Protocol

import numpy as np

from stplug.conventions import DT

from .choices import Choice, planner_choices
from .ego_view import EgoAccelerationHidden
from .geometry import box_corners, point_in_polygon, segments_cross_boxes
from .observation import Observation, Planner, end_streams
from .state import AgentStates, rear_axle_to_centre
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
        return hide(obs, self.hidden(obs.scenario, obs.t, obs.agents.array.shape[1]))


def hide(obs: Observation, lost: np.ndarray) -> Observation:
    """``obs`` with the objects ``lost`` (A,) bool marked invalid in every frame; ``obs`` itself when none is."""
    if not lost.any():
        return obs
    agents = obs.agents.array.copy()
    agents[:, lost, AgentStates.FIELDS.index("valid")] = 0.0
    return replace(obs, agents=AgentStates(agents))


@dataclass(frozen=True)
class LineOfSight:
    """Each object hidden while every line from the ego's centre to its box (centre and corners) is blocked.

    Every other object present now blocks with its box (vehicles, parked cars, static objects and
    pedestrians alike; an object whose box holds the ego's centre, in a collision, does not); the ego's
    own box does not. As with dropout a hidden object is missing from the whole observation."""

    def hidden(self, obs: Observation) -> np.ndarray:
        """Which objects (A,) bool the line of sight from the ego's centre loses at ``obs``'s present frame."""
        now = obs.agents.array[-1] if len(obs.agents.array) else np.zeros((0, len(AgentStates.FIELDS)))
        present = obs.agents.valid[-1] if len(obs.agents.array) else np.zeros(0, dtype=bool)
        if present.sum() < 2:  # nothing can stand between the ego and a lone object
            return np.zeros(len(present), dtype=bool)
        ego = obs.ego_now
        sensor = rear_axle_to_centre(np.array([ego.x, ego.y]), ego.heading)  # (2,)
        centres, heading = now[:, :2], now[:, 2]
        length, width = obs.size[:, 0], obs.size[:, 1]
        corners = box_corners(centres[:, 0], centres[:, 1], heading, length, width)  # (A, 4, 2)
        points = np.concatenate([centres[:, None], corners], 1)  # (A, 5, 2)
        agents = len(present)
        crossed = segments_cross_boxes(sensor, points.reshape(-1, 2), centres, heading, length, width).reshape(
            agents, 5, agents
        )  # (A, 5, K): object, point, blocker
        holds_sensor = np.array([point_in_polygon(sensor, box) for box in corners], dtype=bool)  # (K,)
        blocks = present & ~holds_sensor
        crossed &= blocks[None, None, :] & ~np.eye(agents, dtype=bool)[:, None, :]
        return present & crossed.any(-1).all(-1)

    def observe(self, obs: Observation) -> Observation:
        """``obs`` with the objects out of sight marked invalid in every frame; the same object when none is."""
        return hide(obs, self.hidden(obs))


class Perception(Protocol):
    """What a planner's perception makes of an observation (the world's own is untouched)."""

    def observe(self, obs: Observation) -> Observation: ...


@dataclass(frozen=True)
class Perceptions:
    """Several perception models, applied in order (``perception_at``: line of sight, then dropout)."""

    models: tuple[Perception, ...]

    def observe(self, obs: Observation) -> Observation:
        for model in self.models:
            obs = model.observe(obs)
        return obs


def perception_at(
    rate: float | None, occlusion: bool = False, hide_ego_acceleration: bool = False
) -> Perception | None:
    """The perception the drivers' options ask for: line of sight when ``occlusion``, then dropout of
    ``rate``, then the ego's acceleration shown as 0 when ``hide_ego_acceleration`` (ego_view); None when
    none of them (everything shown). Line of sight comes first, on every real object: an object the detector
    loses still blocks the view."""
    models: list[Perception] = (
        ([LineOfSight()] if occlusion else [])
        + ([] if rate is None or rate == 0.0 else [PerceptionDropout(rate)])
        + ([EgoAccelerationHidden()] if hide_ego_acceleration else [])
    )
    if not models:
        return None
    return models[0] if len(models) == 1 else Perceptions(tuple(models))


class Occluded:
    """``planner`` shown every observation through ``perception`` (its ``observe``)."""

    def __init__(self, planner: Planner, perception: Perception) -> None:
        self.planner, self.perception = planner, perception

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        return self.planner.plan([self.perception.observe(o) for o in observations], stream_ids)

    def choices(self, stream_ids: Sequence[str]) -> list[Choice | None]:
        """The wrapped planner's report of what it chose (stplug.sim.choices)."""
        return planner_choices(self.planner, stream_ids)

    def end(self, stream_ids: Sequence[str]) -> None:
        end_streams(self.planner, stream_ids)


def shows_everything(perception: Perception | None) -> bool:
    """Whether ``perception`` shows every object (None, or dropout of rate 0)."""
    return perception is None or (isinstance(perception, PerceptionDropout) and perception.rate == 0.0)


def occluded(planner: Planner, perception: Perception | None) -> Planner:
    """``planner`` behind ``perception``; None (or dropout of rate 0): ``planner`` itself."""
    return planner if shows_everything(perception) else Occluded(planner, perception)  # type: ignore[arg-type]


@dataclass
class OccludedLog(Log):
    """A log as the planner's perception shows it: ``observation(frame)`` through ``perception`` (the log's
    own states, which the world, the targets and the scoring read, are the log's)."""

    perception: Perception = PerceptionDropout(0.0)

    def observation(self, frame: int) -> Observation:
        return self.perception.observe(super().observation(frame))


def occluded_logs(logs: Sequence[Log], perception: Perception | None) -> list[Log]:
    """Every log seen through ``perception`` (``OccludedLog``); None (or dropout of rate 0): the logs themselves."""
    if shows_everything(perception):
        return list(logs)
    return [
        OccludedLog(**{f.name: getattr(log, f.name) for f in fields(Log)}, perception=perception)  # type: ignore[arg-type]
        for log in logs
    ]


@dataclass(frozen=True)
class Perceiving:
    """A picklable planner factory: ``factory()`` seen through perception dropout of ``rate`` (None or 0: none),
    with ``occlusion`` line of sight, and with ``hide_ego_acceleration`` the ego's acceleration shown as 0
    (``perception_at``)."""

    factory: Callable[[], Planner]
    rate: float | None = None
    occlusion: bool = False
    hide_ego_acceleration: bool = False

    def __call__(self) -> Planner:
        return occluded(self.factory(), perception_at(self.rate, self.occlusion, self.hide_ego_acceleration))
