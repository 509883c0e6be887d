"""The simulated calibration cases of the acceptance tests and their error figures against the truth.

Shared by ``test_calib_sim_accuracy.py`` (one fixed seed per case) and the seed sweep
``python -m tests.calib.sweep_sim_accuracy`` (run by hand, not part of the suite).

Cases (all with the default 4 mm-lens distortion, k1, k2, p1, p2; the simulator renders no k3):

- ``chessboard``: 11 x 8 inner corners, 15 mm squares, 20 views of the coverage plan;
- ``circles``: 9 x 7 symmetric circle grid, 18 mm spacing, 20 views;
- ``stereo``: the same circle grid, 32 views of the rig plan (12 corner views per camera, i.e. 3
  per image corner, and 8 pairs seen by both cameras; with 2 per corner some seeds reached 0.12 px).

The coverage plan retakes lost views (``dicvd.sim.targets.retake_coverage_views``), so every
planned goal is met; for the rig, a corner view's frame in the other camera is discarded when the
board is cut by that camera's border (so the rig's pairs are its 8 edge/centre views).
"""
from __future__ import annotations

import cv2
import numpy as np

from dicvd.calib import (MonoParams, StereoParams, TargetSpec, calibrate_mono_images, calibrate_stereo_images,
                         epipolar_errors)
from dicvd.calib.undistort import distortion_displacement, undistort_points
from dicvd.sim.targets import simulate_mono_views, simulate_stereo_views

CHESSBOARD = TargetSpec("chessboard", 11, 8, 15.0)
CIRCLES = TargetSpec("circles", 9, 7, 18.0)
N_MONO_VIEWS = 20
N_STEREO_VIEWS = 32
# The fixed seeds of the test suite: each case's worst seed of the 0-7 sweep (field 0.050, 0.043, 0.063 px).
SEEDS = {"chessboard": 3, "circles": 1, "stereo": 2}


def chessboard_views(seed: int = SEEDS["chessboard"]):
    return simulate_mono_views(CHESSBOARD, n_views=N_MONO_VIEWS, seed=seed, blur_sigma_px=1.0, plan="coverage")


def circles_views(seed: int = SEEDS["circles"]):
    return simulate_mono_views(CIRCLES, n_views=N_MONO_VIEWS, seed=seed, blur_sigma_px=1.0, plan="coverage")


def stereo_views(seed: int = SEEDS["stereo"]):
    return simulate_stereo_views(CIRCLES, n_views=N_STEREO_VIEWS, seed=seed, blur_sigma_px=1.0, plan="coverage",
                                 corner_share=0.75)


def calibrate_mono_views(v):
    return calibrate_mono_images(list(v.images), v.target, MonoParams(exclude_outliers=True), names=v.names)


def calibrate_stereo_views(sv):
    return calibrate_stereo_images(list(sv.left.images), list(sv.right.images), sv.left.target,
                                   StereoParams(mono=MonoParams(exclude_outliers=True)))


def _grid(size, step_px):
    grid, _ = distortion_displacement(np.eye(3), np.zeros(5), size, step_px=step_px)
    return grid


def _in_hull(cal, grid):
    hull = cv2.convexHull(cal.image_points_px.reshape(-1, 2).astype(np.float32))
    return np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in grid])


def ray_errors(cam, cal, step_px: int = 8) -> tuple[float, float]:
    """(max over the whole image, max inside the hull of the detected points) of the full-model ray error, px.

    The measure of the acceptance test: for a grid over the full image (its last row/column on
    the last pixel, so the four extreme corners are included) every pixel is undistorted to
    normalised coordinates (the ray x/z, y/z) once with the calibrated (K, dist) and once with
    the true ones, and the difference is expressed in pixels (x f_true). This is what a user of
    the calibration gets wrong at that pixel: K and distortion together, nothing traded between
    them is hidden or counted twice.
    """
    grid = _grid(cal.image_size_px, step_px)
    xt = undistort_points(grid, cam.K, cam.dist, P=np.eye(3))
    xe = undistort_points(grid, cal.K, cal.dist, P=np.eye(3))
    err = np.linalg.norm((xe - xt) * np.array([cam.fx_px, cam.fy_px]), axis=1)
    return float(err.max()), float(err[_in_hull(cal, grid)].max())


def field_errors(cam, cal, step_px: int = 8) -> tuple[float, float]:
    """The same maxima for the distortion displacement fields, each in its own K: the issue's criterion.

    :func:`dicvd.calib.undistort.distortion_displacement` of each model in its own camera's
    ideal pixels (what the tests check at 0.1 px, see the test module's docstring). The fields
    are centred on different principal points, so a principal-point error alone (0.2 px) shifts
    the corner displacements by ~0.1 px even when both models map every pixel to the same ray
    (cross-talk that makes it stricter), while an error in the focal length is not seen at all.
    """
    grid, d_true = distortion_displacement(cam.K, cam.dist, cal.image_size_px, step_px=step_px)
    _, d_est = distortion_displacement(cal.K, cal.dist, cal.image_size_px, step_px=step_px)
    err = np.linalg.norm(d_true - d_est, axis=1)
    return float(err.max()), float(err[_in_hull(cal, grid)].max())


def k_errors(cam, K) -> dict:
    """Relative focal-length errors and principal-point errors (as a fraction of the focal length)."""
    return {"fx": abs(K[0, 0] / cam.fx_px - 1), "fy": abs(K[1, 1] / cam.fy_px - 1),
            "cx": abs(K[0, 2] - cam.cx_px) / cam.fx_px, "cy": abs(K[1, 2] - cam.cy_px) / cam.fy_px}


def mono_figures(cam, cal) -> dict:
    whole, hull = ray_errors(cam, cal)
    f_whole, f_hull = field_errors(cam, cal)
    ke = k_errors(cam, cal.K)
    return {"K_err_pct": 100 * max(ke.values()), "model_whole_px": whole, "model_hull_px": hull,
            "field_whole_px": f_whole, "field_hull_px": f_hull, "rms_px": float(cal.rms_px),
            "n_views": cal.n_views, "n_lost": len(cal.skipped_views) + len(cal.excluded_views)}


def stereo_figures(sv, st) -> dict:
    out = {}
    for side, cam, cal in (("left", sv.rig.left, st.left), ("right", sv.rig.right, st.right)):
        out.update({f"{side}_{k}": v for k, v in mono_figures(cam, cal).items()})
    out["baseline_err_pct"] = 100 * abs(st.baseline_mm / sv.rig.baseline_mm - 1)
    dR, _ = cv2.Rodrigues(st.R @ sv.rig.R.T)
    out["rotation_err_deg"] = float(np.degrees(np.linalg.norm(dR)))
    ep = epipolar_errors(st)
    out["row_mean_px"] = ep["rectified_row_mean_px"]
    out["epipolar_mean_px"] = ep["epipolar_mean_px"]
    out["n_pairs"] = len(st.view_names)
    return out
