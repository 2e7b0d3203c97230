"""The clearance term: circle covers of boxes, the ego's gaps to obstacles, the loss, the Pluto-like batch's
obstacles and the wiring through PlanningLoss, FinetuneSettings, ablate keys and the PGP-like refusal."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.utils.data import default_collate

from stplug.candidates import Candidates
from stplug.conventions import EGO_LENGTH, EGO_WIDTH, REAR_AXLE_TO_CENTER
from stplug.losses import CLEARANCE_MARGIN, Obstacles, PlanningLoss, clearance_loss, ego_gaps
from stplug.losses.clearance import CIRCLES, circle_cover
from stplug.sim.geometry import box_corners, boxes_overlap

CAR = (4.5, 1.9)  # m, length and width of an obstacle car


def one_obstacle(
    xy: list[tuple[float, float]],
    heading: float = 0.0,
    size: tuple[float, float] = CAR,
    valid: list[bool] | None = None,
) -> Obstacles:
    """One obstacle (b=1, N=1) at the positions xy over T steps."""
    t = len(xy)
    return Obstacles(
        torch.tensor(xy, dtype=torch.float64)[None, None],
        torch.full((1, 1, t), heading, dtype=torch.float64),
        torch.tensor([[size]], dtype=torch.float64),
        torch.tensor([valid if valid is not None else [True] * t])[None],
    )


def straight(xs: list[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """Rear-axle poses along the x axis (1, T, 2) and headings 0 (1, T)."""
    xy = torch.tensor([[(x, 0.0) for x in xs]], dtype=torch.float64)
    return xy, torch.zeros(1, len(xs), dtype=torch.float64)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(0.5, 20.0), st.floats(0.3, 4.0), st.floats(-math.pi, math.pi), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0)
)
def test_the_circles_cover_the_box(length: float, width: float, heading: float, u: float, v: float) -> None:
    centres, radius = circle_cover(
        torch.tensor([3.0, -2.0], dtype=torch.float64),
        torch.tensor(heading, dtype=torch.float64),
        torch.tensor(length, dtype=torch.float64),
        torch.tensor(width, dtype=torch.float64),
    )
    assert centres.shape == (CIRCLES, 2) and radius.shape == (1,)
    direction = np.array([math.cos(heading), math.sin(heading)])
    normal = np.array([-direction[1], direction[0]])
    point = np.array([3.0, -2.0]) + u * length / 2 * direction + v * width / 2 * normal  # anywhere in the box
    distance = np.linalg.norm(centres.numpy() - point, axis=1).min()
    assert distance <= float(radius) + 1e-9


def test_the_gap_to_a_car_ahead_in_line_is_the_circles_distance() -> None:
    xy, heading = straight([0.0])
    ahead = 20.0  # m between the ego's box centre and the car's
    gap = ego_gaps(xy, heading, one_obstacle([(REAR_AXLE_TO_CENTER + ahead, 0.0)]))
    ego_r = math.hypot(EGO_LENGTH / (2 * CIRCLES), EGO_WIDTH / 2)
    car_r = math.hypot(CAR[0] / (2 * CIRCLES), CAR[1] / 2)
    # the ego's front circle and the car's rear circle, each a third of their length from the box centre
    expected = ahead - EGO_LENGTH / 3 - CAR[0] / 3 - ego_r - car_r
    assert float(gap) == pytest.approx(expected, abs=1e-6)
    true_gap = ahead - EGO_LENGTH / 2 - CAR[0] / 2
    assert float(gap) < true_gap  # the cover is never smaller than the boxes


@settings(max_examples=80, deadline=None)
@given(st.floats(-12.0, 12.0), st.floats(-8.0, 8.0), st.floats(-math.pi, math.pi), st.floats(-math.pi, math.pi))
def test_a_positive_gap_means_the_worlds_boxes_do_not_touch(x: float, y: float, own: float, other: float) -> None:
    xy, heading = torch.zeros(1, 1, 2, dtype=torch.float64), torch.full((1, 1), own, dtype=torch.float64)
    gap = float(ego_gaps(xy, heading, one_obstacle([(x, y)], heading=other)))
    centre = np.array([REAR_AXLE_TO_CENTER * math.cos(own), REAR_AXLE_TO_CENTER * math.sin(own)])
    ego_box = box_corners(np.array(centre[0]), np.array(centre[1]), np.array(own), EGO_LENGTH, EGO_WIDTH)
    car_box = box_corners(np.array(x), np.array(y), np.array(other), CAR[0], CAR[1])
    if bool(boxes_overlap(ego_box, car_box)):
        assert gap < 0
    if gap > 0:
        assert not bool(boxes_overlap(ego_box, car_box))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 3.0))
def test_gaps_within_a_bound_are_exact_and_the_rest_read_at_least_the_bound(seed: int, within: float) -> None:
    g = torch.Generator().manual_seed(seed)
    b, n, t = 3, 5, 7
    xy, heading = (
        torch.randn(b, t, 2, generator=g, dtype=torch.float64) * 4,
        torch.randn(b, t, generator=g, dtype=torch.float64),
    )
    obstacles = Obstacles(
        torch.randn(b, n, t, 2, generator=g, dtype=torch.float64) * 8,
        torch.randn(b, n, t, generator=g, dtype=torch.float64),
        torch.rand(b, n, 2, generator=g, dtype=torch.float64) * 4 + 0.5,
        torch.rand(b, n, t, generator=g) > 0.3,
    )
    exact, bounded = ego_gaps(xy, heading, obstacles), ego_gaps(xy, heading, obstacles, within=within)
    near = exact < within
    assert torch.equal(bounded[near], exact[near])
    assert bool((bounded[~near] >= within).all())
    plan = xy.clone().requires_grad_(True)
    target = xy + 0.5
    got = clearance_loss(plan, heading, target, heading, obstacles, margin=within)
    expected = torch.relu(
        torch.relu(within - ego_gaps(xy, heading, obstacles))
        - torch.relu(within - ego_gaps(target, heading, obstacles))
    ).mean(-1)
    torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)
    got.sum().backward()
    reference = xy.clone().requires_grad_(True)
    torch.relu(
        torch.relu(within - ego_gaps(reference, heading, obstacles))
        - torch.relu(within - ego_gaps(target, heading, obstacles))
    ).mean(-1).sum().backward()
    torch.testing.assert_close(plan.grad, reference.grad, rtol=0, atol=1e-12)


def test_invalid_obstacles_and_steps_without_any_are_never_near() -> None:
    xy, heading = straight([0.0, 1.0])
    hidden = one_obstacle([(3.0, 0.0), (3.0, 0.0)], valid=[False, True])  # on top of the ego, known at step 1 only
    gaps = ego_gaps(xy, heading, hidden)
    assert float(gaps[0, 0]) > 1e5 and float(gaps[0, 1]) < 0


def test_the_loss_counts_only_how_much_closer_than_the_target_the_plan_comes() -> None:
    car = one_obstacle([(12.0, 0.0)] * 3)  # a standing car ahead
    target_xy, target_heading = straight([0.0, 0.5, 1.0])
    base = ego_gaps(target_xy, target_heading, car)
    assert (base > CLEARANCE_MARGIN).all()  # the expert keeps its distance
    assert float(clearance_loss(target_xy, target_heading, target_xy, target_heading, car)) == 0.0
    short_xy, _ = straight([0.0, 0.3, 0.6])  # a plan that stays further back costs nothing
    assert float(clearance_loss(short_xy, target_heading, target_xy, target_heading, car)) == 0.0
    into_xy, _ = straight([0.0, 3.0, 6.0])  # a plan that runs into the car
    plan_gaps = ego_gaps(into_xy, target_heading, car)[0]
    expected = torch.relu(CLEARANCE_MARGIN - plan_gaps).mean()
    assert float(clearance_loss(into_xy, target_heading, target_xy, target_heading, car)) == pytest.approx(
        float(expected), abs=1e-9
    )
    assert float(expected) > 0
    valid = torch.tensor([[True, True, False]])  # the step closest to the car not supervised
    masked = torch.relu(CLEARANCE_MARGIN - plan_gaps[:2]).sum() / 2
    assert float(masked) < float(expected)  # the masked step was the one into the car
    assert float(clearance_loss(into_xy, target_heading, target_xy, target_heading, car, valid)) == pytest.approx(
        float(masked), abs=1e-9
    )
    assert (
        float(
            clearance_loss(into_xy, target_heading, target_xy, target_heading, car, torch.zeros(1, 3, dtype=torch.bool))
        )
        == 0.0
    )


def test_where_the_expert_passes_close_only_the_plans_extra_closeness_costs() -> None:
    car = one_obstacle([(8.0, 0.0)] * 2)
    target_xy, heading = straight([0.0, 0.7])
    plan_xy, _ = straight([0.0, 1.2])
    expert = torch.relu(CLEARANCE_MARGIN - ego_gaps(target_xy, heading, car))[0]
    plan = torch.relu(CLEARANCE_MARGIN - ego_gaps(plan_xy, heading, car))[0]
    assert float(expert[1]) > 0 and float(plan[1]) > float(expert[1])  # both within the margin at step 1
    got = clearance_loss(plan_xy, heading, target_xy, heading, car)
    assert float(got) == pytest.approx(float((plan - expert).clamp(min=0).mean()), abs=1e-9)


def test_a_gradient_step_holds_the_plan_back_from_the_car() -> None:
    car = one_obstacle([(10.0, 0.0)] * 2)
    target_xy, heading = straight([0.0, 0.5])
    plan = torch.tensor([[[0.0, 0.0], [3.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    clearance_loss(plan, heading, target_xy, heading, car).sum().backward()
    assert plan.grad is not None and float(plan.grad[0, 1, 0]) > 0  # descending moves the point back (-x)
    assert float(plan.grad[0, 0].abs().sum()) == 0.0


def test_obstacles_and_the_loss_refuse_what_they_cannot_read() -> None:
    good = one_obstacle([(5.0, 0.0)] * 2)
    with pytest.raises(ValueError, match="xy must be \\(b, N, T, 2\\)"):
        Obstacles(torch.zeros(1, 2, 2), good.heading, good.size, good.valid)
    with pytest.raises(ValueError, match="heading must be \\(1, 1, 2\\)"):
        Obstacles(good.xy, torch.zeros(1, 1, 3), good.size, good.valid)
    with pytest.raises(ValueError, match="valid must be a bool tensor"):
        Obstacles(good.xy, good.heading, good.size, good.valid.float())
    with pytest.raises(ValueError, match="xy holds NaN or inf at valid steps"):
        Obstacles(good.xy.clone().fill_(float("nan")), good.heading, good.size, good.valid)
    unknown = Obstacles(
        torch.tensor([[[[5.0, 0.0], [float("nan"), float("nan")]]]], dtype=torch.float64),
        good.heading,
        good.size,
        torch.tensor([[[True, False]]]),
    )  # unknown steps may hold NaN
    plan = torch.tensor([[[0.0, 0.0], [4.0, 0.0]]], dtype=torch.float64, requires_grad=True)
    steps = torch.zeros(1, 2, dtype=torch.float64)
    loss = clearance_loss(plan, steps, plan.detach() - torch.tensor([10.0, 0.0], dtype=torch.float64), steps, unknown)
    loss.sum().backward()
    assert torch.isfinite(loss).all() and float(loss.detach()) > 0 and torch.isfinite(plan.grad).all()
    xy, heading = straight([0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="must share b and T"):
        ego_gaps(xy, heading, good)
    xy, heading = straight([0.0, 1.0])
    with pytest.raises(ValueError, match="margin must be > 0"):
        clearance_loss(xy, heading, xy, heading, good, margin=0.0)
    with pytest.raises(ValueError, match="must match the plan"):
        clearance_loss(xy, heading, xy[:, :1], heading[:, :1], good)


def test_planning_loss_adds_the_weighted_term_on_the_supervised_candidate() -> None:
    car = one_obstacle([(9.0, 0.0)] * 3)
    target_xy, _ = straight([0.5, 1.0, 1.5])
    plan_xy, _ = straight([1.5, 3.0, 4.5])
    channels = ("x", "y")
    trajectory = plan_xy.float()[:, None].clone().requires_grad_(True)  # (1, K=1, T, 2)
    candidates = Candidates(trajectory, torch.zeros(1, 1), None)
    loss = PlanningLoss(channels, comfort_weight=0.0, clearance_weight=2.0)
    total, logs = loss(None, candidates, {"target": target_xy.float(), "obstacles": car})
    # headings from the direction of travel: 0 along the x axis
    expected = clearance_loss(
        plan_xy, torch.zeros(1, 3, dtype=torch.float64), target_xy, torch.zeros(1, 3, dtype=torch.float64), car
    )
    assert logs["clearance"] == pytest.approx(float(expected), rel=1e-5) and logs["clearance"] > 0
    assert float(total.detach()) == pytest.approx(logs["imitation"] + 2.0 * logs["clearance"], rel=1e-5)
    with pytest.raises(KeyError, match="needs batch\\['obstacles'\\]"):
        loss(None, candidates, {"target": target_xy.float()})
    assert (
        "clearance"
        not in PlanningLoss(channels, comfort_weight=0.0)(None, candidates, {"target": target_xy.float()})[1]
    )
    with pytest.raises(ValueError, match="clearance_weight must be"):
        PlanningLoss(channels, clearance_weight=-1.0)


# ----------------------------------------------------------------------------- the Pluto-like batch
@pytest.fixture(scope="module")
def turn_batch():  # noqa: ANN201 - (log, collated samples) of a left turn with traffic
    from stplug.backbones.pluto.data import log_samples

    from stplug.sim import generate_log, make_scenario

    log = generate_log(make_scenario("starting_left_turn", 0, duration=3.0))
    samples = log_samples(log, stride=10, past_offsets=())
    return log, default_collate(samples)


def test_pluto_obstacles_are_the_agents_logged_futures_and_the_parked_objects(turn_batch) -> None:  # noqa: ANN001
    from stplug.backbones.pluto.obstacles import MOVING_STEP, batch_obstacles

    _, batch = turn_batch
    inputs = batch["inputs"]
    obstacles = Obstacles(*batch_obstacles(batch))
    b, a, t, _ = batch["agent_future"].shape
    s = inputs["static"].shape[1]
    assert obstacles.xy.shape == (b, a + s, t, 2)
    torch.testing.assert_close(obstacles.xy[:, :a], batch["agent_future"].float())
    assert torch.equal(obstacles.valid[:, :a], batch["agent_future_mask"].bool() & ~inputs["agents_mask"][..., None])
    assert not obstacles.valid[:, :a][inputs["agents_mask"]].any()  # padding never counts
    torch.testing.assert_close(obstacles.size[:, :a], inputs["agents"][:, :, -1, 6:8])
    torch.testing.assert_close(obstacles.size[:, a:], inputs["static"][..., 3:5])
    assert torch.equal(obstacles.valid[:, a:], (~inputs["static_mask"])[..., None].expand(b, s, t))
    moving = obstacles.valid[:, :a, 1:] & obstacles.valid[:, :a, :-1]
    step = obstacles.xy[:, :a, 1:] - obstacles.xy[:, :a, :-1]
    fast = moving & (step.norm(dim=-1) > MOVING_STEP)
    assert fast.any()
    travel = torch.atan2(step[..., 1], step[..., 0])
    torch.testing.assert_close(obstacles.heading[:, :a, 1:][fast], travel[fast])


def test_pluto_loss_reads_the_batch_and_the_setting_reaches_it(turn_batch) -> None:  # noqa: ANN001
    from stplug.adapters.pluto import BACKBONE, PlutoLoss
    from stplug.backbones.pluto import TINY, PlutoPlanner

    from stplug.recipes.ablate import EvalSet, Run
    from stplug.recipes.finetune import FinetuneSettings

    _, batch = turn_batch
    planner = PlutoPlanner(TINY).eval()
    loss = BACKBONE.loss(planner, FinetuneSettings(clearance_weight=2.0))
    assert isinstance(loss, PlutoLoss) and loss.clearance_weight == 2.0
    with torch.no_grad():
        out = planner(batch["inputs"])
    candidates = Candidates(out["trajectory"].flatten(1, 2), out["score"].flatten(1), None)
    _, logs = loss(out, candidates, batch)
    assert "clearance" in logs and logs["clearance"] >= 0.0
    with pytest.raises(KeyError, match="needs batch\\['agent_future'\\]"):
        loss(out, candidates, {k: v for k, v in batch.items() if k != "agent_future"})
    with pytest.raises(ValueError, match="clearance_weight"):
        FinetuneSettings(clearance_weight=-1.0)
    evaluation = EvalSet(("following_lane_with_lead",), (300,))
    keys = {
        Run(FinetuneSettings(clearance_weight=w), evaluation, ("following_lane_with_lead",), "sha").key()
        for w in (0.0, 1.0, 3.0)
    }
    assert len(keys) == 3  # the term's weight keys runs of its own


def test_fine_tuning_with_the_term_reports_it(turn_batch, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    from stplug.recipes import finetune
    from stplug.recipes.finetune import FinetuneSettings, finetune_adapter

    log, _ = turn_batch
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(finetune, "logs_for", lambda *_args, **_kw: [log])
    done = finetune_adapter(
        FinetuneSettings(clearance_weight=1.0, epochs=1),
        tmp_path / "out",
        ["starting_left_turn"],
        seeds=[0],
        progress=False,
    )
    first = done.result.history[0]
    assert "clearance" in first and first["clearance"] >= 0.0
    # the Pluto-like backbone's default speed-profile term (weight 1) beside it
    assert first["loss"] == pytest.approx(first["imitation"] + first["speed"] + first["clearance"], rel=1e-5)


def test_pgp_refuses_the_term_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stplug.recipes import finetune

    with pytest.raises(SystemExit) as stop:
        finetune.main(["--backbone", "pgp", "--set", "clearance_weight=1", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and "no supervised plan to take a clearance term" in capsys.readouterr().err
