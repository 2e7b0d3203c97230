"""Comfort and imitation losses on hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from stplug.candidates import Candidates
from stplug.losses import (
    NUPLAN_LIMITS,
    PlanningLoss,
    comfort_excess,
    comfort_loss,
    filtered_kinematics,
    imitation_loss,
    kinematics,
    winner_takes_all,
)

DT = 0.1
T = 30


def times() -> torch.Tensor:
    return torch.arange(T, dtype=torch.float64) * DT


def straight(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return torch.stack([x, torch.zeros_like(x)], -1), torch.zeros_like(x)


def circle(speed: float, radius: float, start_heading: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Counter-clockwise circle: heading theta, position centre + R (sin theta, -cos theta)."""
    theta = start_heading + speed / radius * times()
    xy = radius * torch.stack([torch.sin(theta), -torch.cos(theta)], -1)
    return xy, torch.atan2(torch.sin(theta), torch.cos(theta))  # headings wrapped into (-pi, pi]


@pytest.mark.parametrize(
    ("acc", "term", "excess"), [(3.0, "lon_acc_max", 0.6), (-5.0, "lon_acc_min", 0.95), (1.0, None, 0.0)]
)
def test_constant_acceleration(acc: float, term: str | None, excess: float) -> None:
    t = times()
    xy, heading = straight(20.0 * t + 0.5 * acc * t**2)
    k = kinematics(xy, heading, DT)
    assert torch.allclose(k["lon_acc"], torch.full_like(k["lon_acc"], acc), atol=1e-6)
    assert torch.allclose(k["lon_jerk"], torch.zeros_like(k["lon_jerk"]), atol=1e-5)
    for smoothing in ("none", "nuplan"):  # a quadratic path: both give the exact answer
        terms = comfort_excess(xy, heading, DT, smoothing=smoothing)
        for name, value in terms.items():
            assert float(value) == pytest.approx(excess if name == term else 0.0, abs=1e-6), (smoothing, name)
        assert float(comfort_loss(xy, heading, DT, smoothing=smoothing)) == pytest.approx(excess, abs=1e-6)


def test_constant_radius_turn() -> None:
    speed, radius = 10.0, 10.0  # yaw rate 1.0 rad/s, lateral acceleration about 10 m/s^2
    xy, heading = circle(speed, radius)
    chord_speed = 2 * radius * math.sin(speed / radius * DT / 2) / DT
    k = kinematics(xy, heading, DT)
    assert torch.allclose(k["yaw_rate"], torch.full_like(k["yaw_rate"], 1.0), atol=1e-9)
    assert torch.allclose(k["lat_acc"], torch.full_like(k["lat_acc"], chord_speed * 1.0), atol=1e-6)
    expected = (1.0 - NUPLAN_LIMITS.yaw_rate) + (chord_speed - NUPLAN_LIMITS.lat_acc)
    assert float(comfort_loss(xy, heading, DT, smoothing="none")) == pytest.approx(expected, abs=1e-6)
    filtered = filtered_kinematics(xy, heading, DT)  # heading is linear in time: the filters are exact for it
    assert torch.allclose(filtered["yaw_rate"], torch.full_like(filtered["yaw_rate"], 1.0), atol=1e-9)
    assert torch.allclose(filtered["lat_acc"], torch.full_like(filtered["lat_acc"], speed), rtol=0.02)
    smooth = (1.0 - NUPLAN_LIMITS.yaw_rate) + (speed - NUPLAN_LIMITS.lat_acc)
    assert float(comfort_loss(xy, heading, DT)) == pytest.approx(smooth, rel=0.02)


def test_heading_crossing_pi_is_unwrapped() -> None:
    xy, heading = circle(10.0, 20.0, start_heading=math.pi - 0.4)
    assert (heading.diff().abs() > math.pi).any()  # the raw headings do jump
    reference_xy, reference_heading = circle(10.0, 20.0)
    k = kinematics(xy, heading, DT)
    assert torch.allclose(k["yaw_rate"], torch.full_like(k["yaw_rate"], 0.5), atol=1e-9)
    for smoothing in ("none", "nuplan"):
        assert float(comfort_loss(xy, heading, DT, smoothing=smoothing)) == pytest.approx(
            float(comfort_loss(reference_xy, reference_heading, DT, smoothing=smoothing)), abs=1e-9
        )
    # Heading from the path itself: same yaw rate, also across the jump.
    k_path = kinematics(xy, None, DT)
    assert torch.allclose(k_path["yaw_rate"], torch.full_like(k_path["yaw_rate"], 0.5), atol=1e-6)


def test_constant_jerk() -> None:
    jerk = 5.0
    t = times()
    xy, heading = straight(5.0 * t + jerk * t**3 / 6)
    k = kinematics(xy, heading, DT)
    assert torch.allclose(k["lon_jerk"], torch.full_like(k["lon_jerk"], jerk), atol=1e-6)
    acc = k["lon_acc"].numpy()
    expected_acc_excess = sum(max(a - 2.40, 0.0) for a in acc) / len(acc)
    terms = comfort_excess(xy, heading, DT, smoothing="none")
    assert float(terms["lon_jerk"]) == pytest.approx(jerk - 4.13, abs=1e-6)
    assert float(terms["jerk"]) == pytest.approx(0.0, abs=1e-9)  # 5 < 8.37
    assert float(terms["lon_acc_max"]) == pytest.approx(expected_acc_excess, abs=1e-6)


def test_comfort_is_differentiable_at_rest() -> None:
    xy = torch.zeros(2, 12, 2, requires_grad=True)
    loss = comfort_loss(xy, None, DT).sum()
    loss.backward()
    assert torch.isfinite(xy.grad).all()
    jerky = (torch.randn(3, 12, 2) * 3).requires_grad_()
    comfort_loss(jerky, None, DT).sum().backward()
    assert torch.isfinite(jerky.grad).all() and jerky.grad.abs().sum() > 0


def test_comfort_rejects_short_or_misshapen_input() -> None:
    with pytest.raises(ValueError, match="at least 4"):
        comfort_loss(torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"\(\.\.\., T, 2\)"):
        comfort_loss(torch.zeros(5, 3))


def test_winner_takes_all_and_imitation_terms() -> None:
    target = torch.zeros(2, 5, 2)
    traj = torch.stack([torch.full((5, 2), 3.0), torch.full((5, 2), 0.5), torch.full((5, 2), 0.1)])  # (K, T, C)
    traj = traj.unsqueeze(0).repeat(2, 1, 1, 1)
    mask = torch.ones(2, 5, dtype=torch.bool)
    assert winner_takes_all(traj, target, mask).tolist() == [2, 2]
    padding = torch.tensor([[False, False, True], [False, False, False]])
    assert winner_takes_all(traj, target, mask, padding).tolist() == [1, 2]
    score = torch.tensor([[0.0, 1.0, 2.0], [2.0, 1.0, 0.0]])
    total, terms = imitation_loss(traj, score, target)
    expected_reg = F.smooth_l1_loss(torch.full((5, 2), 0.1), torch.zeros(5, 2))
    assert float(terms["reg"]) == pytest.approx(float(expected_reg))
    assert float(terms["cls"]) == pytest.approx(float(F.cross_entropy(score, torch.tensor([2, 2]))))
    assert float(total) == pytest.approx(float(terms["reg"] + terms["cls"]))


def test_masked_target_steps_are_ignored() -> None:
    target = torch.zeros(1, 4, 2)
    traj = torch.zeros(1, 1, 4, 2)
    traj[0, 0, 3] = 100.0
    mask = torch.tensor([[True, True, True, False]])
    total, _ = imitation_loss(traj, None, target, target_mask=mask)
    assert float(total) == 0.0


def test_target_shape_mismatch_is_an_error() -> None:
    with pytest.raises(ValueError, match=r"target must be \(b, T, C\) = \(1, 4, 2\)"):
        imitation_loss(torch.zeros(1, 3, 4, 2), None, torch.zeros(1, 4, 3))


def test_planning_loss_adds_comfort_on_the_target_mode() -> None:
    t = times()[:10].float()
    fast = torch.stack([20 * t + 1.5 * t**2, torch.zeros_like(t), torch.zeros_like(t)], -1)  # acc 3.0
    far = fast + 50.0
    traj = torch.stack([far, fast]).unsqueeze(0)  # (1, 2, T, 3)
    captured = Candidates(traj, torch.zeros(1, 2), None)
    loss = PlanningLoss(("x", "y", "heading"))
    total, logs = loss(None, captured, {"target": fast.unsqueeze(0)})
    assert logs["reg"] == pytest.approx(0.0, abs=1e-6)
    assert logs["comfort"] == pytest.approx(0.6, abs=1e-4)
    assert logs["cls"] == pytest.approx(math.log(2), abs=1e-6)
    assert float(total) == pytest.approx(logs["imitation"] + logs["comfort"], abs=1e-6)


def test_filtered_comfort_on_constant_jerk_away_from_the_ends() -> None:
    jerk = 5.0
    t = torch.arange(81, dtype=torch.float64) * DT  # a plan's length
    xy, heading = straight(5.0 * t + jerk * t**3 / 6)
    k = filtered_kinematics(xy, heading, DT)
    inner = slice(15, -15)  # the filters' edge fits (and those they feed) are of order 2 only
    # an even window (8) centres between samples, as scipy and nuPlan do: half a step later
    assert torch.allclose(k["lon_acc"][inner], jerk * (t[inner] + DT / 2), atol=1e-6)
    assert torch.allclose(k["lon_jerk"][inner], torch.full_like(k["lon_jerk"][inner], jerk), atol=1e-6)


def test_filtered_comfort_ignores_centimetre_noise_that_dominates_raw_differences() -> None:
    torch.manual_seed(0)
    t = times()
    clean, heading = straight(10.0 * t)
    noisy = clean + 0.03 * torch.randn_like(clean)  # 3 cm of noise at 10 m/s
    raw = float(comfort_loss(noisy, None, DT, smoothing="none"))
    filtered = float(comfort_loss(noisy, None, DT))
    assert raw > 50.0  # jerks of hundreds of m/s^3 from the noise alone
    assert filtered < raw / 10
    with pytest.raises(ValueError, match="smoothing"):
        comfort_loss(clean, heading, DT, smoothing="scipy")  # type: ignore[arg-type]


# ------------------------------------------------------------------------- relative comfort (LHPF's code)
@pytest.mark.parametrize("smoothing", ["nuplan", "none"])
def test_relative_comfort_is_zero_when_the_plan_is_as_uncomfortable_as_the_expert(smoothing: str) -> None:
    from stplug.losses import relative_comfort_loss

    t = times()
    harsh, heading = straight(20.0 * t + 0.5 * 6.0 * t**2)  # 6 m/s^2: beyond the 2.4 limit
    assert float(comfort_loss(harsh, heading, DT, smoothing=smoothing)) > 1.0  # the hinge penalises it
    same = relative_comfort_loss(harsh, harsh.clone(), heading, heading.clone(), smoothing=smoothing)
    assert float(same) == 0.0  # the relative term does not: the expert drives so too


def test_relative_comfort_penalises_only_the_excess_the_expert_does_not_show() -> None:
    from stplug.losses import relative_comfort_loss

    t = times()
    gentle, heading = straight(20.0 * t + 0.5 * 1.0 * t**2)
    harsh, _ = straight(20.0 * t + 0.5 * 6.0 * t**2)
    harsher, _ = straight(20.0 * t + 0.5 * 8.0 * t**2)
    assert float(relative_comfort_loss(gentle, gentle, heading, heading)) == 0.0  # both within the limits
    excess = (6.0 - NUPLAN_LIMITS.lon_acc_max) ** 2  # relu(excess)^2 of the plan, the expert's is 0
    expected = excess - 0.5  # smooth-L1 (beta 1) of a difference above 1, one term of seven, every step
    assert float(relative_comfort_loss(harsh, gentle, heading, heading, smoothing="none")) == pytest.approx(
        expected, rel=1e-6
    )
    further = relative_comfort_loss(harsher, harsh, heading, heading, smoothing="none")
    assert float(further) == pytest.approx((8.0 - 2.4) ** 2 - (6.0 - 2.4) ** 2 - 0.5, rel=1e-6)


def test_relative_comfort_ignores_invalid_target_points() -> None:
    from stplug.losses import relative_comfort_loss
    from stplug.losses.comfort import FILTER_REACH

    t = times()
    plan, heading = straight(10.0 * t)
    target = plan.clone()
    target[20:] = 0.0  # missing ground truth (padding) from step 20 on
    valid = torch.arange(T) < 20
    assert float(relative_comfort_loss(plan, target, heading, heading)) > 1.0  # read as real, padding is a crash stop
    assert float(relative_comfort_loss(plan, target, heading, heading, valid)) == 0.0
    assert 20 - FILTER_REACH > 0  # some steps were compared


def test_planning_loss_relative_comfort_reads_the_target_and_trains() -> None:
    t = times()[1:]
    target = torch.stack([10.0 * t, torch.zeros_like(t)], -1)[None]  # (1, T, 2) x, y
    trajectory = target[:, None].repeat(1, 2, 1, 1).clone().requires_grad_(True)  # (1, K=2, T, 2)
    with torch.no_grad():
        trajectory[0, 0, 10:, 0] += torch.linspace(0.0, 3.0, T - 11)  # a lurch forward on candidate 0
    cand = Candidates(trajectory, torch.zeros(1, 2, requires_grad=True), None)
    batch = {"target": target}
    relative = PlanningLoss(("x", "y"), prepend_origin=True, comfort="relative", comfort_heading=False)
    _, logs = relative(None, cand, batch)
    assert logs["comfort"] == pytest.approx(0.0, abs=1e-9)  # candidate 1 (the target itself) is supervised
    with torch.no_grad():
        trajectory[0, 1] = trajectory[0, 0]  # now both lurch
    loss, logs = relative(None, cand, batch)
    assert logs["comfort"] > 0.0
    loss.backward()
    assert trajectory.grad is not None and trajectory.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="comfort must be one of"):
        PlanningLoss(("x", "y"), comfort="squared")  # type: ignore[arg-type]
