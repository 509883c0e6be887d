"""The track -> estimate split: tables, equivalence with the frame-by-frame route, errors, params."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import scenes  # noqa: E402

import dicvd.sideslip as ss  # noqa: E402
from dicvd.errors import DicvdError  # noqa: E402
from dicvd.sideslip.planar import PlanarOdometry, run_pipeline  # noqa: E402
from dicvd.sideslip.stereo import StereoOdometry, as_stereo  # noqa: E402
from dicvd.sideslip.track import INTERVAL_COLUMNS, TRACK_COLUMNS, XYZ_COLUMNS, as_intrinsics  # noqa: E402
from dicvd.sideslip.vehicle import as_mount  # noqa: E402

MOUNT = {"height_mm": 300.0, "rpy_deg": [180.0, 0.0, -90.0], "xyz_mm": [0.0, 0.0, 300.0]}


@pytest.fixture(scope="module")
def stereo_clip():
    return scenes.clip(20, 5.0, 24, fps=500.0, stereo=True)


def test_tables_mono_with_flagged_interval():
    c = scenes.clip(20, 0.0, 10, fps=500.0)
    frames = c.frames.copy()
    frames[5] = 128  # a blank frame: flagged intervals are rows too
    iv, tr = ss.track_run(frames, c.t_s, c.camera, ss.TrackParams(), ss.SamplingParams())
    assert list(iv.columns) == list(INTERVAL_COLUMNS) and list(tr.columns) == list(TRACK_COLUMNS)
    assert iv["sample"].tolist() == list(range(len(iv)))
    assert iv["quality_ok"].dtype == bool and iv["frame1"].is_monotonic_increasing
    bad = iv[~iv["quality_ok"]]
    assert len(bad) >= 1 and bad["reason"].str.startswith("textureless").all()
    good = iv[iv["quality_ok"]]
    assert (good["reason"] == "").all() and set(good["tracker"]) == {"lk"}
    # tracks only for good intervals, n_features of each
    assert set(tr["sample"]) == set(good["sample"])
    assert tr.groupby("sample").size().to_dict() == dict(zip(good["sample"], good["n_features"]))
    assert np.allclose(iv.loc[good.index, "t1_s"], c.t_s[good["frame1"]])
    # features keep their track id over intervals
    ids = tr.groupby("sample")["feature"].apply(set).tolist()
    assert len(ids[0] & ids[1]) > 0.5 * len(ids[0])
    df = ss.estimate_from_tracks("planar", iv, tr, c.camera, MOUNT)
    assert len(df) == len(iv) and (df["reason"].to_numpy()[~iv["quality_ok"]] == bad["reason"]).all()
    assert df.loc[~iv["quality_ok"].to_numpy(), "slip_angle_deg"].isna().all()
    assert scenes.errors(c, df)["slip_rms_deg"] < 0.1


def test_split_equals_frame_by_frame_route():
    c = scenes.clip(40, 5.0, 20, fps=500.0, stereo=True)
    K, d = as_intrinsics(c.camera)
    live = run_pipeline(PlanarOdometry(K, d, as_mount(c.mount)), c.frames, c.t_s)
    iv, tr = ss.track_run(c.frames, c.t_s, c.camera, *ss.tracking_params("planar"), mount=MOUNT)
    split = ss.estimate_from_tracks("planar", iv, tr, c.camera, MOUNT)
    pd.testing.assert_frame_equal(live, split)
    assert ss.estimate_planar(c.frames, c.t_s, c.camera, c.mount).equals(split)


def test_stereo_tables_and_rerun_from_parquet(stereo_clip, tmp_path):
    c = stereo_clip
    tp, sp = ss.tracking_params("stereo")
    iv, tr = ss.track_run(c.frames, c.t_s, c.rig.left, tp, sp, right=c.right, rig=c.rig, mount=MOUNT)
    assert list(tr.columns) == list(TRACK_COLUMNS + XYZ_COLUMNS)
    xyz = tr[list(XYZ_COLUMNS)].to_numpy()
    assert np.isfinite(xyz).all(axis=1).mean() > 0.6  # the left strip is not seen by the right camera
    z = tr[["Z0_mm", "Z1_mm"]].to_numpy()
    assert np.nanmax(np.abs(z - 300.0)) < 5.0  # flat ground 300 mm under a level camera
    # the key frame's 3D points are the previous interval's end points for features carried over
    s0, s1 = tr[tr["sample"] == 0].set_index("feature"), tr[tr["sample"] == 1].set_index("feature")
    both = s0.index.intersection(s1.index)
    assert len(both) > 20
    assert np.allclose(s0.loc[both, ["X1_mm", "Y1_mm", "Z1_mm"]].to_numpy(),
                       s1.loc[both, ["X0_mm", "Y0_mm", "Z0_mm"]].to_numpy(), equal_nan=True)
    iv.to_parquet(tmp_path / "iv.parquet")
    tr.to_parquet(tmp_path / "tr.parquet")
    df = ss.estimate_from_tracks("stereo", pd.read_parquet(tmp_path / "iv.parquet"),
                                 pd.read_parquet(tmp_path / "tr.parquet"), None, MOUNT, rig=c.rig)
    direct = ss.estimate_stereo(c.frames, c.right, c.t_s, c.rig, c.mount)
    pd.testing.assert_frame_equal(df, direct)
    assert "_rotvec" not in df.columns and {"roll_deg", "pitch_deg", "height_mm"} <= set(df.columns)
    # the live route (per-sample rates) gives the same velocities
    live = run_pipeline(StereoOdometry(as_stereo(c.rig), as_mount(c.mount)), c.frames, c.t_s, c.right)
    assert np.allclose(live["vx_m_s"], df["vx_m_s"]) and np.allclose(live["slip_angle_deg"], df["slip_angle_deg"])
    # pose and planar run on the same (left) tracks
    for m in ("planar", "pose"):
        assert scenes.errors(c, ss.estimate_from_tracks(m, iv, tr, c.rig.left, MOUNT))["slip_rms_deg"] < 0.1


def test_rerun_with_other_estimator_params(stereo_clip):
    c = stereo_clip
    iv, tr = ss.track_run(c.frames, c.t_s, c.camera)
    a = ss.estimate_from_tracks("pose", iv, tr, c.camera, MOUNT, ss.PoseParams(threshold_px=0.5))
    b = ss.estimate_from_tracks("pose", iv, tr, c.camera, MOUNT, {"threshold_px": "1.0", "method": "usac"})
    assert len(a) == len(b) and not a["slip_angle_deg"].equals(b["slip_angle_deg"])
    assert scenes.errors(c, b)["slip_rms_deg"] < 0.2


def test_errors_name_the_method(stereo_clip):
    c = stereo_clip
    iv, tr = ss.track_run(c.frames[:8], c.t_s[:8], c.camera)
    with pytest.raises(DicvdError, match="'optical_flow' unknown"):
        ss.estimate_from_tracks("optical_flow", iv, tr, c.camera, MOUNT)
    with pytest.raises(DicvdError, match="stereo.*no 3D points"):
        ss.estimate_from_tracks("stereo", iv, tr, c.camera, MOUNT)
    with pytest.raises(DicvdError, match="pose.*PoseParams"):
        ss.estimate_from_tracks("pose", iv, tr, c.camera, MOUNT, ss.PlanarParams())
    with pytest.raises(DicvdError, match="planar.*lacks"):
        ss.estimate_from_tracks("planar", iv.drop(columns=["t0_s"]), tr, c.camera, MOUNT)
    with pytest.raises(DicvdError, match="planar: no usable sample"):
        ss.estimate_from_tracks("planar", iv, tr, c.camera, MOUNT, {"min_inliers": 10_000})
    with pytest.raises(DicvdError, match="rig"):
        ss.track_run(c.frames[:4], c.t_s[:4], c.camera, right=c.right[:4])


def test_params_from_plain_values():
    assert ss.TrackParams(max_features="100", min_features=50.0, forward_backward="false").forward_backward is False
    assert ss.SamplingParams(min_motion_px=20).min_motion_px == 20.0
    p = ss.PlanarParams(angle_tol_deg="1.5", track={"max_features": 90}, sampling={"min_motion_px": "15"})
    assert p.angle_tol_deg == 1.5 and p.track.max_features == 90 and p.sampling.min_motion_px == 15.0
    assert ss.StereoParams(threshold_mm=2, rate_window_s="0").rate_window_s == 0.0
    assert ss.PoseParams(method="ransac", prefilter=0).prefilter is False
    assert ss.CompareParams(estimate_lag="no").estimate_lag is False
    with pytest.raises(DicvdError, match="PlanarParams.n_hypotheses"):
        ss.PlanarParams(n_hypotheses="many")
    with pytest.raises(DicvdError, match="PoseParams.method: must be one of"):
        ss.PoseParams(method="eight_point")
    with pytest.raises(DicvdError, match="unknown field"):
        ss.PlanarParams(track={"max_feature": 3})
