"""OpenCRG export/import through the ASAM reference C API (PyPI pycrg), PLY and Parquet exports,
and the simulator's surface from a CRG file.

Ground truth: the ASAM sample files (../shared/data/opencrg-samples) and the values the
reference C API evaluates on them (REFERENCE_pycrg_eval.txt: z(u, v) and x/y(u, v) at 9 interior
points per file).
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd
import pycrg
import pytest

from dicvd.errors import DicvdError
from dicvd.terrain import crg

SAMPLES = Path("/work/shared/data/opencrg-samples")
BELGIAN = SAMPLES / "crg-bin" / "belgian_block.crg"


def _reference_points() -> dict[str, np.ndarray]:
    out, cur = {}, None
    for line in (SAMPLES / "REFERENCE_pycrg_eval.txt").read_text().splitlines():
        m = re.match(r"(crg-\S+\.crg):", line)
        if m:
            cur = m.group(1)
            out[cur] = []
            continue
        m = re.match(r"\s+u=(\S+) v=(\S+) z=(\S+) xy=\((\S+), (\S+)\)", line)
        if m:
            out[cur].append([float(v) for v in m.groups()])
    return {k: np.array(v) for k, v in out.items()}


REFERENCE = _reference_points()
LOADABLE = sorted(k for k in REFERENCE if "testOptionBorderMode" not in k)


def _evaluate(path, pts):
    with pycrg.DataSet.open(str(path)) as ds:
        cp = ds.create_contact_point()
        z = cp.uv_to_z_many(pts[:, 0], pts[:, 1])
        x, y = cp.uv_to_xy_many(pts[:, 0], pts[:, 1])
    return np.asarray(z), np.asarray(x), np.asarray(y)


@pytest.mark.parametrize("name", LOADABLE)
def test_asam_samples_import_and_reexport_exactly(name, tmp_path):
    """Every ASAM sample imports; re-exported by dicvd it reads back through the reference C API
    with z within 1e-6 m and x/y within 1e-6 m of the reference at the sample points
    (measured: <= 5e-8 m z, <= 7e-7 m x/y on the circle)."""
    pts = REFERENCE[name]
    road = crg.read_crg(SAMPLES / name)
    assert np.isfinite(road.z_m).any() and road.z_m.shape == (road.u_m.size, road.v_m.size)
    out = tmp_path / "re.crg"
    crg.write_crg(out, road.z_m, road.u_m[0], road.du_m, road.v_m, phi_rad=road.phi_rad, x0_m=road.x_m[0],
                  y0_m=road.y_m[0], comment=f"re-export of {name}")
    z, x, y = _evaluate(out, pts)
    np.testing.assert_allclose(z, pts[:, 2], atol=1e-6, rtol=0)
    np.testing.assert_allclose(x, pts[:, 3], atol=1e-6, rtol=0)
    np.testing.assert_allclose(y, pts[:, 4], atol=1e-6, rtol=0)


def test_real_belgian_block_imports_as_a_dicvd_grid():
    road = crg.read_crg(BELGIAN)
    g = crg.road_to_grid(road)
    assert g["height_mm"].shape == (1001, 341) and g["step_mm"] == 10.0
    assert (g["x0_mm"], g["y0_mm"]) == (730_000.0, -1700.0)
    # the reference z at its 9 points are nodes of the grid (u, v on the 1 cm lattice)
    pts = REFERENCE["crg-bin/belgian_block.crg"]
    i = np.rint((pts[:, 0] * 1000 - g["x0_mm"]) / 10).astype(int)
    j = np.rint((pts[:, 1] * 1000 - g["y0_mm"]) / 10).astype(int)
    np.testing.assert_allclose(g["height_mm"][i, j] / 1000.0, pts[:, 2], atol=1e-6)


def test_dicvd_grid_reads_back_through_the_reference_reader(tmp_path):
    """A dicvd grid (x along, y left, mm) written as CRG: z at every node and between nodes
    (bilinear, OpenCRG's interpolation) within 1e-6 m; x/y of the nodes are the grid's."""
    rng = np.random.default_rng(4)
    nx, ny, step = 301, 41, 5.0
    x0, y0 = 1234.0, -100.0
    h = (rng.normal(0, 8.0, (nx, ny)) + 40.0 * np.sin(np.arange(nx) / 30.0)[:, None]).astype(np.float32)
    h[:, :2] = np.nan                              # a strip narrower at one side: NaN at the border
    h[100, 20] = np.nan                            # a hole inside a cross section: filled across
    out = tmp_path / "grid.crg"
    info = crg.write_grid_crg(out, h, x0_mm=x0, y0_mm=y0, step_mm=step,
                              comment="dicvd terrain: a-campaign-with-a-long-name-of-forty-characters / run01, "
                                      "detrended grid (stage detrend), step 5 mm\n$not a header")
    assert info["filled"] == 1 and info["nu"] == nx
    ct = " ".join(str(pycrg.read_header(str(out)).comment).split())   # records <= 72 characters: wrapped
    assert "a-campaign-with-a-long-name-of-forty-characters" in ct and "step 5 mm" in ct
    uu, vv = np.meshgrid((x0 + step * np.arange(nx)) / 1000, (y0 + step * np.arange(ny)) / 1000, indexing="ij")
    sel = np.isfinite(h)
    z, x, y = _evaluate(out, np.column_stack([uu[sel], vv[sel]]))
    np.testing.assert_allclose(z, h[sel] / 1000.0, atol=1e-6, rtol=0)
    np.testing.assert_allclose(x, uu[sel], atol=1e-6)
    np.testing.assert_allclose(y, vv[sel], atol=1e-6)
    # the filled node: the mean of its neighbours across; between nodes: bilinear
    zf, _, _ = _evaluate(out, np.array([[uu[100, 20], vv[100, 20]]]))
    assert zf[0] == pytest.approx((h[100, 19] + h[100, 21]) / 2000.0, abs=1e-6)
    um, vm = (uu[10, 10] + uu[11, 10]) / 2, (vv[10, 10] + vv[10, 11]) / 2
    zm, _, _ = _evaluate(out, np.array([[um, vm]]))
    assert zm[0] == pytest.approx(h[10:12, 10:12].astype(float).mean() / 1000.0, abs=1e-6)


def test_crg_refusals_name_the_file(tmp_path):
    with pytest.raises(DicvdError, match="testOptionBorderMode.crg: OpenCRG cannot read it.*handmade_sloped_opt"):
        crg.read_crg(SAMPLES / "crg-txt" / "testOptionBorderMode.crg")
    with pytest.raises(DicvdError, match="nothere.crg: not found"):
        crg.read_crg(tmp_path / "nothere.crg")
    h = np.zeros((5, 4))
    h[2] = np.nan
    with pytest.raises(DicvdError, match="x = 20 mm .*has no height"):
        crg.write_grid_crg(tmp_path / "bad.crg", h, x0_mm=0.0, y0_mm=0.0, step_mm=10.0)
    assert not (tmp_path / "bad.crg").exists()
    with pytest.raises(DicvdError, match="equal, regular steps"):
        crg.road_to_grid(crg.read_crg(SAMPLES / "crg-txt" / "handmade_curved.crg"))


def test_ply_and_parquet_exports(tmp_path):
    import open3d as o3d

    h = np.arange(12.0).reshape(4, 3)
    h[0, 0] = np.nan
    keep = np.ones_like(h, bool)
    keep[3, 2] = False
    n = crg.write_ply(tmp_path / "g.ply", h, x0_mm=100.0, y0_mm=-10.0, step_mm=2.0, keep=keep)
    pc = o3d.io.read_point_cloud(str(tmp_path / "g.ply"))
    pts = np.asarray(pc.points)
    assert n == 10 == len(pts) and pc.has_colors()
    np.testing.assert_allclose(pts[0], [100.0, -8.0, 1.0])
    prof = pd.DataFrame({"line": 0, "y_mm": 0.0, "x_m": [0.0, 0.001], "height_mm": [1.0, 2.0], "filled": False})
    crg.write_profiles_parquet(tmp_path / "p.parquet", prof)
    import pyarrow.parquet as pq
    t = pq.read_table(tmp_path / "p.parquet")
    assert b"height_mm" in t.schema.metadata[b"units"]
    pd.testing.assert_frame_equal(t.to_pandas(), prof)


def test_simulator_surface_from_crg_is_the_reference_readers():
    """The simulator's CRG height field equals the C API's z(u, v) off the nodes (bilinear both)."""
    from dicvd.sim import heightfield as hf

    s = hf.crg_surface(BELGIAN)
    rng = np.random.default_rng(0)
    x = rng.uniform(-400.0, 9400.0, 2000)
    y = rng.uniform(-1690.0, 1690.0, 2000)
    with pycrg.DataSet.open(str(BELGIAN)) as ds:
        g = ds.grid()
        cp = ds.create_contact_point()
        z_ref = np.asarray(cp.uv_to_z_many(730.5 + x / 1000, y / 1000)) * 1000
        uu, vv = np.meshgrid(g.u, g.v, indexing="ij")
        mean = float(np.mean(cp.uv_to_z_many(uu.ravel(), vv.ravel()))) * 1000
    np.testing.assert_allclose(s.height_mm(x, y), z_ref - mean, atol=1e-3)   # 1 um


def test_sim_surface_option_is_checked():
    from dicvd.sim.scenarios import scenario_params

    p = scenario_params("terrain_profile", {"surface": f"crg {BELGIAN}"})
    assert p.surface.endswith("belgian_block.crg")
    with pytest.raises(DicvdError, match="surface.*'crg FILE'"):
        scenario_params("terrain_profile", {"surface": "belgian"})
    with pytest.raises(DicvdError, match="surface.*not found"):
        scenario_params("terrain_profile", {"surface": "crg /nonexistent/road.crg"})
