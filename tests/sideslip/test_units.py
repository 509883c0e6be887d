"""Unit tests of the side-slip building blocks, flags and errors (no or few rendered frames)."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import scenes  # noqa: E402

from dicvd.errors import DicvdError  # noqa: E402
from dicvd.sideslip.planar import PlanarOdometry, PlanarParams, direction_ransac, estimate_planar  # noqa: E402
from dicvd.sideslip.pose import estimate_pose  # noqa: E402
from dicvd.sideslip.stereo import kabsch, kabsch_ransac  # noqa: E402
from dicvd.sideslip.track import (FeatureTracker, TrackParams, TrackResult, detect_corners,  # noqa: E402
                                  iter_frames, sift_match)
from dicvd.sideslip.vehicle import Mount, camera_to_vehicle, slip_angle_deg, wrap_deg  # noqa: E402


@pytest.mark.parametrize("angle_deg", [0.0, 60.0, -120.0, 179.0, -179.0, 90.0])
def test_direction_ransac_full_circle(angle_deg):
    rng = np.random.default_rng(1)
    a = np.radians(angle_deg)
    f = np.tile([12 * np.cos(a), 12 * np.sin(a)], (80, 1)) + rng.normal(0, 0.03, (80, 2))
    f[:20] = rng.uniform(-20, 20, (20, 2))  # 25 % outliers
    m, inl = direction_ransac(f)
    assert abs(wrap_deg(np.degrees(np.arctan2(m[1], m[0])) - angle_deg)) < 0.05
    assert inl[20:].all() and inl[:20].sum() <= 2


def test_kabsch_ransac_with_outliers():
    rng = np.random.default_rng(2)
    P = rng.uniform(-150, 150, (80, 3)) * [1, 1, 0.05] + [0, 0, 300]  # near-planar ground patch
    R_true = cv2.Rodrigues(np.radians([0.3, -0.2, 1.0]))[0]
    Q = P @ R_true.T + [2.0, -30.0, 0.5] + rng.normal(0, 0.02, P.shape)
    Q[:15] += rng.uniform(3, 20, (15, 3))
    R, t, inl, rms = kabsch_ransac(P, Q, 0.2, rng=np.random.default_rng(0))
    assert inl[15:].all() and not inl[:15].any()
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(R @ R_true.T)[0])) < 0.01
    assert rms < 0.05
    # batched kabsch agrees with the single one
    Rb, tb = kabsch(np.stack([P[15:], P[15:]]), np.stack([Q[15:], Q[15:]]))
    R1, t1 = kabsch(P[15:], Q[15:])
    assert np.allclose(Rb[0], R1) and np.allclose(tb[1], t1)


def test_camera_to_vehicle_lever_arm():
    m = Mount(300.0)
    # Pure roll about the vehicle origin on the ground: the camera moves sideways, the origin not.
    w_body = np.radians([10.0, 0.0, 0.0])
    v_cam_body = np.cross(w_body, m.t_body_cam_m)
    R = m.R_body_cam
    v, w = camera_to_vehicle(R.T @ v_cam_body, R.T @ w_body, m)
    assert np.allclose(v, 0.0, atol=1e-12) and np.allclose(w, w_body)
    assert slip_angle_deg(-1.0, 0.0) == 180.0 and np.isnan(slip_angle_deg(0.0, 0.0))


def test_iter_frames_chunks_and_errors():
    frames = np.zeros((5, 8, 8), np.uint8)
    t = np.arange(5) * 0.01
    got = [tt for _, tt in iter_frames([frames[:2], frames[2:]], t)]
    assert got == list(t)
    got = [tt for _, tt in iter_frames([(frames[:3], t[:3]), (frames[3:], t[3:])])]
    assert got == list(t)
    with pytest.raises(DicvdError, match="uint8"):
        list(iter_frames(frames.astype(np.uint16), t))
    with pytest.raises(DicvdError, match="timestamps"):
        list(iter_frames(frames, t[:3]))


def test_sift_fallback_on_a_jump():
    # 150 px between two frames without a prediction: beyond LK's pyramid; LK started from the
    # phase-correlation shift follows it, and without that guess SIFT takes over.
    c = scenes.clip(40, 0.0, 2, fps=130.0)
    expected = 40 / 3.6 / 130.0 * 1000 / (300 / c.camera.fx_px)
    for guess, tracker in ((True, "lk"), (False, "sift")):
        tr = FeatureTracker(TrackParams(cold_shift_guess=guess))
        tr.start(c.frames[0])
        res = tr.track(c.frames[1])
        assert res.tracker == tracker and len(res) > 20, (guess, res.tracker, len(res))
        flow = np.median(res.flow_px, axis=0)
        assert abs(flow[1] - expected) < 1.0, (guess, flow)
    p0, p1 = sift_match(c.frames[0], c.frames[1])
    assert len(p0) == len(p1) > 20


def test_new_corners_in_the_empty_edge_bands():
    # Kept features away from the top and left edges (the ground that entered the view since the
    # last detection): new corners come from those two bands only, once each, away from the border.
    rng = np.random.default_rng(1)
    img = cv2.GaussianBlur((rng.random((480, 640)) * 255).astype(np.uint8), (0, 0), 1.5)
    p = TrackParams()
    full = detect_corners(img, p)
    kept = full[(full[:, 0] > 120) & (full[:, 1] > 120)]
    new = detect_corners(img, p, kept)
    assert len(new) == p.max_features - len(kept)
    assert (np.minimum(new[:, 0], new[:, 1]) < 130).all() and len(np.unique(new, axis=0)) == len(new)
    assert (new >= p.border_px).all()
    # no band (features everywhere along the edges): the whole frame, as before
    spread = detect_corners(img, p, full[::3])
    assert len(spread) == p.max_features - len(full[::3]) and (np.minimum(spread[:, 0], spread[:, 1]) > 130).any()


def test_wrong_prediction_is_retried_without_it():
    # A prediction 25 px off (a hard stop the prediction missed): level 0 cannot reach the
    # match, the pair is tracked again as a first pair, LK (not SIFT) takes it.
    c = scenes.clip(20, 0.0, 2, fps=500.0)
    tr = FeatureTracker(TrackParams())
    tr.start(c.frames[0])
    res = tr.track(c.frames[1], np.array([0.0, -5.0]))  # true flow ~ +20 px along y
    assert tr.n_retries == 1 and res.tracker == "lk" and len(res) > 0.8 * res.n_key
    assert abs(np.median(res.flow_px[:, 1]) - 20 / 3.6 / 500.0 * 1000 / (300 / c.camera.fx_px)) < 0.3
    good = tr.track(c.frames[1], np.median(res.flow_px, axis=0))
    assert tr.n_retries == 1 and len(good) >= len(res) - 2


def test_textureless_frames_are_flagged():
    c = scenes.clip(20, 0.0, 10, fps=500.0)
    frames = c.frames.copy()
    frames[4:7] = 128  # three blank frames (lens cap, over-exposure)
    df = estimate_planar(frames, c.t_s, c.camera, c.mount)
    bad = df[~df["quality_ok"]]
    assert len(bad) >= 1 and bad["reason"].str.startswith("textureless").all()
    assert bad[["slip_angle_deg", "speed_m_s", "vx_m_s"]].isna().all().all()
    good = df[df["quality_ok"]]
    assert len(good) >= 4 and np.isfinite(good["slip_angle_deg"]).all()
    # the blank interval is never bridged by a good sample
    assert not ((good["t0_s"] < c.t_s[6]) & (good["t1_s"] > c.t_s[4])).any()


def test_motion_blurred_frames_are_flagged():
    # 40 km/h with a 4 ms exposure: ~80 px of blur along the direction of travel.
    c = scenes.clip(40, 0.0, 4, fps=500.0, exposure_s=4e-3, n_sub=24)
    with pytest.raises(DicvdError, match="motion blur"):
        estimate_planar(c.frames, c.t_s, c.camera, c.mount)


def test_too_few_inliers_is_flagged():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    odo = PlanarOdometry(K, np.zeros(5), Mount(300.0), PlanarParams())
    rng = np.random.default_rng(3)
    p0 = rng.uniform(50, 400, (40, 2)).astype(np.float32)
    p1 = p0 + rng.uniform(-20, 20, (40, 2)).astype(np.float32)  # no consistent motion
    row, inl = odo.estimate(TrackResult(p0, p1, np.arange(40), "lk", 40), 0.0, 0.01, None, None)
    assert not row["quality_ok"] and row["reason"].startswith("too few inliers")
    assert np.isnan(row["slip_angle_deg"]) and np.isnan(row["speed_m_s"])


def test_unprocessable_run_raises():
    c = scenes.clip(20, 0.0, 3, fps=500.0)
    with pytest.raises(DicvdError, match="no usable sample"):
        estimate_pose(np.full_like(c.frames, 90), c.t_s, c.camera, c.mount)
    with pytest.raises(DicvdError, match="at least 2"):
        estimate_planar(c.frames[:1], c.t_s[:1], c.camera, c.mount)
    with pytest.raises(DicvdError, match="increase"):
        estimate_planar(c.frames, c.t_s[::-1].copy(), c.camera, c.mount)


def test_stationary_vehicle_gives_no_motion_flags():
    c = scenes.clip(0.0, 0.0, 8, fps=10.0)  # 0.7 s standing still
    with pytest.raises(DicvdError, match="no motion"):
        estimate_planar(c.frames, c.t_s, c.camera, c.mount)
