"""The stereo stage in the run flow on a simulated terrain run (``dicvd sim terrain_profile``):
the output contract, the depth against the simulator's truth, the PLY export, parameters, and
the refusals."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import yaml

from dicvd.mount import Mount
from dicvd.rig import depth_resolution_canonical_mm
from storage.store import Store
from storage.tables import read_table
from tests.helpers import run_cli
from tests.terrain import stereo_truth as truth

N_FRAMES = 4


@pytest.fixture(scope="module")
def terrain_run(tmp_path_factory):
    from dicvd.sim.scenarios import write_scenario
    out = tmp_path_factory.mktemp("terrain")
    # 320x240 keeps it quick; 12 chessboard views calibrate the rig (the stage rectifies with that)
    return write_scenario("terrain_profile", out / "sim", seed=2,
                          overrides={"n_frames": N_FRAMES, "width_px": 320, "height_px": 240, "calib_views": 12})


@pytest.fixture(scope="module")
def processed(prefect, terrain_run, tmp_path_factory):
    store = tmp_path_factory.mktemp("store") / "store"
    r = run_cli("campaign", "run", terrain_run, store=store)
    assert r.exit_code == 0, r.output
    st = Store(store)
    camp = st.campaigns()[0]
    return store, st, camp


def test_output_contract(processed):
    store, st, camp = processed
    d = st.stage_dir(camp, "run01", "stereo")
    import zarr
    g = zarr.open_group(str(d / "clouds.zarr"), mode="r")
    assert g["xyz_mm"].dtype == np.float32 and g["xyz_mm"].shape == (N_FRAMES, 240, 320, 3)
    assert g["grey"].dtype == np.uint8 and g["grey"].shape == (N_FRAMES, 240, 320)
    assert g["valid"].dtype == bool and g["valid"].shape == (N_FRAMES, 240, 320)
    assert g["xyz_mm"].chunks == (1, 240, 320, 3) and g["grey"].chunks == (1, 240, 320)
    assert g["valid"].chunks == (1, 240, 320)
    xyz, valid = g["xyz_mm"][1], g["valid"][1]
    assert np.isfinite(xyz[valid]).all() and np.isnan(xyz[~valid]).all()
    samples = read_table(d / "samples.parquet")
    assert list(samples.columns[:4]) == ["sample", "frame", "t_s", "valid_share"]
    assert samples["frame"].tolist() == list(range(N_FRAMES)) and samples.attrs["units"]["t_s"] == "s"
    sim_truth = pd.read_parquet(json.loads((st.campaign_dir(camp) / "spec.json").read_text())["runs"][0]["truth"])
    np.testing.assert_allclose(samples["t_s"], sim_truth["t_s"], atol=1e-4)    # the DAQ clock
    np.testing.assert_allclose(samples["valid_share"], g["valid"][:].mean(axis=(1, 2)))
    rect = json.loads((d / "rectification.json").read_text())
    assert {"R1", "P1", "Q", "size"} <= set(rect) and rect["size"] == [320, 240]
    m = st.manifest(camp, "run01", "stereo")
    assert m["params"]["mode"] == "sgbm" and m["params"]["lr_max_diff_px"] == 1.0


def test_depth_against_the_simulated_truth(processed, terrain_run):
    store, st, camp = processed
    import zarr
    d = st.stage_dir(camp, "run01", "stereo")
    g = zarr.open_group(str(d / "clouds.zarr"), mode="r")
    rect = json.loads((d / "rectification.json").read_text())
    spec = yaml.safe_load(terrain_run.read_text())
    sim = terrain_run.parent / "run01"
    rows = pd.read_parquet(sim / "truth.parquet").set_index("frame")
    heights = np.load(sim / "truth_height.npz")
    mount = Mount.from_dict(spec["rig"]["mount"])
    samples = read_table(d / "samples.parquet")
    errors = np.concatenate([
        truth.run_depth_errors_mm(g["xyz_mm"][i], g["valid"][i], rect["R1"], rows.loc[int(f)], mount, heights)
        for i, f in zip(samples["sample"], samples["frame"])])
    z = float(samples["depth_median_mm"].median())
    step = depth_resolution_canonical_mm(z, truth.BASELINE_MM, truth.FOCAL_MM, truth.PIXEL_UM / 1000.0)
    med = float(np.median(errors))
    robust = 1.4826 * float(np.median(np.abs(errors - med)))
    print(f"\nsinusoid run, {errors.size} points at {z:.0f} mm (1 px = {step:.2f} mm): bias {med:+.3f} mm, "
          f"robust sd {robust:.3f} mm, rms {np.sqrt(np.mean(errors ** 2)):.3f} mm, valid "
          f"{samples['valid_share'].mean():.3f}")
    assert samples["valid_share"].min() >= 0.4
    # a calibrated rig: its baseline and focal length are known to ~0.05 % here (12 views), which is
    # 0.3 mm at 600 mm on top of the matcher's own bias (< 0.05 px); the spread as on the exact rig
    assert abs(med) <= 0.1 * step
    assert robust <= 0.25 * step


def test_ply_export(processed, tmp_path):
    import open3d as o3d
    import zarr
    store, st, camp = processed
    r = run_cli("export", camp, "run01", "stereo", "--sample", "2", "--ply", tmp_path / "s2.ply", store=store)
    assert r.exit_code == 0, r.output
    g = zarr.open_group(str(st.stage_dir(camp, "run01", "stereo") / "clouds.zarr"), mode="r")
    pcd = o3d.io.read_point_cloud(str(tmp_path / "s2.ply"))
    assert len(pcd.points) == int(g["valid"][2].sum()) and f"{len(pcd.points)} points" in r.output
    np.testing.assert_allclose(np.asarray(pcd.points), g["xyz_mm"][2][g["valid"][2]], atol=1e-3)
    r = run_cli("export", camp, "run01", "stereo", "--sample", str(N_FRAMES), "--ply", tmp_path / "x.ply",
                store=store)
    assert r.exit_code == 2 and f"has samples 0..{N_FRAMES - 1}" in r.output
    assert not (tmp_path / "x.ply").exists()


def test_stride_and_bad_parameters(processed):
    store, st, camp = processed
    r = run_cli("run", camp, "run01", "--set", "stereo.stride=2", store=store)
    assert r.exit_code == 0, r.output
    assert "ingest       Cached" in r.output and "stereo       Completed" in r.output
    samples = read_table(st.stage_dir(camp, "run01", "stereo") / "samples.parquet")
    assert samples["frame"].tolist() == list(range(0, N_FRAMES, 2))
    before = st.manifest(camp, "run01", "stereo")["fingerprint"]
    for bad, why in (("stereo.num_disparities_px=20", "multiple of 16"),
                     ("stereo.block_size_px=4", "odd"),
                     ("stereo.depth_min_mm=900", "greater than depth_min_mm"),
                     ("stereo.mode=bm", "one of")):
        sets = ["--set", bad] + (["--set", "stereo.depth_max_mm=500"] if "depth_min" in bad else [])
        r = run_cli("run", camp, "run01", *sets, store=store)
        assert r.exit_code == 2 and why in r.output, (bad, r.output)
    assert st.manifest(camp, "run01", "stereo")["fingerprint"] == before     # the store as it was


def test_mono_calibration_is_refused(prefect, terrain_run, tmp_path):
    spec = yaml.safe_load(terrain_run.read_text())
    spec["rig"].pop("calibration")        # the rig file's left K only: a mono calibration
    rig = yaml.safe_load((terrain_run.parent / spec["rig"]["file"]).read_text())
    rig["cameras"].pop("right")           # (a stereo section would give its nominal stereo calibration)
    rig.pop("stereo")
    (terrain_run.parent / "mono_rig.yaml").write_text(yaml.safe_dump(rig))
    spec["rig"]["file"] = "mono_rig.yaml"
    path = terrain_run.with_name("mono.yaml")
    path.write_text(yaml.safe_dump(spec))
    r = run_cli("campaign", "run", path, store=tmp_path / "store")
    assert r.exit_code == 2
    assert "stereo" in r.output and "needs a stereo calibration" in r.output


def test_report_sections(processed):
    from dicvd.report import html_report
    from tasks.terrain_stereo import stereo_sections
    store, st, camp = processed
    sections = stereo_sections(st, camp, "run01")
    assert [s.heading for s in sections] == ["Terrain: stereo point clouds"]
    n = sections[0].items["samples"]     # 4, or 2 after the stride test
    assert n >= 2 and len(sections[0].figures) == min(3, n)
    html = html_report("t", sections)
    assert html.count("<img") == min(3, n) and "valid_share" in html


def test_a_wrong_depth_range_is_said_on_every_run(processed):
    """Depths searched that miss the ground (100-200 mm for ground at 600 mm): the samples come out
    nearly empty and the console says so, also when the stage is Cached."""
    store, st, camp = processed
    sets = ["--set", "stereo.depth_min_mm=100", "--set", "stereo.depth_max_mm=200"]
    for state in ("Completed", "Cached"):
        r = run_cli("run", camp, "run01", *sets, store=store)
        # the terrain branch goes on to the grid, which refuses clouds without points (or poses)
        assert r.exit_code == 2 and "no stereo sample has a usable cloud" in r.output, r.output
        assert f"stereo       {state}" in r.output
        assert "WARNING" in r.output and "valid pixels" in r.output and "depth_min_mm" in r.output, r.output
    samples = read_table(st.stage_dir(camp, "run01", "stereo") / "samples.parquet")
    assert (samples["valid_share"] < 0.2).all()
