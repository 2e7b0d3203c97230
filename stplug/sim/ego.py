"""The ego vehicle: a kinematic bicycle with actuator lags, and a trajectory tracker.

Settings follow nuPlan's (../shared/reference/nuplan-metrics.md): maximum
steering pi/3, acceleration time constant 0.2 s, steering time constant
0.05 s. The tracker plays the role of nuPlan's LQR: longitudinally a
proportional speed controller with the plan's acceleration as feed-forward,
laterally pure pursuit on the plan with a heading-error term. It tracks a
plan given as (T, 3) [x, y, heading] at PLAN_DT steps in the ego frame at
planning time (x forward, y left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import Array, from_frame, wrap_angle

WHEELBASE = 3.089  # m (nuPlan's Pacifica)
EGO_LENGTH = 5.176  # m
EGO_WIDTH = 2.297  # m
REAR_AXLE_TO_CENTER = 1.461  # m
MAX_STEER = np.pi / 3  # rad
ACCEL_TIME_CONSTANT = 0.2  # s
STEER_TIME_CONSTANT = 0.05  # s
MAX_ACCEL = 3.0  # m/s^2
MAX_DECEL = 8.0  # m/s^2
PLAN_DT = 0.1  # s between plan points
PLAN_STEPS = 80  # 8 s
SPEED_GAIN = 2.0  # 1/s, longitudinal feedback
PREVIEW_STEPS = 5  # plan points (0.5 s) ahead that set the speed command
LOOKAHEAD_TIME = 0.6  # s of the plan ahead the pure-pursuit point is taken at
MIN_LOOKAHEAD = 4.0  # m


@dataclass(frozen=True)
class EgoState:
    """Rear-axle pose and dynamics (world frame)."""

    x: float
    y: float
    heading: float
    v: float  # m/s
    a: float = 0.0  # m/s^2 (actual, after the actuator lag)
    steer: float = 0.0  # rad

    @property
    def center(self) -> Array:
        return np.array([self.x + REAR_AXLE_TO_CENTER * np.cos(self.heading),
                         self.y + REAR_AXLE_TO_CENTER * np.sin(self.heading)])

    @property
    def yaw_rate(self) -> float:
        return self.v * np.tan(self.steer) / WHEELBASE

    def as_array(self) -> Array:
        return np.array([self.x, self.y, self.heading, self.v, self.a, self.steer])


def bicycle_step(state: EgoState, accel_cmd: float, steer_cmd: float, dt: float) -> EgoState:
    """Advance the kinematic bicycle with first-order actuator lags."""
    a = state.a + (np.clip(accel_cmd, -MAX_DECEL, MAX_ACCEL) - state.a) * min(dt / ACCEL_TIME_CONSTANT, 1.0)
    steer = state.steer + (np.clip(steer_cmd, -MAX_STEER, MAX_STEER) - state.steer) * min(dt / STEER_TIME_CONSTANT, 1.0)
    v = max(state.v + a * dt, 0.0)
    mean_v = (state.v + v) / 2
    heading = state.heading + mean_v * np.tan(steer) / WHEELBASE * dt
    mid = (state.heading + heading) / 2
    return EgoState(state.x + mean_v * np.cos(mid) * dt, state.y + mean_v * np.sin(mid) * dt,
                    float(wrap_angle(heading)), v, a if v > 0 or a > 0 else 0.0, steer)


def plan_to_world(plan: Array, state: EgoState) -> Array:
    """An ego-frame plan (T, 3) in the world frame (T, 3)."""
    xy, heading = from_frame(plan[:, :2], plan[:, 2], np.array([state.x, state.y]), state.heading)
    return np.concatenate([xy, heading[:, None]], axis=1)


def track(state: EgoState, plan_world: Array, dt: float, elapsed: int = 0) -> EgoState:
    """One tracker step along a world-frame plan (T, 3) made ``elapsed`` steps ago.

    The plan is read in time: the point PREVIEW_STEPS ahead sets the speed command
    (distance along the heading / its time), the plan's own speed change the
    feed-forward acceleration; pure pursuit steers towards the first plan point at
    least the lookahead distance ahead.
    """
    plan = plan_world[min(elapsed, len(plan_world) - 2):]
    here = np.array([state.x, state.y])
    forward = np.array([np.cos(state.heading), np.sin(state.heading)])
    k = min(PREVIEW_STEPS, len(plan)) - 1
    along = (plan[:, :2] - here) @ forward  # (T,)
    v_cmd = max(float(along[k]) / ((k + 1) * PLAN_DT), 0.0)
    speeds = np.linalg.norm(np.diff(plan[:, :2], axis=0), axis=1) / PLAN_DT
    a_ff = float(speeds[k: 2 * k + 1].mean() - speeds[: k + 1].mean()) / ((k + 1) * PLAN_DT) if len(speeds) > 2 * k else 0.0
    accel = a_ff + SPEED_GAIN * (v_cmd - state.v)
    if v_cmd < 0.05 and state.v < 0.5:
        accel = -MAX_DECEL  # hold still
    lookahead = max(MIN_LOOKAHEAD, state.v * LOOKAHEAD_TIME)
    ahead = np.flatnonzero(along >= lookahead)
    target = plan[ahead[0], :2] if len(ahead) else plan[-1, :2]
    rel = target - here
    distance = float(np.linalg.norm(rel))
    if distance < 0.5 or (along[-1] < 0.5):  # nothing ahead: keep the plan's heading
        alpha = float(wrap_angle(plan[min(k, len(plan) - 1), 2] - state.heading))
        distance = MIN_LOOKAHEAD
    else:
        alpha = float(wrap_angle(np.arctan2(rel[1], rel[0]) - state.heading))
    steer = float(np.arctan2(2 * WHEELBASE * np.sin(alpha), distance))
    return bicycle_step(state, accel, steer, dt)
