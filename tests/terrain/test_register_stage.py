"""The register stage in the run flow on a simulated terrain run (``dicvd sim terrain_profile``,
Belgian paving, 320 x 240, a few frames): the output contract, the comparison with the INS and
the truth, the report section, a blurred frame taking the fallback path, parameters."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from storage.store import Store
from storage.tables import read_table
from tests.helpers import run_cli

N_FRAMES = 6
BLURRED = 3          # both cameras' frame 3 blurred (a bump, a vibration): the chain refuses it


@pytest.fixture(scope="module")
def terrain_run(tmp_path_factory):
    from dicvd.sim.scenarios import write_scenario
    out = tmp_path_factory.mktemp("terrain")
    spec = write_scenario("terrain_profile", out / "sim", seed=1,
                          overrides={"n_frames": N_FRAMES, "width_px": 320, "height_px": 240, "calib_views": 12,
                                     "variant": "belgian"})
    for cam in ("cam0", "cam1"):
        f = sorted((spec.parent / "run01" / cam).glob("*.png"))[BLURRED]
        cv2.imwrite(str(f), cv2.GaussianBlur(cv2.imread(str(f), cv2.IMREAD_UNCHANGED), (0, 0), 2.5))
    return spec


@pytest.fixture(scope="module")
def processed(prefect, terrain_run, tmp_path_factory):
    store = tmp_path_factory.mktemp("store") / "store"
    r = run_cli("campaign", "run", terrain_run, store=store)
    assert r.exit_code == 0, r.output
    st = Store(store)
    return store, st, st.campaigns()[0], r.output


def test_poses_contract(processed):
    store, st, camp, _ = processed
    d = st.stage_dir(camp, "run01", "register")
    poses = read_table(d / "poses.parquet")
    for c in ("sample", "frame", "t_s", "x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "method",
              "fitness", "rmse_mm", "height_mm"):
        assert c in poses.columns
    assert len(poses) == N_FRAMES and poses["method"].isin(["chain", "chain+icp", "fpfh+icp", "none"]).all()
    assert poses.attrs["units"]["x_m"] == "m" and poses.attrs["units"]["t_s"] == "s"
    samples = read_table(st.stage_dir(camp, "run01", "stereo") / "samples.parquet")
    np.testing.assert_array_equal(poses["frame"], samples["frame"])
    np.testing.assert_allclose(poses["t_s"], samples["t_s"])                 # the DAQ clock
    T = np.load(d / "transforms.npy")
    assert T.shape == (N_FRAMES, 4, 4)
    ok = poses["method"].ne("none").to_numpy()
    assert np.isfinite(T[ok]).all() and np.isnan(T[~ok]).all()
    # T_world_cam maps the first cloud's optical centre to the mount's height above the world origin
    rig = json.loads((st.stage_dir(camp, "_rig", "calibrate") / "rig.json").read_text())["mount"]
    np.testing.assert_allclose(T[0][:3, 3], [0.0, 0.0, rig["height_mm"]], atol=1e-9)
    assert abs(poses["x_m"].iloc[-1] - 0.05 * (N_FRAMES - 1)) < 0.01        # 1 m/s, 20 fps


def test_blurred_frame_takes_the_fallback_and_the_run_completes(processed):
    store, st, camp, output = processed
    poses = read_table(st.stage_dir(camp, "run01", "register") / "poses.parquet")
    row = poses.loc[BLURRED]
    assert row["reason"].startswith("chain failed: blurred image"), row["reason"]
    assert row["method"] in ("fpfh+icp", "none")
    if row["method"] == "none":
        assert "FPFH+ICP failed" in row["reason"] and "no pose" in output
    assert poses.loc[BLURRED + 1, "method"] in ("chain", "chain+icp")        # bridged from the last sharp image
    assert "register     Completed" in output


def test_comparison_tables_and_report(processed):
    store, st, camp, _ = processed
    d = st.stage_dir(camp, "run01", "register")
    for name in ("truth", "ins"):
        t = read_table(d / f"{name}_errors.parquet").set_index("quantity")
        assert {"x", "y", "z", "roll", "pitch", "yaw", "position drift"} <= set(t.index)
        assert (t.loc[["x", "roll"], "n"] >= N_FRAMES - 1).all()
    truth = read_table(d / "truth_errors.parquet").set_index("quantity")
    assert "height" in truth.index
    # the INS is a noisy consumer-grade unit (its own noise, ~cm and ~0.05 deg): what is asserted
    # against it is that the comparison is on the DAQ clock (a 120 s clock offset otherwise)
    ins = read_table(d / "ins_errors.parquet").set_index("quantity")
    assert ins.loc["roll", "rms"] < 1.0
    html = (st.stage_dir(camp, "run01", "report") / "report.html").read_text()
    assert "Terrain: registration" in html and "against the simulated truth" in html
    assert (d / "trajectory.png").stat().st_size > 10_000


def test_register_parameters_rerun_only_register(processed):
    store, st, camp, _ = processed
    r = run_cli("run", camp, "run01", "--set", "register.use_icp=false", store=store)
    assert r.exit_code == 0, r.output
    assert "stereo       Cached" in r.output and "register     Completed" in r.output
    poses = read_table(st.stage_dir(camp, "run01", "register") / "poses.parquet")
    assert not poses["method"].eq("chain+icp").any()
    r = run_cli("run", camp, "run01", "--set", "register.icp={max_distanse_mm: 3}", store=store)
    assert r.exit_code != 0 and "max_distanse_mm" in r.output and "max_distance_mm" in r.output
