"""Traffic lights: a light per stop line, its state over the scenario's time, and what vehicles do at it.

A ``TrafficLight`` controls the stop line of one lane (``roadmap.StopLine``: the lane and the arc length s
where vehicles stop) with a timetable of states: GREEN, AMBER or RED from each change time on (s since the
scenario's start; the log's first frame is at -2 s, and before the first change the first state holds). The
light's state applies to the lane with the stop line and to the lane connectors leaving it
(``TrafficLights.states_at``: lane id -> state), which is what a planner sees in ``Observation.traffic_lights``.

Vehicles (log and reactive agents, ``agent_stops``) stop at a red light and at an amber one they can stop for
with at most AGENT_AMBER_DECEL; the expert (stplug.sim.expert) decides stop or go once, when it first sees
amber, and holds the decision. The metric ``red_light_runs`` (stplug.sim.metrics.rules) counts the ego's
front crossing a stop line while its light is red.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .geometry import Array
from .roadmap import RoadMap

GREEN, AMBER, RED = 0, 1, 2
LIGHT_STATES = ("green", "amber", "red")  # name of each state, by its value
UNCONTROLLED = -1  # the state of a lane without a light (features)
AGENT_AMBER_DECEL = 4.0  # m/s^2: an agent stops at amber if it needs no harder braking than this
STOP_LINE_GAP = 0.5  # m an agent's front keeps before the stop line when it stops
STOP_LINE_SEARCH = 80.0  # m of an agent's path ahead searched for a stop line
STOP_LINE_LATERAL = 1.5  # m: a stop line this far from an agent's path is not on it
STOP_LINE_HEADING = 0.5  # rad: a path crossing the stop line further from its lane's heading is not stopped by it


class TrafficLightError(ValueError):
    """A light timetable or placement that makes no sense (says what was expected and found)."""


@dataclass(frozen=True)
class TrafficLight:
    """The light of one lane's stop line: ``states[k]`` holds from ``times[k]`` (s) on, times increasing."""

    lane: int  # lane id of the stop line (roadmap.StopLine.lane)
    times: tuple[float, ...]  # (K,) s since the scenario's start, increasing
    states: tuple[int, ...]  # (K,) GREEN / AMBER / RED

    def __post_init__(self) -> None:
        if len(self.times) != len(self.states) or not self.times:
            raise TrafficLightError(
                f"light of lane {self.lane}: needs as many change times as states, at least one; "
                f"got {len(self.times)} times and {len(self.states)} states"
            )
        if any(b <= a for a, b in zip(self.times, self.times[1:])):
            raise TrafficLightError(f"light of lane {self.lane}: change times must increase, got {self.times}")
        unknown = [s for s in self.states if s not in (GREEN, AMBER, RED)]
        if unknown:
            raise TrafficLightError(
                f"light of lane {self.lane}: states are GREEN {GREEN}, AMBER {AMBER}, RED {RED}; got {unknown}"
            )

    def state_at(self, t: float | Array) -> Array:
        """The state (int, shaped like t) at time(s) t (s since the scenario's start)."""
        k = np.searchsorted(np.asarray(self.times), np.asarray(t, float), side="right") - 1
        return np.asarray(self.states)[np.maximum(k, 0)]


@dataclass(frozen=True)
class StopPoint:
    """Where a light's stop line is: the lane centreline's point at the stop line and its heading there."""

    lane: int
    xy: Array  # (2,) m, world frame
    heading: float  # rad
    half_width: float  # m, half the lane's width


@dataclass(frozen=True)
class TrafficLights:
    """Every light of a scenario (at most one per lane)."""

    lights: tuple[TrafficLight, ...]

    def __post_init__(self) -> None:
        lanes = [light.lane for light in self.lights]
        if len(set(lanes)) != len(lanes):
            raise TrafficLightError(f"at most one light per lane; lanes {sorted(lanes)} repeat")

    def check(self, roadmap: RoadMap) -> "TrafficLights":
        """Raise TrafficLightError for a light on a lane without a stop line of ``roadmap``."""
        lines = {line.lane for line in roadmap.stop_lines}
        for light in self.lights:
            if light.lane not in lines:
                raise TrafficLightError(
                    f"map {roadmap.name!r}: a light on lane {light.lane}, which has no stop line "
                    f"(stop lines on lanes {sorted(lines)})"
                )
        return self

    def states_at(self, t: float, roadmap: RoadMap) -> dict[int, int]:
        """Lane id -> state at time t (s): each light's lane and the connectors that leave it."""
        out: dict[int, int] = {}
        for light in self.lights:
            state = int(light.state_at(t))
            out[light.lane] = state
            for succ in roadmap.lanes[light.lane].successors:
                if roadmap.lanes[succ].is_connector:
                    out[succ] = state
        return out

    def stop_points(self, roadmap: RoadMap) -> list[StopPoint]:
        """Each light's stop point, in the order of ``lights``."""
        lines = {line.lane: line.s for line in roadmap.stop_lines}
        out = []
        for light in self.lights:
            lane = roadmap.lanes[light.lane]
            xy, heading = lane.centerline.interpolate(lines[light.lane])
            out.append(StopPoint(light.lane, np.asarray(xy, float), float(heading), lane.width / 2))
        return out


def lights_at(lights: TrafficLights | None, t: float, roadmap: RoadMap) -> dict[int, int]:
    """``lights.states_at(t, roadmap)``; {} for a scenario without lights."""
    return {} if lights is None else lights.states_at(t, roadmap)


def stop_line_ahead(paths: Array, s: Array, point: StopPoint, spacing: float) -> Array:
    """Arc length (m) along each path (A, P, 2), sampled every ``spacing`` m, where it crosses ``point``'s stop
    line, searched from s (A,) m to STOP_LINE_SEARCH m ahead; nan where it does not."""
    n = paths.shape[1]
    base = np.floor(np.maximum(s, 0.0) / spacing).astype(int)
    offsets = np.arange(int(STOP_LINE_SEARCH / spacing) + 1)
    idx = np.minimum(base[:, None] + offsets[None], n - 2)  # (A, L)
    rows = np.arange(len(s))[:, None]
    a, b = paths[rows, idx], paths[rows, idx + 1]
    seg = b - a
    length = np.maximum(np.linalg.norm(seg, axis=-1), 1e-9)
    direction = seg / length[..., None]
    rel = point.xy - a
    along = (rel * direction).sum(-1)
    lateral = np.abs(rel[..., 0] * direction[..., 1] - rel[..., 1] * direction[..., 0])
    heading = np.arctan2(direction[..., 1], direction[..., 0])
    aligned = np.cos(heading - point.heading) > np.cos(STOP_LINE_HEADING)
    hit = (along >= 0) & (along < length) & (lateral < STOP_LINE_LATERAL) & aligned
    first = hit.argmax(axis=1)
    found = hit.any(axis=1)
    r = np.arange(len(s))
    at = idx[r, first] * spacing + along[r, first]
    return np.where(found, at, np.nan)


def agent_stops(
    paths: Array,
    s: Array,
    v: Array,
    half_length: Array,
    scene: Array,
    lights: Sequence[TrafficLights | None],
    roadmaps: Sequence[RoadMap],
    t: float,
    spacing: float,
) -> Array:
    """Distance (m) from each vehicle's front (A,) to the point it stops at for a light ahead, inf where none:
    a red light, or an amber one it can stop for at AGENT_AMBER_DECEL; a vehicle whose front is past the line
    goes on. Paths (A, P, 2) every ``spacing`` m, s (A,) m along them at the box centre, v (A,) m/s, scene (A,)
    indexes ``lights`` and ``roadmaps``; t s since the scenario's start."""
    out = np.full(len(s), np.inf)
    for k, scene_lights in enumerate(lights):
        if scene_lights is None:
            continue
        members = np.flatnonzero(scene == k)
        if len(members) == 0:
            continue
        for light, point in zip(scene_lights.lights, scene_lights.stop_points(roadmaps[k])):
            state = int(light.state_at(t))
            if state == GREEN:
                continue
            at = stop_line_ahead(paths[members], s[members], point, spacing)
            front = s[members] + half_length[members]
            distance = at - front  # nan: not on the path
            ahead = np.isfinite(distance) & (distance > 0)
            if state == AMBER:
                ahead &= v[members] ** 2 <= 2 * AGENT_AMBER_DECEL * np.maximum(distance - STOP_LINE_GAP, 1e-3)
            stop = np.where(ahead, np.maximum(distance - STOP_LINE_GAP, 0.0), np.inf)
            out[members] = np.minimum(out[members], stop)
    return out


__all__ = [
    "AMBER",
    "GREEN",
    "LIGHT_STATES",
    "RED",
    "UNCONTROLLED",
    "StopPoint",
    "TrafficLight",
    "TrafficLightError",
    "TrafficLights",
    "agent_stops",
    "lights_at",
    "stop_line_ahead",
]
