"""Acceptance on real data: OpenCV's 13 stereo chessboard pairs against OpenCV's published results.

See ../shared/data/opencv-stereo-chessboard/PROVENANCE.txt and EXPECTED_RESULTS.txt.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dicvd.calib import (DetectionParams, MonoParams, StereoParams, TargetSpec, calibrate_mono_images,
                         calibrate_stereo_images, epipolar_errors, flag_outlier_views, load_opencv_intrinsics,
                         read_opencv_matrices)

SPEC = TargetSpec("chessboard", 9, 6, 25.0)  # OpenCV's yml: square_size 0.025 m
PUBLISHED_RMS_PX = 0.39259098975581364
PUBLISHED_F_PX = 535.91573396163199
# OpenCV's samples/cpp/calibration.cpp: cornerSubPix(11x11, eps 0.1, 30 it), CALIB_FIX_ASPECT_RATIO, k3 free,
# and no fronto-parallel corner refinement (dicvd's default; not part of OpenCV's procedure).
OPENCV_SAMPLE_DETECTION = DetectionParams(methods=("classic",), subpix_win_px=11, subpix_eps=0.1)
OPENCV_SAMPLE_MONO = MonoParams(k3=True, fix_aspect_ratio=True, refine_passes=0)


@pytest.fixture(scope="module")
def left_sample_settings(left_images):
    return calibrate_mono_images(left_images, SPEC, OPENCV_SAMPLE_MONO, detection=OPENCV_SAMPLE_DETECTION)


def test_left_mono_reproduces_published(left_sample_settings, opencv_stereo_dir):
    cal = left_sample_settings
    assert cal.n_views == 13 and cal.skipped_views == ()
    assert abs(cal.rms_px / PUBLISHED_RMS_PX - 1) < 0.05
    assert abs(cal.K[0, 0] / PUBLISHED_F_PX - 1) < 0.005
    pub = load_opencv_intrinsics(opencv_stereo_dir / "left_intrinsics.yml")
    assert np.allclose(cal.K[:2, 2], pub.K[:2, 2], atol=1.0)
    # Same per-view pattern: left02 is the worst view in both.
    assert np.argmax(cal.per_view_rms_px) == np.argmax(pub.per_view_rms_px) == 1
    assert np.allclose(cal.per_view_rms_px, pub.per_view_rms_px, atol=0.1)


def test_left_mono_default_settings(left_images):
    # dicvd's default caps the corner window at 40 % of the corner spacing (left02's corners are
    # 22 px apart, OpenCV's 23 x 23 px window spans neighbours): RMS halves, f moves by ~0.5 %.
    cal = calibrate_mono_images(left_images, SPEC, MonoParams(k3=True))
    assert cal.rms_px < 0.25
    # The fronto-parallel refinement (default) keeps the real set's RMS (0.181 px without, 0.182 px with).
    plain = calibrate_mono_images(left_images, SPEC, MonoParams(k3=True, refine_passes=0))
    assert cal.rms_px < 1.05 * plain.rms_px
    assert abs(cal.K[0, 0] / plain.K[0, 0] - 1) < 0.001
    assert abs(cal.K[0, 0] / PUBLISHED_F_PX - 1) < 0.01
    assert abs(cal.K[1, 1] / cal.K[0, 0] - 1) < 0.001  # square pixels
    assert set(cal.std_intrinsics) >= {"fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"}
    assert 0 < cal.std_intrinsics["fx"] < 5.0


def test_outlier_rule_flags_left02(left_sample_settings):
    cal = left_sample_settings
    bad = flag_outlier_views(cal.per_view_rms_px, cal.rms_px)
    flagged = [n for n, b in zip(cal.view_names, bad) if b]
    assert "left02.jpg" in flagged and len(flagged) <= 2


def test_outlier_exclusion_recalibrates(left_images):
    cal = calibrate_mono_images(left_images, SPEC, MonoParams(k3=True, fix_aspect_ratio=True, exclude_outliers=True),
                                detection=OPENCV_SAMPLE_DETECTION)
    assert "left02.jpg" in cal.excluded_views and "left02.jpg" not in cal.view_names
    assert cal.rms_px < 0.3


def test_stereo_agrees_with_published(left_images, right_images, opencv_stereo_dir):
    st = calibrate_stereo_images(left_images, right_images, SPEC, StereoParams())
    assert len(st.view_names) == 13 and st.skipped_views == ()
    pub = read_opencv_matrices(opencv_stereo_dir / "intrinsics.yml")
    # intrinsics.yml: one shared f (SAME_FOCAL_LENGTH) from an older run, "use only as a loose check".
    for cal, M in ((st.left, pub["M1"]), (st.right, pub["M2"])):
        assert abs(cal.K[0, 0] / M[0, 0] - 1) < 0.01
        assert abs(cal.K[1, 1] / M[1, 1] - 1) < 0.01
        assert np.all(np.abs(cal.K[:2, 2] - M[:2, 2]) < 10.0)
    # EXPECTED_RESULTS.txt section B (OpenCV 5.1.0, stereo_calib.cpp flags): baseline 83.39 mm, R.
    assert st.baseline_mm == pytest.approx(83.39395314272487, rel=0.01)
    R_ref = np.array([0.99990897, 0.0039241, -0.01290966, -0.00405614, 0.99993957, -0.01021746,
                      0.01286878, 0.01026889, 0.99986446]).reshape(3, 3)
    dR, _ = cv2.Rodrigues(st.R @ R_ref.T)
    # Section B's rational model puts the right principal point 7.7 px (0.8 deg) elsewhere, and
    # the rig rotation follows it: agree to 1.5 deg.
    assert np.degrees(np.linalg.norm(dR)) < 1.5
    assert st.T[0, 0] < 0  # right camera to the right of the left one
    ep = epipolar_errors(st)
    assert ep["epipolar_mean_px"] < 0.434  # sample's own average epipolar error (section B)
    assert ep["rectified_row_mean_px"] < 0.434
    assert st.rms_px < 0.605  # section B stereo RMS
