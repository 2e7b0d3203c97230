"""The speed-profile term (stplug.losses.speed) on hand-computed cases and as PlanningLoss adds it."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from stplug.candidates import Candidates
from stplug.losses import PlanningLoss, speed_profile_loss, step_speeds

DT = 0.1  # s between points
T = 30  # points


def straight_at(speed: float, lateral: float = 0.0, steps: int = T) -> torch.Tensor:
    """(steps, 2): constant ``speed`` (m/s) along x from one step ahead of the origin, offset ``lateral`` in y."""
    x = speed * DT * torch.arange(1, steps + 1, dtype=torch.float64)
    return torch.stack([x, torch.full_like(x, lateral)], -1)


def test_step_speeds_of_a_constant_speed_path() -> None:
    xy = straight_at(7.0)
    assert torch.allclose(step_speeds(xy, DT), torch.full((T - 1,), 7.0, dtype=torch.float64), atol=1e-6)
    with pytest.raises(ValueError, match=r"positions \(\.\.\., T >= 2, 2\)"):
        step_speeds(torch.zeros(5, 3))


def test_speed_profile_loss_is_smooth_l1_of_the_speed_gap() -> None:
    pred, truth = straight_at(5.4)[None], straight_at(3.2)[None]  # the gap seen on the backbone: 2.2 m/s
    expected = F.smooth_l1_loss(torch.tensor(5.4), torch.tensor(3.2))  # 2.2 - 0.5
    assert float(speed_profile_loss(pred, truth, dt=DT)) == pytest.approx(float(expected), abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(speed=st.floats(0.0, 30.0), lateral=st.floats(-5.0, 5.0), turn=st.floats(-3.0, 3.0))
def test_a_path_of_the_same_speeds_costs_nothing_whatever_its_shape(speed: float, lateral: float, turn: float) -> None:
    """The term is on speeds only: a shifted or rotated path driven at the target's speeds costs 0."""
    truth = straight_at(speed)
    rotation = torch.tensor(
        [
            [torch.cos(torch.tensor(turn)), -torch.sin(torch.tensor(turn))],
            [torch.sin(torch.tensor(turn)), torch.cos(torch.tensor(turn))],
        ],
        dtype=torch.float64,
    )
    pred = truth @ rotation.T + torch.tensor([0.0, lateral], dtype=torch.float64)
    assert float(speed_profile_loss(pred[None], truth[None], dt=DT)) == pytest.approx(0.0, abs=1e-5)


def test_invalid_target_points_are_not_compared() -> None:
    truth = straight_at(4.0)[None]
    pred = truth.clone()
    pred[0, 20:] += 100.0  # wild after step 20
    valid = torch.ones(1, T, dtype=torch.bool)
    valid[0, 20:] = False  # ... where the target does not exist
    assert float(speed_profile_loss(pred, truth, valid, DT)) == pytest.approx(0.0, abs=1e-6)
    assert float(speed_profile_loss(pred, truth, None, DT)) > 1.0
    with pytest.raises(ValueError, match="valid must be"):
        speed_profile_loss(pred, truth, valid[:, :5], DT)
    with pytest.raises(ValueError, match="differ"):
        speed_profile_loss(pred[:, :5], truth, None, DT)


def test_planning_loss_ties_the_plan_start_to_the_present_speed_through_the_origin() -> None:
    """With the origin in front, a plan at the right speed that starts one step too far ahead is caught."""
    truth = straight_at(3.2)  # (T, 2): what the ego at 3.2 m/s drives
    rushed = truth + torch.tensor([2.2 * DT, 0.0], dtype=torch.float64)  # same speeds, first step 5.4 m/s
    trajectory = torch.stack([rushed, rushed])[None].float().requires_grad_(True)  # (1, K=2, T, 2)
    cand = Candidates(trajectory, torch.zeros(1, 2), None)
    batch = {"target": truth[None].float()}
    with_origin = PlanningLoss(("x", "y"), prepend_origin=True, comfort_weight=0.0, speed_weight=1.0)
    total, logs = with_origin(None, cand, batch)
    first_step = float(F.smooth_l1_loss(torch.tensor(5.4), torch.tensor(3.2)))
    assert logs["speed"] == pytest.approx(first_step / T, abs=1e-4)  # one step of T differs
    assert float(total.detach()) == pytest.approx(logs["imitation"] + logs["speed"], abs=1e-6)
    total.backward()
    assert trajectory.grad is not None and trajectory.grad.abs().sum() > 0
    without_origin = PlanningLoss(("x", "y"), comfort_weight=0.0, speed_weight=1.0)
    assert without_origin(None, cand, batch)[1]["speed"] == pytest.approx(0.0, abs=1e-5)  # blind to the start
    off = PlanningLoss(("x", "y"), prepend_origin=True, comfort_weight=0.0)
    assert "speed" not in off(None, cand, batch)[1]
    with pytest.raises(ValueError, match="speed_weight must be"):
        PlanningLoss(("x", "y"), speed_weight=-1.0)
