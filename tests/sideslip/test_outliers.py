"""Samples far from their neighbours are flagged with the reason (issue 17)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import scenes  # noqa: E402

from dicvd.errors import DicvdError  # noqa: E402
from dicvd.sideslip import estimate_from_tracks, track_run, tracking_params  # noqa: E402
from dicvd.sideslip.outliers import OutlierParams, flag_outliers  # noqa: E402


def _series(slip, speed, yaw=None, dt=0.008):
    n = len(slip)
    df = pd.DataFrame({"t_s": np.arange(n) * dt, "slip_angle_deg": np.asarray(slip, float),
                       "speed_m_s": np.asarray(speed, float), "vx_m_s": 1.0, "quality_ok": True, "reason": ""})
    if yaw is not None:
        df["yaw_rate_deg_s"] = np.asarray(yaw, float)
    return df


def test_spikes_are_flagged_with_the_reason():
    rng = np.random.default_rng(0)
    n = 400
    slip = 5.0 + 0.02 * rng.standard_normal(n)
    speed = 5.3 * (1 + 0.002 * rng.standard_normal(n))
    yaw = 0.5 * rng.standard_normal(n)
    slip[100] = 2.5                      # the concrete sample of issue 17: 2.50 deg for 5
    speed[100] *= 1.12                   # ... and 12 % fast
    yaw[250] = 91.0                      # 91 deg/s between samples at 0
    speed[399] = 8.0                     # the last sample: 2.7 m/s in 8 ms
    df = flag_outliers(_series(slip, speed, yaw))
    bad = np.flatnonzero(~df["quality_ok"].to_numpy())
    assert bad.tolist() == [100, 250, 399], bad
    assert df.loc[100, "reason"].startswith("outlier: slip 2.5 deg") and "5" in df.loc[100, "reason"]
    assert df.loc[250, "reason"].startswith("outlier: yaw rate 91")
    assert df.loc[399, "reason"].startswith("outlier: speed 8")
    assert df.loc[bad, ["slip_angle_deg", "speed_m_s", "vx_m_s"]].isna().all().all()


def test_real_fast_changes_and_noisy_runs_are_kept():
    # the gimbal test's 0.05 s slip transitions (1.1 -> 2 deg within a sample), a speed step,
    # and a noisy run (rough ground: 0.3 deg, 2 % and 6 deg/s of scatter) keep every sample
    slip = [0.0] * 10 + [0.03, 0.47, 1.73, 2.0] + [2.0] * 10 + [2.06, 2.74, 4.62, 5.0] + [5.0] * 10
    speed = np.r_[np.full(20, 5.0), np.full(len(slip) - 20, 5.5)]
    assert flag_outliers(_series(slip, speed))["quality_ok"].all()
    rng = np.random.default_rng(1)
    n = 500
    df = _series(5 + 0.3 * rng.standard_normal(n), 5 * (1 + 0.02 * rng.standard_normal(n)),
                 6.0 * rng.standard_normal(n))
    assert flag_outliers(df)["quality_ok"].mean() > 0.995
    assert flag_outliers(_series([5.0, 2.5, 5.0], [5, 5, 5.0]), OutlierParams(enabled=False))["quality_ok"].all()
    with pytest.raises(DicvdError, match="n_sigma"):
        OutlierParams(n_sigma=0)


def test_a_wrong_but_consistent_sample_is_flagged():
    # one interval's correspondences replaced by a consistent wrong motion (its flow 12 % longer
    # and turned 2.5 deg): every per-sample gate passes it; before, it stayed quality_ok with a
    # 2.5 deg slip error. Now flagged; the other samples are kept and within 0.1 deg.
    c = scenes.clip(20, 5.0, 60, fps=250.0)
    for method in ("pose", "planar"):
        iv, tr = track_run(c.frames, c.t_s, c.camera, *tracking_params(method))
        k = int(iv["sample"][iv["quality_ok"]].iloc[len(iv) // 2])
        sel = tr["sample"] == k
        x0, y0 = tr.loc[sel, "x0_px"].to_numpy(), tr.loc[sel, "y0_px"].to_numpy()
        fx, fy = tr.loc[sel, "x1_px"].to_numpy() - x0, tr.loc[sel, "y1_px"].to_numpy() - y0
        a = np.radians(2.5)
        tr = tr.copy()
        tr.loc[sel, "x1_px"] = x0 + 1.12 * (np.cos(a) * fx - np.sin(a) * fy)
        tr.loc[sel, "y1_px"] = y0 + 1.12 * (np.sin(a) * fx + np.cos(a) * fy)
        raw = estimate_from_tracks(method, iv, tr, c.camera, c.mount, {"outliers": {"enabled": False}})
        i = int(np.flatnonzero(iv["sample"].to_numpy() == k)[0])
        assert raw["quality_ok"].iloc[i] and abs(raw["slip_angle_deg"].iloc[i] - 5.0) > 2.0, method
        df = estimate_from_tracks(method, iv, tr, c.camera, c.mount)
        assert not df["quality_ok"].iloc[i] and df["reason"].iloc[i].startswith("outlier:"), (method, df["reason"].iloc[i])
        assert df["quality_ok"].sum() == raw["quality_ok"].sum() - 1, method
        e = scenes.errors(c, df)
        assert e["slip_rms_deg"] <= 0.1, (method, e)
