"""How well a calibration is determined: parameter covariance and the model's pixel error across the image.

OpenCV's ``calibrateCameraExtended`` reports the standard deviation of each intrinsic
(``stdDeviationsIntrinsics``, the diagonal of ``sigma^2 (J^T J)^-1``) but not their covariance,
and the distortion coefficients are strongly correlated (k1, k2, k3 trade against each other
over the radii the target covered), so the diagonal alone says nothing about the error of the
*model* at a given pixel: each k alone moved by its sigma would predict tens of pixels at a
640 x 480 corner where the fitted combination is good to a fraction of a pixel, and vice versa.
:func:`intrinsic_covariance` therefore rebuilds the same least-squares problem from
``cv2.projectPoints``' Jacobians (the same residuals, the same free parameters as the
calibration's flags, the same ``sigma^2 = sum r^2 / (2 N - n_params)`` as OpenCV), whose
diagonal reproduces OpenCV's ``stdDeviationsIntrinsics``, and :func:`pixel_std_px` propagates
the full covariance to the pixel a fixed ray lands on, 1 sigma, at any image point.

:func:`model_reliability` evaluates that over a grid covering the whole image (its last row and
column on the last pixel, so the four extreme corners are included), compares inside and
outside the area the target points covered (their convex hull), and flags a calibration whose
model error outside the covered area exceeds ``limit_px``, naming the parameter that causes
it (the one whose uncertainty, removed, lowers the worst point the most) and what to do.

Example
-------
>>> rel = model_reliability(cal)                # doctest: +SKIP
>>> rel["image_std_px"], rel["warnings"]        # doctest: +SKIP
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from dicvd.calib.targets import object_points

if TYPE_CHECKING:  # pragma: no cover
    from dicvd.calib.mono import Calibration

__all__ = ["intrinsic_covariance", "pixel_std_px", "model_reliability", "INTRINSIC_NAMES"]

INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
#: the pixel error (1 sigma) of the model beyond which a calibration is flagged, px: 5x the 0.1 px the
#: simulated calibrations reach over the whole image, and what moves a tracked feature by a visible amount
LIMIT_PX = 0.5

_ADVICE = {
    "k3": "calibrate without k3 (calibrate.k3: false; a 4-6 mm lens rarely needs it) or add views with the "
          "target reaching the image corners",
    "p1": "fix the tangential terms (calibrate.zero_tangent: true) or add tilted views reaching the image edges",
    "p2": "fix the tangential terms (calibrate.zero_tangent: true) or add tilted views reaching the image edges",
    "fx": "add views with the target tilted 30-45 deg (tilt makes the focal length observable)",
    "fy": "add views with the target tilted 30-45 deg (tilt makes the focal length observable)",
    "cx": "add views with the target tilted 30-45 deg in several directions",
    "cy": "add views with the target tilted 30-45 deg in several directions",
}
_DEFAULT_ADVICE = "add views with the target reaching the image corners and edges"


def _free_parameters(flags: int) -> list[str]:
    """Intrinsics the calibration estimated (``f`` for fx = a fy with CALIB_FIX_ASPECT_RATIO)."""
    names = ["f"] if flags & cv2.CALIB_FIX_ASPECT_RATIO else ["fx", "fy"]
    if not flags & cv2.CALIB_FIX_PRINCIPAL_POINT:
        names += ["cx", "cy"]
    names += ["k1", "k2"]
    if not flags & cv2.CALIB_ZERO_TANGENT_DIST:
        names += ["p1", "p2"]
    if not flags & cv2.CALIB_FIX_K3:
        names += ["k3"]
    return names


def _intrinsic_jacobian(jac: np.ndarray, free: list[str], aspect: float) -> np.ndarray:
    """Columns of ``cv2.projectPoints``' Jacobian (fx, fy, cx, cy, k1, k2, p1, p2, k3 at 6..14) for ``free``."""
    col = {n: 6 + i for i, n in enumerate(INTRINSIC_NAMES)}
    cols = []
    for n in free:
        if n == "f":   # fx free, fy = fx / aspect (aspect = fx / fy of the result)
            cols.append(jac[:, col["fx"]] + jac[:, col["fy"]] / aspect)
        else:
            cols.append(jac[:, col[n]])
    return np.column_stack(cols)


def _expand(free: list[str], aspect: float) -> np.ndarray:
    """Matrix A with theta_all (the 9 INTRINSIC_NAMES) = A theta_free (+ constants)."""
    A = np.zeros((len(INTRINSIC_NAMES), len(free)))
    for j, n in enumerate(free):
        if n == "f":
            A[0, j], A[1, j] = 1.0, 1.0 / aspect
        else:
            A[INTRINSIC_NAMES.index(n), j] = 1.0
    return A


def intrinsic_covariance(cal: "Calibration") -> dict:
    """Covariance of the 9 intrinsics (fx, fy, cx, cy, k1, k2, p1, p2, k3) of a mono calibration.

    Returns ``{"names", "cov" (9 x 9, zero rows for fixed parameters), "std" (name -> sigma),
    "sigma_px" (residual scale), "n_points", "n_params"}``. Needs the calibration's views (poses
    and image points); raises ValueError for a calibration loaded without them.
    """
    n_views = len(cal.view_names)
    pts = np.asarray(cal.image_points_px, float)
    if n_views == 0 or pts.size == 0 or len(cal.rvecs) != n_views:
        raise ValueError("intrinsic_covariance: the calibration carries no views (poses and image points)")
    free = _free_parameters(int(cal.flags))
    K, dist = np.asarray(cal.K, float), np.asarray(cal.dist, float).ravel()[:5]
    aspect = K[0, 0] / K[1, 1]
    obj = object_points(cal.target).reshape(-1, 1, 3).astype(np.float64)
    n_in, n_pts = len(free), obj.shape[0]
    n_par = n_in + 6 * n_views
    JtJ = np.zeros((n_par, n_par))
    sse = 0.0
    for v in range(n_views):
        proj, jac = cv2.projectPoints(obj, np.asarray(cal.rvecs[v], float), np.asarray(cal.tvecs[v], float), K, dist)
        r = (pts[v].reshape(-1, 2) - proj.reshape(-1, 2)).ravel()
        sse += float(r @ r)
        Ji = _intrinsic_jacobian(jac, free, aspect)
        Je = jac[:, :6]
        s = slice(n_in + 6 * v, n_in + 6 * v + 6)
        JtJ[:n_in, :n_in] += Ji.T @ Ji
        JtJ[:n_in, s] += Ji.T @ Je
        JtJ[s, :n_in] += Je.T @ Ji
        JtJ[s, s] += Je.T @ Je
    dof = 2 * n_pts * n_views - n_par
    sigma2 = sse / dof if dof > 0 else float("nan")
    # Scale columns before inverting: focal lengths (~500 px) and k3 (~1e-1) differ by orders of magnitude.
    d = np.sqrt(np.clip(np.diag(JtJ), 1e-300, None))
    inv = np.linalg.pinv(JtJ / np.outer(d, d), rcond=1e-15) / np.outer(d, d)
    A = _expand(free, aspect)
    cov = A @ (sigma2 * inv[:n_in, :n_in]) @ A.T
    std = {n: float(np.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(INTRINSIC_NAMES)
           if any(A[i])}
    return {"names": INTRINSIC_NAMES, "cov": cov, "std": std, "sigma_px": float(np.sqrt(sigma2)),
            "n_points": int(n_pts * n_views), "n_params": int(n_par)}


def _pixel_jacobian(grid_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """d(pixel)/d(intrinsics) at the fixed ray each grid pixel sees: (n, 2, 9)."""
    from dicvd.calib.undistort import undistort_points
    rays = undistort_points(grid_px, K, dist, P=np.eye(3))
    xyz = np.column_stack([rays, np.ones(len(rays))]).reshape(-1, 1, 3)
    _, jac = cv2.projectPoints(xyz, np.zeros(3), np.zeros(3), K, dist)
    return jac[:, 6:15].reshape(-1, 2, 9)


def pixel_std_px(grid_px, K, dist, cov: np.ndarray) -> np.ndarray:
    """1-sigma error (RMS of the 2-D error) of where each pixel's ray lands, from the intrinsics' covariance."""
    J = _pixel_jacobian(np.asarray(grid_px, float).reshape(-1, 2), np.asarray(K, float),
                        np.asarray(dist, float).ravel()[:5])
    C = np.einsum("nij,jk,nlk->nil", J, cov, J)
    return np.sqrt(np.clip(C[:, 0, 0] + C[:, 1, 1], 0.0, None))


def _grid(size, step_px: int) -> np.ndarray:
    w, h = size
    xs = np.unique(np.r_[np.arange(0, w, step_px), w - 1]).astype(float)
    ys = np.unique(np.r_[np.arange(0, h, step_px), h - 1]).astype(float)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


def _where(p, size) -> str:
    w, h = size
    fx, fy = p[0] / (w - 1), p[1] / (h - 1)
    v = "top" if fy < 1 / 3 else ("bottom" if fy > 2 / 3 else "")
    u = "left" if fx < 1 / 3 else ("right" if fx > 2 / 3 else "")
    if v and u:
        return f"{v}-{u} corner"
    return f"{v or u} edge" if (v or u) else "centre"


def _conditional_worst(cov, J, i) -> float:
    """Worst pixel error with parameter i known exactly (its uncertainty and what it drags along removed)."""
    if cov[i, i] <= 0:
        return float("nan")
    c = cov - np.outer(cov[:, i], cov[i, :]) / cov[i, i]
    C = np.einsum("nij,jk,nlk->nil", J, c, J)
    return float(np.sqrt(np.clip(C[:, 0, 0] + C[:, 1, 1], 0.0, None)).max())


def model_reliability(cal: "Calibration", *, limit_px: float = LIMIT_PX, step_px: int = 8,
                      camera: str = "camera") -> dict:
    """The model's 1-sigma pixel error over the whole image, inside and outside the covered area, and warnings.

    Returns ``image_std_px`` (worst over the image) with ``worst_at_px``/``worst_where``,
    ``covered_std_px`` (worst inside the convex hull of the target points), ``std_intrinsics``
    (from the covariance: matches OpenCV's), ``significance`` (|value| / sigma of each
    distortion coefficient), ``reducing`` (per parameter: the worst error with that parameter
    known exactly), ``cause`` (the parameter whose removal lowers it most), and ``warnings``: one
    message when the worst error is over ``limit_px`` outside the covered area, naming the
    parameter, its value and sigma, where and how large the error is, and what to do.
    """
    size = tuple(int(v) for v in cal.image_size_px)
    cv = intrinsic_covariance(cal)
    cov = cv["cov"]
    K, dist = np.asarray(cal.K, float), np.asarray(cal.dist, float).ravel()[:5]
    grid = _grid(size, step_px)
    J = _pixel_jacobian(grid, K, dist)
    C = np.einsum("nij,jk,nlk->nil", J, cov, J)
    std = np.sqrt(np.clip(C[:, 0, 0] + C[:, 1, 1], 0.0, None))
    hull = cv2.convexHull(np.asarray(cal.image_points_px, np.float32).reshape(-1, 2))
    inside = np.array([cv2.pointPolygonTest(hull, (float(x), float(y)), False) >= 0 for x, y in grid])
    k = int(np.argmax(std))
    worst, covered = float(std[k]), float(std[inside].max()) if inside.any() else float("nan")
    values = dict(zip(INTRINSIC_NAMES, [K[0, 0], K[1, 1], K[0, 2], K[1, 2], *dist]))
    reducing = {n: _conditional_worst(cov, J, i) for i, n in enumerate(INTRINSIC_NAMES) if n in cv["std"]}
    cause = min(reducing, key=lambda n: reducing[n]) if reducing else None
    signif = {n: (float(abs(values[n]) / cv["std"][n]) if cv["std"][n] > 0 else float("inf"))
              for n in ("k1", "k2", "p1", "p2", "k3") if n in cv["std"]}
    warnings = []
    where = _where(grid[k], size)
    if worst > limit_px and not inside[k]:
        n = cause
        val, sd = values[n], cv["std"][n]
        warnings.append(
            f"{camera}: {n} = {val:.4g} +/- {sd:.2g} is poorly determined: the model's error reaches "
            f"{worst:.1f} px (1 sigma) at the {where}, outside the area the target covered (at most "
            f"{covered:.2f} px inside it); measurements there are unreliable. Without {n}'s uncertainty it "
            f"would be {reducing[n]:.2f} px. Fix: {_ADVICE.get(n, _DEFAULT_ADVICE)}.")
    return {"image_std_px": worst, "worst_at_px": [float(v) for v in grid[k]], "worst_where": where,
            "covered_std_px": covered, "limit_px": float(limit_px),
            "std_intrinsics": cv["std"], "residual_sigma_px": cv["sigma_px"],
            "significance": signif, "reducing": reducing, "cause": cause, "warnings": warnings}
