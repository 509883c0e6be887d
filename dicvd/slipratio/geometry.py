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

__all__ = ["undistort_px", "road_points_mm", "road_scale_px_per_mm"]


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
