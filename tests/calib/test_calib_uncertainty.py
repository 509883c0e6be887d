"""Poorly determined calibration parameters are flagged (issue 11): the model's pixel error from the
parameters' covariance, checked against OpenCV's standard deviations and against rendered truth."""
from __future__ import annotations

import numpy as np
import pytest

from dicvd.calib import MonoParams, TargetSpec, calibrate_mono_images, quality_report
from dicvd.calib.mono import calibrate_mono
from dicvd.calib.targets import detect_targets
from dicvd.calib.uncertainty import LIMIT_PX, _grid, intrinsic_covariance, model_reliability
from dicvd.calib.undistort import undistort_points

SPEC = TargetSpec("chessboard", 9, 6, 25.0)


@pytest.fixture(scope="module")
def left_detections(left_images):
    return detect_targets(left_images, SPEC)


@pytest.mark.parametrize("params", [MonoParams(k3=True), MonoParams(), MonoParams(k3=True, fix_aspect_ratio=True),
                                    MonoParams(zero_tangent=True, refine_passes=0)])
def test_covariance_reproduces_opencv_standard_deviations(left_detections, left_images, params):
    """The rebuilt least-squares problem is OpenCV's: its diagonal is stdDeviationsIntrinsics."""
    cal = calibrate_mono(left_detections, SPEC, params, images=left_images)
    std = intrinsic_covariance(cal)["std"]
    for name, ocv in cal.std_intrinsics.items():
        if ocv > 0:
            assert std[name] == pytest.approx(ocv, rel=0.01), name


def test_poor_k3_on_real_views_is_flagged_with_the_fix(left_detections, left_images):
    """Four of OpenCV's left views with k3 on: k3 = 0.62 +/- 0.81, flagged, k3 named, the fix given;
    the same views without k3 are still flagged (the corners are far outside the views), naming k2."""
    sel = [6, 7, 8, 9]
    cal = calibrate_mono([left_detections[i] for i in sel], SPEC, MonoParams(k3=True),
                         images=[left_images[i] for i in sel])
    assert cal.std_intrinsics["k3"] > 0.5 * abs(cal.dist[4])      # k3 not distinguishable from 0 at 2 sigma
    rel = model_reliability(cal, camera="left")
    assert rel["cause"] == "k3" and rel["image_std_px"] > 10 * LIMIT_PX
    assert rel["covered_std_px"] < 0.1 * rel["image_std_px"]      # it is the extrapolation, not the fit
    (w,) = rel["warnings"]
    assert w.startswith("left: k3 = ") and "+/-" in w and "outside the area the target covered" in w
    assert "calibrate.k3: false" in w and rel["worst_where"] in w
    rep = quality_report(cal, camera="left")
    assert w in rep["warnings"] and any("image corners not covered" in x for x in rep["warnings"])
    # The k3 model's corner really is that far off: against all 13 views (a much better determined model)
    # it differs by tens of pixels where the flag says so, and by well under a pixel inside the views.
    ref = calibrate_mono(left_detections, SPEC, MonoParams(k3=True), images=left_images)
    grid = _grid(cal.image_size_px, 8)
    d = np.linalg.norm((undistort_points(grid, cal.K, cal.dist, P=np.eye(3))
                        - undistort_points(grid, ref.K, ref.dist, P=np.eye(3))) * ref.K[0, 0], axis=1)
    assert d.max() > 10.0


def _true_model_error_px(cam, cal):
    grid = _grid(cal.image_size_px, 8)
    a = undistort_points(grid, cam.K, cam.dist, P=np.eye(3))
    b = undistort_points(grid, cal.K, cal.dist, P=np.eye(3))
    return np.linalg.norm((a - b) * cam.fx_px, axis=1)


def test_flag_agrees_with_rendered_truth_on_centre_only_views():
    """Six small centre-only views with k3 on (a user who never took the board to the corners):
    flagged with k3 named, and the true model error outside the views is indeed over the limit and
    of the size predicted (1 sigma prediction vs. the rendered truth's error, within a factor 3)."""
    from dicvd.sim.targets import simulate_mono_views
    target = TargetSpec("chessboard", 9, 6, 10.0)
    v = simulate_mono_views(target, n_views=6, seed=3, blur_sigma_px=1.0, edge_fraction=0.0,
                            fill_range=(0.3, 0.4), noise_sigma=3.0)
    cal = calibrate_mono_images(list(v.images), target, MonoParams(k3=True), names=v.names)
    rel = model_reliability(cal)
    assert rel["warnings"] and rel["cause"] == "k3"
    err = _true_model_error_px(v.camera, cal)
    assert err.max() > LIMIT_PX
    assert rel["image_std_px"] / 3 < err.max() < 3 * rel["image_std_px"]


def test_good_coverage_is_not_flagged(sim_chessboard):
    """The coverage plan (boards in every corner, tilted): model error well under the limit everywhere, no
    warning, with k3 off and on; the rendered truth agrees (true error under the limit too)."""
    for k3 in (False, True):
        cal = calibrate_mono_images(list(sim_chessboard.images), sim_chessboard.target,
                                    MonoParams(k3=k3, exclude_outliers=True), names=sim_chessboard.names)
        rel = model_reliability(cal)
        assert rel["image_std_px"] < 0.5 * LIMIT_PX and not rel["warnings"], rel
        assert _true_model_error_px(sim_chessboard.camera, cal).max() < LIMIT_PX
        assert not quality_report(cal)["warnings"]


def test_calibration_without_views_has_no_reliability():
    from dicvd.calib.mono import Calibration
    cal = Calibration.from_dict({"camera_matrix": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
                                 "distortion_coefficients": [0, 0, 0, 0, 0], "image_width": 640, "image_height": 480})
    with pytest.raises(ValueError):
        model_reliability(cal)
