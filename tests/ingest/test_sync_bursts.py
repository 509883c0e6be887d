"""Frames <-> trigger edges on recordings in bursts, camera clocks with offset and drift, dropped
and duplicated frames (CASES.md "Recordings"), against DAQ logs made exactly by dicvd.sim.daqlog."""
from __future__ import annotations

import numpy as np
import pytest

from dicvd.ingest.daq import match_frames, read_daq, sync_frames
from dicvd.sim import daqlog

FPS, RATE = 200.0, 10_000.0
HALF_SAMPLE = 0.5 / RATE   # the sim's step pulses cross 2.5 V half a sample before the edge sample


def _log(tmp_path, ft, **kw):
    log = daqlog.make_daq_log(ft, RATE, FPS, **kw)
    path = daqlog.write_daq_csv(log, tmp_path / "daq.csv")
    return read_daq({"file": str(path), "time": {"channel": "time_s", "unit": "s"},
                     "trigger": {"channel": "trigger_V", "threshold": 2.5, "hysteresis": 0.5}})


@pytest.fixture
def bursts(tmp_path):
    """75 frames in 5 bursts of 15, 0.6 s apart: one DAQ edge per frame, nothing in the gaps."""
    ft = daqlog.frame_times_s(75, FPS, RATE, t0_s=0.02, bursts=5, burst_gap_s=0.6)
    return ft, _log(tmp_path, ft)


def _exact(sync, ft):
    return np.max(np.abs(sync.t_daq_s - ft)) <= HALF_SAMPLE + 1e-9


def test_bursts_without_camera_clock_paired_in_order(bursts):
    """An image folder without timestamps: the 5 x 15 frames were timed up to 2.4 s wrong
    (frames 15-74 'missing pulses', 'ambiguous') and the run still ended Completed."""
    ft, log = bursts
    assert len(log.edges_s) == 75
    sync = sync_frames(log, n_frames=75, fps=FPS)
    assert sync.trustworthy, sync.warnings
    assert sync.method == "pairing in order (edge count = frame count)"
    assert _exact(sync, ft)
    assert sync.bursts == ((0, 14), (15, 29), (30, 44), (45, 59), (60, 74))
    assert not sync.missing_pulse_frames and not sync.ambiguous_frames
    assert any("paired in order" in w for w in sync.warnings)
    d = sync.to_dict()
    assert d["bursts"] == [[0, 14], [15, 29], [30, 44], [45, 59], [60, 74]] and d["trustworthy"] is True
    assert d["camera_clock_offset_s"] is None and d["camera_clock_drift_ppm"] is None


@pytest.mark.parametrize("ids", ["gaps", "consecutive"])
def test_bursts_on_the_camera_clock_with_offset_and_drift(bursts, ids):
    """Camera timestamps show the gaps (frame ids too, or not: a gated trigger); the clock is
    1234.5 s off and 150 ppm fast, and both are found."""
    ft, log = bursts
    fid, t_ns = daqlog.camera_clock(ft, FPS, first_id=500, offset_s=1234.5, drift_ppm=150.0)
    if ids == "consecutive":
        fid = 500 + np.arange(len(ft))
    sync = match_frames(log.edges_s, frame_id=fid, t_device_ns=t_ns)
    assert sync.method == "camera timestamps" and sync.trustworthy and sync.ok, sync.report()
    assert _exact(sync, ft)
    assert len(sync.bursts) == 5
    # offset: DAQ minus camera time at the first frame (the DAQ's edge is half a sample early)
    assert sync.camera_clock_offset_s == pytest.approx(log.edges_s[0] - t_ns[0] * 1e-9, abs=2e-6)
    assert sync.camera_clock_drift_ppm == pytest.approx(150.0, abs=1.0)   # 1 us stamps over 2.8 s
    assert "+150.0 ppm" in sync.report() or "+149.9 ppm" in sync.report() or "+150.1 ppm" in sync.report()


def test_bursts_missing_and_extra_pulse_found_on_the_camera_clock(tmp_path):
    ft = daqlog.frame_times_s(75, FPS, RATE, t0_s=0.02, bursts=5, burst_gap_s=0.6)
    log = _log(tmp_path, ft, missing_pulses=[37], extra_pulses_s=[ft[52] + 0.0025])
    fid, t_ns = daqlog.camera_clock(ft, FPS, offset_s=50.0, drift_ppm=-80.0)
    sync = sync_frames(log, meta={"frame_id": fid, "t_device_ns": t_ns})
    assert sync.trustworthy, sync.warnings
    assert sync.missing_pulse_frames == (37,) and sync.extra_pulse_after_frame == (52,)
    assert np.max(np.abs(sync.t_daq_s - ft)) < HALF_SAMPLE + 5e-6   # frame 37 on the camera clock
    assert any("no trigger pulse" in w and "[37]" in w for w in sync.warnings)
    assert any("belong to no frame" in w and "[52]" in w for w in sync.warnings)


@pytest.mark.parametrize("case", ["missing pulse", "leading edges"])
def test_bursts_the_log_cannot_place_are_not_trusted(tmp_path, case):
    """Without a camera clock and with edge count != frame count nothing can place the bursts:
    the sync says it is not trustworthy (the ingest stage then refuses the run)."""
    ft = daqlog.frame_times_s(75, FPS, RATE, t0_s=0.05, bursts=5, burst_gap_s=0.6)
    if case == "missing pulse":
        log = _log(tmp_path, ft, missing_pulses=[40])
    else:
        log = _log(tmp_path, ft, extra_pulses_s=[0.0400, 0.0450], pre_s=0.04)
    sync = sync_frames(log, n_frames=75, fps=FPS)
    assert not sync.trustworthy and not sync.ok
    assert len(sync.untrusted_frames) >= 15
    assert "NOT TRUSTWORTHY" in sync.report()
    assert sync.warnings[0].startswith("the DAQ log shows 5 bursts of trigger edges that the camera clock")


def test_continuous_run_with_drift_dropped_frame_and_id_glitch(tmp_path):
    """A camera clock 7.5 s ahead and 60 ppm slow; one frame dropped by the camera (its edge in the
    log); one frame id repeated where the timestamps tell the two frames apart."""
    ft = daqlog.frame_times_s(120, FPS, RATE, t0_s=0.02)
    log = _log(tmp_path, ft)
    fid, t_ns = daqlog.camera_clock(ft, FPS, first_id=65000, offset_s=7.5, drift_ppm=-60.0)
    keep = np.delete(np.arange(120), 50)             # frame 50 dropped by the camera
    fid, t_ns, truth = fid[keep], t_ns[keep], ft[keep]
    fid = (fid - 1) % 65535 + 1                      # GigE 16-bit block ids wrap within the run
    glitch = fid.copy()
    glitch[80] = glitch[79]                          # id repeated, timestamps distinct
    sync = match_frames(log.edges_s, frame_id=glitch, t_device_ns=t_ns)
    assert sync.trustworthy, sync.warnings
    assert len(sync.dropped_frame_edges) == 1 and not sync.duplicate_frames
    assert np.max(np.abs(sync.t_daq_s - truth)) <= HALF_SAMPLE + 1e-9
    assert sync.camera_clock_drift_ppm == pytest.approx(-60.0, abs=2.0)
    assert sync.camera_clock_offset_s == pytest.approx(log.edges_s[0] - t_ns[0] * 1e-9, abs=2e-6)
    assert any("repeat" in w for w in sync.warnings) and any("dropped" in w for w in sync.warnings)


@pytest.mark.parametrize("stamped", [True, False])
def test_duplicated_frame_is_not_trusted(tmp_path, stamped):
    """The same exposure stored twice (same id, same or no timestamp): flagged, not timed as a
    frame of its own, and the sync not trustworthy."""
    ft = daqlog.frame_times_s(60, FPS, RATE, t0_s=0.02)
    log = _log(tmp_path, ft)
    fid, t_ns = daqlog.camera_clock(ft, FPS)
    order = np.insert(np.arange(60), 31, 30)         # frame 30 written twice
    sync = match_frames(log.edges_s, frame_id=fid[order], t_device_ns=t_ns[order] if stamped else None,
                        fps=FPS)
    assert sync.duplicate_frames == (31,)
    assert not sync.trustworthy and 31 in sync.untrusted_frames
    assert sync.t_daq_s[31] == sync.t_daq_s[30]
    others = np.delete(np.arange(61), 31)
    assert np.max(np.abs(sync.t_daq_s[others] - ft)) <= HALF_SAMPLE + 1e-9
    assert any("repeat the frame id" in w for w in sync.warnings)


@pytest.mark.parametrize("over,key", [({"bursts": 30, "n_frames": 40}, "bursts"),
                                      ({"bursts": 2, "burst_gap_s": 0.0}, "burst_gap_s"),
                                      ({"camera_meta": "exif"}, "camera_meta"),
                                      ({"camera_meta": "csv", "video": True}, "camera_meta")])
def test_scenario_burst_and_clock_options_checked(over, key):
    from dicvd.errors import DicvdError
    from dicvd.sim.scenarios import scenario_params
    with pytest.raises(DicvdError, match=f"scenario parameter {key}"):
        scenario_params("sideslip_flat", over)


def test_stereo_pair_that_recorded_other_triggers_refused():
    """A stereo pair of image folders whose right camera dropped frame 30 (and kept one more at the
    end, so the counts agree): every later pair would be one trigger apart."""
    from dicvd.errors import DicvdError
    from dicvd.ingest.daq import check_stereo_pair
    ft = daqlog.frame_times_s(61, FPS, RATE, t0_s=0.02)
    fid, t_ns = daqlog.camera_clock(ft, FPS, offset_s=5.0)
    left = {"frame_id": fid[:60], "t_device_ns": t_ns[:60]}
    right = {"frame_id": np.delete(fid, 30), "t_device_ns": np.delete(t_ns, 30)}
    check_stereo_pair(left, dict(left))
    with pytest.raises(DicvdError, match="frame ids step differently at frame 30"):
        check_stereo_pair(left, right, what="run01.frames")
    with pytest.raises(DicvdError, match="timestamps disagree at frame 30"):
        check_stereo_pair({"t_device_ns": left["t_device_ns"]}, {"t_device_ns": right["t_device_ns"]})
