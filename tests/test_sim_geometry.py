"""Box overlap: the bounding-circle shortcut decides exactly what the full separating-axis test decides."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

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
    a = box_corners(rng.uniform(-spread, spread, n), rng.uniform(-spread, spread, n), rng.uniform(-3, 3, n),
                    rng.uniform(0.5, 6, n), rng.uniform(0.3, 2.5, n))
    b = box_corners(rng.uniform(-spread, spread, m), rng.uniform(-spread, spread, m), rng.uniform(-3, 3, m),
                    rng.uniform(0.5, 6, m), rng.uniform(0.3, 2.5, m))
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
