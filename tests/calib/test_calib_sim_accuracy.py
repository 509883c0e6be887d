"""Acceptance on rendered targets with known truth (lens distortion included).

Tolerances: K within 0.5 %; distortion model (undistortion displacement field, each model in
its own K) within 0.1 px wherever the target points reached (convex hull, ~70 % of the image)
and within 0.3 px at the extreme image corners, which no fully visible target reaches and
where the polynomial is extrapolated; baseline within 0.5 %; rectified row error < 0.1 px.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dicvd.calib import (DetectionParams, MonoParams, StereoParams, calibrate_mono_images, calibrate_stereo_images,
                         coverage, detect_targets, epipolar_errors, rectification_maps, remap_stack)
from dicvd.calib.undistort import distortion_displacement


def field_errors(cam, cal, step_px=8):
    """(max over the image, max inside the hull of the detected points) of the displacement-field difference."""
    grid, d_true = distortion_displacement(cam.K, cam.dist, cal.image_size_px, step_px=step_px)
    _, d_est = distortion_displacement(cal.K, cal.dist, cal.image_size_px, step_px=step_px)
    err = np.linalg.norm(d_true - d_est, axis=1)
    hull = cv2.convexHull(cal.image_points_px.reshape(-1, 2).astype(np.float32))
    inside = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in grid])
    return float(err.max()), float(err[inside].max())


def check_K(cam, K, rel=0.005):
    assert abs(K[0, 0] / cam.fx_px - 1) < rel
    assert abs(K[1, 1] / cam.fy_px - 1) < rel
    # 0.5 % of the focal length as a principal-point tolerance too (~2.7 px); measured ~0.1 px.
    assert abs(K[0, 2] - cam.cx_px) < rel * cam.fx_px and abs(K[1, 2] - cam.cy_px) < rel * cam.fy_px


def test_mono_chessboard_with_distortion(sim_chessboard):
    v = sim_chessboard
    cal = calibrate_mono_images(list(v.images), v.target, MonoParams(exclude_outliers=True), names=v.names)
    check_K(v.camera, cal.K)
    assert cal.rms_px < 0.1
    whole, hull = field_errors(v.camera, cal)
    # cornerSubPix's pixel-locking (~0.05 px RMS on these renders) limits chessboards.
    assert hull < 0.1
    assert whole < 0.5
    assert coverage(cal.image_points_px, cal.image_size_px)["hull_fraction"] > 0.6


def test_mono_circles_with_distortion(sim_circles):
    v = sim_circles
    cal = calibrate_mono_images(list(v.images), v.target, MonoParams(exclude_outliers=True), names=v.names)
    check_K(v.camera, cal.K, rel=0.001)
    assert cal.rms_px < 0.05
    whole, hull = field_errors(v.camera, cal)
    assert hull < 0.1
    assert whole < 0.3


def test_detected_points_match_truth(sim_circles):
    v = sim_circles
    dets = detect_targets(list(v.images), v.target)
    errs = [np.linalg.norm(d.corners_px - p, axis=1) for d, p in zip(dets, v.points_px) if d.found]
    assert len(errs) >= 15
    # ~0.05 px: mostly the known bias of circle targets (a blob's centroid is not the projection
    # of the circle's centre under perspective and distortion), common to all views, so the
    # calibration RMS stays ~0.02 px.
    assert np.median(np.concatenate(errs)) < 0.1


@pytest.fixture(scope="module")
def stereo_cal(sim_stereo):
    sv = sim_stereo
    return calibrate_stereo_images(list(sv.left.images), list(sv.right.images), sv.left.target,
                                   StereoParams(mono=MonoParams(exclude_outliers=True)))


def test_stereo_with_distortion(sim_stereo, stereo_cal):
    sv, st = sim_stereo, stereo_cal
    assert st.baseline_mm == pytest.approx(sv.rig.baseline_mm, rel=0.005)
    dR, _ = cv2.Rodrigues(st.R @ sv.rig.R.T)
    assert np.degrees(np.linalg.norm(dR)) < 0.05
    t_dir = np.ravel(st.T) / st.baseline_mm
    assert np.degrees(np.arccos(np.clip(t_dir @ sv.rig.t_mm / sv.rig.baseline_mm, -1, 1))) < 0.1
    for cam, cal in ((sv.rig.left, st.left), (sv.rig.right, st.right)):
        check_K(cam, cal.K)
        assert field_errors(cam, cal)[1] < 0.1
    # Skipped (a camera missed the grid) and excluded pairs are listed, not fatal.
    assert len(st.view_names) + len(st.skipped_views) + len(st.excluded_views) == len(sv.left.images)


def test_rectified_pairs_have_equal_rows(sim_stereo, stereo_cal):
    sv, st = sim_stereo, stereo_cal
    ep = epipolar_errors(st)
    assert ep["rectified_row_mean_px"] < 0.1 and ep["epipolar_mean_px"] < 0.1
    # On the images themselves: rectify, detect again, compare rows of the same points.
    ml, mr = rectification_maps(st)
    rl = remap_stack(sv.left.images, ml)
    rr = remap_stack(sv.right.images, mr)
    dl = detect_targets(list(rl), sv.left.target)
    dr = detect_targets(list(rr), sv.left.target)
    dy = [np.abs(a.corners_px[:, 1] - b.corners_px[:, 1]) for a, b in zip(dl, dr) if a.found and b.found]
    assert len(dy) >= 6
    assert np.mean(np.concatenate(dy)) < 0.1
