"""Recordings in bursts and camera clocks through `dicvd campaign run`, against the simulator's
exact frame times and motion (issue 11, "Sync and time")."""
from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest
import yaml

from storage.frames import FrameStore
from storage.store import Store
from storage.tables import read_table
from tests.helpers import run_cli

DAQ_RATE_HZ = 10_000.0                # the simulator's DAQ
HALF_SAMPLE = 0.5 / DAQ_RATE_HZ       # its step pulses cross 2.5 V half a sample before the edge sample
SMALL = {"width_px": 160, "height_px": 120, "n_frames": 40, "speed_start_km_h": 10.0, "speed_end_km_h": 10.0}


def _campaign(root, runs: dict, name: str):
    """One campaign of several simulated runs: {run name: scenario overrides}; no measurements."""
    from dicvd.sim.scenarios import write_scenario
    spec = None
    for run, over in runs.items():
        sub = write_scenario("sideslip_flat", root / run, seed=2, overrides={**over, "run_name": run})
        one = yaml.safe_load(sub.read_text())
        r = one["runs"][0]
        r.pop("measurements")
        text = json.dumps(r).replace(f'"{run}/', f'"{run}/{run}/')   # paths relative to root
        if spec is None:
            spec = {**one, "campaign": name, "runs": []}
            spec["rig"]["file"] = f"{run}/rig.yaml"
        spec["runs"].append(json.loads(text))
    path = root / "campaign.yaml"
    path.write_text(yaml.safe_dump(spec))
    return path


def _truth_t(root, run):
    return pd.read_parquet(root / run / run / "truth.parquet")["t_s"].to_numpy()


@pytest.fixture(scope="module")
def burst_run(tmp_path_factory):
    """The side-slip scene of tests/test_sideslip_flow.py (set points 0/2/5/10 deg at 20 km/h,
    160 frames at 200 fps, seed 4), recorded in 4 bursts of 40 frames 0.5 s apart; an image
    folder without timestamps, one DAQ edge per frame."""
    from dicvd.sim.scenarios import write_scenario
    out = tmp_path_factory.mktemp("bursts")
    return write_scenario("sideslip_flat", out / "sim", seed=4,
                          overrides={"n_frames": 160, "speed_start_km_h": 20.0, "speed_end_km_h": 20.0,
                                     "bursts": 4, "burst_gap_s": 0.5})


def test_sideslip_on_a_burst_run_against_truth(prefect, burst_run, tmp_path):
    """Before: frames 40-159 'missing pulses', timed up to 1.5 s wrong, `Completed`, and side-slip
    5.0 deg (planar) / 38 deg (pose) RMS with +171 % / +151 % speed error.
    After: times exact, and speed and slip as on the continuous run (planar 0.011 deg RMS,
    pose 0.029 deg; continuous 0.011 / 0.019 deg; speed errors 0.003-0.004 % on both)."""
    store = tmp_path / "store"
    r = run_cli("campaign", "run", burst_run, store=store)
    assert r.exit_code == 0, r.output
    assert "ingest      WARNING" in r.output and "paired in order" in r.output
    st = Store(store)
    camp = st.campaigns()[0]
    ingest = st.stage_dir(camp, "run01", "ingest")
    t = FrameStore(ingest / "frames.zarr").meta("left")["t_daq_s"]
    truth = pd.read_parquet(burst_run.parent / "run01" / "truth.parquet")
    assert np.max(np.abs(t - truth["t_s"].to_numpy())) <= HALF_SAMPLE + 1e-6   # trigger noise 10 mV: < 1 us
    sync = json.loads((ingest / "sync.json").read_text())
    assert sync["trustworthy"] and sync["ok"]
    assert sync["bursts"] == [[0, 39], [40, 79], [80, 119], [120, 159]]
    assert {"missing_pulse_frames", "extra_pulse_after_frame", "ambiguous_frames", "period_s",
            "residual_rms_s", "camera_clock_offset_s", "camera_clock_drift_ppm", "warnings"} <= set(sync)
    # no sample pairs frames across a gap: the 3 intervals over the gaps are flagged, per group
    track = st.stage_dir(camp, "run01", "track")
    for f in sorted(track.glob("intervals_*.parquet")):
        iv = read_table(f)
        ok = iv["quality_ok"].astype(bool)
        assert (iv.loc[ok, "t1_s"] - iv.loc[ok, "t0_s"]).max() < 0.1, f.name
        assert iv.loc[~ok, "reason"].str.startswith("no overlap").sum() == 3, iv.loc[~ok]
    errors = read_table(st.stage_dir(camp, "run01", "compare") / "truth_errors.parquet")
    held = errors[errors["part"] == "held set points"].set_index("source")
    assert set(held.index) == {"planar", "pose"}
    # the continuous run's tolerances (tests/test_sideslip_flow.py), and its speed accuracy
    assert (held["slip_rms_error_deg"] <= 0.1).all(), held
    assert (held["slip_bias_deg"].abs() <= 0.05).all(), held
    assert (held["speed_error_pct"].abs() <= 0.1).all(), held


def test_camera_clocks_and_pulses_on_the_console(prefect, tmp_path):
    """Image folders with their camera's frame ids and timestamps (a frames CSV; the file names),
    a clock 1000.25 s ahead and 120 ppm fast (or 75 ppm slow), in bursts; and a continuous run
    with a missing and an extra trigger pulse, said on the console."""
    root = tmp_path / "sim"
    burst = {**SMALL, "bursts": 4, "burst_gap_s": 0.3}
    spec = _campaign(root, {
        "csv": {**burst, "camera_meta": "csv", "camera_clock_offset_s": 1000.25, "camera_clock_drift_ppm": 120.0},
        "names": {**burst, "camera_meta": "names", "camera_clock_offset_s": 3.5, "camera_clock_drift_ppm": -75.0},
        "pulses": {**SMALL, "missing_pulses": [7], "extra_pulses_s": [0.02 + 12.5 / 200.0]},
    }, "clocks")
    store = tmp_path / "store"
    r = run_cli("campaign", "run", spec, store=store)
    assert r.exit_code == 0, r.output
    st = Store(store)
    for run, offset, drift in (("csv", 1000.25, 120.0), ("names", 3.5, -75.0)):
        d = st.stage_dir("clocks", run, "ingest")
        sync = json.loads((d / "sync.json").read_text())
        assert sync["method"] == "camera timestamps" and sync["trustworthy"], sync
        assert sync["bursts"] == [[0, 9], [10, 19], [20, 29], [30, 39]]
        t = _truth_t(root, run)
        # DAQ minus camera at the first frame: -(offset + drift * t0), the edge half a sample early
        want = -(offset + t[0] * drift * 1e-6) - HALF_SAMPLE
        assert sync["camera_clock_offset_s"] == pytest.approx(want, abs=2e-6)
        assert sync["camera_clock_drift_ppm"] == pytest.approx(drift, abs=2.0)   # 1 us stamps, 1.1 s
        meta = FrameStore(d / "frames.zarr").meta("left")
        assert np.max(np.abs(meta["t_daq_s"] - t)) <= HALF_SAMPLE + 1e-6   # trigger noise 10 mV: < 1 us
        assert meta["frame_id"][10] - meta["frame_id"][9] == 1 + round(0.3 * 200)   # ids show the gap
        summary = json.loads((d / "summary.json").read_text())
        assert summary["camera_clock_drift_ppm"] == pytest.approx(drift, abs=2.0) and summary["bursts"] == 4
    sync = json.loads((st.stage_dir("clocks", "pulses", "ingest") / "sync.json").read_text())
    assert sync["missing_pulse_frames"] == [7] and sync["extra_pulse_after_frame"] == [12]
    assert "pulses         ingest      WARNING: 1 frames have no trigger pulse in the DAQ log (frames [7])" in r.output
    assert "pulses         ingest      WARNING: 1 trigger pulses belong to no frame (after frames [12])" in r.output
    # said again when the run is read from the cache: the frames it qualifies are read every time
    r = run_cli("run", "clocks", "pulses", store=store)
    assert r.exit_code == 0 and re.search(r"ingest\s+Cached", r.output), r.output
    assert "pulses         ingest      WARNING: 1 frames have no trigger pulse in the DAQ log (frames [7])" in r.output


def test_sync_not_trustworthy_refuses_the_run(prefect, tmp_path):
    """Bursts without camera timestamps and a pulse lost inside a burst: nothing can place the
    frames; and a frame stored twice (same id and timestamp in the frames CSV). Each run is
    refused with the reason and the fix, and no ingest is stored."""
    import shutil
    root = tmp_path / "sim"
    spec = _campaign(root, {"lost": {**SMALL, "bursts": 4, "burst_gap_s": 0.3, "missing_pulses": [15]},
                            "dup": {**SMALL, "camera_meta": "csv", "camera_clock_offset_s": 20.0}}, "refused")
    cams = root / "dup" / "dup" / "cam0"
    rows = pd.read_csv(cams / "frames.csv")
    rows.loc[21, ["frame_id", "timestamp_us"]] = rows.loc[20, ["frame_id", "timestamp_us"]].to_numpy()
    rows.to_csv(cams / "frames.csv", index=False)
    shutil.copy(cams / rows.loc[20, "file"], cams / rows.loc[21, "file"])
    store = tmp_path / "store"
    r = run_cli("campaign", "run", spec, store=store)
    assert r.exit_code != 0
    out = " ".join(r.output.split())
    assert "lost: the frames cannot be matched to the trigger edges of" in out and "daq.csv" in out
    assert "NOT TRUSTWORTHY" in out and "frames.<camera>.timestamps" in out
    assert "the DAQ log shows 4 bursts of trigger edges that the camera clock" in out
    assert "dup: the frames cannot be matched" in out and "frames [21] repeat the frame id and camera timestamp" in out
    assert f"remove the duplicated frames ({rows.loc[21, 'file']})" in out
    for run in ("lost", "dup"):
        assert Store(store).manifest("refused", run, "ingest", missing_ok=True) is None
