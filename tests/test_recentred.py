"""Re-centred past views: past observations re-expressed in the present ego frame, in fine-tuning and closed loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from stplug.backbones.pluto import TINY, PlutoPlanner, build_features
from stplug.backbones.pluto.data import log_samples
from stplug.backbones.pluto.features import ego_frame
from stplug.backbones.pluto.planner import PlutoSimPlanner
from torch.utils.data import default_collate

import stplug
from stplug.recipes.backbone import get_backbone
from stplug.recipes.finetune import FinetuneSettings, finetune_adapter, resolve
from stplug.sim import generate_log, make_scenario, run_closed_loop
from stplug.sim.geometry import to_frame, wrap_angle
from stplug.testing import randomise_adapter

SHORT = 2.0  # s of log
RECENTRED = stplug.STConfig(interval=2, window=4, past_view="current")  # one past slot, 0.2 s back


@pytest.fixture(scope="module")
def log() -> object:
    return generate_log(make_scenario("starting_left_turn", 1, duration=SHORT))


def _tensors(features: dict) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(v) for k, v in features.items()}


def _move(xy: np.ndarray, heading: np.ndarray, own: tuple, frame: tuple) -> tuple[np.ndarray, np.ndarray]:
    """Points and headings given in the frame ``own`` (origin, heading), expressed in ``frame``."""
    c, s = np.cos(own[1]), np.sin(own[1])
    world = np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1) + own[0]
    return to_frame(world, heading + own[1], frame[0], frame[1])


def test_the_own_frame_is_the_default(log: object) -> None:
    obs = log.observation(log.start + 12)  # type: ignore[attr-defined]
    plain, framed = build_features(obs), build_features(obs, frame=ego_frame(obs))
    assert plain.keys() == framed.keys()
    assert all(np.array_equal(plain[k], framed[k]) for k in plain)


@settings(max_examples=25, deadline=None)
@given(dx=st.floats(-40, 40), dy=st.floats(-40, 40), dh=st.floats(-np.pi, np.pi))
def test_a_view_in_another_frame_is_the_same_scene_moved_rigidly(log: object, dx: float, dy: float, dh: float) -> None:
    obs = log.observation(log.start + 15)  # type: ignore[attr-defined]
    own = ego_frame(obs)
    frame = (own[0] + np.array([dx, dy]), own[1] + dh)
    a, b = build_features(obs), build_features(obs, frame=frame)
    for key in (
        "agents_mask",
        "agents_kind",
        "agents_index",
        "static_mask",
        "polylines_mask",
        "polyline_attr",
        "refs_mask",
        "refs_ids",
    ):
        assert np.array_equal(a[key], b[key]), key  # the same things are seen, only their coordinates move
    assert np.array_equal(a["ego_state"][3:], b["ego_state"][3:])
    pose, heading = _move(np.zeros(2), np.zeros(()), own, frame)
    assert b["ego_state"][:3] == pytest.approx([*pose, wrap_angle(heading)], abs=1e-4)
    valid = a["agents"][..., 8] > 0
    xy, hd = _move(a["agents"][..., :2], np.arctan2(a["agents"][..., 3], a["agents"][..., 2]), own, frame)
    assert np.allclose(b["agents"][..., :2][valid], xy[valid], atol=1e-3)
    assert np.allclose(b["agents"][..., 2][valid], np.cos(hd)[valid], atol=1e-4)
    live = ~a["refs_mask"]
    xy, hd = _move(a["refs"][..., :2], a["refs"][..., 2], own, frame)
    assert np.allclose(b["refs"][live][..., :2], xy[live], atol=1e-3)
    assert np.allclose(np.cos(b["refs"][live][..., 2] - hd[live]), 1.0, atol=1e-5)
    lanes = ~a["polylines_mask"]
    xy, _ = _move(a["polylines"], np.zeros(a["polylines"].shape[:-1]), own, frame)
    assert np.allclose(b["polylines"][lanes], xy[lanes], atol=1e-3)


def test_recentred_samples_see_the_past_from_the_present_pose(log: object) -> None:
    own = log_samples(log, stride=5, past_offsets=-10)  # type: ignore[arg-type]
    recentred = log_samples(log, stride=5, past_offsets=-10, past_view="current")  # type: ignore[arg-type]
    k = 3  # frame start + 15: its past frame (start + 5) is inside the log
    frame, past_frame = log.start + 15, log.start + 5  # type: ignore[attr-defined]
    expected = build_features(log.observation(past_frame), frame=ego_frame(log.observation(frame)))  # type: ignore[attr-defined]
    assert all(np.array_equal(recentred[k]["past"][-10][key].numpy(), expected[key]) for key in expected)
    assert all(
        np.array_equal(own[k]["past"][-10][key].numpy(), v)
        for key, v in build_features(log.observation(past_frame)).items()
    )  # type: ignore[attr-defined]
    assert not np.allclose(own[k]["past"][-10]["agents"].numpy(), recentred[k]["past"][-10]["agents"].numpy())
    for a, b in zip(own, recentred):  # the present and the targets are the same
        assert all(torch.equal(a["inputs"][key], b["inputs"][key]) for key in a["inputs"])
        assert torch.equal(a["target"], b["target"])
        assert torch.equal(a["past_valid"][-10], b["past_valid"][-10])
    with pytest.raises(ValueError, match="past_view must be one of"):
        log_samples(log, past_view="future")  # type: ignore[arg-type]


def _recentred_model() -> stplug.STModel:
    torch.manual_seed(0)
    model = stplug.attach(PlutoPlanner(TINY).eval(), config=RECENTRED)
    randomise_adapter(model)  # so that the history changes the plans
    return model


def test_an_adapter_of_recentred_views_refuses_streams() -> None:
    model = _recentred_model()
    with pytest.raises(RuntimeError, match="re-expressed in the present ego frame"):
        with model.streams(["a"]):
            pass


def test_closed_loop_replays_the_recent_observations_in_the_present_frame(log: object) -> None:
    model = _recentred_model()
    planner = PlutoSimPlanner(model)
    observations = [log.observation(log.start + k) for k in range(5)]  # type: ignore[attr-defined]
    plans = [planner.plan([obs], ["s"]) for obs in observations]

    def by_hand(now: object, past: object | None) -> np.ndarray:
        batch = default_collate([_tensors(build_features(now))])  # type: ignore[arg-type]
        history = None if past is None else default_collate([_tensors(build_features(past, frame=ego_frame(now)))])  # type: ignore[arg-type]
        with torch.no_grad(), model.replay({-2: history}):
            out = model(batch)
        return planner.plans(batch, out, [now])  # type: ignore[list-item]

    assert np.array_equal(plans[0], by_hand(observations[0], None))  # no frame 0.2 s ago yet
    assert np.array_equal(plans[1], by_hand(observations[1], None))
    for k in (2, 3, 4):
        assert np.array_equal(plans[k], by_hand(observations[k], observations[k - 2]))
    own_view = default_collate([_tensors(build_features(observations[2]))])
    with torch.no_grad(), model.replay({-2: own_view}):
        not_recentred = planner.plans(
            default_collate([_tensors(build_features(observations[4]))]),
            model(default_collate([_tensors(build_features(observations[4]))])),
            [observations[4]],
        )
    assert not np.allclose(plans[4], not_recentred)  # the frame of the past view matters
    planner.end(["s"])
    assert planner.seen == {} and np.array_equal(planner.plan([observations[0]], ["s"]), plans[0])


def test_a_recentred_adapter_drives_a_whole_episode_and_forgets_it(log: object) -> None:
    planner = PlutoSimPlanner(_recentred_model())
    first = run_closed_loop([log], planner, reactive=True)[0]  # type: ignore[list-item]
    assert first.error is None and planner.seen == {}
    again = run_closed_loop([log], planner, reactive=True)[0]  # type: ignore[list-item]
    assert np.array_equal(first.ego.array, again.ego.array)


def test_a_planner_without_present_frame_views_refuses_such_an_adapter() -> None:
    from stplug.backbones.pgp.planner import PGPSimPlanner

    with pytest.raises(ValueError, match="cannot build past views in the present frame"):
        PGPSimPlanner(_recentred_model())


def test_finetuning_on_recentred_views_saves_an_adapter_that_drives_them(
    tmp_path: Path, log: object, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    settings = FinetuneSettings(history="recentred", epochs=1, finetune_seeds="100")
    finetune_adapter(settings, tmp_path / "out", ["following_lane_with_lead"], duration=SHORT, progress=False)
    backbone = get_backbone("pluto")
    model = backbone.frozen_model(backbone.weights, tmp_path / "out" / "adapter")
    assert model.config.past_view == "current"
    planner = backbone.drive(model)
    assert planner.offsets == (-10,)
    assert run_closed_loop([log], planner, reactive=False)[0].error is None  # type: ignore[list-item]


def test_a_backbone_without_present_frame_views_refuses_recentred_history() -> None:
    with pytest.raises(ValueError, match="cannot build past views in the present frame"):
        resolve(FinetuneSettings(backbone="pgp", history="recentred"))


def test_the_encoder_cache_tells_past_views_in_other_frames_apart(log: object) -> None:
    from stplug.backbones.pluto.encoder_cache import _fingerprint

    planner = PlutoPlanner(TINY).eval()
    own = log_samples(log, stride=5, past_offsets=-10)  # type: ignore[arg-type]
    recentred = log_samples(log, stride=5, past_offsets=-10, past_view="current")  # type: ignore[arg-type]
    assert _fingerprint(planner, own) != _fingerprint(planner, recentred)  # the same targets, other past inputs
    assert _fingerprint(planner, own) == _fingerprint(planner, log_samples(log, stride=5, past_offsets=-10))  # type: ignore[arg-type]


def test_the_backbones_know_the_past_views_of_the_core_config() -> None:
    from stplug.backbones.past_frames import PAST_VIEWS

    from stplug.config import PAST_VIEWS as CORE_PAST_VIEWS

    assert PAST_VIEWS == CORE_PAST_VIEWS  # mirrored: backbones do not import the core's config
