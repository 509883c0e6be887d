"""The structured inverse-distance grid (thesis eqs 7.6-7.13) against the KD-tree IDW reference
and the exact surface, its extrapolation, and bad input."""
from __future__ import annotations

import numpy as np
import pytest

from dicvd.errors import DicvdError
from dicvd.terrain import grid as tg
from tests.terrain.grid_scenes import truth_scene


@pytest.fixture(scope="module")
def moving_clouds():
    """Six clouds over the thesis sinusoid with roll, pitch, yaw and heave per sample (rig motion)
    and 20 % of their points invalid (stereo holes)."""
    sc = truth_scene(n_samples=6, spacing_mm=150.0, roll_deg=[0, 2, -1, 0, 1.5, -2], pitch_deg=[0, 1, -1.5, 2, 0, 1],
                     yaw_deg=[0, 1, 3, 5, 2, -2], heave_mm=[0, 5, -3, 2, 0, 8], hole_share=0.2, seed=1)
    clouds = [tg.organised_cloud(c, T, k) for k, (c, T) in enumerate(zip(sc.clouds_cam, sc.T_world_cam))]
    return sc, clouds


@pytest.mark.parametrize("radius_mm, power", [(4.0, 2.0), (7.0, 3.0)])
def test_structured_equals_kdtree(moving_clouds, radius_mm, power):
    """Acceptance: equal to the KD-tree grid within 1e-6 m where both are defined (and defined at
    the same nodes, from the same number of points)."""
    _, clouds = moving_clouds
    p = tg.IdwParams(step_mm=2.0, power=power, radius_mm=radius_mm)
    spec = tg.grid_covering(clouds, p.step_mm)
    s = tg.structured_idw(clouds, spec, p, extrapolate=False)
    k = tg.kdtree_idw(clouds, spec, p)
    fs, fk = np.isfinite(s.height_mm), np.isfinite(k.height_mm)
    assert fs.sum() > 0.5 * fs.size
    np.testing.assert_array_equal(fs, fk)
    np.testing.assert_array_equal(s.count, k.count)
    assert float(np.max(np.abs(s.height_mm[fs] - k.height_mm[fs]))) <= 1e-3      # 1e-6 m
    np.testing.assert_allclose(s.spread_mm[fs], k.spread_mm[fs], atol=1e-6)


def test_chunks_equal_the_whole_grid(moving_clouds):
    """Rows computed chunk by chunk (what the stage does) are the rows of the whole grid."""
    _, clouds = moving_clouds
    p = tg.IdwParams(radius_mm=4.0, max_extrapolation_mm=20.0)
    spec = tg.grid_covering(clouds, 2.0)
    whole = tg.structured_idw(clouds, spec, p)
    edges = [0, 37, 200, spec.nx]
    parts = [tg.idw_block(clouds, spec, p, a, b) for a, b in zip(edges[:-1], edges[1:])]
    h = np.concatenate([b.height_mm for b in parts])
    np.testing.assert_array_equal(np.isnan(h), np.isnan(whole.height_mm))
    np.testing.assert_allclose(h, whole.height_mm, atol=1e-9, equal_nan=True)
    np.testing.assert_array_equal(np.concatenate([b.extrapolated for b in parts]), whole.extrapolated)


def test_grid_follows_the_true_surface(moving_clouds):
    sc, clouds = moving_clouds
    p = tg.IdwParams(radius_mm=4.0)
    spec = tg.grid_covering(clouds, 1.0)
    g = tg.structured_idw(clouds, spec, p, extrapolate=False)
    gx, gy = np.meshgrid(spec.x_mm(), spec.y_mm(), indexing="ij")
    err = g.height_mm - sc.surface.height_mm(gx, gy)
    ok = np.isfinite(err)
    # exact points: the IDW's averaging over R on the sinusoid (slope <= 0.21) is all that is left
    assert float(np.sqrt(np.mean(err[ok] ** 2))) < 0.1


def test_extrapolation_is_the_nearest_neighbour_and_flagged(moving_clouds):
    """Nodes no point reaches take the height of the nearest cloud point (the thesis' ranked boundary
    search), flagged; beyond max_extrapolation_mm they are NaN."""
    _, clouds = moving_clouds
    p = tg.IdwParams(radius_mm=3.0, max_extrapolation_mm=15.0)
    spec = tg.grid_covering(clouds, 2.0)
    g = tg.structured_idw(clouds, spec, p)
    ext = g.extrapolated
    assert ext.sum() > 100 and np.all(g.count[ext] == 0) and np.all(np.isnan(g.spread_mm[ext]))
    pts = np.concatenate([c.xyz_mm[np.isfinite(c.xyz_mm[..., 0])] for c in clouds])
    from scipy.spatial import cKDTree
    ix, iy = np.nonzero(ext)
    q = np.column_stack([spec.x0_mm + ix * spec.step_mm, spec.y0_mm + iy * spec.step_mm])
    d, idx = cKDTree(pts[:, :2]).query(q)
    assert float(d.max()) <= 15.0 + 1e-9
    same = np.isclose(g.height_mm[ext], pts[idx, 2], atol=1e-9)
    # the halting rule (stop at the first cloud whose nearest point is no closer) may keep another
    # cloud's point where two clouds' boundaries are about as close; the height is then as near
    assert same.mean() > 0.95
    assert float(np.max(np.abs(g.height_mm[ext] - pts[idx, 2]))) < 2.0
    # nothing beyond 15 mm of every point
    empty = np.isnan(g.height_mm)
    ex, ey = np.nonzero(empty)
    if ex.size:
        d2, _ = cKDTree(pts[:, :2]).query(np.column_stack([spec.x0_mm + ex * spec.step_mm, spec.y0_mm + ey * spec.step_mm]))
        assert float(d2.min()) > 15.0 - 1e-9


def test_a_node_on_a_point_takes_its_height():
    """d = 0 (eq 7.7's infinite weight): the node takes that point's height."""
    xyz = np.zeros((3, 3, 3))
    xyz[..., 0], xyz[..., 1] = np.meshgrid(np.arange(3.0), np.arange(3.0), indexing="ij")
    xyz[..., 2] = np.arange(9.0).reshape(3, 3)
    c = tg.organised_cloud(xyz)
    g = tg.structured_idw([c], tg.GridSpec(0.0, 0.0, 1.0, 3, 3), tg.IdwParams(radius_mm=1.5))
    np.testing.assert_allclose(g.height_mm, xyz[..., 2], atol=1e-9)
    assert g.count[1, 1] == 9 and g.count[0, 0] == 4


def test_bad_clouds_and_parameters_are_refused():
    with pytest.raises(DicvdError, match="sample 7: 2 valid points"):
        bad = np.full((4, 4, 3), np.nan)
        bad[0, 0] = bad[1, 1] = 0.0
        tg.organised_cloud(bad, sample=7)
    with pytest.raises(DicvdError, match="expected an \\(H, W, 3\\) array"):
        tg.organised_cloud(np.zeros((4, 4)))
    with pytest.raises(DicvdError, match="T_world_cloud must be a finite 4 x 4"):
        tg.organised_cloud(np.zeros((4, 4, 3)), np.full((4, 4), np.nan), sample=2)
    with pytest.raises(DicvdError, match="radius_mm"):
        tg.IdwParams(radius_mm=0.0)
    with pytest.raises(DicvdError, match="iterations"):
        tg.IdwParams(iterations=-1)


def test_poses_from_trajectory_are_the_simulators_camera_poses():
    from dicvd.mount import Mount
    from dicvd.sim import motion as mo
    tr = mo.straight_run(mo.constant_speed(3.6), 0.0).sample(np.array([0.0, 0.5]))
    mount = Mount(600.0)
    T = tg.poses_from_trajectory(tr.x_mm, tr.y_mm, tr.z_mm, tr.roll_deg, tr.pitch_deg, tr.yaw_deg, mount)
    sim = mo.camera_poses(tr, mount)
    for k in range(2):
        np.testing.assert_allclose(T[k, :3, :3], sim[k].R_world_cam, atol=1e-12)
        np.testing.assert_allclose(T[k, :3, 3], sim[k].t_world_mm - [tr.x_mm[0], tr.y_mm[0], 0.0], atol=1e-9)
