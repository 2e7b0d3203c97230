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

from .geometry import Array, wrap_angle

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


def bicycle_steps(states: Array, accel_cmd: Array, steer_cmd: Array, dt: float) -> Array:
    """The bicycle for B egos at once: states (B, 6) [x, y, heading, v, a, steer], commands (B,) -> (B, 6)."""
    x, y, heading0, v0, a0, steer0 = states.T
    a = a0 + (np.clip(accel_cmd, -MAX_DECEL, MAX_ACCEL) - a0) * min(dt / ACCEL_TIME_CONSTANT, 1.0)
    steer = steer0 + (np.clip(steer_cmd, -MAX_STEER, MAX_STEER) - steer0) * min(dt / STEER_TIME_CONSTANT, 1.0)
    v = np.maximum(v0 + a * dt, 0.0)
    mean_v = (v0 + v) / 2
    heading = heading0 + mean_v * np.tan(steer) / WHEELBASE * dt
    mid = (heading0 + heading) / 2
    return np.stack([x + mean_v * np.cos(mid) * dt, y + mean_v * np.sin(mid) * dt, wrap_angle(heading), v,
                     np.where((v > 0) | (a > 0), a, 0.0), steer], axis=1)


def plan_to_world(plan: Array, state: EgoState) -> Array:
    """An ego-frame plan (T, 3) in the world frame (T, 3)."""
    return plans_to_world(plan[None], state.as_array()[None])[0]


def plans_to_world(plans: Array, states: Array) -> Array:
    """B ego-frame plans (B, T, 3) in the world frame, egos (B, 6) [x, y, heading, ...]."""
    c, s = np.cos(states[:, 2])[:, None], np.sin(states[:, 2])[:, None]
    x = (c * plans[..., 0] - s * plans[..., 1]) + states[:, None, 0]
    y = (s * plans[..., 0] + c * plans[..., 1]) + states[:, None, 1]
    return np.stack([x, y, wrap_angle(plans[..., 2] + states[:, None, 2])], axis=-1)


def track(state: EgoState, plan_world: Array, dt: float, elapsed: int = 0) -> EgoState:
    """One tracker step along a world-frame plan (T, 3) made ``elapsed`` steps ago (see ``track_many``)."""
    return EgoState(*track_many(state.as_array()[None], plan_world[None], dt, elapsed)[0])


def track_many(states: Array, plans_world: Array, dt: float, elapsed: int = 0) -> Array:
    """One tracker step for B egos (B, 6) along world-frame plans (B, T, 3) made ``elapsed`` steps ago.

    The plan is read in time: the point PREVIEW_STEPS ahead sets the speed command
    (distance along the heading / its time), the plan's own speed change the
    feed-forward acceleration; pure pursuit steers towards the first plan point at
    least the lookahead distance ahead.
    """
    plan = plans_world[:, min(elapsed, plans_world.shape[1] - 2):]
    n = plan.shape[1]
    rows = np.arange(len(states))
    here, heading, v = states[:, :2], states[:, 2], states[:, 3]
    forward = np.stack([np.cos(heading), np.sin(heading)], -1)
    k = min(PREVIEW_STEPS, n) - 1
    along = np.einsum("btc,bc->bt", plan[..., :2] - here[:, None], forward)  # (B, T)
    v_cmd = np.maximum(along[:, k] / ((k + 1) * PLAN_DT), 0.0)
    speeds = np.linalg.norm(np.diff(plan[..., :2], axis=1), axis=-1) / PLAN_DT
    if speeds.shape[1] > 2 * k:
        a_ff = (speeds[:, k: 2 * k + 1].mean(1) - speeds[:, : k + 1].mean(1)) / ((k + 1) * PLAN_DT)
    else:
        a_ff = np.zeros(len(states))
    accel = np.where((v_cmd < 0.05) & (v < 0.5), -MAX_DECEL, a_ff + SPEED_GAIN * (v_cmd - v))  # hold still
    lookahead = np.maximum(MIN_LOOKAHEAD, v * LOOKAHEAD_TIME)
    reached = along >= lookahead[:, None]
    first = np.where(reached.any(1), reached.argmax(1), n - 1)
    rel = plan[rows, first, :2] - here
    distance = np.linalg.norm(rel, axis=1)
    nothing_ahead = (distance < 0.5) | (along[:, -1] < 0.5)  # keep the plan's heading
    alpha = np.where(nothing_ahead, wrap_angle(plan[:, min(k, n - 1), 2] - heading),
                     wrap_angle(np.arctan2(rel[:, 1], rel[:, 0]) - heading))
    distance = np.where(nothing_ahead, MIN_LOOKAHEAD, distance)
    steer = np.arctan2(2 * WHEELBASE * np.sin(alpha), distance)
    return bicycle_steps(states, accel, steer, dt)
