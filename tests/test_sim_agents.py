"""Scenario-batched agents and egos: many scenarios in one array step exactly as each alone, and never meet."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stplug.conventions import DT
from stplug.sim import agents as ag
from stplug.sim import maps
from stplug.sim.scenarios import CAR, AgentSpec, lane_path
from stplug.sim.state import EgoStates
from stplug.sim.world import blockers, build_agents

ROAD = maps.straight_road(400.0, 3, 15.0)


def scene(seed: int, vehicles: int) -> tuple[ag.Agents, EgoStates]:
    """A few vehicles on the 3-lane road with lane changes allowed, and an ego state (a record of shape ())."""
    rng = np.random.default_rng(seed)
    specs = []
    for k in range(vehicles):
        lane = ROAD.lanes[k % 3]
        sides = tuple(lane_path(ROAD, [n]) if n is not None else None for n in (lane.left, lane.right))
        specs.append(
            AgentSpec(
                ag.VEHICLE,
                CAR,
                lane_path(ROAD, [k % 3]),
                30.0 + 12.0 * k + rng.uniform(0, 4),
                rng.uniform(5, 15),
                v0=rng.uniform(10, 16),
                neighbours=sides,
            )
        )
    ego = EgoStates.from_fields(x=10.0, y=-3.5 * rng.integers(0, 3), heading=0.0, v=8.0, acc=0.0, steer=0.0)
    return build_agents(specs, lane_changes=True), ego


def roll(agents: ag.Agents, egos: EgoStates, steps: int) -> ag.Agents:
    for k in range(steps):
        boxes = blockers(agents, egos)
        if k % ag.MOBIL_PERIOD == 0:
            agents = ag.mobil(agents, boxes)
        agents = ag.step(agents, DT, boxes, [ROAD] * len(egos), k * DT)
    return agents


def test_a_batch_of_scenes_steps_exactly_as_each_scene_alone() -> None:
    parts = [scene(seed, n) for seed, n in ((0, 7), (1, 3), (2, 10))]
    together = roll(ag.Agents.concat([p[0] for p in parts]), EgoStates.stack([p[1] for p in parts]), 60)
    for i, (agents, ego) in enumerate(parts):
        alone = roll(agents, ego[None], 60)
        mine = together.scenes == i
        np.testing.assert_allclose(together.s[mine], alone.s, atol=1e-9)
        np.testing.assert_allclose(together.v[mine], alone.v, atol=1e-9)
        np.testing.assert_allclose(together.d[mine], alone.d, atol=1e-9)


def test_agents_of_different_scenes_never_block_each_other() -> None:
    lead = build_agents([AgentSpec(ag.VEHICLE, CAR, lane_path(ROAD, [1]), 50.0, 10.0)], lane_changes=False)
    box = build_agents([AgentSpec(ag.STATIC, CAR, lane_path(ROAD, [1]), 60.0, 0.0)], lane_changes=False)
    far_egos = EgoStates.from_fields(x=np.full(2, 300.0), y=20.0, heading=0.0, v=0.0, acc=0.0, steer=0.0)
    apart = ag.Agents.concat([lead, box])  # the static box 10 m ahead on the same lane, but in another scene
    gap, _ = ag.leaders(apart, blockers(apart, far_egos))
    assert np.isinf(gap[0])
    together = dataclasses.replace(apart, scene=np.zeros(2, dtype=int))  # the same two boxes in one scene
    gap, _ = ag.leaders(together, blockers(together, far_egos[:1]))
    assert gap[0] == pytest.approx(10.0 - CAR[0], abs=1e-6)


def test_take_keeps_the_chosen_scenes_renumbered_in_order() -> None:
    parts = [scene(seed, n) for seed, n in ((0, 2), (1, 3), (2, 4))]
    batch = ag.Agents.concat([p[0] for p in parts])
    kept = batch.take(batch.scenes != 1)
    assert kept.scenes.tolist() == [0, 0, 1, 1, 1, 1]
    np.testing.assert_array_equal(kept.s, np.concatenate([parts[0][0].s, parts[2][0].s]))
    assert kept.side_paths is not None and kept.side_paths.shape[1] == 6 and kept.v0.shape == (6,)


def test_padded_paths_go_straight_on_at_the_path_spacing() -> None:
    path = np.array([[0.0, 0.0], [0.6, 0.8]])
    padded = ag.pad_paths(path, 5)
    steps = np.diff(padded, axis=0)
    np.testing.assert_allclose(np.linalg.norm(steps[1:], axis=1), ag.PATH_SPACING)
    np.testing.assert_allclose(steps[1:] / ag.PATH_SPACING, np.tile([0.6, 0.8], (3, 1)))
    np.testing.assert_array_equal(ag.pad_paths(padded, 2), path)


def test_an_empty_scene_can_join_a_batch() -> None:
    empty = build_agents([], lane_changes=True)
    full, ego = scene(0, 4)
    batch = ag.Agents.concat([empty, full])
    assert batch.scenes.tolist() == [1, 1, 1, 1]
    stepped = roll(batch, EgoStates.stack([ego, ego]), 5)
    alone = roll(full, ego[None], 5)
    np.testing.assert_allclose(stepped.s, alone.s, atol=1e-9)
