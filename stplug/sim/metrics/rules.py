"""Traffic rules the CLS does not score, reported beside it: red-light runs.

nuPlan's CLS has no red-light term (its lights enter only through the agents); Waymax-style simulators count
red-light runs separately. ``red_light_runs`` is the number of times the ego's front (the middle of its front
bumper) crosses a stop line that has a light (stplug.sim.traffic_lights) while that light is red: moving from
before the line to on or past it between two consecutive states, within the lane's half width plus
RED_LIGHT_LATERAL_MARGIN of the lane's centre, heading within 90 degrees of the lane's. A scenario without
lights has no value (the tables say "n/a").
"""

from __future__ import annotations

import numpy as np

from ...conventions import DT
from ..ego import EGO_LENGTH
from ..geometry import Array
from ..state import EgoStates
from ..traffic_lights import RED, TrafficLights
from .base import RolloutRecord, register_metric

RED_LIGHT_LATERAL_MARGIN = 0.5  # m beyond the lane's half width where crossing a stop line still counts


def ego_front(ego: EgoStates) -> Array:
    """The middle of the ego's front bumper (N, 2), m, world frame, from its rear-axle states (N,)."""
    direction = np.stack([np.cos(ego.heading), np.sin(ego.heading)], -1)
    return ego.centre + EGO_LENGTH / 2 * direction


def red_light_crossings(ego: EgoStates, lights: TrafficLights, roadmap, times: Array) -> list[tuple[int, int]]:
    """(state index, lane) of each crossing of a stop line by the ego's front while its light is red: ego (N,)
    states at ``times`` (N,) s since the scenario's start; the state index is the first on or past the line."""
    front = ego_front(ego)
    heading = np.asarray(ego.heading, float)
    out = []
    for light, point in zip(lights.lights, lights.stop_points(roadmap)):
        along_dir = np.array([np.cos(point.heading), np.sin(point.heading)])
        rel = front - point.xy
        along = rel @ along_dir
        lateral = np.abs(rel[:, 0] * along_dir[1] - rel[:, 1] * along_dir[0])
        aligned = np.cos(heading - point.heading) > 0
        crossed = np.flatnonzero((along[:-1] < 0) & (along[1:] >= 0)) + 1
        for k in crossed:
            near = lateral[k] <= point.half_width + RED_LIGHT_LATERAL_MARGIN
            if near and aligned[k] and int(light.state_at(times[k])) == RED:
                out.append((int(k), light.lane))
    return out


@register_metric("red_light_runs", "reported")
def red_light_runs(record: RolloutRecord) -> float | None:
    """How many times the ego's front crossed a stop line on red (see the module docstring); None without lights."""
    if record.lights is None:
        return None
    times = np.arange(len(record.ego)) * DT
    return float(len(red_light_crossings(record.ego, record.lights, record.roadmap, times)))


RULE_METRICS = ("red_light_runs",)

__all__ = ["RED_LIGHT_LATERAL_MARGIN", "RULE_METRICS", "ego_front", "red_light_crossings", "red_light_runs"]
