"""The PGP-like backbone: lane-graph features, traversal sampling, K-means, losses, the tap, files, training."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from stplug.backbones.pgp.checkpoint import load_planner, save_planner
from stplug.backbones.pgp.data import log_samples
from stplug.backbones.pgp.features import (
    NODE_POSES,
    PROXIMAL,
    SUCCESSOR,
    FeatureConfig,
    build_features,
    lane_graph,
    node_sequence,
    traversal_targets,
)
from stplug.backbones.pgp.model import PGPConfig, PGPPlanner, kmeans, sample_traversals
from stplug.backbones.pgp.planner import PGPSimPlanner, on_route, resample_plan
from stplug.backbones.pgp.train import min_ade, miss_rate, pgp_loss, train_backbone, traversal_nll
from torch.utils.data import default_collate

import stplug
from stplug.sim import generate_log, make_scenario
from stplug.sim.agents import VEHICLE
from stplug.sim.observation import HISTORY_STEPS, Observation
from stplug.sim.roadmap import Lane, RoadMap
from stplug.sim.state import AgentStates, EgoStates

SMALL = PGPConfig(samples=64, train_samples=32, modes=4)
H = HISTORY_STEPS + 1


def hand_map() -> RoadMap:
    """Lane 0 (0..38 m, y = 0) continues into lane 1 (38..76 m); lane 2 runs beside lane 0 at y = 3.5 the same
    way; lane 3 at y = -3.5 the other way."""
    line = lambda x0, x1, y: np.stack([np.linspace(x0, x1, 39), np.full(39, y)], -1)  # noqa: E731
    lanes = {
        0: Lane.from_points(0, line(0, 38, 0.0), 3.5, 10.0, successors=[1]),
        1: Lane.from_points(1, line(38, 76, 0.0), 3.5, 10.0, predecessors=[0]),
        2: Lane.from_points(2, line(0, 38, 3.5), 3.5, 10.0),
        3: Lane.from_points(3, line(38, 0, -3.5), 3.5, 10.0),
    }
    return RoadMap(lanes)


def hand_observation(roadmap: RoadMap, agent_x: float = 25.0) -> Observation:
    t = np.arange(-HISTORY_STEPS, 1) * 0.1
    ego = EgoStates.from_fields(x=5 + 8 * t, y=0.0, heading=0.0, v=8.0, acc=0.0, steer=0.0)
    car = AgentStates.from_fields(x=np.full(H, agent_x), y=3.5, heading=0.0, v=0.0, valid=1.0)
    return Observation(
        "hand", 0.0, ego, AgentStates.stack([car], axis=1), np.array([VEHICLE]), np.array([[4.7, 1.9]]), roadmap, (0, 1)
    )


def _nodes_by_lane(f: dict[str, np.ndarray]) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    for i, lane in enumerate(f["lane_ids"]):
        if lane >= 0:
            out.setdefault(int(lane), []).append(i)
    for lane, rows in out.items():  # along the lane: by the first pose's distance from the lane's start
        start = hand_map().lanes[lane].centerline.points[0]
        rows.sort(key=lambda r: float(np.linalg.norm(f["nodes"][r, 0, :2] + [5.0, 0.0] - start)))
    return out


def test_lane_graph_nodes_and_edges_on_a_hand_built_map() -> None:
    roadmap = hand_map()
    graph = lane_graph(roadmap)
    assert graph is lane_graph(roadmap)  # built once per map
    assert graph.poses_valid.sum(axis=1).max() <= NODE_POSES
    f = build_features(hand_observation(roadmap), FeatureConfig(radius=200.0))
    lanes = _nodes_by_lane(f)
    assert [len(lanes[k]) for k in range(4)] == [2, 2, 2, 2]  # 39 poses -> 20 + 20, one pose shared
    first = f["nodes"][lanes[0][0]]
    assert first[0, :4] == pytest.approx([-5.0, 0.0, 1.0, 0.0], abs=1e-5)  # the ego frame: the ego is at x = 5
    edges = {(i, int(j), int(k)) for i in range(len(f["edges"])) for j, k in zip(f["edges"][i], f["edge_type"][i]) if k}
    chain = lanes[0] + lanes[1]
    for a, b in zip(chain[:-1], chain[1:]):
        assert (a, b, SUCCESSOR) in edges  # along the lane and into its successor
    proximal = {(a, b) for a, b, k in edges if k == PROXIMAL}
    assert (lanes[0][0], lanes[2][0]) in proximal and (lanes[2][0], lanes[0][0]) in proximal  # side by side, same way
    assert not any(a in lanes[3] or b in lanes[3] for a, b in proximal)  # the opposite lane: never proximal
    successors = {(a, b) for a, b, k in edges if k == SUCCESSOR}
    assert not (proximal & successors) and not (proximal & {(b, a) for a, b in successors})
    assert f["init_nodes"].sum() == 1 and f["init_nodes"][lanes[0][0]]  # the ego's own node only
    car_nodes = set(np.flatnonzero(f["links"][:, 1]))  # the parked car at x = 25, y = 3.5 (ego frame x = 20)
    assert lanes[2][1] in car_nodes and lanes[1][-1] not in car_nodes
    assert f["links"][lanes[0][0], 0]  # the target attends to its own node


def test_ground_truth_traversal_follows_the_lane_into_its_successor() -> None:
    roadmap = hand_map()
    f = build_features(hand_observation(roadmap), FeatureConfig(radius=200.0))
    lanes = _nodes_by_lane(f)
    path = np.stack([np.linspace(0, 60, 61), np.zeros(61)], -1)  # ego frame: 0 .. 60 m straight ahead
    sequence = node_sequence(path, np.zeros(61), f)
    assert sequence[0] == lanes[0][0] and sequence[-1] in lanes[1]
    table = traversal_targets(sequence, f)
    assert table[sequence[-1], -1] == 1.0 and table.sum() == len(sequence)  # one edge per hop + the terminal


def _batch(n: int = 3) -> dict[str, torch.Tensor]:
    log = generate_log(make_scenario("starting_left_turn", 0, duration=4.0))
    return default_collate([s["inputs"] for s in log_samples(log)[:n]])


def test_sampled_traversals_follow_real_edges() -> None:
    torch.manual_seed(0)
    batch = _batch()
    log_pi = torch.log_softmax(torch.randn(*batch["edges"].shape[:2], batch["edges"].shape[2] + 1), -1)
    log_pi = log_pi.masked_fill(
        torch.cat([batch["edge_type"] == 0, torch.zeros_like(batch["edge_type"][..., :1], dtype=torch.bool)], -1), -1e9
    )
    paths, valid = sample_traversals(
        log_pi, batch["edges"], batch["init_nodes"], 200, 15, torch.Generator().manual_seed(1)
    )
    assert paths.shape == (3, 200, 16) and valid[..., 0].all()
    for b in range(3):
        assert batch["init_nodes"][b, paths[b, :, 0]].all()
        for s in range(200):
            for k in range(15):
                u, v = int(paths[b, s, k]), int(paths[b, s, k + 1])
                if valid[b, s, k + 1]:
                    assert v in batch["edges"][b, u].tolist()
                else:
                    assert v == u and not valid[b, s, k + 1 :].any()  # stopped: stays, and stays stopped
    assert (valid.sum(-1) > 1).any()


def reference_kmeans(points: np.ndarray, k: int, iterations: int) -> tuple[np.ndarray, np.ndarray]:
    """Plain Lloyd's K-means, one row and one point at a time, with the model's initialisation."""
    centres_out, sizes_out = [], []
    for row in points:
        s = len(row)
        centres = row[np.round(np.linspace(0, s - 1, k)).astype(int)].copy()
        assign = np.zeros(s, int)
        for _ in range(iterations + 1):
            for i in range(s):
                assign[i] = int(np.argmin([np.linalg.norm(row[i] - c) for c in centres]))
            for c in range(k):
                members = row[assign == c]
                if len(members):
                    centres[c] = members.mean(axis=0)
        centres_out.append(centres)
        sizes_out.append(np.bincount(assign, minlength=k))
    return np.stack(centres_out), np.stack(sizes_out)


@settings(max_examples=15, deadline=None)
@given(st.integers(1, 3), st.integers(8, 40), st.integers(2, 5), st.integers(1, 6), st.integers(0, 10_000))
def test_kmeans_equals_a_plain_reference(b: int, s: int, k: int, iterations: int, seed: int) -> None:
    points = np.random.default_rng(seed).normal(size=(b, s, 3))
    centres, sizes = kmeans(torch.as_tensor(points), k, iterations)
    ref_centres, ref_sizes = reference_kmeans(points, k, iterations)
    np.testing.assert_array_equal(sizes.numpy(), ref_sizes)
    np.testing.assert_allclose(centres.numpy(), ref_centres, atol=1e-9)


def test_loss_terms_on_hand_computed_cases() -> None:
    target = torch.zeros(1, 4, 2)
    mask = torch.tensor([[True, True, True, False]])
    modes = torch.zeros(1, 2, 4, 2)
    modes[0, 0, :, 0] = 3.0  # 3 m off everywhere
    modes[0, 1, :, 1] = torch.tensor([0.0, 1.0, 2.0, 100.0])  # ADE 1 on the valid steps, worst 2
    assert float(min_ade(modes, target, mask, 1)) == pytest.approx(3.0)
    assert float(min_ade(modes, target, mask, 2)) == pytest.approx(1.0)
    assert float(miss_rate(modes, target, mask, 1)) == 1.0 and float(miss_rate(modes, target, mask, 2)) == 0.0
    log_pi = torch.log(torch.tensor([[[0.5, 0.25, 0.25], [0.1, 0.1, 0.8]]]))
    truth = torch.tensor([[[1.0, 0, 0], [0, 0, 1.0]]])
    assert float(traversal_nll(log_pi, truth)) == pytest.approx(-(np.log(0.5) + np.log(0.8)) / 2)


def test_the_registered_tap_is_exact_at_init_and_disabled_is_the_backbone() -> None:
    torch.manual_seed(0)
    # frozen as attach() freezes it: on some CPUs torch runs a GRU whose weights need no gradient by
    # another kernel, whose float rounding differs (3.6e-7 on an AMD EPYC), so the
    # reference is the frozen backbone's own output, which is what a user of the frozen planner gets
    planner = PGPPlanner(SMALL).eval().requires_grad_(False)
    batch = _batch()
    with torch.no_grad():
        reference = planner(batch)
        model = stplug.attach(planner, config=stplug.STConfig(train_modules=("decoder",)))  # no tap: registered
        with model.streams(["a", "b", "c"]):
            wrapped = model(batch)
        with model.disabled():
            off = model(batch)
    for key in ("trajectory", "probability", "samples"):
        assert torch.equal(wrapped[key], reference[key]) and torch.equal(off[key], reference[key])


def test_a_pgp_adapter_saves_and_loads(tmp_path: Path) -> None:
    torch.manual_seed(0)
    batch = _batch(2)
    model = stplug.attach(PGPPlanner(SMALL).eval(), config=stplug.STConfig(train_modules=("decoder",)))
    with torch.no_grad():
        for p in model.adapter.parameters():
            p.add_(0.05 * torch.randn_like(p))
        with model.streams(["a", "b"]):
            before = model(batch)["trajectory"]
    model.save_adapter(tmp_path / "adapter")
    torch.manual_seed(0)
    fresh = PGPPlanner(SMALL).eval()
    loaded = stplug.load_adapter(fresh, tmp_path / "adapter")
    with torch.no_grad(), loaded.streams(["a", "b"]):
        after = loaded(batch)["trajectory"]
    assert torch.equal(before, after)


def test_weight_files_round_trip_and_refuse_other_files(tmp_path: Path) -> None:
    planner = PGPPlanner(SMALL)
    path = save_planner(planner, tmp_path / "pgp.safetensors", {"command": "test"})
    back = load_planner(path)
    assert back.cfg == SMALL and not back.training
    assert all(torch.equal(a, b) for a, b in zip(planner.state_dict().values(), back.state_dict().values()))
    from stplug.backbones.pluto.checkpoint import SHIPPED_SMALL

    with pytest.raises(ValueError, match="holds no stplug PGP weights"):
        load_planner(SHIPPED_SMALL)
    (tmp_path / "broken.safetensors").write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_planner(tmp_path / "broken.safetensors")


def test_a_short_training_lowers_the_loss() -> None:
    log = generate_log(make_scenario("starting_right_turn", 100, duration=6.0))
    samples = log_samples(log)
    torch.manual_seed(0)
    planner = PGPPlanner(SMALL)
    history = train_backbone(planner, samples, epochs=6, batch_size=8, lr=3e-3, progress=False)
    assert history[-1]["loss"] < 0.7 * history[0]["loss"]
    assert not planner.training
    total, logs = pgp_loss(
        planner(default_collate([s["inputs"] for s in samples[:4]])),
        default_collate([{k: v for k, v in s.items() if k != "inputs"} for s in samples[:4]]),
    )
    assert torch.isfinite(total) and set(logs) >= {"min_ade_5", "min_ade_10", "mr_5", "mr_10", "pi_bc"}


def test_resampled_plans_pass_through_the_modes_points() -> None:
    points = np.stack([np.arange(1, 13) * 5.0, np.arange(1, 13) * 0.5], -1)  # 10 m/s and 1 m/s sideways
    plan = resample_plan(points)
    assert plan.shape == (80, 3)
    np.testing.assert_allclose(plan[4::5][:12, :2], points, atol=1e-12)
    np.testing.assert_allclose(plan[:3, :2], [[1.0, 0.1], [2.0, 0.2], [3.0, 0.3]], atol=1e-12)
    np.testing.assert_allclose(plan[60:, :2] - plan[59:-1, :2], np.tile([1.0, 0.1], (20, 1)), atol=1e-9)
    np.testing.assert_allclose(plan[:, 2], np.arctan2(0.1, 1.0), atol=1e-12)
    standing = resample_plan(np.zeros((12, 2)))
    assert np.all(standing == 0.0)


class _FixedModes(torch.nn.Module):
    """Returns given modes (K, T, 2) for every row, most probable first."""

    def __init__(self, modes: np.ndarray) -> None:
        super().__init__()
        self.modes = torch.as_tensor(modes)

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        b = batch["target"].shape[0]
        k = len(self.modes)
        return {"trajectory": self.modes.expand(b, -1, -1, -1), "probability": torch.full((b, k), 1 / k)}


def test_the_plan_is_the_most_probable_mode_that_stays_on_the_route() -> None:
    obs = hand_observation(hand_map())
    t = np.arange(1, 13)
    off_route = np.stack([t * 2.0, t * 0.6], -1)  # drifts into lane 2, which is not on the route
    along = np.stack([t * 3.0, np.zeros(12)], -1)
    modes = np.stack([off_route, along])
    assert on_route(obs, modes).tolist() == [False, True]
    plan = PGPSimPlanner(_FixedModes(modes)).plan([obs], ["x"])[0]
    np.testing.assert_allclose(plan[4::5][:12, :2], along, atol=1e-9)
    lost = PGPSimPlanner(_FixedModes(np.stack([off_route, off_route + [0.0, 1.0]]))).plan([obs], ["x"])[0]
    np.testing.assert_allclose(lost[4::5][:12, :2], off_route, atol=1e-9)  # none stays: the most probable


def test_train_backbone_cli_writes_pgp_weights_with_their_command(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import json

    from stplug.backbones.pgp.checkpoint import read_metadata

    from stplug.recipes import train_backbone

    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "pgp.safetensors"
    argv = ["--backbone", "pgp", "--seeds", "100", "--types", "starting_left_turn", "--epochs", "1", "--out", str(out)]
    train_backbone.main(argv)
    extra = json.loads(read_metadata(out)["extra"])
    assert extra["command"] == "stplug train-backbone " + " ".join(argv) and extra["samples"] == 41  # 20 s at 0.5 s
    assert load_planner(out).cfg == PGPConfig()


def test_ablate_refuses_a_commonroad_backbone(capsys: pytest.CaptureFixture[str]) -> None:
    from stplug.recipes import ablate

    with pytest.raises(SystemExit) as stop:
        ablate.main(["--backbone", "pgp", "--quick"])
    assert stop.value.code == 2 and "stplug demo --backbone pgp" in capsys.readouterr().err


def test_finetune_refuses_a_comfort_term_for_pgp_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from stplug.recipes import finetune

    with pytest.raises(SystemExit) as stop:
        finetune.main(["--backbone", "pgp", "--comfort", "relative", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and "without a comfort term" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit) as stop:
        finetune.main(["--backbone", "pgp", "--set", "speed_weight=0.3", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and "no supervised plan to take a speed-profile term" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    with pytest.raises(SystemExit) as stop:
        finetune.main(["--backbone", "pgp", "--set", "slot_motion=yes", "--out", str(tmp_path / "out")])
    assert stop.value.code == 2 and "no ego pose for motion-aware past slots" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
