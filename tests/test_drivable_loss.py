"""The drivable-area term: ego-frame outside-distance maps, the ego box's corners on them, the loss, its wiring."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from stplug.candidates import Candidates
from stplug.losses import (PlanningLoss, cross_track_loss, drivable_loss, ego_corners, path_distances,
                           outside_at_corners, sample_map)
from stplug.sim.drivable_map import DRIVABLE_GRID, MapGrid, grid_centres, outside_maps
from stplug.sim.ego import EGO_LENGTH, EGO_WIDTH
from stplug.sim.geometry import box_corners
from stplug.sim.maps import LANE_WIDTH, straight_road
from stplug.sim.state import rear_axle_to_centre

ROAD = straight_road(length=300.0, n_lanes=1)  # one lane along the x axis: drivable |y| <= 1.75 m, 0 <= x <= 300
HALF = LANE_WIDTH / 2
SMALL = MapGrid(x_min=-4.0, x_max=12.0, y_min=-6.0, y_max=6.0, resolution=0.5)


def test_the_grid_checks_its_extent_and_places_cell_centres() -> None:
    assert SMALL.shape == (32, 24)
    centres = grid_centres(SMALL)
    assert centres.shape == (32, 24, 2)
    assert centres[0, 0].tolist() == [-3.75, -5.75] and centres[-1, -1].tolist() == [11.75, 5.75]
    with pytest.raises(ValueError, match="not a whole number"):
        MapGrid(x_min=0.0, x_max=1.2, resolution=0.5)
    with pytest.raises(ValueError, match="x_max > x_min"):
        MapGrid(x_min=5.0, x_max=5.0)


@pytest.mark.parametrize("pose", [(100.0, 0.0, 0.0), (150.0, 1.0, 0.3), (40.0, -0.5, -2.0)])
def test_maps_are_the_worlds_outside_distance_at_the_cells_seen_from_the_pose(pose: tuple[float, float, float]) -> None:
    maps = outside_maps(ROAD, np.array([pose]), SMALL)
    assert maps.shape == (1, *SMALL.shape) and maps.dtype == np.float32
    x, y, heading = pose
    c, s = np.cos(heading), np.sin(heading)
    local = grid_centres(SMALL).reshape(-1, 2)
    world = np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], -1)
    np.testing.assert_allclose(maps[0].ravel(), ROAD.outside_distance(world), atol=1e-5)
    if heading == 0.0 and y == 0.0:  # along the lane: 0 inside, |y| - 1.75 m beside it
        np.testing.assert_allclose(maps[0], np.maximum(np.abs(grid_centres(SMALL)[..., 1]) - HALF, 0.0), atol=1e-5)


def test_maps_refuse_poses_of_another_shape_or_with_nan() -> None:
    with pytest.raises(ValueError, match="poses must be \\(N, 3\\)"):
        outside_maps(ROAD, np.zeros((2, 2)), SMALL)
    with pytest.raises(ValueError, match="NaN"):
        outside_maps(ROAD, np.array([[0.0, np.nan, 0.0]]), SMALL)


def test_ego_corners_are_the_worlds_box_corners() -> None:
    rng = np.random.default_rng(0)
    xy, heading = rng.normal(size=(5, 7, 2)) * 10, rng.uniform(-np.pi, np.pi, size=(5, 7))
    centre = rear_axle_to_centre(xy, heading)
    expected = box_corners(centre[..., 0], centre[..., 1], heading, EGO_LENGTH, EGO_WIDTH)
    got = ego_corners(torch.as_tensor(xy), torch.as_tensor(heading)).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_sampling_reads_cell_centres_exactly_interpolates_between_them_and_reads_zero_beyond() -> None:
    maps = torch.arange(float(np.prod(SMALL.shape))).reshape(1, *SMALL.shape)
    centres = torch.as_tensor(grid_centres(SMALL), dtype=torch.float32)
    at = sample_map(maps, centres.reshape(1, -1, 2), SMALL)
    torch.testing.assert_close(at, maps.reshape(1, -1))
    between = (centres[3, 4] + centres[4, 5]) / 2  # the middle of four cells
    expected = (maps[0, 3, 4] + maps[0, 3, 5] + maps[0, 4, 4] + maps[0, 4, 5]) / 4
    torch.testing.assert_close(sample_map(maps, between.reshape(1, 1, 2), SMALL)[0, 0], expected)
    far = torch.tensor([[[SMALL.x_max + 5.0, 0.0], [0.0, SMALL.y_min - 5.0]]])
    assert sample_map(maps, far, SMALL).tolist() == [[0.0, 0.0]]
    with pytest.raises(ValueError, match="maps must be"):
        sample_map(maps[:, :10], centres.reshape(1, -1, 2), SMALL)
    with pytest.raises(ValueError, match="points must be"):
        sample_map(maps, centres.reshape(1, -1, 2)[..., :1], SMALL)


def _straight_plan(lateral: float, steps: int = 10, step: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """A plan (1, T, 2) along x at a constant lateral offset, heading 0 (1, T); with the default 10 steps
    every corner of the box lies on SMALL."""
    x = torch.arange(1, steps + 1, dtype=torch.float64) * step
    return torch.stack([x, torch.full_like(x, lateral)], -1)[None], torch.zeros(1, steps, dtype=torch.float64)


POSE = (100.0, 0.8, 0.0)  # the maps' ego pose: 0.8 m left of the lane's centre, so that a left-right flip shows


def _road_maps(grid: MapGrid = SMALL) -> torch.Tensor:
    return torch.as_tensor(outside_maps(ROAD, np.array([POSE]), grid), dtype=torch.float64)


def _on_road(lateral: float) -> float:
    """The lateral offset (ego frame) of a point ``lateral`` m left of the lane's centre."""
    return lateral - POSE[1]


def test_the_loss_is_zero_in_the_lane_and_the_corners_excess_off_the_road() -> None:
    maps = _road_maps()
    centred = _straight_plan(_on_road(0.0))
    assert float(drivable_loss(*centred, *centred, maps, grid=SMALL)) == 0.0
    offset = 2.0  # m left of the centre: the right corners inside, the left ones 2.0 + 1.15 - 1.75 = 1.40 m outside
    off = _straight_plan(_on_road(offset))
    got = drivable_loss(*off, *centred, maps, grid=SMALL)
    assert float(got) == pytest.approx((offset + EGO_WIDTH / 2 - HALF) / 2, abs=1e-6)  # half of the corners
    assert float(drivable_loss(*_straight_plan(_on_road(-offset)), *centred, maps, grid=SMALL)) == pytest.approx(float(got))
    assert float(drivable_loss(*off, *off, maps, grid=SMALL)) == 0.0  # where the expert goes, it costs nothing
    valid = torch.zeros(1, 10, dtype=torch.bool)
    assert float(drivable_loss(*off, *centred, maps, valid, SMALL)) == 0.0  # no valid step: nothing to compare
    valid[0, :4] = True
    assert float(drivable_loss(*off, *centred, maps, valid, SMALL)) == pytest.approx(float(got), abs=1e-6)


@settings(max_examples=40, deadline=None)
@given(lateral=st.floats(-3.5, 3.5), heading=st.floats(-0.2, 0.2))  # every corner on SMALL
def test_the_corners_read_the_worlds_outside_distance_within_a_cell(lateral: float, heading: float) -> None:
    maps = _road_maps()
    xy, _ = _straight_plan(lateral)
    yaw = torch.full((1, 10), heading, dtype=torch.float64)
    corners = ego_corners(xy, yaw).reshape(-1, 2).numpy()
    exact = ROAD.outside_distance(corners + np.array(POSE[:2])).reshape(10, 4)  # the maps' pose has heading 0
    got = outside_at_corners(xy, yaw, maps, SMALL)[0].numpy()
    assert (got >= 0.0).all()
    np.testing.assert_allclose(got, exact, atol=SMALL.resolution / 2)


@settings(max_examples=40, deadline=None)
@given(lateral=st.floats(-3.5, 3.5), shift=st.floats(-2.0, 2.0))
def test_the_loss_is_never_negative_and_zero_for_a_plan_no_further_off_than_the_target(lateral: float, shift: float) -> None:
    assume(abs(lateral + shift) <= 3.5)  # the target's corners on SMALL too (beyond it the maps read 0)
    maps = _road_maps()
    plan, target = _straight_plan(lateral), _straight_plan(lateral + shift)
    loss = float(drivable_loss(*plan, *target, maps, grid=SMALL))
    assert loss >= 0.0
    centre = _on_road(0.0)  # the lane's centre line in the maps' ego frame
    mine, expert = lateral - centre, lateral + shift - centre
    if mine * expert >= 0 and abs(mine) <= abs(expert):  # on the target's side, no further from the centre: corner by
        assert loss == 0.0  # corner no further off the road than the target's


def test_a_gradient_step_on_the_loss_brings_an_off_road_plan_back_towards_the_lane() -> None:
    maps = _road_maps()
    xy, heading = _straight_plan(_on_road(2.5))
    target = _straight_plan(_on_road(0.0))
    xy.requires_grad_(True)
    before = drivable_loss(xy, heading, *target, maps, grid=SMALL).sum()
    start = float(before.detach())
    before.backward()
    assert xy.grad is not None and (xy.grad[..., 1] > 0).all()  # every point pushed to the right, into the lane
    moved = (xy - 0.5 * xy.grad / xy.grad.abs().max()).detach()
    assert float(drivable_loss(moved, heading, *target, maps, grid=SMALL)) < start


def test_the_loss_refuses_maps_with_nan_and_plans_of_another_shape() -> None:
    maps = _road_maps()
    xy, heading = _straight_plan(0.0)
    with pytest.raises(ValueError, match="NaN or inf"):
        drivable_loss(xy, heading, xy, heading, maps.clone().fill_(float("nan")), grid=SMALL)
    with pytest.raises(ValueError, match="xy must be"):
        drivable_loss(xy, heading[:, :5], xy, heading[:, :5], maps, grid=SMALL)
    with pytest.raises(ValueError, match="must match the plan"):
        drivable_loss(xy, heading, xy[:, :5], heading[:, :5], maps, grid=SMALL)
    with pytest.raises(ValueError, match="valid must be"):
        drivable_loss(xy, heading, xy, heading, maps, torch.ones(1, 3, dtype=torch.bool), SMALL)


def test_planning_loss_adds_the_weighted_term_on_the_supervised_candidate_over_the_targets_valid_steps() -> None:
    maps = _road_maps(DRIVABLE_GRID).float()
    on, heading = _straight_plan(_on_road(0.0), steps=80)
    off, _ = _straight_plan(_on_road(2.0), steps=80)
    channels = ("x", "y", "cos", "sin")

    def poses(xy: torch.Tensor) -> torch.Tensor:
        return torch.cat([xy, torch.cos(heading)[..., None], torch.sin(heading)[..., None]], -1).float()

    trajectory = poses(off)[:, None].clone().requires_grad_(True)  # (1, K=1, T, 4): the supervised candidate
    target, mask = poses(on), torch.ones(1, 80, dtype=torch.bool)
    mask[0, 40:] = False  # the last 4 s unknown
    cand = Candidates(trajectory, torch.zeros(1, 1), None)
    loss = PlanningLoss(channels, comfort_weight=0.0, drivable_weight=0.5)
    total, logs = loss(None, cand, {"target": target, "target_mask": mask, "drivable_map": maps})
    expected = float(drivable_loss(off.float(), heading.float(), on.float(), heading.float(), maps, mask))
    assert logs["drivable"] == pytest.approx(expected, abs=1e-6) and expected > 0
    assert float(total.detach()) == pytest.approx(logs["imitation"] + 0.5 * expected, abs=1e-6)
    total.backward()
    assert trajectory.grad is not None and trajectory.grad[0, 0, :40, 1].abs().sum() > 0
    xy_only = PlanningLoss(("x", "y"), comfort_weight=0.0, drivable_weight=0.5)  # headings from the positions
    _, logs_xy = xy_only(None, Candidates(trajectory[..., :2], torch.zeros(1, 1), None),
                         {"target": target[..., :2], "target_mask": mask, "drivable_map": maps})

    def travel(xy: torch.Tensor) -> torch.Tensor:  # from the origin, step to step
        steps = torch.diff(torch.cat([torch.zeros(1, 1, 2), xy.float()], 1), dim=1)
        return torch.atan2(steps[..., 1], steps[..., 0])

    by_travel = drivable_loss(off.float(), travel(off), on.float(), travel(on), maps, mask)
    assert logs_xy["drivable"] == pytest.approx(float(by_travel), abs=1e-6)
    with pytest.raises(KeyError, match="needs batch\\['drivable_map'\\]"):
        loss(None, cand, {"target": target})
    assert "drivable" not in PlanningLoss(channels, comfort_weight=0.0)(None, cand, {"target": target})[1]
    with pytest.raises(ValueError, match="drivable_weight must be"):
        PlanningLoss(channels, drivable_weight=-1.0)


# ----------------------------------------------------------------------------- samples and settings
@pytest.fixture(scope="module")
def log():  # noqa: ANN201 - a stplug.sim Log
    from stplug.sim import generate_log, make_scenario

    return generate_log(make_scenario("following_lane_with_lead", 0, duration=2.0))


def test_samples_get_the_map_around_their_pose_and_a_second_call_reads_the_cache(
        log, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    from stplug.backbones.pluto.data import log_samples
    from stplug.recipes import drivable_maps
    from stplug.recipes.drivable_maps import MAP_KEY, with_drivable_maps

    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path))
    samples = log_samples(log, stride=10, past_offsets=())
    mapped = with_drivable_maps(samples, log.scenario.roadmap)
    assert len(mapped) == len(samples) and all(MAP_KEY not in s for s in samples)  # copies
    poses = np.stack([s["inputs"]["ego_pose"].numpy() for s in samples])
    expected = outside_maps(log.scenario.roadmap, poses)
    for i, sample in enumerate(mapped):
        assert sample[MAP_KEY].dtype == torch.float16 and tuple(sample[MAP_KEY].shape) == DRIVABLE_GRID.shape
        np.testing.assert_allclose(sample[MAP_KEY].float().numpy(), expected[i], atol=1e-2)  # float16
        assert sample["inputs"] is samples[i]["inputs"]
    files = list((tmp_path / "drivable-maps").glob("*.safetensors"))
    assert len(files) == 1

    def fail(*_: object) -> None:
        raise AssertionError("the maps were computed again")

    monkeypatch.setattr(drivable_maps, "outside_maps", fail)
    again = with_drivable_maps(samples, log.scenario.roadmap)
    assert all(torch.equal(a[MAP_KEY], b[MAP_KEY]) for a, b in zip(again, mapped))
    monkeypatch.undo()
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path))
    files[0].write_bytes(b"not a safetensors file")
    with pytest.warns(UserWarning, match="cannot be read .*; computing the maps again"):
        repaired = with_drivable_maps(samples, log.scenario.roadmap)
    assert all(torch.equal(a[MAP_KEY], b[MAP_KEY]) for a, b in zip(repaired, mapped))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the file was replaced: read without a warning
        with_drivable_maps(samples, log.scenario.roadmap)


def test_samples_without_a_world_pose_are_refused() -> None:
    from stplug.recipes.drivable_maps import with_drivable_maps

    with pytest.raises(ValueError, match="needs each sample's world pose as inputs\\['ego_pose'\\]"):
        with_drivable_maps([{"inputs": {"x": torch.zeros(2)}}], ROAD)
    with pytest.raises(ValueError, match="must be \\(3,\\)"):
        with_drivable_maps([{"inputs": {"ego_pose": torch.zeros(2)}}], ROAD)
    assert with_drivable_maps([], ROAD) == []


def test_the_setting_reaches_the_loss_and_is_checked() -> None:
    from stplug.adapters.pluto import BACKBONE
    from stplug.backbones.pluto import TINY, PlutoPlanner
    from stplug.recipes.ablate import EvalSet, Run
    from stplug.recipes.finetune import FinetuneSettings

    assert BACKBONE.loss(PlutoPlanner(TINY), FinetuneSettings(drivable_weight=2.0)).drivable_weight == 2.0
    with pytest.raises(ValueError, match="drivable_weight"):
        FinetuneSettings(drivable_weight=-1.0)
    with pytest.raises(ValueError, match="drivable_weight > 0 with history='self-rollout' is not built"):
        FinetuneSettings(drivable_weight=1.0, history="self-rollout")
    evaluation = EvalSet(("following_lane_with_lead",), (300,))
    off = Run(FinetuneSettings(speed_weight=0.0, hide_ego_acceleration=False, clearance_weight=0.0, drivable_weight=0.0), evaluation, ("following_lane_with_lead",), "sha")
    assert off.key() == "b671ff7e097ddbc6"  # the pinned key of the run without the speed term (tests/test_ablate.py)
    assert Run(FinetuneSettings(drivable_weight=1.0), evaluation, ("following_lane_with_lead",), "sha").key() != off.key()


def test_fine_tuning_with_the_term_reports_it(log, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # noqa: ANN001
    from stplug.recipes import finetune
    from stplug.recipes.finetune import FinetuneSettings, finetune_adapter

    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(finetune, "logs_for", lambda *_args, **_kw: [log])
    done = finetune_adapter(FinetuneSettings(drivable_weight=1.0, clearance_weight=0.0, epochs=1), tmp_path / "out",
                            ["following_lane_with_lead"], seeds=[0], progress=False)
    first = done.result.history[0]
    assert "drivable" in first and first["drivable"] >= 0.0
    # the Pluto-like backbone's default speed-profile term (weight 1) beside it
    assert first["loss"] == pytest.approx(first["imitation"] + first["speed"] + first["drivable"], rel=1e-5)
    assert (tmp_path / "out" / "adapter").is_dir()


# ----------------------------------------------------------------------------- the cross-track term
def test_path_distances_are_to_the_targets_path_whatever_the_timing() -> None:
    target = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [2.0, 1.0]]])  # from the origin along x, then left
    plan = torch.tensor([[[0.5, 0.3], [1.8, 0.6], [2.0, 3.0]]])  # 0.3 m off, 0.2 m off the turn, on the extension
    torch.testing.assert_close(path_distances(plan, target), torch.tensor([[0.3, 0.2, 0.0]]), atol=1e-4, rtol=0)
    assert float(cross_track_loss(plan, target)) == pytest.approx(0.5 / 3, abs=1e-4)
    early = torch.tensor([[True, True, False]])  # the last point unknown: the path ends at (2, 0), extended along x
    torch.testing.assert_close(path_distances(plan, target, early)[0, :2], torch.tensor([0.3, 0.6]), atol=1e-4, rtol=0)
    assert float(cross_track_loss(plan, target, early)) == pytest.approx(0.45, abs=1e-4)
    assert float(cross_track_loss(plan, target, torch.zeros(1, 3, dtype=torch.bool))) == 0.0
    with pytest.raises(ValueError, match="valid must be"):
        cross_track_loss(plan, target, torch.ones(1, 2, dtype=torch.bool))
    with pytest.raises(ValueError, match="must both be"):
        path_distances(plan[..., :1], target[..., :1])


@settings(max_examples=40, deadline=None)
@given(across=st.floats(-3.0, 3.0), speed=st.floats(0.3, 3.0), heading=st.floats(-np.pi, np.pi))
def test_a_plan_on_a_straight_targets_line_costs_its_offset_at_any_speed(across: float, speed: float,
                                                                           heading: float) -> None:
    direction = torch.tensor([np.cos(heading), np.sin(heading)], dtype=torch.float64)
    normal = torch.tensor([-np.sin(heading), np.cos(heading)], dtype=torch.float64)
    steps = torch.arange(1, 11, dtype=torch.float64)[:, None]
    target = (steps * direction)[None]  # 1 m a step along the heading
    plan = (steps * speed * direction + across * normal)[None]  # another pace, offset sideways
    assert float(cross_track_loss(plan, target)) == pytest.approx(abs(across), abs=1e-5)


def test_planning_loss_adds_the_weighted_cross_track_term_and_the_setting_reaches_it() -> None:
    from stplug.adapters.pluto import BACKBONE
    from stplug.backbones.pluto import TINY, PlutoPlanner
    from stplug.recipes.ablate import EvalSet, Run
    from stplug.recipes.finetune import FinetuneSettings

    on, _ = _straight_plan(0.0, steps=20)
    off, _ = _straight_plan(0.3, steps=20)
    mask = torch.ones(1, 20, dtype=torch.bool)
    mask[0, 10:] = False
    trajectory = off.float()[:, None].clone().requires_grad_(True)
    loss = PlanningLoss(("x", "y"), comfort_weight=0.0, cross_track_weight=2.0)
    total, logs = loss(None, Candidates(trajectory, torch.zeros(1, 1), None),
                       {"target": on.float(), "target_mask": mask})
    assert logs["cross_track"] == pytest.approx(0.3, abs=1e-6)
    assert float(total.detach()) == pytest.approx(logs["imitation"] + 2.0 * 0.3, abs=1e-6)
    total.backward()
    assert trajectory.grad is not None and (trajectory.grad[0, 0, :10, 1] > 0).all()  # pulled back to the right
    with pytest.raises(ValueError, match="cross_track_weight must be"):
        PlanningLoss(("x", "y"), cross_track_weight=-1.0)
    assert BACKBONE.loss(PlutoPlanner(TINY), FinetuneSettings(cross_track_weight=2.0)).cross_track_weight == 2.0
    with pytest.raises(ValueError, match="cross_track_weight"):
        FinetuneSettings(cross_track_weight=-1.0)
    evaluation = EvalSet(("following_lane_with_lead",), (300,))
    off_run = Run(FinetuneSettings(speed_weight=0.0, hide_ego_acceleration=False, clearance_weight=0.0, cross_track_weight=0.0), evaluation, ("following_lane_with_lead",), "sha")
    assert off_run.key() == "b671ff7e097ddbc6"  # the pinned key of the run without the speed term
    on_run = Run(FinetuneSettings(cross_track_weight=1.0), evaluation, ("following_lane_with_lead",), "sha")
    assert on_run.key() != off_run.key()


@pytest.mark.parametrize(("option", "term"), [("--drivable-weight", "drivable-area"), ("--cross-track-weight", "cross-track")])
def test_pgp_refuses_either_term_before_any_work(option: str, term: str, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    from stplug.recipes import finetune

    with pytest.raises(SystemExit) as stop:
        finetune.main(["--backbone", "pgp", option, "1", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and f"no supervised plan to take a {term} term" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
