"""The real Belgian block (ASAM OpenCRG sample, measured by DaimlerChrysler) as the terrain of a
simulated stereo run (``dicvd sim terrain_profile --set 'surface=crg FILE'``), processed end to
end: ingest, calibrate, stereo (the run flow), then subsample (true poses), detrend and profile,
and the CRG export -- against the CRG surface itself.

Small here (2 m at 320x240, 20 stereo samples); the 10 m, 640x480 acceptance run with the PSD
from 0.5 cycles/m is bench/bench_terrain_profile.py.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dicvd.sim import heightfield as hf
from dicvd.terrain import profile as pr
from storage.grid_store import GridReader
from storage.store import Store
from tasks.stage import StageContext
from tests.helpers import run_cli

BELGIAN = Path("/work/shared/data/opencrg-samples/crg-bin/belgian_block.crg")


def _stage(store, camp, name, params, inputs, spec):
    from tasks import terrain_grid as tgr
    from tasks import terrain_profile as tpr
    cls, fn = {"subsample": (tgr.SubsampleStageParams, tgr.subsample), "detrend": (tgr.DetrendStageParams, tgr.detrend),
               "profile": (tpr.ProfileParams, tpr.profile)}[name]
    out = store.root / "e2e" / name
    out.mkdir(parents=True)
    refs = {k: {"path": str(v.relative_to(store.root)), "run": "run01", "stage": k, "fingerprint": k}
            for k, v in inputs.items()}
    ctx = StageContext(store, camp, "run01", name, cls(**params), out, refs, spec)
    return out, fn(ctx)


@pytest.fixture(scope="module")
def belgian_run(prefect, tmp_path_factory):
    from dicvd.sim.scenarios import write_scenario
    tmp = tmp_path_factory.mktemp("belgian")
    spec_path = write_scenario("terrain_profile", tmp / "sim", seed=0, overrides={
        "n_frames": 40, "width_px": 320, "height_px": 240, "calib_views": 12, "surface": f"crg {BELGIAN}"})
    r = run_cli("campaign", "run", spec_path, "--set", "stereo.stride=2", "--set", "subsample.poses=truth",
                store=tmp / "store")
    assert r.exit_code == 0, r.output
    store = Store(tmp / "store")
    camp = store.campaigns()[0]
    spec = {"name": "run01", "truth": str(tmp / "sim" / "run01" / "truth.parquet")}
    stereo = store.stage_dir(camp, "run01", "stereo")
    sub, _ = _stage(store, camp, "subsample", {"poses": "truth"},
                    {"stereo": stereo, "calibrate": store.stage_dir(camp, "_rig", "calibrate")}, spec)
    det, _ = _stage(store, camp, "detrend", {}, {"subsample": sub}, spec)
    prof, summary = _stage(store, camp, "profile", {}, {"detrend": det}, spec)
    samples = pd.read_parquet(stereo / "samples.parquet")
    first = pd.read_parquet(spec["truth"]).set_index("frame").loc[int(samples["frame"].iloc[0])]
    return {"store": store, "sub": sub, "det": det, "prof": prof, "summary": summary, "tmp": tmp,
            "offset_mm": (float(first["x_mm"]), float(first["y_mm"])), "surface": hf.crg_surface(BELGIAN)}


def test_belgian_block_heights_and_psd_against_the_crg(belgian_run):
    """Height RMS against the CRG <= 1.5 mm after the detrend's polynomial (measured 0.79 mm; raw
    1.6 mm, a +1.4 mm offset of the calibrated rig's depth the detrend removes), the centre-line
    PSD within 10 % of the CRG's per octave over 1-16 cycles/m (measured <= 7 %)."""
    r = belgian_run
    dx, dy = r["offset_mm"]
    g = GridReader(r["sub"] / "grid.zarr")
    h = g["height_mm"][:].astype(float)
    ok = np.isfinite(h) & ~g["extrapolated"][:]
    assert ok.mean() > 0.6
    gx, gy = np.meshgrid(g.x_mm(), g.y_mm(), indexing="ij")
    e = (h - r["surface"].height_mm(gx + dx, gy + dy))[ok]
    xx = gx[ok] / 1000.0
    rms = float(np.sqrt(np.mean((e - np.polyval(np.polyfit(xx, e, 2), xx)) ** 2)))
    assert rms <= 1.5, rms

    prof = pd.read_parquet(r["prof"] / "profiles.parquet")
    y = float(prof["y_mm"].iloc[0])
    x_m, meas = prof["x_m"].to_numpy(), prof["height_mm"].to_numpy()
    fin = np.flatnonzero(np.isfinite(meas))
    sl = slice(fin[0], fin[-1] + 1)
    m = pd.Series(meas[sl]).interpolate().to_numpy()
    t = r["surface"].height_mm(x_m[sl] * 1000.0 + dx, np.full(m.size, y + dy))
    seg = (m.size - 1) * g.step_mm / 1000.0
    ob_m = pr.octave_bands(*pr.displacement_psd(m, g.step_mm, segment_m=seg), 1.0, 16.0)
    ob_t = pr.octave_bands(*pr.displacement_psd(t, g.step_mm, segment_m=seg), 1.0, 16.0)
    np.testing.assert_allclose(ob_m["power_mm2"], ob_t["power_mm2"], rtol=0.10)


def test_belgian_block_profile_report_and_crg_export(belgian_run):
    """The stage's lines and notes, and the exported CRG: the ASAM reader gives back the detrended grid."""
    import pycrg

    r = belgian_run
    s = r["summary"]
    assert len(s["lines_y_mm"]) == 1 and "centre line" in s["lines_note"]
    metrics = json.loads((r["prof"] / "metrics.json").read_text())
    (line,) = metrics["lines"].values()
    assert line["iso8608_class"] in "ABCDEFGH" and line["iso8608_note"]      # 2 m: Gd(n0) extrapolated, said
    iri = pd.read_parquet(r["prof"] / "iri.parquet")
    assert (iri["flag"].str.contains("lead-in slope over less than 11 m")).all()
    from dicvd.terrain import crg as crgio
    g = GridReader(r["det"] / "grid.zarr")
    h = g["height_mm"][:]
    info = crgio.write_grid_crg(r["tmp"] / "belgian.crg", h, x0_mm=g.x0_mm, y0_mm=g.y0_mm, step_mm=g.step_mm)
    i, j = np.nonzero(np.isfinite(h))
    pick = np.random.default_rng(0).choice(i.size, 500, replace=False)
    with pycrg.DataSet.open(str(r["tmp"] / "belgian.crg"), check=True) as ds:
        z = ds.create_contact_point().uv_to_z_many((g.x0_mm + g.step_mm * i[pick]) / 1000.0,
                                                   (g.y0_mm + g.step_mm * j[pick]) / 1000.0)
    np.testing.assert_allclose(z, h[i[pick], j[pick]] / 1000.0, atol=1e-6)
    assert info["nu"] >= 1000
