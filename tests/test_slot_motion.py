"""Motion-aware past slots (STConfig.slot_motion): each past slot conditioned on the ego's motion since its frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from stplug.backbones.pluto import TINY, PlutoPlanner, build_features
from stplug.backbones.pluto.data import log_samples
from stplug.backbones.pluto.planner import PlutoSimPlanner
from torch.utils.data import default_collate

import stplug
from stplug.config import ConfigError
from stplug.history import slot_poses
from stplug.motion import MOTION_SCALE_M, MotionModulation, relative_motion
from stplug.pool import Frame
from stplug.recipes.backbone import get_backbone
from stplug.recipes.finetune import FinetuneSettings, finetune_adapter
from stplug.recipes.frozen_frames import with_past_frames
from stplug.sim import generate_log, make_scenario, run_closed_loop
from stplug.tap import TapError
from stplug.tap_registry import tap_for
from stplug.testing import randomise_adapter

SHORT = 2.0  # s of log
MOTION = stplug.STConfig(interval=2, window=4, slot_motion=True, dropout=0.0)  # one past slot, 0.2 s back
angles = st.floats(-np.pi, np.pi)
metres = st.floats(-500.0, 500.0)


@pytest.fixture(scope="module")
def log() -> object:
    return generate_log(make_scenario("high_lateral_acceleration", 1, duration=SHORT))


def _batch(features: list[dict]) -> dict[str, torch.Tensor]:
    return default_collate([{k: torch.as_tensor(v) for k, v in f.items()} for f in features])


def _model(config: stplug.STConfig = MOTION) -> stplug.STModel:
    torch.manual_seed(0)
    model = stplug.attach(PlutoPlanner(TINY).eval(), config=config)
    randomise_adapter(model)  # far from the identity, so that the motion changes the plans
    return model.eval()


def _moved(pose: torch.Tensor, dx: float, dy: float, turn: float) -> torch.Tensor:
    """Poses (..., 3) seen from a world frame rotated by ``turn`` and shifted by (dx, dy)."""
    c, s = np.cos(turn), np.sin(turn)
    x, y = pose[..., 0], pose[..., 1]
    return torch.stack([c * x - s * y + dx, s * x + c * y + dy, pose[..., 2] + turn], -1)


def test_the_motion_of_a_slot_is_its_pose_in_the_present_ego_frame() -> None:
    now = torch.tensor([[10.0, 5.0, np.pi / 2]], dtype=torch.float64)  # heading north
    past = torch.tensor(
        [[[10.0, 5.0, np.pi / 2], [10.0, -5.0, np.pi / 2], [12.0, 5.0, np.pi / 4]]], dtype=torch.float64
    )
    motion = relative_motion(now, past)  # (1, 3, 4)
    assert torch.allclose(motion[0, 0], torch.zeros(4, dtype=torch.float64))  # the present: no motion
    # 10 m south of an ego heading north: 10 m behind it
    assert torch.allclose(
        motion[0, 1], torch.tensor([-10.0 / MOTION_SCALE_M, 0.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12
    )
    # 2 m east of it: 2 m to its right, heading 45 degrees to its right
    expected = torch.tensor(
        [0.0, -2.0 / MOTION_SCALE_M, -np.sin(np.pi / 4), 1 - np.cos(np.pi / 4)], dtype=torch.float64
    )
    assert torch.allclose(motion[0, 2], expected, atol=1e-12)
    with pytest.raises(ValueError, match="expects now"):
        relative_motion(now[0], past)


@settings(max_examples=40, deadline=None)
@given(x=metres, y=metres, h=angles, px=metres, py=metres, ph=angles, dx=metres, dy=metres, turn=angles)
def test_the_motion_does_not_depend_on_the_world_frame(
    x: float, y: float, h: float, px: float, py: float, ph: float, dx: float, dy: float, turn: float
) -> None:
    now = torch.tensor([[x, y, h]], dtype=torch.float64)
    past = torch.tensor([[[x, y, h], [px, py, ph]]], dtype=torch.float64)
    a = relative_motion(now, past)
    b = relative_motion(_moved(now, dx, dy, turn), _moved(past, dx, dy, turn))
    assert torch.allclose(a, b, atol=1e-9)


def test_the_modulation_is_the_identity_at_init_and_never_touches_the_present_slot() -> None:
    torch.manual_seed(0)
    module = MotionModulation(8)
    slots, motion = torch.randn(2, 3, 4, 5, 8), torch.randn(2, 3, 4)
    assert torch.equal(module(slots, motion), slots)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape))
    out = module(slots, motion)
    assert torch.equal(out[:, 0], slots[:, 0]) and not torch.allclose(out[:, 1:], slots[:, 1:])
    with pytest.raises(ValueError, match="motion must be"):
        module(slots, motion[:, :2])


def test_slot_poses_take_each_frames_pose_and_refuse_a_frame_without_one() -> None:
    now = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    emb, pad = torch.zeros(2, 4), torch.zeros(2, dtype=torch.bool)
    frames = [[Frame(emb, pad, None, torch.tensor([5.0, 6.0, 0.5])), None]]  # row 1 has no frame yet
    poses = slot_poses(now, frames)
    assert poses.shape == (2, 2, 3)
    assert torch.equal(poses[0, 1], torch.tensor([5.0, 6.0, 0.5])) and torch.equal(poses[1, 1], now[1])
    with pytest.raises(ValueError, match="has no ego pose"):
        slot_poses(now, [[Frame(emb, pad), None]])


def test_bad_motion_settings_are_refused() -> None:
    with pytest.raises(ConfigError, match="already shows them in the present frame"):
        stplug.STConfig(slot_motion=True, past_view="current")
    with pytest.raises(ConfigError, match="True or False"):
        stplug.STConfig(slot_motion="yes")  # type: ignore[arg-type]
    planner = PlutoPlanner(TINY).eval()
    tap = tap_for(planner).replace(ego_pose=None)
    with pytest.raises(TapError, match="needs the tap's ego_pose site"):
        stplug.attach(planner, tap, MOTION)
    with pytest.raises(TapError, match="must be 'b pose'"):
        tap.replace(ego_pose=("@0[ego_pose]", "b c"))
    with pytest.raises(ValueError, match="already shows them in the present frame"):
        FinetuneSettings(slot_motion=True, history="recentred")


def test_at_init_the_wrapped_planner_is_the_backbone(log: object) -> None:
    torch.manual_seed(0)
    planner = PlutoPlanner(TINY).eval()
    model = stplug.attach(planner, config=MOTION).eval()
    samples = log_samples(log, stride=5, past_offsets=-2)  # type: ignore[arg-type]
    batch = default_collate(samples)
    with torch.no_grad(), model.replay(batch["past"], batch["past_valid"]):
        out = model(batch["inputs"])
    with torch.no_grad():
        assert torch.equal(out["trajectory"], planner(batch["inputs"])["trajectory"])


def test_the_past_slots_motion_changes_the_plan_and_the_world_frame_does_not(log: object) -> None:
    model = _model()
    samples = log_samples(log, stride=5, past_offsets=-2)  # type: ignore[arg-type]
    batch = default_collate(samples[1:])  # past frames inside the log

    def plan(present_pose: torch.Tensor, past_pose: torch.Tensor) -> torch.Tensor:
        inputs = dict(batch["inputs"], ego_pose=present_pose)
        past = {-2: dict(batch["past"][-2], ego_pose=past_pose)}
        with torch.no_grad(), model.replay(past, batch["past_valid"]):
            return model(inputs)["trajectory"]

    now, then = batch["inputs"]["ego_pose"], batch["past"][-2]["ego_pose"]
    base = plan(now, then)
    shifted = plan(_moved(now, 120.0, -40.0, 0.7), _moved(then, 120.0, -40.0, 0.7))  # another world frame
    assert torch.allclose(base, shifted, atol=1e-4)
    turned = then.clone()
    turned[:, 2] += 0.3  # the same past embedding, as if the ego had turned 0.3 rad since
    assert not torch.allclose(base, plan(now, turned), atol=1e-3)


def test_closed_loop_streams_keep_each_frames_pose_as_replay_does(log: object) -> None:
    model = _model()
    planner = PlutoSimPlanner(model)
    observations = [log.observation(log.start + k) for k in range(5)]  # type: ignore[attr-defined]
    plans = [planner.plan([obs], ["s"]) for obs in observations]
    for k in (2, 3, 4):
        now, past = _batch([build_features(observations[k])]), _batch([build_features(observations[k - 2])])
        with torch.no_grad(), model.replay({-2: past}):
            by_hand = planner.plans(now, model(now), [observations[k]])
        assert np.array_equal(plans[k], by_hand)
    stored = model.pool.lookup(["s"], [-1])[0][0]
    assert stored is not None and torch.equal(stored.pose, torch.as_tensor(build_features(observations[4])["ego_pose"]))


def test_precomputed_past_frames_carry_their_pose(log: object) -> None:
    model = _model()
    samples = log_samples(log, stride=5, past_offsets=-2)  # type: ignore[arg-type]
    frozen = with_past_frames(model, samples)
    raw, pre = default_collate(samples), default_collate(frozen)
    with torch.no_grad():
        with model.replay(raw["past"], raw["past_valid"]):
            a = model(raw["inputs"])["trajectory"]
        with model.replay(pre["past"], pre["past_valid"]):
            b = model(pre["inputs"])["trajectory"]
    assert torch.allclose(a, b, atol=1e-5)
    assert torch.equal(pre["past"][-2]["stplug.past_pose"], raw["past"][-2]["ego_pose"])


def test_an_adapter_without_slot_motion_never_reads_the_pose(log: object) -> None:
    model = _model(stplug.STConfig(interval=2, window=4, dropout=0.0))
    features = build_features(log.observation(log.start + 3))  # type: ignore[attr-defined]
    del features["ego_pose"]  # a batch built before the pose existed
    with torch.no_grad(), model.streams(["s"]):
        model(_batch([features]))


def test_finetuning_with_slot_motion_saves_an_adapter_that_drives(
    tmp_path: Path, log: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    settings = FinetuneSettings(slot_motion=True, epochs=2, finetune_seeds="100")  # the output layer is zero at
    # init, so what lies before it gets gradients from the second step on
    finetune_adapter(settings, tmp_path / "out", ["high_lateral_acceleration"], duration=2 * SHORT, progress=False)
    backbone = get_backbone("pluto")
    model = backbone.frozen_model(backbone.weights, tmp_path / "out" / "adapter")
    assert model.config.slot_motion and model.adapter.motion is not None
    assert any(not torch.equal(p, torch.zeros_like(p)) for p in model.adapter.motion.mlp[-1].parameters())  # trained
    assert run_closed_loop([log], backbone.drive(model), reactive=False)[0].error is None  # type: ignore[list-item]
