"""nuPlan's numbers that the core and the embedded world both use, defined once (imports nothing).

The core's comfort loss and stplug.sim's comfort metric apply the same limits;
trajectories, logs and the closed loop share one time step; the expert and the
TTC metric share one bound; the core's clearance loss and the world's metrics the ego's box.
"""

from __future__ import annotations

from dataclasses import dataclass

DT = 0.1  # s: nuPlan's 10 Hz; the spacing of logs, closed-loop steps and planned trajectories
TTC_BOUND = 0.95  # s: nuPlan's time-to-collision threshold
EGO_LENGTH = 5.176  # m (nuPlan's Pacifica)
EGO_WIDTH = 2.297  # m
REAR_AXLE_TO_CENTER = 1.461  # m the box's centre lies ahead of the rear axle (the ego's reference point)


@dataclass(frozen=True)
class ComfortLimits:
    """nuPlan's ego_is_comfortable bounds (the paper's comfort-loss table)."""

    lon_acc_min: float = -4.05  # m/s^2
    lon_acc_max: float = 2.40  # m/s^2
    lat_acc: float = 4.89  # m/s^2, absolute
    yaw_acc: float = 1.93  # rad/s^2, absolute
    yaw_rate: float = 0.95  # rad/s, absolute
    lon_jerk: float = 4.13  # m/s^3, absolute
    jerk: float = 8.37  # m/s^3, absolute magnitude


NUPLAN_LIMITS = ComfortLimits()
COMFORT_TERMS = ("lon_acc_max", "lon_acc_min", "lat_acc", "yaw_acc", "yaw_rate", "lon_jerk", "jerk")
