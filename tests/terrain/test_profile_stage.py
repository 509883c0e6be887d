"""The profile stage on detrend-shaped grids (grid.zarr: height_mm, extrapolated, x0/y0/step_mm)
made from dicvd's simulated surfaces, whose heights are exact: PSD peaks of Belgian paving and
the ISO 8608 class read off profiles taken from the grid, holes and extrapolated nodes kept out
of the metrics, the lines named for what they are, and the report's section.

The stage function runs in a StageContext over a real Store directory (no Prefect: the stage
machinery has its own tests); the end-to-end run through stereo and grid is in test_profile_e2e.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from dicvd.errors import DicvdError
from dicvd.sim import heightfield as hf
from dicvd.terrain import profile as pr
from storage.store import Store
from storage.tables import read_table
from tasks.stage import StageContext
from tasks.terrain_profile import ProfileParams, profile


def write_grid(path, h, x0_mm, y0_mm, step_mm, extrapolated=None):
    """grid.zarr as subsample / detrend write it (the COMMON.md contract)."""
    g = zarr.open_group(str(path), mode="w")
    nx, ny = h.shape
    g.create_array("height_mm", data=np.asarray(h, np.float32), chunks=(min(1000, nx), ny))
    ext = np.zeros(h.shape, bool) if extrapolated is None else extrapolated
    g.create_array("extrapolated", data=ext, chunks=(min(1000, nx), ny))
    g.attrs.update({"x0_mm": float(x0_mm), "y0_mm": float(y0_mm), "step_mm": float(step_mm)})


def run_profile(tmp_path, h, x0_mm, y0_mm, step_mm, extrapolated=None, **params):
    store = Store(tmp_path / "store")
    rel = "campaigns/c/runs/r/stages/detrend"
    (store.root / rel).mkdir(parents=True)
    write_grid(store.root / rel / "grid.zarr", h, x0_mm, y0_mm, step_mm, extrapolated)
    out = store.root / "campaigns/c/runs/r/stages/profile"
    out.mkdir()
    ctx = StageContext(store, "c", "r", "profile", ProfileParams(**params), out,
                       {"detrend": {"path": rel, "run": "r", "stage": "detrend", "fingerprint": "x"}}, {})
    return ctx, profile(ctx), out


@pytest.fixture(scope="module")
def paving_grid():
    """10 m of dicvd's Belgian paving (with its ISO 8608 B undulation) on a 2 mm grid, 0.3 m wide."""
    road = hf.belgian_paving(seed=2)
    step = 2.0
    nx, ny = 5001, 151
    h = road.raster(0.0, -120.0, step, nx, ny).T      # raster is (ny, nx): the grid is (nx, ny); centre line y = 30 mm (off the joints)
    return road, h, step


def test_paving_psd_peaks_from_grid_profiles(tmp_path, paving_grid):
    """Peaks at the brick pitch (7.32 and 14.64 cycles/m) within 2 %, read off the stage's PSD
    of the profile the grid gives along the strip's centre line (no wheel track on 0.3 m)."""
    road, h, step = paving_grid
    ctx, summary, out = run_profile(tmp_path, h, 0.0, -120.0, step)
    assert summary["lines_y_mm"] == [30.0]
    assert "centre line" in summary["lines_note"] and "-750.0" in summary["lines_note"]
    psd = read_table(out / "psd.parquet")
    assert psd.attrs["units"]["gd_m3"] == "m^3"
    peaks = pr.psd_peaks(psd["n_cyc_m"], psd["gd_m3"], band_cyc_m=(4.0, 20.0), n_peaks=2)
    want = np.array([1000.0, 2000.0]) / road.layout.pitch_x_mm
    np.testing.assert_allclose(peaks, want, rtol=0.02)
    # the stage's profile is the surface's line, and the IRI the same as from the exact line
    prof = read_table(out / "profiles.parquet")
    x, exact = road.profile_mm(10_002.0, step, y_mm=30.0)
    np.testing.assert_allclose(prof["height_mm"], exact[:len(prof)], atol=1e-3)
    iri = read_table(out / "iri.parquet")
    ref = pr.iri(x / 1000.0, exact / 1000.0, segment_m=20.0)
    assert iri["iri_m_km"].iloc[0] == pytest.approx(ref["iri_m_km"].iloc[0], rel=1e-4)
    assert not iri["complete"].iloc[0] and "shorter than 20 m" in iri["flag"].iloc[0]
    for name in ("height_map", "profiles", "psd", "iri"):
        assert (out / f"{name}.png").stat().st_size > 5000
    # the report's section lists the lines, the class and the IRI, with the four figures
    from tasks.report import SECTION_BUILDERS
    ctx.inputs["profile"] = {"path": "campaigns/c/runs/r/stages/profile"}
    (sec,) = SECTION_BUILDERS["profile"](ctx)
    assert len(sec.figures) == 4 and any("ISO 8608" in k for k in sec.items)
    assert "centre line" in sec.items["lines note"]


@pytest.mark.parametrize("road_class", ["B", "C"])
def test_iso8608_class_from_grid_profiles(tmp_path, road_class):
    """dicvd's ISO 8608 B and C roads, 60 m on a 10 mm grid: classed right on both wheel tracks."""
    road = hf.iso8608_road(road_class, seed=4, n_components=600)
    h = road.raster(0.0, -800.0, 10.0, 6101, 161).T   # 61 m: three full 20 m segments after the 250 mm average
    _, summary, out = run_profile(tmp_path, h, 0.0, -800.0, 10.0, psd_segment_m=10.0)
    assert summary["lines_y_mm"] == [-750.0, 750.0] and summary["lines_note"] == ""
    assert summary["iso8608"] == {"-750": road_class, "750": road_class}
    metrics = json.loads((out / "metrics.json").read_text())
    for m in metrics["lines"].values():
        assert m["gd0_m3"] == pytest.approx(pr.ISO8608_GD0_M3[road_class], rel=0.6)
        assert m["iri_complete_segments"] == 3


def test_holes_and_extrapolated_nodes_stay_out_of_the_metrics(tmp_path):
    x = np.arange(3001) * 2.0
    h = np.tile((5.0 * np.sin(2 * np.pi * x / 700.0))[:, None], (1, 11))
    ext = np.zeros(h.shape, bool)
    ext[1000:1500] = True           # 1 m the grid extrapolated: not a measurement
    h[2000:2010] = np.nan           # a 20 mm hole: bridged
    _, summary, out = run_profile(tmp_path, h, 0.0, -10.0, 2.0, extrapolated=ext, lines_y_mm=[0.0])
    prof = read_table(out / "profiles.parquet")
    assert prof["filled"].sum() == 10 and prof["extrapolated"].sum() == 500
    assert prof["height_mm"][1000:1500].isna().all()
    iri = read_table(out / "iri.parquet")
    assert sorted(iri["piece"].unique()) == [0, 1]            # the car restarts after the gap
    assert iri["start_m"].iloc[-1] == pytest.approx(3.0)
    metrics = json.loads((out / "metrics.json").read_text())
    notes = " ".join(metrics["lines"]["0"]["notes"])
    assert "500 extrapolated nodes left out" in notes and "10 nodes bridged" in notes
    with pytest.raises(DicvdError, match="lines_y_mm.*outside the measured strip"):
        run_profile(tmp_path / "b", h, 0.0, -10.0, 2.0, lines_y_mm=[50.0])


def test_profile_params_are_checked():
    from dicvd.params import ParamError

    with pytest.raises(ParamError, match="ProfileParams.wheel_tracks_y_mm"):
        ProfileParams(wheel_tracks_y_mm=["left"])
    with pytest.raises(ParamError, match="ProfileParams.iri_segment_m"):
        ProfileParams(iri_segment_m=0)
    assert ProfileParams(lines_y_mm=[10, 20]).lines_y_mm == (10.0, 20.0)


def _publish(store, stage_name, write, inputs=None):
    """A stage published through the store's atomic write, as the stage machinery does."""
    m = {"stage": stage_name, "version": "t", "fingerprint": f"{stage_name}-fp", "params": {},
         "inputs": inputs or {}}
    with store.write_stage("c", "r", stage_name, m) as out:
        return write(out)


def test_export_crg_ply_parquet(tmp_path):
    """`dicvd export c r profile`: the CRG reads back through the ASAM C API with z = the grid's
    detrended heights within 1e-6 m; PLY holds the measured nodes; Parquet the stage's profiles.
    A damaged detrend stage is refused, and no file is left behind."""
    import open3d as o3d
    import pycrg

    from tests.helpers import run_cli

    road = hf.iso8608_road("C", seed=1, n_components=200)
    step = 5.0
    h = road.raster(1000.0, -60.0, step, 801, 25).T
    ext = np.zeros(h.shape, bool)
    ext[:, :2] = True
    store = Store(tmp_path / "store")
    _publish(store, "detrend", lambda out: write_grid(out / "grid.zarr", h, 1000.0, -60.0, step, ext))
    rel = str(store.stage_dir("c", "r", "detrend").relative_to(store.root))

    def run_stage(out):
        ctx = StageContext(store, "c", "r", "profile", ProfileParams(lines_y_mm=[0.0]), out,
                           {"detrend": {"path": rel, "run": "r", "stage": "detrend", "fingerprint": "x"}}, {})
        return profile(ctx)
    _publish(store, "profile", run_stage)

    res = run_cli("export", "c", "r", "profile", "--crg", tmp_path / "road.crg", "--ply", tmp_path / "road.ply",
                  "--parquet", tmp_path / "prof.parquet", store=store.root)
    assert res.exit_code == 0, res.output
    assert "OpenCRG KRBI, 801 x 25 nodes at 5 mm" in res.output
    with pycrg.DataSet.open(str(tmp_path / "road.crg")) as ds:
        cp = ds.create_contact_point()
        uu, vv = np.meshgrid((1000.0 + step * np.arange(801)) / 1000, (-60.0 + step * np.arange(25)) / 1000,
                             indexing="ij")
        z = np.asarray(cp.uv_to_z_many(uu.ravel(), vv.ravel())).reshape(uu.shape)
    np.testing.assert_allclose(z, h / 1000.0, atol=1e-6)
    assert len(o3d.io.read_point_cloud(str(tmp_path / "road.ply")).points) == 801 * 23
    np.testing.assert_allclose(read_table(tmp_path / "prof.parquet")["height_mm"], h[:, 12], atol=1e-4)
    # averaged to 10 mm: the block means
    res = run_cli("export", "c", "r", "profile", "--crg", tmp_path / "road10.crg", "--step-mm", "10",
                  store=store.root)
    assert res.exit_code == 0 and "400 x 12 nodes at 10 mm" in res.output, res.output
    res = run_cli("export", "c", "r", "profile", "--crg", tmp_path / "x.crg", "--step-mm", "7", store=store.root)
    assert res.exit_code == 2 and "whole multiple" in res.output
    res = run_cli("export", "c", "r", "profile", "--sample", "2", "--crg", tmp_path / "x.crg", store=store.root)
    assert res.exit_code == 2 and "--sample is for the stereo stage" in res.output
    # damage the grid: refused, nothing written
    victim = next(p for p in (store.stage_dir("c", "r", "detrend") / "grid.zarr").rglob("*") if p.is_file()
                  and p.stat().st_size > 100)
    victim.write_bytes(b"x" * victim.stat().st_size)
    res = run_cli("export", "c", "r", "profile", "--crg", tmp_path / "bad.crg", store=store.root)
    assert res.exit_code == 2 and "detrend" in res.output and "damaged" in res.output, res.output
    assert not (tmp_path / "bad.crg").exists() and not list(tmp_path.glob(".bad.crg*"))


def test_a_run_too_short_for_metrics_completes_and_says_why(tmp_path):
    """0.4 m of grid (a 4-frame test run): the profile is kept, no PSD / IRI / class is made up,
    and the reason goes to the console on every run (console_warnings) and into the report."""
    h = np.random.default_rng(1).normal(0, 1.0, (400, 21))
    ctx, summary, out = run_profile(tmp_path, h, 0.0, -10.0, 1.0)
    (w,) = summary["console_warnings"]
    assert "no road metrics along y = 0 mm" in w and "1 m" in w
    assert len(read_table(out / "profiles.parquet")) == 400
    assert read_table(out / "iri.parquet").empty and read_table(out / "psd.parquet").empty
    from tasks.report import SECTION_BUILDERS
    ctx.inputs["profile"] = {"path": "campaigns/c/runs/r/stages/profile"}
    (sec,) = SECTION_BUILDERS["profile"](ctx)
    assert "no road metrics" in sec.items["y = 0 mm"]
