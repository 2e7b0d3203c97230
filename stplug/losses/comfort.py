"""Comfort loss: a differentiable hinge on nuPlan's comfort limits.

From trajectory points p_t (..., T, 2) at spacing dt and, optionally, their
headings psi_t (..., T) (unwrapped here: each step's change is wrapped into
(-pi, pi], so crossing +-pi is not a jump):

    speed        v      = |p_{t+1} - p_t| / dt                      (T-1, half steps)
    yaw rate     omega  = wrap(psi_{t+1} - psi_t) / dt              (T-1, half steps)
    lon. acc.    a_lon  = (v_{t+1} - v_t) / dt                      (T-2)
    lat. acc.    a_lat  = v * omega (the paper's code's definition)  (T-1)
    yaw acc.     alpha  = (omega_{t+1} - omega_t) / dt              (T-2)
    lon. jerk    j_lon  = (a_lon_{t+1} - a_lon_t) / dt              (T-3)
    jerk mag.    j      = (|a|_{t+1} - |a|_t) / dt, |a| = hypot(a_lon, a_lat at the same steps)

Without headings, psi is the direction of travel of each step, and the yaw
terms are one step shorter. The loss per trajectory is, as in the paper,
sum over the seven limits of mean_t relu(excess).

That is ``smoothing="none"``, the paper's finite differences. The default,
``smoothing="nuplan"``, first applies nuPlan's own Savitzky-Golay filters (the
ones its comfort metric applies, stplug.savgol), all points on one grid:

    velocity     (vx, vy) = SG'(x), SG'(y)            window 5, order 2
    psi          heading, else the direction of the velocity
    yaw rate     SG'(psi)  window 5, order 2;  yaw acc.  SG''(psi)  window 5, order 3
    lon. acc.    SG'(|v|)  window 8, order 2;  lat. acc. SG(|v| yaw rate)  window 8, order 2
    jerks        SG'(lon. acc.), SG'(|a|)       window 15, order 2

Why it is the default: a learned planner's points carry centimetres of noise,
which three finite differences at 0.1 s turn into jerks of hundreds of m/s^3;
unfiltered, that noise, not the plan's real dynamics, dominates the loss (by orders of
magnitude over the imitation loss).
"""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor

from ..conventions import COMFORT_TERMS, DT, NUPLAN_LIMITS, ComfortLimits
from ..savgol import ACC_ORDER, ACC_WINDOW, JERK_ORDER, JERK_WINDOW, YAW_ACC_ORDER, YAW_ORDER, YAW_WINDOW, savgol_matrix

DEFAULT_DT = DT  # s, nuPlan's and Pluto's trajectory spacing
Smoothing = Literal["nuplan", "none"]
# steps on either side of a point that its filtered (nuPlan) or finite-difference (raw) signals read
FILTER_REACH = (YAW_WINDOW + ACC_WINDOW + JERK_WINDOW) // 2 + 1
RAW_REACH = 3
_EPS = 1e-9  # squared units of the rooted quantity; keeps sqrt differentiable at rest


TERMS = COMFORT_TERMS


def wrap_angle(angle: Tensor) -> Tensor:
    """Angles wrapped into (-pi, pi], differentiably."""
    return torch.atan2(torch.sin(angle), torch.cos(angle))


def unwrap(heading: Tensor) -> Tensor:
    """Headings (..., T) made continuous: each step's change wrapped into (-pi, pi]."""
    steps = wrap_angle(heading.diff(dim=-1))
    return torch.cat([heading[..., :1], heading[..., :1] + steps.cumsum(dim=-1)], dim=-1)


def _midpoint(x: Tensor) -> Tensor:
    return 0.5 * (x[..., 1:] + x[..., :-1])


def _check(xy: Tensor, heading: Tensor | None) -> None:
    if xy.shape[-1] != 2:
        raise ValueError(f"comfort needs positions (..., T, 2), got shape {tuple(xy.shape)}")
    if xy.shape[-2] < 4:
        raise ValueError(f"comfort needs at least 4 trajectory points for jerk, got {xy.shape[-2]}")
    if heading is not None and heading.shape != xy.shape[:-1]:
        raise ValueError(f"heading shape {tuple(heading.shape)} does not match positions {tuple(xy.shape[:-1])}")


def kinematics(xy: Tensor, heading: Tensor | None = None, dt: float = DEFAULT_DT) -> dict[str, Tensor]:
    """The signals the limits apply to, each (..., T_k) along its own time grid.

    xy (..., T, 2) positions in m; heading (..., T) in rad or None.
    """
    _check(xy, heading)
    step = xy.diff(dim=-2)  # (..., T-1, 2)
    speed = torch.sqrt((step**2).sum(-1) + _EPS) / dt  # (..., T-1) at half steps
    if heading is not None:
        psi = unwrap(heading)  # (..., T) at the points
        yaw_rate = psi.diff(dim=-1) / dt  # (..., T-1) at half steps, aligned with speed
        lat_acc_half = speed * yaw_rate
        lat_acc = _midpoint(lat_acc_half)  # (..., T-2) at the points 1..T-2
    else:
        psi = unwrap(torch.atan2(step[..., 1], step[..., 0]))  # (..., T-1) at half steps
        yaw_rate = psi.diff(dim=-1) / dt  # (..., T-2) at the points 1..T-2
        lat_acc_half = lat_acc = _midpoint(speed) * yaw_rate
    lon_acc = speed.diff(dim=-1) / dt  # (..., T-2) at the points 1..T-2
    acc_mag = torch.sqrt(lon_acc**2 + lat_acc**2 + _EPS)
    return {
        "speed": speed,
        "yaw_rate": yaw_rate,
        "yaw_acc": yaw_rate.diff(dim=-1) / dt,
        "lon_acc": lon_acc,
        "lat_acc": lat_acc_half,
        "lon_jerk": lon_acc.diff(dim=-1) / dt,
        "jerk": acc_mag.diff(dim=-1) / dt,
    }


def _filter(x: Tensor, window: int, order: int, deriv: int = 0, dt: float = 1.0) -> Tensor:
    """Savitzky-Golay along the last axis of x (..., T), as a fixed linear map."""
    matrix = torch.tensor(savgol_matrix(x.shape[-1], window, order, deriv, dt), dtype=x.dtype, device=x.device)
    return x @ matrix.T


def filtered_kinematics(xy: Tensor, heading: Tensor | None = None, dt: float = DEFAULT_DT) -> dict[str, Tensor]:
    """The signals after nuPlan's comfort filters (module docstring), each (..., T) on the points' grid."""
    _check(xy, heading)
    vx = _filter(xy[..., 0], YAW_WINDOW, YAW_ORDER, 1, dt)
    vy = _filter(xy[..., 1], YAW_WINDOW, YAW_ORDER, 1, dt)
    speed = torch.sqrt(vx**2 + vy**2 + _EPS)
    psi = unwrap(heading if heading is not None else torch.atan2(vy, vx))
    yaw_rate = _filter(psi, YAW_WINDOW, YAW_ORDER, 1, dt)
    lon_acc = _filter(speed, ACC_WINDOW, ACC_ORDER, 1, dt)
    lat_acc = _filter(speed * yaw_rate, ACC_WINDOW, ACC_ORDER)
    return {
        "speed": speed,
        "yaw_rate": yaw_rate,
        "yaw_acc": _filter(psi, YAW_WINDOW, YAW_ACC_ORDER, 2, dt),
        "lon_acc": lon_acc,
        "lat_acc": lat_acc,
        "lon_jerk": _filter(lon_acc, JERK_WINDOW, JERK_ORDER, 1, dt),
        "jerk": _filter(torch.sqrt(lon_acc**2 + lat_acc**2 + _EPS), JERK_WINDOW, JERK_ORDER, 1, dt),
    }


def excess_series(
    xy: Tensor,
    heading: Tensor | None = None,
    dt: float = DEFAULT_DT,
    limits: ComfortLimits = NUPLAN_LIMITS,
    smoothing: Smoothing = "nuplan",
) -> dict[str, Tensor]:
    """Per limit, relu(signal beyond the limit) at every step of that signal's grid, each (..., T_k)."""
    if smoothing not in ("nuplan", "none"):
        raise ValueError(f"smoothing must be 'nuplan' or 'none', got {smoothing!r}")
    k = filtered_kinematics(xy, heading, dt) if smoothing == "nuplan" else kinematics(xy, heading, dt)
    return {
        "lon_acc_max": F.relu(k["lon_acc"] - limits.lon_acc_max),
        "lon_acc_min": F.relu(limits.lon_acc_min - k["lon_acc"]),
        "lat_acc": F.relu(k["lat_acc"].abs() - limits.lat_acc),
        "yaw_acc": F.relu(k["yaw_acc"].abs() - limits.yaw_acc),
        "yaw_rate": F.relu(k["yaw_rate"].abs() - limits.yaw_rate),
        "lon_jerk": F.relu(k["lon_jerk"].abs() - limits.lon_jerk),
        "jerk": F.relu(k["jerk"].abs() - limits.jerk),
    }


def comfort_excess(
    xy: Tensor,
    heading: Tensor | None = None,
    dt: float = DEFAULT_DT,
    limits: ComfortLimits = NUPLAN_LIMITS,
    smoothing: Smoothing = "nuplan",
) -> dict[str, Tensor]:
    """Per-limit mean hinge over time, each (...,)."""
    return {name: e.mean(-1) for name, e in excess_series(xy, heading, dt, limits, smoothing).items()}


def relative_comfort_loss(
    xy: Tensor,
    target_xy: Tensor,
    heading: Tensor | None = None,
    target_heading: Tensor | None = None,
    valid: Tensor | None = None,
    dt: float = DEFAULT_DT,
    limits: ComfortLimits = NUPLAN_LIMITS,
    smoothing: Smoothing = "none",
) -> Tensor:
    """The comfort term of LHPF's code: discomfort the ground truth does not show, (...,).

    Per limit and step, e = relu(excess)^2 of the prediction and of the ground truth (the same
    kinematics on both); the loss is the sum over the seven limits of the mean over steps of
    smooth-L1(e_pred, e_gt). A plan exactly as (un)comfortable as the expert's costs nothing, so the
    term never pulls a manoeuvre the expert makes (a lane change, a turn) towards driving straight.
    ``valid`` (..., T) marks ground-truth points that exist; a step whose derivatives reach an
    invalid point is not compared (the reach of the filters, or of three differences, is masked).
    """
    pred = excess_series(xy, heading, dt, limits, smoothing)
    truth = excess_series(target_xy, target_heading, dt, limits, smoothing)
    keep = None
    if valid is not None:
        reach = FILTER_REACH if smoothing == "nuplan" else RAW_REACH
        # a step is kept when no invalid point lies within ``reach`` of it
        invalid = (~valid.bool()).to(xy.dtype).reshape(-1, 1, valid.shape[-1])  # (N, 1, T)
        near = F.max_pool1d(invalid, 2 * reach + 1, stride=1, padding=reach)[:, 0].reshape(valid.shape)
        keep = near < 0.5
    total = xy.new_zeros(xy.shape[:-2])
    for name in pred:
        per_step = F.smooth_l1_loss(pred[name] ** 2, truth[name] ** 2, reduction="none")
        if keep is None:
            total = total + per_step.mean(-1)
        else:
            weight = keep[..., : per_step.shape[-1]].to(per_step.dtype)
            total = total + (per_step * weight).sum(-1) / weight.sum(-1).clamp(min=1.0)
    return total


def comfort_loss(
    xy: Tensor,
    heading: Tensor | None = None,
    dt: float = DEFAULT_DT,
    limits: ComfortLimits = NUPLAN_LIMITS,
    smoothing: Smoothing = "nuplan",
) -> Tensor:
    """Sum over the seven limits of the mean hinge: (...,)."""
    return torch.stack(list(comfort_excess(xy, heading, dt, limits, smoothing).values())).sum(0)


def heading_from_channels(trajectory: Tensor, channels: tuple[str, ...]) -> Tensor | None:
    """The heading (..., T) from 'heading'/'yaw' or 'cos'+'sin' channels, else None."""
    for name in ("heading", "yaw"):
        if name in channels:
            return trajectory[..., channels.index(name)]
    if "cos" in channels and "sin" in channels:
        return torch.atan2(trajectory[..., channels.index("sin")], trajectory[..., channels.index("cos")])
    return None
