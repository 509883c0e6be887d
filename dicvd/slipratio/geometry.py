"""Camera geometry of the contact-patch camera: undistortion and the road plane.

The contact camera's mount (``measurements.slip_ratio.mount``, else ``rig.mount``) places its
optical centre relative to the wheel's contact point on the road (vehicle axes: x forward, y left,
z up, road plane z = 0). With it and the calibration, an image point on the road maps to the
road plane in mm, which gives the road speed in m/s without the parallax of pixel speeds.

Examples
--------
>>> from dicvd.mount import Mount
>>> m = Mount(300.0)                      # looking straight down, 300 mm up
>>> K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
>>> road_points_mm(np.array([[320.0, 240.0], [320.0, 180.0]]), K, None, m).round(3).tolist()
[[0.0, 0.0], [30.0, 0.0]]
"""
from __future__ import annotations

import cv2
import numpy as np

from dicvd.errors import DicvdError
from dicvd.mount import Mount, as_mount

__all__ = ["undistort_px", "road_points_mm", "road_scale_px_per_mm", "tread_rotation", "predict_tread",
           "distort_px"]


def undistort_px(uv: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """Distorted pixels (N, 2) -> ideal pinhole pixels of the same K (N, 2)."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    if dist is None or not np.any(np.asarray(dist, float)) or len(uv) == 0:
        return uv.copy()
    out = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), K, np.asarray(dist, np.float64), None, K,
                                  (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10))
    return out.reshape(-1, 2)


def road_points_mm(uv_ideal: np.ndarray, K: np.ndarray, dist, mount) -> np.ndarray:
    """Road-plane points (N, 2: x forward, y left, mm) seen at ideal pixels ``uv_ideal``.

    ``dist`` is ignored (give undistorted pixels); rays that miss the road ahead of the camera
    (above the horizon) give NaN.
    """
    m: Mount = as_mount(mount)
    uv = np.asarray(uv_ideal, np.float64).reshape(-1, 2)
    Kinv = np.linalg.inv(np.asarray(K, np.float64))
    rays = np.column_stack([uv, np.ones(len(uv))]) @ Kinv.T @ m.R_body_cam.T
    c = m.t_body_cam_mm
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -c[2] / rays[:, 2]
    t = np.where(t > 0, t, np.nan)
    return (c[None, :2] + t[:, None] * rays[:, :2])


def road_scale_px_per_mm(uv_ideal, K, mount, direction=(-1.0, 0.0), step_mm: float = 1.0) -> np.ndarray:
    """Image motion (px) per mm of road motion along ``direction`` at the road points seen at ``uv_ideal``."""
    m = as_mount(mount)
    P = road_points_mm(uv_ideal, K, None, m)
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    Q = P + step_mm * d[None, :]
    pts = np.column_stack([Q, np.zeros(len(Q))])
    cam = (pts - m.t_body_cam_mm[None, :]) @ m.R_body_cam     # vehicle -> camera axes
    if np.any(cam[:, 2] <= 0):
        raise DicvdError("road_scale_px_per_mm: a road point is behind the camera; check the mount")
    uv = (cam @ np.asarray(K, float).T)
    uv = uv[:, :2] / uv[:, 2:]
    return np.linalg.norm(uv - np.asarray(uv_ideal, float).reshape(-1, 2), axis=1) / step_mm


def _cylinder_hits(c: np.ndarray, d: np.ndarray, R: float) -> np.ndarray:
    """First hit of rays ``c + t d`` (d: (n, 3)) on the tread cylinder of radius R whose axis runs
    along y through (0, R) in x-z: the tyre touching the road at x = 0. Rays that pass it give
    their closest approach (continuous in R, so the fit below stays smooth)."""
    cx, cz = c[0], c[2] - R
    a = d[:, 0] ** 2 + d[:, 2] ** 2
    b = 2 * (cx * d[:, 0] + cz * d[:, 2])
    q = cx * cx + cz * cz - R * R
    disc = np.maximum(b * b - 4 * a * q, 0.0)
    t = (-b - np.sqrt(disc)) / (2 * a)
    return c[None, :] + t[:, None] * d


def _rotate_y(P: np.ndarray, R: float, angle: float) -> np.ndarray:
    """Rotate points about the axle (the y axis through (0, R)) by ``angle`` (rad, positive rolls forward)."""
    ca, sa = np.cos(angle), np.sin(angle)
    x, z = P[:, 0], P[:, 2] - R
    return np.column_stack([x * ca + z * sa, P[:, 1], -x * sa + z * ca + R])


def tread_rotation(u0: np.ndarray, u1: np.ndarray, K: np.ndarray, mount, R0_mm: float, dtheta0: float,
                   f_scale_px: float = 0.5):
    """The wheel's rotation between two frames from tread matches (ideal pixels), and its radius.

    Each frame-k point is put on the tread cylinder (radius R, touching the road at the contact
    point below the axle), turned about the axle by ``dtheta`` and projected into frame k+1;
    (R, dtheta) minimise the reprojection error (robust, scipy's least_squares with a soft-l1
    loss). The tread surface speed is then ``R dtheta / dt``. Returns (R_mm, dtheta_rad,
    inliers, rms_px) or None.
    """
    from scipy.optimize import least_squares
    m = as_mount(mount)
    Kinv = np.linalg.inv(K)
    d0 = np.column_stack([u0, np.ones(len(u0))]) @ Kinv.T @ m.R_body_cam.T
    c = m.t_body_cam_mm

    def project(P):
        cam = (P - c[None, :]) @ m.R_body_cam
        uv = cam @ K.T
        return uv[:, :2] / uv[:, 2:3]

    def resid(x, idx):
        R, a = x
        P0 = _cylinder_hits(c, d0[idx], R)
        return (project(_rotate_y(P0, R, a)) - u1[idx]).ravel()

    idx = np.arange(len(u0))
    if len(idx) < 4:
        return None
    x0 = np.array([R0_mm, dtheta0])
    try:
        sol = least_squares(resid, x0, args=(idx,), loss="soft_l1", f_scale=f_scale_px, x_scale=[10.0, 0.01],
                            bounds=([0.3 * R0_mm, -np.pi / 2], [3.0 * R0_mm, np.pi / 2]))
    except ValueError:
        return None
    r = resid(sol.x, idx).reshape(-1, 2)
    err = np.linalg.norm(r, axis=1)
    inl = err < max(3 * f_scale_px, 3 * np.median(err))
    if inl.sum() >= 4 and inl.sum() < len(idx):
        sol = least_squares(resid, sol.x, args=(idx[inl],), loss="soft_l1", f_scale=f_scale_px, x_scale=[10.0, 0.01],
                            bounds=([0.3 * R0_mm, -np.pi / 2], [3.0 * R0_mm, np.pi / 2]))
        err = np.linalg.norm(resid(sol.x, idx).reshape(-1, 2), axis=1)
        inl = err < max(3 * f_scale_px, 3 * np.median(err[inl]))
    return float(sol.x[0]), float(sol.x[1]), inl, float(np.sqrt(np.mean(err[inl] ** 2))) if inl.any() else np.inf


def distort_px(uv_ideal: np.ndarray, K: np.ndarray, dist) -> np.ndarray:
    """Ideal pixels -> distorted (raw) pixels of the same camera."""
    uv = np.asarray(uv_ideal, np.float64).reshape(-1, 2)
    if dist is None or not np.any(np.asarray(dist, float)) or len(uv) == 0:
        return uv.copy()
    rays = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T
    out, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, np.asarray(dist, np.float64))
    return out.reshape(-1, 2)


def predict_tread(u0_ideal: np.ndarray, K: np.ndarray, mount, R_mm: float, dtheta_rad: float) -> np.ndarray:
    """Where tread points seen at ``u0_ideal`` appear after the wheel turns by ``dtheta_rad`` (ideal pixels)."""
    m = as_mount(mount)
    d0 = np.column_stack([u0_ideal, np.ones(len(u0_ideal))]) @ np.linalg.inv(K).T @ m.R_body_cam.T
    c = m.t_body_cam_mm
    P1 = _rotate_y(_cylinder_hits(c, d0, R_mm), R_mm, dtheta_rad)
    cam = (P1 - c[None, :]) @ m.R_body_cam
    uv = cam @ np.asarray(K, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return uv[:, :2] / uv[:, 2:3]
