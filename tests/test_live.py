"""dicvd live: the planar and pose pipelines fed frame by frame, as from a camera."""
from __future__ import annotations

import threading

import cv2
import numpy as np
import yaml

from dicvd.sideslip.live import LiveSideslip, format_sample
from storage.store import Store
from storage.tables import read_table
from tests.helpers import run_cli


def test_live_estimates_match_truth_on_simulated_frames(tmp_path):
    from dicvd.sim.scenarios import write_scenario
    spec = yaml.safe_load(write_scenario("sideslip_flat", tmp_path / "sim", seed=5, overrides={
        "n_frames": 60, "speed_start_km_h": 20.0, "speed_end_km_h": 20.0, "slip_setpoints_deg": [5.0]}).read_text())
    rig = yaml.safe_load((tmp_path / "sim" / "rig.yaml").read_text())
    cam = rig["cameras"]["left"]
    truth = read_table(tmp_path / "sim" / "run01" / "truth.parquet")
    live = LiveSideslip(cam["K"], cam["dist"], spec["rig"]["mount"], max_queue=len(truth))
    for k, t in enumerate(truth["t_s"]):
        assert live.offer(cv2.imread(str(tmp_path / "sim" / "run01" / "cam0" / f"{k:06d}.png"), 0), t)
    rows = {"planar": [], "pose": []}
    stop = threading.Event()
    stop.set()   # consume what is queued, then return
    live.run(stop, lambda m, row: rows[m].append(row))
    for method, got in rows.items():
        good = [r for r in got if r["quality_ok"]]
        assert len(good) >= 3, (method, [r["reason"] for r in got])
        slip = np.array([r["slip_angle_deg"] for r in good])
        assert np.sqrt(np.mean((slip - 5.0) ** 2)) <= 0.1, (method, slip)
        line = format_sample(method, good[-1])
        assert f"slip {good[-1]['slip_angle_deg']:+7.2f} deg" in line and "km/h" in line


def test_live_command_records_and_flags_a_test_pattern(store_root, tmp_path):
    rig = tmp_path / "rig.yaml"
    rig.write_text("cameras:\n  left: {width_px: 160, height_px: 120, pixel_size_um: 15, fps: 100,\n"
                   "         exposure_ms: 0.1, focal_length_mm: 4.0, f_number: 2.8}\n"
                   "mount: {height_mm: 300.0, rpy_deg: [180, 0, -90]}\n")
    r = run_cli("live", "bench", "run01", "--camera", "Fake_1", "--frames", "30", "--width", "160",
                "--height", "120", "--rig", rig, store=store_root)
    assert r.exit_code == 0, r.output
    # Aravis' fake camera shows a gradient: no trackable texture, so flagged samples, never a number
    assert "flagged:" in r.output and "slip " not in r.output
    assert "30 received, 30 stored, 0 dropped" in r.output
    assert Store(store_root).manifest("bench", "run01", "acquire")["status"] == "complete"
    r = run_cli("live", "nocal", "run01", "--camera", "Fake_1", "--frames", "5", store=store_root)
    assert r.exit_code == 2 and "give --rig RIGFILE" in r.output
