"""Acceptance on rendered targets with known truth (lens distortion included), the issue's tolerances.

K within 0.5 %; the distortion model within 0.1 px over the whole image (a grid over the full
frame, the four extreme corners included); baseline within 0.5 %; rectified row error < 0.1 px.
The views follow the coverage plan of :func:`dicvd.sim.targets.coverage_target_poses` (boards in
every image corner, tilted 30-45 deg, several distances), shot like a test engineer does: a view
the detector misses or the calibration would exclude as an outlier is retaken with a new pose
for the same goal, and a corner view is retaken while its image corner is more than 50 px from
the nearest kept point, per camera (:func:`dicvd.sim.targets.retake_coverage_views`).
``tests/calib/sweep_sim_accuracy.py`` runs the same cases over seeds 0-7 (not part of the suite).

Which measure. What a user needs is that the calibrated model maps every pixel to the right
ray, so the physical measure is the **full model** (:func:`simcases.ray_errors`): undistort a
grid over the whole image to normalised coordinates with (K_est, dist_est) and with
(K_true, dist_true), difference x f_true, in px. It is reported by the sweep and printed here,
but it is *not* how the issue's "distortion model within 0.1 px" reads: the full model is
dominated by K, which the issue bounds separately at 0.5 %. With 20 views at 1.5 grey levels of
noise OpenCV's own standard deviations were ~0.13 px on (cx, cy) and ~0.09 px on f (before the
point refinement below; ~0.06 and ~0.05 px with it), and a principal point 0.2 px off moves every
ray by 0.2 px, so the full model landed at 0.1-0.4 px (chessboard seed 4: 0.38 px with K off by
0.036 %, inside the hull as much as in the corners; 0.05-0.17 px now);
reading the issue that way would put a ~0.02 % tolerance on K, 25x tighter than its own. The
issue's distortion criterion is therefore checked on the distortion model itself, the
undistortion displacement field of each model in its own camera's pixels
(:func:`simcases.field_errors`), at exactly 0.1 px. That field carries a known cross-talk from
the principal point (0.2 px off moves corner displacements by ~0.1 px), which makes it stricter,
not looser.

What limited it was the localisation of the points, not the plan or the measure's definition.
The field error at the corners was mostly that principal-point cross-talk: chessboard seed 4 had
(cx, cy) 0.20/0.03 px off and a field of 0.117 px, 0.043 px with the true principal point put in;
so the cure is a better principal point, i.e. better points. Calibrating iid-noisy true points at the detector's per-view noise gave
fields of 0.04-0.19 px (mean 0.11): noise, not bias, for the chessboard. Its corners were
0.030-0.036 px RMS off the rendered truth (at 1.5 grey levels of noise on a 180-level contrast
and a 1 px PSF, a decent machine-vision camera), because cornerSubPix's window is one square for
the whole view, capped at 40 % of the *smallest* spacing: 2-8 px on the far, tilted and
corner-compressed boards (5-25 px squares); SB's own corners were 0.18 px RMS off. Circle centres
were 0.049 px RMS off, nearly all of it smooth per view (0.012 px left after a quadratic per
view): the known perspective/distortion bias of blob centroids.

Fix: fronto-parallel refinement of the points (Datta, Kim & Kanade 2009;
:func:`dicvd.calib.targets.refine_points_fronto_parallel`, ``MonoParams.refine_passes=2``, the
default): with the first calibration each view is resampled on the target plane, points are
located there (cornerSubPix with a window of 0.6 square; circles: disc centroid, a circle being a
circle there) and projected back with the same model. Corner error 0.030-0.036 -> 0.014-0.016 px
RMS, circle centres 0.049 -> 0.010 px, OpenCV's std of (cx, cy) 0.13 -> ~0.06 px. On OpenCV's real
stereo set it keeps the mono RMS (0.181 -> 0.182 px) and lowers the epipolar error a little
(0.123 -> 0.120 px). The view plan, rendering, 20 views and the measure are unchanged.

SWEEP, seeds 0-7, worst over the 8 seeds, the same measures as before (``field`` the issue's
criterion at 0.1 px; ``full model`` reported only):

==========  ======  ================  ==========  ==========  ===========  ==========
case        K err   field, whole img  full model  (in hull)   baseline     row error
==========  ======  ================  ==========  ==========  ===========  ==========
before (no refinement, commit 72d7d07):
chessboard  0.036%  0.117 px (3 > .1) 0.38 px     0.38 px     -            -
circles     0.022%  0.092 px (0 > .1) 0.27 px     0.27 px     -            -
stereo      0.022%  0.120 px (1 > .1) 0.31 px     0.29 px     0.013 %      0.012 px
after (2 refinement passes):
chessboard  0.012%  0.050 px (0 > .1) 0.13 px     0.13 px     -            -
circles     0.011%  0.043 px (0 > .1) 0.12 px     0.10 px     -            -
stereo      0.015%  0.063 px (0 > .1) 0.17 px     0.14 px     0.009 %      0.007 px
==========  ======  ================  ==========  ==========  ===========  ==========

Every seed of every case passes, with a margin of 1.6x at the worst one; the fixed seeds here
(``simcases.SEEDS``) are each case's worst seed of the sweep. All corners of every camera reached
on every seed (gaps < 50 px); one circle view lost on circles seed 3 (not detected in 8 retakes),
none on the others.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from dicvd.calib import (MonoParams, calibrate_mono_images, coverage, detect_targets, epipolar_errors,
                         rectification_maps, remap_stack)
from tests.calib import simcases
from tests.calib.simcases import field_errors, ray_errors


def check_K(cam, K, rel=0.005):
    assert abs(K[0, 0] / cam.fx_px - 1) < rel
    assert abs(K[1, 1] / cam.fy_px - 1) < rel
    # 0.5 % of the focal length as a principal-point tolerance too (~2.7 px); measured ~0.1 px.
    assert abs(K[0, 2] - cam.cx_px) < rel * cam.fx_px and abs(K[1, 2] - cam.cy_px) < rel * cam.fy_px


def check_views_kept(cal):
    """The retaking plan lost no view and reached every image corner (within 50 px)."""
    assert cal.skipped_views == () and cal.excluded_views == ()
    cov = coverage(cal.image_points_px, cal.image_size_px)
    assert max(cov["corner_gaps_px"].values()) < 50.0, cov["corner_gaps_px"]


def report_full_model(cam, cal, label):
    whole, hull = ray_errors(cam, cal)
    print(f"{label}: full model (K + distortion) ray error {whole:.3f} px whole image, {hull:.3f} px in the hull")


def test_mono_chessboard_with_distortion(sim_chessboard):
    v = sim_chessboard
    cal = simcases.calibrate_mono_views(v)
    check_K(v.camera, cal.K)
    assert cal.rms_px < 0.1
    whole, hull = field_errors(v.camera, cal)
    assert whole < 0.1
    check_views_kept(cal)
    report_full_model(v.camera, cal, "chessboard")
    cov = coverage(cal.image_points_px, cal.image_size_px)
    assert cov["hull_fraction"] > 0.8 and cov["corners_covered"], cov["message"]


def test_mono_circles_with_distortion(sim_circles):
    v = sim_circles
    cal = simcases.calibrate_mono_views(v)
    check_K(v.camera, cal.K, rel=0.001)
    assert cal.rms_px < 0.05
    whole, hull = field_errors(v.camera, cal)
    assert whole < 0.1
    check_views_kept(cal)
    report_full_model(v.camera, cal, "circles")


def test_coverage_says_when_corners_are_not_covered(sim_circles):
    """A set without the corner views: the report names the corners and the extrapolated radius."""
    v = sim_circles
    dets = detect_targets(list(v.images), v.target)
    pts = np.concatenate([d.corners_px for d in dets if d.found])
    full = coverage(pts, (640, 480))
    assert full["corners_covered"] and full["message"] == ""
    # Drop every point within 120 px of the top-left corner.
    far = pts[np.hypot(pts[:, 0], pts[:, 1]) > 120]
    cov = coverage(far, (640, 480))
    assert not cov["corners_covered"]
    assert cov["message"].startswith("image corners not covered: top-left")
    assert "distortion extrapolated beyond r = " in cov["message"] and "top-right" not in cov["message"]
    assert cov["corner_gaps_px"]["top-left"] > 120 > full["corner_gaps_px"]["top-left"]


def test_detected_points_match_truth(sim_circles):
    v = sim_circles
    dets = detect_targets(list(v.images), v.target)
    errs = [np.linalg.norm(d.corners_px - p, axis=1) for d, p in zip(dets, v.points_px) if d.found]
    assert len(errs) >= 15
    # ~0.05 px: mostly the known bias of circle targets (a blob's centroid is not the projection
    # of the circle's centre under perspective and distortion), common to all views, so the
    # calibration RMS stays ~0.02 px.
    assert np.median(np.concatenate(errs)) < 0.1


def _point_errors(v, cal):
    """Per-point distance (px) of the calibration's points to the rendered truth (either numbering)."""
    errs = []
    for name, pts in zip(cal.view_names, cal.image_points_px):
        truth = v.points_px[int(name[3:])]
        if np.abs(pts - truth).mean() > np.abs(pts[::-1] - truth).mean():
            pts = pts[::-1]  # a 180-deg symmetric grid numbered from the other end
        errs.append(np.linalg.norm(pts - truth, axis=1))
    return np.concatenate(errs)


@pytest.mark.parametrize("case", ["chessboard", "circles"])
def test_refined_points_beat_the_detector(case, sim_chessboard, sim_circles):
    """The fronto-parallel refinement (default) against the detector's own points, both vs the truth.

    Measured: chessboard 0.030 -> 0.015 px RMS, circles 0.049 -> 0.010 px (the centroid bias gone).
    """
    v = sim_chessboard if case == "chessboard" else sim_circles
    refined = _point_errors(v, simcases.calibrate_mono_views(v))
    plain = _point_errors(v, calibrate_mono_images(list(v.images), v.target,
                                                   MonoParams(exclude_outliers=True, refine_passes=0), names=v.names))
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))  # noqa: E731
    assert rms(refined) < 0.02 and rms(refined) < 0.6 * rms(plain), (rms(refined), rms(plain))


@pytest.fixture(scope="module")
def stereo_cal(sim_stereo):
    return simcases.calibrate_stereo_views(sim_stereo)


def test_stereo_with_distortion(sim_stereo, stereo_cal):
    sv, st = sim_stereo, stereo_cal
    assert st.baseline_mm == pytest.approx(sv.rig.baseline_mm, rel=0.005)
    dR, _ = cv2.Rodrigues(st.R @ sv.rig.R.T)
    assert np.degrees(np.linalg.norm(dR)) < 0.05
    t_dir = np.ravel(st.T) / st.baseline_mm
    assert np.degrees(np.arccos(np.clip(t_dir @ sv.rig.t_mm / sv.rig.baseline_mm, -1, 1))) < 0.1
    for cam, cal in ((sv.rig.left, st.left), (sv.rig.right, st.right)):
        check_K(cam, cal.K)
        assert field_errors(cam, cal)[1] < 0.1  # inside the area the points reached
        # The retaking plan reached every image corner of each camera.
        gaps = coverage(cal.image_points_px, cal.image_size_px)["corner_gaps_px"]
        assert max(gaps.values()) < 50.0, gaps
    # Skipped (a camera missed the grid) and excluded pairs are listed, not fatal.
    assert len(st.view_names) + len(st.skipped_views) + len(st.excluded_views) == len(sv.left.images)


def test_stereo_distortion_over_whole_image(sim_stereo, stereo_cal):
    """Was xfail (the rig plan left the outer image corners 160-180 px from any point); the retaking
    plan reached the corners, the point refinement made it hold on every seed (worst 0.063 px, SWEEP)."""
    sv, st = sim_stereo, stereo_cal
    for side, cam, cal in (("left", sv.rig.left, st.left), ("right", sv.rig.right, st.right)):
        assert field_errors(cam, cal)[0] < 0.1
        report_full_model(cam, cal, f"stereo {side}")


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
