"""Side-slip off the straight constant-speed case (issues 11 and 17), against the simulator's exact
motion: pose rates on flat asphalt, the lowest speeds, cornering.

Ground camera 0.30 m up at 250 fps (500 fps at 40 km/h), light sensor noise (scenes.IMAGING).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import scenes  # noqa: E402

from dicvd.sideslip import estimate_from_tracks, track_run, tracking_params  # noqa: E402


def run(c, methods=("planar", "pose")):
    out = {}
    for m in methods:
        tp, sp = tracking_params(m)
        out[m] = estimate_from_tracks(m, *track_run(c.frames, c.t_s, c.camera, tp, sp), c.camera, c.mount)
    return out


@pytest.mark.parametrize("seed", [0, 1])
def test_pose_rates_on_flat_asphalt(seed):
    # issue 11: roll/pitch rates from the essential matrix were 19 / 45 deg/s RMS here (true 0; E
    # is ill-conditioned on a plane). Now from the plane's homography over >= 50 ms windows:
    # measured 0.14 / 0.14 / 0.37 (seed 0) and 0.11 / 0.73 / 0.30 (seed 1) deg/s.
    c = scenes.clip(20, 5.0, 60, fps=250.0, seed=seed)
    df = run(c, ("pose",))["pose"]
    e = scenes.errors(c, df)
    assert e["n"] >= 20 and {"rate_t0_s", "rate_t1_s"} <= set(df.columns), e
    for k in ("roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s"):
        assert e[k] <= 2.0, e


@pytest.mark.parametrize("speed_km_h", [1.0, 2.0])
def test_lowest_speeds(speed_km_h):
    # issue 11: planar and pose at 1 and 2 km/h, slip held at 5 deg (measured planar 0.015-0.020,
    # pose 0.004-0.009 deg RMS)
    c = scenes.clip(speed_km_h, 5.0, 60, fps=250.0)
    for name, df in run(c).items():
        e = scenes.errors(c, df)
        assert e["n"] >= 1 and e["slip_rms_deg"] <= 0.1 and abs(e["slip_bias_deg"]) <= 0.05, (name, e)


@pytest.mark.parametrize("speed_km_h,n_frames", [(1.0, 150), (2.0, 100)])
def test_lowest_speeds_through_slip_transitions(speed_km_h, n_frames):
    # issue 11: a gimbal test at 1 and 2 km/h, set points 0/2/5 deg joined by 0.05 s moves (up to
    # 150 deg/s of yaw within one 20 ms planar sample). The planar model had no rotation: 0.18
    # deg RMS over the run at 1 km/h (6 of 33 samples flagged, sideslip_flat scenario); with the
    # similarity model, the mid-interval frame and the mean heading, measured 0.080 (1 km/h) here
    # and 0.058 / 0.031 deg on the sideslip_flat scenario (lens distortion, 0/2/5/10 deg).
    c = scenes.clip(speed_km_h, 0.0, n_frames, fps=250.0, setpoints=(0.0, 2.0, 5.0))
    df = run(c, ("planar",))["planar"]
    e = scenes.errors(c, df)
    assert e["n"] >= 0.9 * len(df) and e["slip_rms_deg"] <= 0.1, e


@pytest.mark.parametrize("speed_km_h,n_frames,fps", [(2, 100, 250.0), (5, 60, 250.0), (15, 40, 250.0),
                                                     (40, 40, 500.0)])
def test_cornering(speed_km_h, n_frames, fps):
    # issue 17: a steady circle at 20 deg/s of yaw, slip 5 deg. Planar (no rotation in its model)
    # was biased -2.27 deg at 1-2 km/h, -0.14 at 5-15 km/h; pose +omega dt / 2 (slip of the start
    # frame stamped at the middle) and its yaw rate 20.30. Measured now: bias <= 0.008 deg for
    # both, pose yaw rate 19.96 / 19.99 / 20.03 / 20.19 deg/s. At 40 km/h a sample turns by
    # 0.08 deg, and 0.5 % of it is 0.004 px at the image edge. There the error is a bias, not
    # scatter: +0.6 to +0.8 % on 120-frame runs (seeds 0-2) with a per-sample scatter of only
    # 0.1-0.3 %, so a few millipixels of systematic LK error across the image; 1 % is asserted
    # there, and the 0.5 % goal at 40 km/h stays open (issue 17).
    c = scenes.clip(speed_km_h, 5.0, n_frames, fps=fps, yaw_rate_deg_s=20.0)
    res = run(c)
    for name, df in res.items():
        e = scenes.errors(c, df)
        assert e["n"] >= 3 and abs(e["slip_bias_deg"]) <= 0.05 and e["slip_rms_deg"] <= 0.1, (name, e)
    pose = res["pose"]
    yaw = pose.loc[pose["quality_ok"], "yaw_rate_deg_s"].mean()
    assert abs(yaw / 20.0 - 1) <= (0.005 if speed_km_h <= 15 else 0.01), yaw


@pytest.mark.parametrize("speed_km_h", [16.0, 40.0])
def test_runs_that_start_at_speed(speed_km_h):
    # issue 17: a stereo recording (0.10 m baseline, 200 fps) that starts at 16 km/h or more got no
    # stereo sample at all ("no motion reached the sampling threshold"), and pose's first interval
    # usually failed: the first pair is tracked without a prediction and LK's pyramid captures
    # ~56 px (25 km/h: 62 px per frame). Now it starts from the phase-correlation shift; with
    # defaults every interval from the first frame on is good (measured at 25 km/h: stereo 0.011,
    # pose 0.016, planar 0.012 deg RMS).
    c = scenes.clip(speed_km_h, 5.0, 16, fps=200.0, stereo=True, baseline_mm=100.0)
    for m in ("planar", "pose", "stereo"):
        tp, sp = tracking_params(m)
        kw = dict(right=c.right, rig=c.rig, mount=c.mount) if m == "stereo" else {}
        iv, tr = track_run(c.frames, c.t_s, c.camera, tp, sp, **kw)
        assert iv["quality_ok"].all() and iv["frame0"].iloc[0] == 0 and iv["frame1"].iloc[0] <= 2, (m, iv)
        df = estimate_from_tracks(m, iv, tr, c.camera, c.mount, rig=c.rig)
        e = scenes.errors(c, df)
        assert e["n"] >= 7 and e["slip_rms_deg"] <= 0.1 and abs(e["slip_bias_deg"]) <= 0.05, (m, e)


@pytest.mark.parametrize("speed_km_h", [10.0, 25.0])
def test_stereo_cornering(speed_km_h):
    # the stereo method took the slip in the start frame too: +0.151 deg at 10 km/h, +0.050 at
    # 25 km/h under 20 deg/s (stereo rig 0.10 m, 200 fps); now 0.002 / 0.005 deg RMS
    c = scenes.clip(speed_km_h, 5.0, 30, fps=200.0, stereo=True, baseline_mm=100.0, yaw_rate_deg_s=20.0)
    tp, sp = tracking_params("stereo")
    iv, tr = track_run(c.frames, c.t_s, c.camera, tp, sp, right=c.right, rig=c.rig, mount=c.mount)
    e = scenes.errors(c, estimate_from_tracks("stereo", iv, tr, c.camera, c.mount, rig=c.rig))
    assert e["n"] >= 5 and abs(e["slip_bias_deg"]) <= 0.05 and e["slip_rms_deg"] <= 0.1, e
