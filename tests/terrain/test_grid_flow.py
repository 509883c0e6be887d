"""subsample and detrend in the run flow on a simulated stereo terrain run (`dicvd sim
terrain_profile`, real SGBM clouds from the stereo stage), placed by the true poses: the grid
against truth_height.npz, caching, a detrend parameter rerunning only detrend."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from storage.grid_store import GridReader
from storage.store import Store
from tests.helpers import run_cli

N_FRAMES = 8


@pytest.fixture(scope="module")
def processed(prefect, tmp_path_factory):
    from dicvd.sim.scenarios import write_scenario
    tmp = tmp_path_factory.mktemp("gridflow")
    spec_path = write_scenario("terrain_profile", tmp / "sim", seed=4, overrides={
        "n_frames": N_FRAMES, "width_px": 320, "height_px": 240, "calib_views": 12})
    store = tmp / "store"
    r = run_cli("campaign", "run", spec_path, "--set", "subsample.poses=truth", store=store)
    assert r.exit_code == 0, r.output
    st = Store(store)
    return spec_path, store, st, st.campaigns()[0], r.output


def _truth_error(st, camp, stage):
    spec = json.loads((st.campaign_dir(camp) / "spec.json").read_text())["runs"][0]
    from scipy.interpolate import RegularGridInterpolator
    th = np.load(Path(spec["truth"]).with_name("truth_height.npz"))
    f = RegularGridInterpolator((th["y_mm"], th["x_mm"]), th["height_mm"].astype(float), bounds_error=False)
    frames = pd.read_parquet(st.stage_dir(camp, "run01", "stereo") / "samples.parquet")["frame"]
    x0, y0 = pd.read_parquet(spec["truth"]).set_index("frame").loc[int(frames.iloc[0]), ["x_mm", "y_mm"]]
    r = GridReader(st.stage_dir(camp, "run01", stage) / "grid.zarr")
    h = r["height_mm"][:]
    gx, gy = np.meshgrid(r.x_mm() + x0, r.y_mm() + y0, indexing="ij")
    tz = f(np.stack([gy, gx], -1))
    meas = np.isfinite(h) & ~r["extrapolated"][:] & np.isfinite(tz)
    xx = np.broadcast_to(r.x_mm()[:, None], h.shape)[meas] / 1000.0
    return (h - tz)[meas], xx, meas.mean()


def test_grid_of_stereo_clouds_against_truth_height(processed):
    """Acceptance on real stereo clouds: <= 1 mm RMS against truth_height.npz after detrending (the
    error less its 2nd-degree polynomial: what the detrend leaves of it)."""
    _, store, st, camp, out = processed
    assert re.search(r"subsample\s+Completed", out) and re.search(r"detrend\s+Completed", out)
    e, xx, share = _truth_error(st, camp, "detrend")
    assert share > 0.8
    res = e - np.polyval(np.polyfit(xx, e, 2), xx)
    assert float(np.sqrt(np.mean(res ** 2))) <= 1.0
    e_sub, _, _ = _truth_error(st, camp, "subsample")
    assert float(np.sqrt(np.mean(e_sub ** 2))) <= 2.0       # true poses: only the stereo's depth error


def test_cached_and_detrend_rerun(processed):
    spec_path, store, st, camp, _ = processed
    before = st.manifest(camp, "run01", "subsample")["fingerprint"]
    r = run_cli("run", camp, "run01", "--set", "subsample.poses=truth", "--set", "detrend.method=highpass",
                store=store)
    assert r.exit_code == 0, r.output
    assert re.search(r"subsample\s+Cached", r.output) and re.search(r"detrend\s+Completed", r.output)
    assert st.manifest(camp, "run01", "subsample")["fingerprint"] == before
    doc = json.loads((st.stage_dir(camp, "run01", "detrend") / "detrend.json").read_text())
    assert doc["method"] == "highpass"
    r = run_cli("run", camp, "run01", "--set", "subsample.step_mm=0", store=store)
    assert r.exit_code == 2 and "subsample.step_mm" in r.output
