"""The simulated calibration cases of the acceptance tests and their error figures against the truth.

Shared by ``test_calib_sim_accuracy.py`` (one fixed seed per case) and the seed sweep
``python -m tests.calib.sweep_sim_accuracy`` (run by hand, not part of the suite).

Cases (all with the default 4 mm-lens distortion, k1, k2, p1, p2; the simulator renders no k3):

- ``chessboard``: 11 x 8 inner corners, 15 mm squares, 20 views of the coverage plan;
- ``circles``: 9 x 7 symmetric circle grid, 18 mm spacing, 20 views;
- ``stereo``: the same circle grid, 32 views of the rig plan (12 corner views per camera, i.e. 3
  per image corner, and 8 pairs seen by both cameras; with 2 per corner some seeds reached 0.12 px).
"""
from __future__ import annotations

import cv2
import numpy as np

from dicvd.calib import (MonoParams, StereoParams, TargetSpec, calibrate_mono_images, calibrate_stereo_images,
                         epipolar_errors)
from dicvd.calib.undistort import distortion_displacement
from dicvd.sim.targets import simulate_mono_views, simulate_stereo_views

CHESSBOARD = TargetSpec("chessboard", 11, 8, 15.0)
CIRCLES = TargetSpec("circles", 9, 7, 18.0)
N_MONO_VIEWS = 20
N_STEREO_VIEWS = 32
SEEDS = {"chessboard": 2, "circles": 1, "stereo": 5}  # the fixed seeds of the test suite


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


def field_errors(cam, cal, step_px: int = 8) -> tuple[float, float]:
    """(max over the whole image, max inside the hull of the detected points) of the distortion-field difference.

    The grid spans the full image, its last row/column on the last pixel, so the four extreme
    corners are included; each model's undistortion displacement is in its own K
    (:func:`dicvd.calib.undistort.distortion_displacement`).
    """
    grid, d_true = distortion_displacement(cam.K, cam.dist, cal.image_size_px, step_px=step_px)
    _, d_est = distortion_displacement(cal.K, cal.dist, cal.image_size_px, step_px=step_px)
    err = np.linalg.norm(d_true - d_est, axis=1)
    hull = cv2.convexHull(cal.image_points_px.reshape(-1, 2).astype(np.float32))
    inside = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in grid])
    return float(err.max()), float(err[inside].max())


def k_errors(cam, K) -> dict:
    """Relative focal-length errors and principal-point errors (as a fraction of the focal length)."""
    return {"fx": abs(K[0, 0] / cam.fx_px - 1), "fy": abs(K[1, 1] / cam.fy_px - 1),
            "cx": abs(K[0, 2] - cam.cx_px) / cam.fx_px, "cy": abs(K[1, 2] - cam.cy_px) / cam.fy_px}


def mono_figures(cam, cal) -> dict:
    whole, hull = field_errors(cam, cal)
    ke = k_errors(cam, cal.K)
    return {"K_err_pct": 100 * max(ke.values()), "field_whole_px": whole, "field_hull_px": hull,
            "rms_px": float(cal.rms_px), "n_views": cal.n_views}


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
