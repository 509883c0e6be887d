"""Camera helpers of the side-slip methods: intrinsics from any camera object, point undistortion.

Tracking runs on the raw frames; the tracked *points* are undistorted (equivalent for sparse
features and far cheaper than remapping every frame).
"""

from __future__ import annotations

import cv2
import numpy as np

from dicvd.errors import DicvdError

__all__ = ["as_intrinsics", "normalise_px", "undistort_px"]


def as_intrinsics(camera) -> tuple[np.ndarray, np.ndarray]:
    """``(K, dist)`` from a sim ``Camera``, a calibration (``.K``, ``.dist``) or a ``(K, dist)`` pair."""
    if isinstance(camera, (tuple, list)) and len(camera) == 2:
        K, dist = camera
    elif hasattr(camera, "K") and hasattr(camera, "dist"):
        K, dist = camera.K, camera.dist
    else:
        raise DicvdError(f"camera: expected an object with K and dist (or a (K, dist) pair), got {type(camera).__name__}")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DicvdError(f"camera: focal lengths must be positive, K = {K.tolist()}")
    return K, dist


def normalise_px(pts_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Raw pixels (N, 2) -> undistorted normalised coordinates (N, 2) (z = 1 rays)."""
    p = np.asarray(pts_px, dtype=np.float64).reshape(-1, 1, 2)
    if p.shape[0] == 0:
        return np.zeros((0, 2))
    if np.any(dist):
        xy = cv2.undistortPointsIter(p, K, dist, None, None,
                                     (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10))
        return xy.reshape(-1, 2)
    # No distortion: a plain affine map, far cheaper than undistortPoints.
    q = p.reshape(-1, 2)
    return np.column_stack([(q[:, 0] - K[0, 2]) / K[0, 0] - K[0, 1] * (q[:, 1] - K[1, 2]) / (K[0, 0] * K[1, 1]),
                            (q[:, 1] - K[1, 2]) / K[1, 1]])


def undistort_px(pts_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Raw pixels -> pixels of the ideal pinhole camera with the same K (P = K)."""
    if not np.any(dist):
        return np.asarray(pts_px, dtype=np.float64).reshape(-1, 2)
    n = normalise_px(pts_px, K, dist)
    return np.column_stack([K[0, 0] * n[:, 0] + K[0, 1] * n[:, 1] + K[0, 2], K[1, 1] * n[:, 1] + K[1, 2]])
