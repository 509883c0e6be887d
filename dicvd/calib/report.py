"""Calibration quality: reprojection errors, outlier views, coverage, epipolar error, plots.

Outlier rule (:func:`flag_outlier_views`): a view is flagged when its RMS error ``e`` is
**materially** larger than typical, i.e.

    (e > median + 3 * sigma_MAD  or  e > 2 * RMS)  and  e > median + 0.1 px

with ``sigma_MAD = 1.4826 * median(|e - median|)`` (the robust standard deviation). The first
test is the robust 3-sigma test, the second catches a single gross view that inflates
everything; the 0.1 px floor stops a very consistent set (all views within a few hundredths of
a pixel) from flagging harmless differences. On OpenCV's real left images this flags left02
(1.18 px with OpenCV's 11 px corner window) and left13 (0.38 px vs median 0.19 px).

Coverage (:func:`coverage`): the fraction of the image inside the convex hull of all detected
points, and the fraction of an ``8 x 6`` grid of image cells holding at least one point; the
distortion model is only constrained where there are points.

Example
-------
>>> rep = quality_report(cal)                    # doctest: +SKIP
>>> rep["rms_px"], rep["outlier_views"]          # doctest: +SKIP
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from dicvd.calib.undistort import undistort_points

if TYPE_CHECKING:  # pragma: no cover
    from dicvd.calib.mono import Calibration
    from dicvd.calib.stereo import StereoCalibration

__all__ = ["flag_outlier_views", "coverage", "epipolar_errors", "quality_report", "stereo_quality_report",
           "plot_view_errors", "plot_coverage"]

MAD_TO_SIGMA = 1.4826


def flag_outlier_views(per_view_rms_px, rms_px: float | None = None, *, k_mad: float = 3.0, k_rms: float = 2.0,
                       min_excess_px: float = 0.1) -> np.ndarray:
    """Boolean mask of outlier views (rule in the module docstring).

    Example
    -------
    >>> flag_outlier_views([0.2, 0.21, 0.19, 0.2, 1.2]).tolist()
    [False, False, False, False, True]
    """
    e = np.asarray(per_view_rms_px, float).ravel()
    if e.size == 0:
        return np.zeros(0, bool)
    if rms_px is None:
        rms_px = float(np.sqrt(np.mean(e ** 2)))
    med = float(np.median(e))
    sigma = MAD_TO_SIGMA * float(np.median(np.abs(e - med)))
    statistical = (e > med + k_mad * sigma) | (e > k_rms * rms_px)
    return statistical & (e > med + min_excess_px)


CORNER_NAMES = ("top-left", "top-right", "bottom-left", "bottom-right")


def coverage(image_points_px, image_size_px: tuple[int, int], grid: tuple[int, int] = (8, 6), *,
             corner_tol: float = 0.08, centre_px=None) -> dict:
    """How much of the image the target points cover, and whether they reach the image corners.

    Returns ``hull_fraction`` (convex hull of all points / image area), ``cells_fraction``
    (share of ``grid`` = (cols, rows) cells holding a point) and the occupancy ``cells``, plus
    the corner check: ``corner_gaps_px`` (per image corner, the distance to the nearest point),
    ``corner_radius_px`` (per corner, its distance from ``centre_px``, default the image centre)
    and ``reached_radius_px`` (per corner, the largest distance from the centre of a point in
    that corner's quadrant: beyond it the distortion polynomial is extrapolated),
    ``corners_covered`` (every gap within ``corner_tol`` x the image diagonal, 64 px for
    640 x 480; on the simulated 4 mm lens gaps up to ~55 px kept the whole-image distortion field
    within 0.1 px) and ``message`` (empty when covered, else which corners and what to do).
    """
    pts = np.asarray(image_points_px, np.float32).reshape(-1, 2)
    w, h = image_size_px
    corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0]) if centre_px is None else np.asarray(centre_px, float).ravel()[:2]
    tol = float(corner_tol) * float(np.hypot(w, h))
    corner_r = np.linalg.norm(corners - c, axis=1)
    if len(pts) < 3:
        names = ", ".join(CORNER_NAMES)
        return {"hull_fraction": 0.0, "cells_fraction": 0.0, "cells": np.zeros(grid[::-1], int).tolist(),
                "corner_gaps_px": {n: float("inf") for n in CORNER_NAMES},
                "corner_radius_px": {n: float(r) for n, r in zip(CORNER_NAMES, corner_r)},
                "reached_radius_px": {n: 0.0 for n in CORNER_NAMES}, "corner_tol_px": tol,
                "corners_covered": False,
                "message": f"image corners not covered ({names}): too few target points to calibrate"}
    hull = cv2.convexHull(pts)
    hull_frac = float(cv2.contourArea(hull)) / float(w * h)
    gx, gy = grid
    cx = np.clip((pts[:, 0] / w * gx).astype(int), 0, gx - 1)
    cy = np.clip((pts[:, 1] / h * gy).astype(int), 0, gy - 1)
    cells = np.zeros((gy, gx), int)
    np.add.at(cells, (cy, cx), 1)
    p = pts.astype(float)
    gaps = np.linalg.norm(corners[:, None, :] - p[None, :, :], axis=2).min(axis=1)
    rad = np.linalg.norm(p - c, axis=1)
    reached = []
    for k in range(4):
        sx, sy = np.sign(corners[k] - c)
        quad = ((p[:, 0] - c[0]) * sx >= 0) & ((p[:, 1] - c[1]) * sy >= 0)
        reached.append(float(rad[quad].max()) if quad.any() else 0.0)
    bad = [k for k in range(4) if gaps[k] > tol]
    msg = ""
    if bad:
        parts = [f"{CORNER_NAMES[k]} (nearest point {gaps[k]:.0f} px away; distortion extrapolated beyond "
                 f"r = {reached[k]:.0f} px, the corner is at r = {corner_r[k]:.0f} px)" for k in bad]
        msg = ("image corners not covered: " + "; ".join(parts)
               + f". Add views with the whole target tilted 30-45 deg and reaching within {tol:.0f} px of "
               "these corners (a smaller board, or the board further away, fits closer to a corner).")
    return {"hull_fraction": hull_frac, "cells_fraction": float((cells > 0).mean()), "cells": cells.tolist(),
            "corner_gaps_px": {n: float(g) for n, g in zip(CORNER_NAMES, gaps)},
            "corner_radius_px": {n: float(r) for n, r in zip(CORNER_NAMES, corner_r)},
            "reached_radius_px": {n: r for n, r in zip(CORNER_NAMES, reached)}, "corner_tol_px": tol,
            "corners_covered": not bad, "message": msg}


def epipolar_errors(stereo: "StereoCalibration", left_px=None, right_px=None) -> dict:
    """Epipolar consistency of matched left/right points (default: the calibration detections).

    ``epipolar_mean_px``: mean distance of an (undistorted) point to the epipolar line of its
    match, both directions averaged (OpenCV's stereo_calib.cpp check).
    ``rectified_row_mean_px`` / ``rectified_row_max_px``: |y_left - y_right| after undistortion +
    rectification (R1/P1, R2/P2): the quantity block matching relies on.
    """
    pl = np.asarray(stereo.left_points_px if left_px is None else left_px, float).reshape(-1, 2)
    pr = np.asarray(stereo.right_points_px if right_px is None else right_px, float).reshape(-1, 2)
    ul = undistort_points(pl, stereo.left.K, stereo.left.dist)
    ur = undistort_points(pr, stereo.right.K, stereo.right.dist)
    hl = np.column_stack([ul, np.ones(len(ul))])
    hr = np.column_stack([ur, np.ones(len(ur))])
    F = np.asarray(stereo.F, float)
    lines_r = hl @ F.T      # epipolar lines in the right image: F x_l
    lines_l = hr @ F        # in the left image: F^T x_r
    d_r = np.abs(np.sum(lines_r * hr, axis=1)) / np.hypot(lines_r[:, 0], lines_r[:, 1])
    d_l = np.abs(np.sum(lines_l * hl, axis=1)) / np.hypot(lines_l[:, 0], lines_l[:, 1])
    rl = undistort_points(pl, stereo.left.K, stereo.left.dist, R=stereo.R1, P=stereo.P1)
    rr = undistort_points(pr, stereo.right.K, stereo.right.dist, R=stereo.R2, P=stereo.P2)
    dy = np.abs(rl[:, 1] - rr[:, 1])
    return {"epipolar_mean_px": float(np.mean(0.5 * (d_l + d_r))), "epipolar_max_px": float(np.max(np.maximum(d_l, d_r))),
            "rectified_row_mean_px": float(dy.mean()), "rectified_row_max_px": float(dy.max()), "n_points": int(len(pl))}


def quality_report(cal: "Calibration", *, camera: str = "camera") -> dict:
    """Plain dict of the quality figures of a mono calibration (JSON/YAML-ready).

    ``reliability`` is :func:`dicvd.calib.uncertainty.model_reliability` (the model's 1-sigma
    pixel error over the image from the parameters' covariance; None with ``reliability_note``
    when the calibration carries no views), ``warnings`` the messages a user must see: outlier
    views, uncovered image corners, and parameters so poorly determined that the model is
    unreliable outside the covered area (which parameter, how much, what to do).

    Example
    -------
    >>> quality_report(cal)["coverage"]["hull_fraction"]   # doctest: +SKIP
    """
    from dicvd.calib.uncertainty import model_reliability
    pve = np.asarray(cal.per_view_rms_px, float)
    bad = flag_outlier_views(pve, cal.rms_px)
    cov = coverage(cal.image_points_px, cal.image_size_px, centre_px=np.asarray(cal.K)[:2, 2])
    try:
        rel, note = model_reliability(cal, camera=camera), ""
    except ValueError as e:
        rel, note = None, str(e)
    outliers = [n for n, b in zip(cal.view_names, bad) if b]
    warnings = []
    if outliers:
        warnings.append(f"{camera}: outlier views {outliers} (per-view RMS well above the median "
                        f"{float(np.median(pve)):.3f} px); check them or set calibrate.exclude_outliers: true")
    if cov["message"]:
        # The covariance says how far parameter noise moves the model there, not whether the
        # distortion polynomial holds beyond the points at all (a lens it does not fit): say both.
        extra = (f" Parameter noise alone puts the model's error there at {rel['image_std_px']:.2f} px (1 sigma); "
                 "whether the distortion model holds beyond the points is not known." if rel is not None else "")
        warnings.append(f"{camera}: {cov['message']}{extra}")
    if rel is not None:
        warnings += rel["warnings"]
    return {
        "reliability": rel, "reliability_note": note, "warnings": warnings,
        "n_views": cal.n_views,
        "rms_px": float(cal.rms_px),
        "per_view_rms_px": {n: float(e) for n, e in zip(cal.view_names, pve)},
        "median_view_rms_px": float(np.median(pve)) if pve.size else float("nan"),
        "outlier_views": [n for n, b in zip(cal.view_names, bad) if b],
        "excluded_views": list(cal.excluded_views),
        "skipped_views": list(cal.skipped_views),
        "coverage": cov,
        "K": np.asarray(cal.K, float).tolist(),
        "dist": np.asarray(cal.dist, float).ravel().tolist(),
        "std_intrinsics": dict(cal.std_intrinsics),
        "detection_methods": {m: list(cal.methods).count(m) for m in sorted(set(cal.methods))},
    }


def stereo_quality_report(stereo: "StereoCalibration") -> dict:
    """Left and right mono reports, stereo RMS, per-pair errors, outlier pairs, baseline, epipolar errors."""
    pve = np.asarray(stereo.per_view_rms_px, float).reshape(-1, 2)
    pair_err = np.sqrt(np.mean(pve ** 2, axis=1)) if len(pve) else np.zeros(0)
    bad = flag_outlier_views(pair_err, stereo.rms_px)
    rvec, _ = cv2.Rodrigues(np.asarray(stereo.R, float))
    return {
        "rms_px": float(stereo.rms_px),
        "baseline_mm": stereo.baseline_mm,
        "T_mm": np.ravel(stereo.T).tolist(),
        "rotation_deg": float(np.degrees(np.linalg.norm(rvec))),
        "n_pairs": len(stereo.view_names),
        "per_pair_rms_px": {n: [float(a), float(b)] for n, (a, b) in zip(stereo.view_names, pve)},
        "outlier_pairs": [n for n, b in zip(stereo.view_names, bad) if b],
        "skipped_pairs": list(stereo.skipped_views),
        "epipolar": epipolar_errors(stereo) if len(stereo.left_points_px) else {},
        "left": (left := quality_report(stereo.left, camera="left")),
        "right": (right := quality_report(stereo.right, camera="right")),
        "warnings": left["warnings"] + right["warnings"],
    }


def _plt():
    import matplotlib
    matplotlib.use("Agg")  # headless: never open a window from a pipeline stage
    import matplotlib.pyplot as plt
    return plt


def plot_view_errors(cal: "Calibration", path: str | Path, *, title: str | None = None) -> Path:
    """Bar chart of per-view RMS error with the overall RMS and outlier views in red; saved as PNG."""
    plt = _plt()
    pve = np.asarray(cal.per_view_rms_px, float)
    bad = flag_outlier_views(pve, cal.rms_px)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(pve) + 2), 3.5))
    ax.bar(range(len(pve)), pve, color=np.where(bad, "tab:red", "tab:blue"))
    ax.axhline(cal.rms_px, color="k", ls="--", lw=1, label=f"RMS {cal.rms_px:.3f} px")
    ax.set_xticks(range(len(pve)))
    ax.set_xticklabels(cal.view_names, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("reprojection RMS [px]")
    ax.set_title(title or f"per-view reprojection error ({int(bad.sum())} outlier views in red)")
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_coverage(cal: "Calibration", path: str | Path, *, grid: tuple[int, int] = (8, 6),
                  title: str | None = None) -> Path:
    """All detected points over the image frame, the convex hull and the empty grid cells; saved as PNG."""
    plt = _plt()
    w, h = cal.image_size_px
    pts = np.asarray(cal.image_points_px, float)
    cov = coverage(pts, cal.image_size_px, grid)
    fig, ax = plt.subplots(figsize=(6.4, 4.8 * 6.4 / 6.4))
    cells = np.asarray(cov["cells"])
    gx, gy = grid
    for j in range(gy):
        for i in range(gx):
            if cells.size and cells[j, i] == 0:
                ax.add_patch(plt.Rectangle((i * w / gx, j * h / gy), w / gx, h / gy, color="tab:red", alpha=0.15))
    for k, p in enumerate(pts):
        ax.plot(p[:, 0], p[:, 1], ".", ms=3)
    if pts.size:
        hull = cv2.convexHull(pts.reshape(-1, 2).astype(np.float32)).reshape(-1, 2)
        hull = np.vstack([hull, hull[:1]])
        ax.plot(hull[:, 0], hull[:, 1], "k-", lw=1)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_aspect("equal")
    ax.set_title(title or f"target coverage: hull {cov['hull_fraction']:.0%}, cells {cov['cells_fraction']:.0%}")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
