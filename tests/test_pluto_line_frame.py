"""Trajectories in a reference line's frame (stplug.backbones.pluto.line_frame) and the planner's
trajectory_frame field that uses them."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from stplug.backbones.pluto import TINY, PlutoPlanner, build_features
from stplug.backbones.pluto.checkpoint import load_planner, save_planner
from stplug.backbones.pluto.line_frame import to_ego_frame
from torch.utils.data import default_collate

from stplug.sim import maps
from stplug.sim.agents import VEHICLE
from stplug.sim.observation import HISTORY_STEPS, Observation
from stplug.sim.state import AgentStates, EgoStates
from stplug.testing import max_abs_diff

ARC_RADIUS = 20.0  # m
POINTS = 60  # every 1 m
SAGITTA = 1.0 / (8 * ARC_RADIUS)  # m: the most a point on a 1 m chord lies off the arc
CHORD_DEFICIT = 1.0 - 2 * ARC_RADIUS * math.sin(0.5 / ARC_RADIUS)  # m per m: chords are shorter than the arc
# m: s is read along the chords, so a point lies off the arc's point at s by the sagitta and the chords' deficit
CHORD_ERROR = SAGITTA + (POINTS - 1) * CHORD_DEFICIT + 1e-9


def _curve_batch(n: int = 2) -> dict[str, torch.Tensor]:
    """The collated features of an ego 10 m before a two-lane left bend of radius 30 m (8 m/s, one car ahead)."""
    t = np.arange(-HISTORY_STEPS, 1) * 0.1
    ego = EgoStates.from_fields(x=-10 + 8 * t, y=0.0, heading=0.0, v=8.0, acc=0.0, steer=0.0)
    lead = AgentStates.from_fields(x=-30 + 5 * t, y=-3.5, heading=0.0, v=5.0, valid=1.0)[:, None]
    obs = Observation(
        "bend", 0.0, ego, lead, np.array([VEHICLE]), np.array([[4.7, 1.9]]), maps.curved_road(radius=30.0), (0,)
    )
    return default_collate([{k: torch.as_tensor(v) for k, v in build_features(obs).items()} for _ in range(n)])


def arc_line(radius: float = ARC_RADIUS, points: int = POINTS) -> torch.Tensor:
    """(1, 1, Q, 3) a left-turning circle of ``radius`` from the origin, heading +x, a point every metre."""
    s = torch.arange(points, dtype=torch.float64)
    phi = s / radius
    return torch.stack([radius * phi.sin(), radius * (1 - phi.cos()), phi], -1)[None, None]


def local(s: torch.Tensor, d: float = 0.0, heading: float = 0.0, v_s: float = 0.0, v_d: float = 0.0) -> torch.Tensor:
    """(1, 1, 1, T, 6) line-frame channels at progresses s (T,)."""
    ones = torch.ones_like(s)
    channels = [s, d * ones, math.cos(heading) * ones, math.sin(heading) * ones, v_s * ones, v_d * ones]
    return torch.stack(channels, -1)[None, None, None]


def test_on_a_straight_line_the_line_frame_is_the_ego_frame_shifted() -> None:
    xs = torch.arange(10, dtype=torch.float64)
    refs = torch.stack([xs, torch.full_like(xs, -1.5), torch.zeros_like(xs)], -1)[None, None]  # y = -1.5, heading +x
    s = torch.tensor([0.0, 2.5, 9.0, 14.0, -3.0], dtype=torch.float64)  # on, between, at the end, past both ends
    out = to_ego_frame(refs, local(s, d=1.5, heading=0.3, v_s=4.0, v_d=-1.0))[0, 0, 0]
    expected = torch.stack(
        [
            s,
            torch.zeros_like(s),
            torch.full_like(s, math.cos(0.3)),
            torch.full_like(s, math.sin(0.3)),
            torch.full_like(s, 4.0),
            torch.full_like(s, -1.0),
        ],
        -1,
    )
    assert max_abs_diff(out, expected) < 1e-12


def test_on_an_arc_the_trajectory_follows_the_curve() -> None:
    s = torch.linspace(0.0, POINTS - 1.0, 37, dtype=torch.float64)
    phi = s / ARC_RADIUS
    out = to_ego_frame(arc_line(), local(s, d=0.0, v_s=5.0))[0, 0, 0]
    on_arc = torch.stack([ARC_RADIUS * phi.sin(), ARC_RADIUS * (1 - phi.cos())], -1)
    assert torch.linalg.vector_norm(out[:, :2] - on_arc, dim=-1).max() <= CHORD_ERROR
    assert torch.allclose(out[:, 2], phi.cos(), atol=1e-3) and torch.allclose(out[:, 3], phi.sin(), atol=1e-3)
    assert torch.allclose(out[:, 4:], 5.0 * out[:, 2:4], atol=1e-12)  # velocity along the tangent
    # d is to the left of the tangent: on a left turn, towards the centre (0, R), and exactly d from the arc
    inner = to_ego_frame(arc_line(), local(s, d=2.0))[0, 0, 0, :, :2]
    centre = torch.tensor([0.0, ARC_RADIUS], dtype=torch.float64)
    distance = torch.linalg.vector_norm(inner - centre, dim=-1)
    assert torch.allclose(distance, torch.full_like(distance, ARC_RADIUS - 2.0), atol=CHORD_ERROR)


def test_past_the_last_point_the_line_goes_on_along_its_last_segment() -> None:
    refs = arc_line()
    end, before = refs[0, 0, -1, :2], refs[0, 0, -2, :2]
    tangent = (end - before) / torch.linalg.vector_norm(end - before)
    length = torch.linalg.vector_norm(refs[0, 0, :, :2].diff(dim=0), dim=-1).sum()  # of the polyline
    out = to_ego_frame(refs, local((length + 10.0)[None]))[0, 0, 0, 0]
    assert max_abs_diff(out[:2], end + 10.0 * tangent) < 1e-9
    heading = refs[0, 0, -1, 2]
    assert (
        max_abs_diff(out[2:4], torch.stack([heading.cos(), heading.sin()])) < 1e-12
    )  # the tangent is not extrapolated


def test_moving_the_line_rigidly_moves_the_trajectory_with_it() -> None:
    @settings(max_examples=30, deadline=None)
    @given(st.floats(-50, 50), st.floats(-50, 50), st.floats(-math.pi, math.pi), st.integers(0, 2**31 - 1))
    def check(dx: float, dy: float, turn: float, seed: int) -> None:
        gen = torch.Generator().manual_seed(seed)
        refs = arc_line(radius=10.0 + 40.0 * float(torch.rand(1, generator=gen)))
        channels = torch.randn(1, 1, 3, 8, 6, generator=gen, dtype=torch.float64)
        channels[..., 0] = channels[..., 0].abs() * 20  # progress 0 .. about 60 m
        base = to_ego_frame(refs, channels)
        c, s = math.cos(turn), math.sin(turn)
        rotation = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
        moved = refs.clone()
        moved[..., :2] = refs[..., :2] @ rotation.T + torch.tensor([dx, dy], dtype=torch.float64)
        moved[..., 2] = refs[..., 2] + turn
        out = to_ego_frame(moved, channels)
        for pair, shift in ((slice(0, 2), (dx, dy)), (slice(2, 4), (0.0, 0.0)), (slice(4, 6), (0.0, 0.0))):
            expected = base[..., pair] @ rotation.T + torch.tensor(shift, dtype=torch.float64)
            assert torch.allclose(out[..., pair], expected, atol=1e-9)

    check()


def test_the_map_is_differentiable_and_padding_stays_finite() -> None:
    refs = torch.cat([arc_line(points=8), torch.zeros(1, 1, 8, 3, dtype=torch.float64)], 1)  # a line and a padded one
    channels = torch.randn(1, 2, 2, 5, 6, dtype=torch.float64)
    channels[..., 0] = channels[..., 0].abs() * 3 + 0.3  # progress clear of the points (the map bends there)
    channels.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: to_ego_frame(refs, x), (channels,))
    out = to_ego_frame(refs, channels)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(channels.grad).all()  # type: ignore[arg-type]


def test_shapes_that_do_not_fit_are_refused() -> None:
    with pytest.raises(
        ValueError,
        match=r"expected refs \(b, r, Q>=2, 3\) and local \(b, r, m, T, 6\).*got \(1, 1, 60, 3\) and \(1, 2, 1, 4, 6\)",
    ):
        to_ego_frame(arc_line(), torch.zeros(1, 2, 1, 4, 6, dtype=torch.float64))


def test_a_reference_frame_planner_plans_along_its_lines() -> None:
    with pytest.raises(ValueError, match=r"trajectory_frame must be one of \['ego', 'reference'\], got 'frenet'"):
        dataclasses.replace(TINY, trajectory_frame="frenet")
    torch.manual_seed(0)
    planner = PlutoPlanner(dataclasses.replace(TINY, trajectory_frame="reference")).eval()
    steps = planner.cfg.future_steps
    last = planner.trajectory_head[-1]
    with torch.no_grad():  # the head says: 0.5 m further along the line every step, on it, along its tangent
        last.weight.zero_()
        bias = torch.zeros(steps, 6)
        bias[:, 0] = 0.5 * torch.arange(1, steps + 1)
        bias[:, 2] = 1.0
        last.bias.copy_(bias.flatten())
    batch = _curve_batch()
    with torch.no_grad():
        out = planner(batch)["trajectory"]  # (b, r, m, T, 6)
    refs, padding = batch["refs"], batch["refs_mask"]
    for b, r in (~padding).nonzero().tolist():
        line = refs[b, r, :, :2].double().numpy()
        arc = np.concatenate([[0.0], np.linalg.norm(np.diff(line, axis=0), axis=1).cumsum()])
        s = 0.5 * np.arange(1, steps + 1)  # within the line's 120 m
        walked = torch.as_tensor(np.stack([np.interp(s, arc, line[:, 0]), np.interp(s, arc, line[:, 1])], -1))
        assert max_abs_diff(out[b, r, :, :, :2].double(), walked.expand_as(out[b, r, :, :, :2])) < 1e-4


def test_the_trajectory_frame_is_kept_in_the_weight_file_and_old_files_read_as_ego(tmp_path: object) -> None:
    from safetensors.torch import load_file, save_file

    from stplug.utils.weight_files import read_metadata

    torch.manual_seed(0)
    planner = PlutoPlanner(dataclasses.replace(TINY, trajectory_frame="reference")).eval()
    batch = _curve_batch()
    again = load_planner(save_planner(planner, tmp_path / "reference.safetensors"))  # type: ignore[operator]
    assert again.cfg.trajectory_frame == "reference"
    with torch.no_grad():
        assert max_abs_diff(again(batch), planner(batch)) == 0.0
        ego = PlutoPlanner(TINY).eval()
        ego.load_state_dict(planner.state_dict())
        assert max_abs_diff(ego(batch)["trajectory"], planner(batch)["trajectory"]) > 1e-3  # the field is read
    path = save_planner(ego, tmp_path / "old.safetensors")  # type: ignore[operator]
    metadata = read_metadata(path)
    config = json.loads(metadata["config"])
    del config["trajectory_frame"]  # written before the field existed
    save_file(load_file(path), path, metadata=dict(metadata, config=json.dumps(config)))
    loaded = load_planner(path)
    assert loaded.cfg.trajectory_frame == "ego"
    with torch.no_grad():
        assert max_abs_diff(loaded(batch), ego(batch)) == 0.0
