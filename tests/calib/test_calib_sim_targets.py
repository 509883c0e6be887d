"""The rendered targets: reproducible, and detections line up with the truth for all three target types."""
from __future__ import annotations

import numpy as np
import pytest

from dicvd.calib import TargetSpec, detect_targets
from dicvd.sim.targets import simulate_mono_views, target_pattern


def test_bit_for_bit_reproducible():
    spec = TargetSpec("chessboard", 9, 6, 20.0)
    a = simulate_mono_views(spec, n_views=2, seed=7)
    b = simulate_mono_views(spec, n_views=2, seed=7)
    c = simulate_mono_views(spec, n_views=2, seed=8)
    assert np.array_equal(a.images, b.images) and np.array_equal(a.rvecs, b.rvecs)
    assert not np.array_equal(a.images, c.images)


@pytest.mark.parametrize("spec", [TargetSpec("chessboard", 9, 6, 20.0), TargetSpec("circles", 7, 5, 25.0),
                                  TargetSpec("acircles", 4, 11, 15.0)], ids=lambda s: s.kind)
def test_detection_order_matches_object_points(spec):
    v = simulate_mono_views(spec, n_views=3, seed=11)
    dets = detect_targets(list(v.images), spec)
    found = [(d, p) for d, p in zip(dets, v.points_px) if d.found]
    assert found
    for d, p in found:
        err = np.linalg.norm(d.corners_px - p, axis=1)
        err_rev = np.linalg.norm(d.corners_px[::-1] - p, axis=1)
        # Same order as object_points, or the grid numbered from the opposite corner (180 deg).
        assert min(err.max(), err_rev.max()) < 0.5


def test_pattern_saddle_at_origin():
    spec = TargetSpec("chessboard", 9, 6, 20.0)
    g = target_pattern(spec, np.array([-1.0, 1.0, -1.0, 1.0]), np.array([-1.0, 1.0, 1.0, -1.0]))
    assert g[0] == g[1] and g[2] == g[3] and g[0] != g[2]
