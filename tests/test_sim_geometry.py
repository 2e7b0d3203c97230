"""Geometry shortcuts that must not change answers: box overlap behind bounding circles, all-lane projection."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stplug.sim import make_scenario
from stplug.sim.geometry import box_corners, boxes_overlap


def separating_axis(a: np.ndarray, b: np.ndarray) -> bool:
    """Plain SAT for two quads (4, 2)."""
    for poly in (a, b):
        for k in range(4):
            edge = poly[(k + 1) % 4] - poly[k]
            normal = np.array([-edge[1], edge[0]])
            pa, pb = a @ normal, b @ normal
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(1.0, 30.0))
def test_overlap_matches_the_plain_test(seed: int, spread: float) -> None:
    rng = np.random.default_rng(seed)
    n, m = 12, 7
    a = box_corners(
        rng.uniform(-spread, spread, n),
        rng.uniform(-spread, spread, n),
        rng.uniform(-3, 3, n),
        rng.uniform(0.5, 6, n),
        rng.uniform(0.3, 2.5, n),
    )
    b = box_corners(
        rng.uniform(-spread, spread, m),
        rng.uniform(-spread, spread, m),
        rng.uniform(-3, 3, m),
        rng.uniform(0.5, 6, m),
        rng.uniform(0.3, 2.5, m),
    )
    got = boxes_overlap(a[:, None], b[None])
    assert got.shape == (n, m)
    expected = np.array([[separating_axis(a[i], b[j]) for j in range(m)] for i in range(n)])
    np.testing.assert_array_equal(got, expected)


def test_touching_and_apart_boxes() -> None:
    unit = box_corners(0.0, 0.0, 0.0, 2.0, 2.0)
    assert boxes_overlap(unit, box_corners(1.9, 0.0, 0.0, 2.0, 2.0))  # 0.1 m of overlap
    assert not boxes_overlap(unit, box_corners(2.1, 0.0, 0.0, 2.0, 2.0))
    assert not boxes_overlap(unit, box_corners(1.9, 1.9, np.pi / 4, 2.0, 2.0))  # corner to corner, rotated: apart
    assert boxes_overlap(unit[None].repeat(3, 0), unit).all()


@pytest.mark.parametrize("scenario_type", ["starting_left_turn", "high_lateral_acceleration", "changing_lane"])
def test_offsets_to_all_lanes_at_once_equal_each_lane_projected_alone(scenario_type: str) -> None:
    roadmap = make_scenario(scenario_type, 1).roadmap
    points = np.concatenate([lane.centerline.points for lane in roadmap.lanes.values()])
    rng = np.random.default_rng(0)
    xy = rng.uniform(points.min(0) - 20.0, points.max(0) + 20.0, (300, 2))  # inside, beside and past the lanes
    s, d, ids = roadmap.lane_offsets(xy)
    for j, lane_id in enumerate(ids):
        s_alone, d_alone = roadmap.lanes[lane_id].centerline.project(xy)
        np.testing.assert_array_equal(s[:, j], s_alone)
        np.testing.assert_array_equal(d[:, j], d_alone)


def test_offsets_within_a_reach_are_exact_near_and_infinite_far() -> None:
    roadmap = make_scenario("starting_left_turn", 2).roadmap
    points = np.concatenate([lane.centerline.points for lane in roadmap.lanes.values()])
    rng = np.random.default_rng(1)
    xy = rng.uniform(points.min(0) - 60.0, points.max(0) + 60.0, (400, 2))
    s, d, ids = roadmap.lane_offsets(xy)
    s_r, d_r, _ = roadmap.lane_offsets(xy, reach=10.0)
    lengths = np.array([roadmap.lanes[i].centerline.length for i in ids])
    distance = np.hypot(d, s - np.clip(s, 0.0, lengths))  # from the exact (s, d): distance to each centreline
    near = distance <= 10.0
    lost = ~near.any(axis=1)  # no lane within reach: the exact row
    assert near.any() and lost.any() and (~near & ~lost[:, None]).any()
    np.testing.assert_array_equal(s_r[near], s[near])
    np.testing.assert_array_equal(d_r[near], d[near])
    np.testing.assert_array_equal(d_r[lost], d[lost])
    assert np.isinf(d_r[~near & ~lost[:, None]]).all()
