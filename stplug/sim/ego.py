"""The ego vehicle: a kinematic bicycle with actuator lags, and a trajectory tracker.

Settings follow nuPlan's (nuplan-devkit's simulation controller and ego model): maximum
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

from ..conventions import DT, EGO_LENGTH, EGO_WIDTH  # noqa: F401 - the ego's box, re-exported for the world
from .geometry import Array, wrap_angle
from .state import EgoStates, rear_axle_to_centre

WHEELBASE = 3.089  # m (nuPlan's Pacifica)
MAX_STEER = np.pi / 3  # rad
ACCEL_TIME_CONSTANT = 0.2  # s
STEER_TIME_CONSTANT = 0.05  # s
MAX_ACCEL = 3.0  # m/s^2
MAX_DECEL = 8.0  # m/s^2
PLAN_DT = DT  # s between plan points (the world's step)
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
        return rear_axle_to_centre(np.array([self.x, self.y]), np.asarray(self.heading))

    @property
    def yaw_rate(self) -> float:
        return self.v * np.tan(self.steer) / WHEELBASE

    def as_states(self) -> EgoStates:
        """This state as a record of shape ()."""
        return EgoStates.from_fields(x=self.x, y=self.y, heading=self.heading, v=self.v, acc=self.a, steer=self.steer)

    def as_array(self) -> Array:
        """This state as a row in EgoStates' layout."""
        return self.as_states().array

    @classmethod
    def from_states(cls, states: EgoStates) -> "EgoState":
        """From a record of shape ()."""
        return cls(
            float(states.x),
            float(states.y),
            float(states.heading),
            float(states.v),
            float(states.acc),
            float(states.steer),
        )


def bicycle_steps(states: EgoStates, accel_cmd: Array, steer_cmd: Array, dt: float) -> EgoStates:
    """The bicycle for B egos at once: states (B,), commands (B,) -> states (B,) after dt."""
    x, y, heading0, v0, a0, steer0 = states.x, states.y, states.heading, states.v, states.acc, states.steer
    a = a0 + (np.clip(accel_cmd, -MAX_DECEL, MAX_ACCEL) - a0) * min(dt / ACCEL_TIME_CONSTANT, 1.0)
    steer = steer0 + (np.clip(steer_cmd, -MAX_STEER, MAX_STEER) - steer0) * min(dt / STEER_TIME_CONSTANT, 1.0)
    v = np.maximum(v0 + a * dt, 0.0)
    mean_v = (v0 + v) / 2
    heading = heading0 + mean_v * np.tan(steer) / WHEELBASE * dt
    mid = (heading0 + heading) / 2
    return EgoStates.from_fields(
        x=x + mean_v * np.cos(mid) * dt,
        y=y + mean_v * np.sin(mid) * dt,
        heading=wrap_angle(heading),
        v=v,
        acc=np.where((v > 0) | (a > 0), a, 0.0),
        steer=steer,
    )


def plan_to_world(plan: Array, state: EgoState) -> Array:
    """An ego-frame plan (T, 3) in the world frame (T, 3)."""
    return plans_to_world(plan[None], state.as_states()[None])[0]


def plans_to_world(plans: Array, states: EgoStates) -> Array:
    """B ego-frame plans (B, T, 3) [x, y, heading] in the world frame, for egos (B,)."""
    c, s = np.cos(states.heading)[:, None], np.sin(states.heading)[:, None]
    x = (c * plans[..., 0] - s * plans[..., 1]) + states.x[:, None]
    y = (s * plans[..., 0] + c * plans[..., 1]) + states.y[:, None]
    return np.stack([x, y, wrap_angle(plans[..., 2] + states.heading[:, None])], axis=-1)


def track(state: EgoState, plan_world: Array, dt: float, elapsed: int = 0) -> EgoState:
    """One tracker step along a world-frame plan (T, 3) made ``elapsed`` steps ago (see ``track_many``)."""
    return EgoState.from_states(track_many(state.as_states()[None], plan_world[None], dt, elapsed)[0])


def track_many(states: EgoStates, plans_world: Array, dt: float, elapsed: int = 0) -> EgoStates:
    """One tracker step for B egos (B,) along world-frame plans (B, T, 3) made ``elapsed`` steps ago.

    The plan is read in time: the point PREVIEW_STEPS ahead sets the speed command
    (distance along the heading / its time), the plan's own speed change the
    feed-forward acceleration; pure pursuit steers towards the first plan point at
    least the lookahead distance ahead.
    """
    plan = plans_world[:, min(elapsed, plans_world.shape[1] - 2) :]
    n = plan.shape[1]
    rows = np.arange(len(states))
    here, heading, v = states.xy, states.heading, states.v
    forward = np.stack([np.cos(heading), np.sin(heading)], -1)
    k = min(PREVIEW_STEPS, n) - 1
    along = np.einsum("btc,bc->bt", plan[..., :2] - here[:, None], forward)  # (B, T)
    v_cmd = np.maximum(along[:, k] / ((k + 1) * PLAN_DT), 0.0)
    speeds = np.linalg.norm(np.diff(plan[..., :2], axis=1), axis=-1) / PLAN_DT
    if speeds.shape[1] > 2 * k:
        a_ff = (speeds[:, k : 2 * k + 1].mean(1) - speeds[:, : k + 1].mean(1)) / ((k + 1) * PLAN_DT)
    else:
        a_ff = np.zeros(len(states))
    accel = np.where((v_cmd < 0.05) & (v < 0.5), -MAX_DECEL, a_ff + SPEED_GAIN * (v_cmd - v))  # hold still
    lookahead = np.maximum(MIN_LOOKAHEAD, v * LOOKAHEAD_TIME)
    reached = along >= lookahead[:, None]
    first = np.where(reached.any(1), reached.argmax(1), n - 1)
    rel = plan[rows, first, :2] - here
    distance = np.linalg.norm(rel, axis=1)
    nothing_ahead = (distance < 0.5) | (along[:, -1] < 0.5)  # keep the plan's heading
    alpha = np.where(
        nothing_ahead,
        wrap_angle(plan[:, min(k, n - 1), 2] - heading),
        wrap_angle(np.arctan2(rel[:, 1], rel[:, 0]) - heading),
    )
    distance = np.where(nothing_ahead, MIN_LOOKAHEAD, distance)
    steer = np.arctan2(2 * WHEELBASE * np.sin(alpha), distance)
    return bicycle_steps(states, accel, steer, dt)
