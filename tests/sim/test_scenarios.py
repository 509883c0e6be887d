"""Scenario writer: layout, campaign.yaml contract, truth, reproducibility, refusals."""

import hashlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml

from dicvd.errors import DicvdError
from dicvd.sim import daqlog
from dicvd.sim.scenarios import SCENARIOS, scenario_params, write_scenario

TINY = {"width_px": 96, "height_px": 72}
# Small but complete runs of every scenario (a few frames each, to stay fast on one core).
CASES = {
    "sideslip_flat": {"n_frames": 6, "calib_views": 4, **TINY},
    "sideslip_rough": {"n_frames": 4, **TINY},
    "stereo_sideslip": {"n_frames": 4, **TINY},
    "slip_ratio_brake": {"n_frames": 3, "width_px": 128, "height_px": 96},
    "terrain_profile": {"n_frames": 3, **TINY},
    "calibration": {"n_frames": 3, "calib_views": 4, "stereo": True, **TINY},
}


def _hashes(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    base = tmp_path_factory.mktemp("scen")
    return {name: write_scenario(name, base / name, seed=3, overrides=ov) for name, ov in CASES.items()}


def test_registry_covers_the_scenarios():
    assert set(CASES) <= set(SCENARIOS)


@pytest.mark.parametrize("name", sorted(CASES))
def test_campaign_yaml_parses_and_files_exist(written, name):
    from dicvd.spec import load_spec

    path = written[name]
    raw = yaml.safe_load(path.read_text())
    spec = load_spec(path)                           # the project's own validator
    assert spec["runs"][0]["name"] == "run01"
    root = path.parent
    rig = yaml.safe_load((root / raw["rig"]["file"]).read_text())
    left = rig["cameras"]["left"]
    assert {"width_px", "height_px", "pixel_size_um", "fps", "exposure_ms", "focal_length_mm", "f_number", "K",
            "dist"} <= set(left)
    assert np.asarray(left["K"]).shape == (3, 3) and len(left["dist"]) == 5
    assert rig["mount"]["height_mm"] > 0 and len(rig["mount"]["rpy_deg"]) == 3
    run = raw["runs"][0]
    n = CASES[name]["n_frames"]
    for cam, src in run["frames"].items():
        folder = root / src["images"]
        assert folder.is_dir() and len(list(folder.glob("*.png"))) == n
        assert (folder / "000000.png").is_file()
    if "right" in run["frames"]:
        assert "right" in rig["cameras"] and rig["stereo"]["baseline_mm"] > 0
    # every referenced file exists, every referenced channel is in it
    daq = pd.read_csv(root / run["daq"]["file"])
    assert run["daq"]["time"]["channel"] in daq.columns
    assert run["daq"]["trigger"]["channel"] in daq.columns
    for ch in run["daq"].get("channels", {}).values():
        assert ch["channel"] in daq.columns
    for sensor, ref in run["reference"].items():
        df = pd.read_csv(root / ref["file"])
        assert ref["time"]["channel"] in df.columns, sensor
        assert isinstance(ref["clock_offset_s"], float)
        for ch in ref["channels"].values():
            assert ch["channel"] in df.columns and ch["unit"]
    for suffix in ("mf4", "tdms"):
        assert (root / run["daq"]["file"]).with_suffix(f".{suffix}").is_file()
    truth = pd.read_parquet(root / run["truth"])
    assert len(truth) == n and list(truth["frame"]) == list(range(n))
    if "calibration" in raw["rig"]:
        for folder in raw["rig"]["calibration"]["images"].values():
            assert len(list((root / folder).glob("*.png"))) == CASES[name]["calib_views"]


def test_truth_on_the_daq_time_base(written):
    root = written["sideslip_flat"].parent / "run01"
    truth = pd.read_parquet(root / "truth.parquet")
    daq = pd.read_csv(root / "daq.csv")
    edges = daqlog.rising_edges_s(daq["time_s"].to_numpy(), daq["trigger_V"].to_numpy())
    assert np.array_equal(edges, truth["t_s"].to_numpy())
    assert np.allclose(np.diff(truth["t_s"]), 1 / 200.0)
    assert np.array_equal(truth["slip_angle_deg"], np.degrees(np.arctan2(truth["vy_m_s"], truth["vx_m_s"])))
    held = truth["setpoint_deg"].notna()
    assert held.any()
    assert np.abs(truth.loc[held, "slip_angle_deg"] - truth.loc[held, "setpoint_deg"]).max() < 1e-9
    # the Correvit on its own clock: offset from the spec brings it onto the DAQ time base
    spec = yaml.safe_load(written["sideslip_flat"].read_text())
    cv = pd.read_csv(root / "correvit.csv")
    t_daq = cv["t"] + spec["runs"][0]["reference"]["correvit"]["clock_offset_s"]
    assert t_daq.min() >= -1e-9 and t_daq.max() <= daq["time_s"].max() + 1e-9


def test_images_are_8_bit_grey(written):
    import cv2

    img = cv2.imread(str(written["sideslip_flat"].parent / "run01/cam0/000000.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint8 and img.shape == (72, 96) and img.std() > 5


def test_slip_ratio_truth(written):
    root = written["slip_ratio_brake"].parent / "run01"
    t = pd.read_parquet(root / "truth.parquet")
    assert np.allclose(t["slip_ratio"], -(t["v_road_m_s"] - t["v_tyre_m_s"]) / t["v_road_m_s"], atol=1e-15)
    assert {"contact_row_px", "rolling_radius_mm", "omega_rad_s"} <= set(t.columns)
    assert t["contact_row_px"].between(0, 95).all()


def test_terrain_height_truth(written):
    root = written["terrain_profile"].parent / "run01"
    z = np.load(root / "truth_height.npz")
    h = z["height_mm"]
    assert h.shape == (z["y_mm"].size, z["x_mm"].size)
    import json

    params = json.loads(str(z["params_json"]))
    assert params == {"type": "sinusoid", "amplitude_mm": 60.0, "wavelength_mm": 1800.0, "direction_deg": 0.0}
    xx = z["x_mm"][None, :]
    assert np.abs(h - 60.0 * np.sin(2 * np.pi * xx / 1800.0)).max() < 1e-3


def test_reproducible_bit_for_bit(written, tmp_path):
    name = "sideslip_flat"
    again = write_scenario(name, tmp_path / "a", seed=3, overrides=CASES[name])
    assert _hashes(again.parent) == _hashes(written[name].parent)
    other = write_scenario(name, tmp_path / "b", seed=4, overrides=CASES[name])
    ha, hb = _hashes(again.parent), _hashes(other.parent)
    assert ha.keys() == hb.keys()
    differ = {k for k in ha if ha[k] != hb[k]}
    assert "run01/cam0/000000.png" in differ and "run01/correvit.csv" in differ


def test_video_and_16_bit(tmp_path):
    import cv2

    spec = write_scenario("sideslip_flat", tmp_path / "v", overrides={"n_frames": 4, "video": True, **TINY})
    png = write_scenario("sideslip_flat", tmp_path / "p", overrides={"n_frames": 4, **TINY})
    run = yaml.safe_load(spec.read_text())["runs"][0]
    cap = cv2.VideoCapture(str(spec.parent / run["frames"]["left"]["video"]))
    n = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        # FFV1 is lossless: the video holds exactly the PNG frames of the same seed
        ref = cv2.imread(str(png.parent / f"run01/cam0/{n:06d}.png"), cv2.IMREAD_GRAYSCALE)
        assert np.array_equal(frame[..., 0], ref)
        n += 1
    assert n == 4
    spec = write_scenario("sideslip_flat", tmp_path / "b16", overrides={"n_frames": 2, "bit_depth": 16, **TINY})
    img = cv2.imread(str(spec.parent / "run01/cam0/000000.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16


def test_missing_and_extra_pulses_in_the_written_daq(tmp_path):
    ov = {"n_frames": 8, "missing_pulses": [2, 5], "extra_pulses_s": [0.0525], "daq_format": "mf4", **TINY}
    spec = write_scenario("sideslip_flat", tmp_path / "m", overrides=ov)
    from dicvd.spec import load_spec

    assert load_spec(spec)["runs"][0]["daq"]["time"]["channel"] == "time"
    root = spec.parent / "run01"
    truth = pd.read_parquet(root / "truth.parquet")
    d = daqlog.read_daq_log(root / "daq.mf4")
    edges = daqlog.rising_edges_s(d["time_s"].to_numpy(), d["trigger_V"].to_numpy())
    want = np.sort(np.append(np.delete(truth["t_s"].to_numpy(), [2, 5]), 0.0525))
    assert np.allclose(edges, want, atol=1e-12)
    assert list(truth["trigger_recorded"]) == [True, True, False, True, True, False, True, True]
    assert len(list((root / "cam0").glob("*.png"))) == 8


def test_overrides_validated():
    with pytest.raises(DicvdError, match=r"'nframes'.*n_frames.*valid keys"):
        scenario_params("sideslip_flat", {"nframes": 5})
    with pytest.raises(DicvdError, match="n_frames"):
        scenario_params("sideslip_flat", {"n_frames": "many"})
    assert scenario_params("sideslip_flat", {"n_frames": "12", "slip_setpoints_deg": "[1, 2]"}).slip_setpoints_deg == (1.0, 2.0)
    with pytest.raises(DicvdError, match="no scenario"):
        scenario_params("nope")


@pytest.mark.parametrize("name, ov, word", [
    ("sideslip_flat", {"speed_start_km_h": -5.0}, "speed_start_km_h"),
    ("sideslip_flat", {"height_mm": -10.0}, "height_mm"),
    ("sideslip_flat", {"height_mm": 0.0}, "height_mm"),
    ("sideslip_flat", {"n_frames": 1}, "n_frames"),
    ("sideslip_flat", {"fps": 0.0}, "fps"),
    ("sideslip_flat", {"fps": -200.0}, "fps"),
    ("sideslip_flat", {"exposure_ms": 10.0}, "exposure_ms"),
    ("sideslip_flat", {"daq_rate_hz": 500.0}, "daq_rate_hz"),
    ("sideslip_flat", {"missing_pulses": [500]}, "missing_pulses"),
    ("slip_ratio_brake", {"speed_km_h": 0.0}, "speed_km_h"),
    ("slip_ratio_brake", {"slip_max": -1.5}, "slip_max"),
    ("terrain_profile", {"variant": "moon"}, "variant"),
    ("stereo_sideslip", {"baseline_mm": 0.0}, "baseline_mm"),
])
def test_impossible_parameters_refused(tmp_path, name, ov, word):
    with pytest.raises(DicvdError, match=word):
        write_scenario(name, tmp_path / "x", overrides={**ov, **TINY})
    assert not (tmp_path / "x").exists()
    assert not any(tmp_path.iterdir())  # nothing half-written


def test_camera_below_terrain_refused(tmp_path):
    # a 60 mm sinusoid under a rig carried level 50 mm up: the camera would hit the crests
    ov = {"height_mm": 50.0, "n_frames": 30, "body_response": False, **TINY}
    with pytest.raises(DicvdError, match="height_mm"):
        write_scenario("terrain_profile", tmp_path / "x", overrides=ov)
    assert not any(tmp_path.iterdir())
