"""Removing lens distortion: whole frames through precomputed maps, or just feature points.

Two equivalent routes, pick by what the stage consumes:

- **Frames** (dense methods: block matching on rectified pairs, image-based DIC):
  :func:`undistort_maps` / :func:`rectification_maps` run ``cv2.initUndistortRectifyMap``
  once per camera (the costly part: per pixel an iterative distortion model), and
  :func:`remap_stack` applies them to a [N, H, W] stack chunk by chunk with ``cv2.remap``
  (fixed-point CV_16SC2 maps; measured 1.5 ms to build, 0.85 ms per 640x480 frame to apply).
  The image is resampled (bilinear by default), which slightly low-pass filters it.
- **Points** (sparse methods: corners + LK, SIFT): track on the raw frames and correct only
  the coordinates with :func:`undistort_points` (``cv2.undistortPointsIter`` with P = K, so
  the output stays in pixels of an ideal pinhole camera with the same K). For 200 features
  this costs 0.07 ms per frame (measured) instead of a 0.85 ms remap, and avoids resampling
  the image, so it is the cheaper route for every sparse method. The two agree to the accuracy of the iterative inversion (the test
  ``test_points_match_remapped_image`` checks < 0.05 px on a rendered target).

Example
-------
>>> import numpy as np
>>> K = np.array([[500., 0, 320], [0, 500, 240], [0, 0, 1]]); dist = np.array([-0.2, 0.05, 0, 0, 0])
>>> maps = undistort_maps(K, dist, (640, 480))
>>> remap_stack(np.zeros((3, 480, 640), np.uint8), maps).shape
(3, 480, 640)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from dicvd.errors import DicvdError

if TYPE_CHECKING:  # pragma: no cover
    from dicvd.calib.stereo import StereoCalibration

__all__ = ["UndistortMaps", "undistort_maps", "rectification_maps", "remap_stack", "undistort_points",
           "distort_points", "distortion_displacement", "max_displacement_difference_px"]

# Tight enough that the inversion error (~1e-6 px) is far below any detector's noise;
# OpenCV's default undistortPoints stops after 5 iterations, which leaves up to ~0.1 px
# in the corners of a strongly distorted 4 mm lens.
_POINT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True, eq=False)
class UndistortMaps:
    """Precomputed remap tables for one camera (``map1``/``map2`` as returned by OpenCV).

    ``K_new`` is the camera matrix of the output images (P[:, :3] for rectification).
    """

    map1: np.ndarray
    map2: np.ndarray
    K_new: np.ndarray
    image_size_px: tuple[int, int]


def undistort_maps(K, dist, image_size_px: tuple[int, int], *, R=None, P=None,
                   m1type: int = cv2.CV_16SC2) -> UndistortMaps:
    """Remap tables that remove distortion (and apply rectification R, projection P if given).

    With ``P=None`` the output camera keeps ``K``, so undistorted frames and
    :func:`undistort_points` share one pixel frame.
    """
    K = np.asarray(K, float)
    P = K if P is None else np.asarray(P, float)
    R = np.eye(3) if R is None else np.asarray(R, float)
    m1, m2 = cv2.initUndistortRectifyMap(K, np.asarray(dist, float), R, P, tuple(image_size_px), m1type)
    return UndistortMaps(m1, m2, P[:3, :3].copy(), tuple(image_size_px))


def rectification_maps(stereo: "StereoCalibration", *, m1type: int = cv2.CV_16SC2) -> tuple[UndistortMaps, UndistortMaps]:
    """(left, right) maps that undistort and rectify a calibrated pair (rows become epipolar lines)."""
    size = stereo.image_size_px
    left = undistort_maps(stereo.left.K, stereo.left.dist, size, R=stereo.R1, P=stereo.P1, m1type=m1type)
    right = undistort_maps(stereo.right.K, stereo.right.dist, size, R=stereo.R2, P=stereo.P2, m1type=m1type)
    return left, right


def remap_stack(frames: np.ndarray, maps: UndistortMaps, *, chunk: int = 16, out: np.ndarray | None = None,
                interpolation: int = cv2.INTER_LINEAR, border_value: int = 0) -> np.ndarray:
    """Apply ``maps`` to a [N, H, W] (or [H, W]) frame stack, ``chunk`` frames at a time.

    ``frames`` may be any array-like supporting slicing (a zarr array reads one chunk at a
    time); ``out`` may be a preallocated array (or zarr array) to write into, chunk by chunk,
    so memory stays at one chunk.
    """
    if getattr(frames, "ndim", None) == 2:
        return cv2.remap(np.asarray(frames), maps.map1, maps.map2, interpolation, borderValue=border_value)
    n = frames.shape[0]
    w, h = maps.image_size_px
    if tuple(frames.shape[1:3]) != (h, w):
        raise DicvdError(f"frames are {frames.shape[2]}x{frames.shape[1]} px but the calibration is for {w}x{h} px; "
                         "use the calibration of this camera at this resolution")
    if out is None:
        out = np.empty((n,) + tuple(frames.shape[1:]), dtype=frames.dtype)
    for s in range(0, n, max(1, int(chunk))):
        block = np.asarray(frames[s:s + chunk])
        res = np.empty_like(block)
        for k in range(block.shape[0]):
            res[k] = cv2.remap(block[k], maps.map1, maps.map2, interpolation, borderValue=border_value)
        out[s:s + block.shape[0]] = res
    return out


def undistort_points(points_px, K, dist, *, R=None, P=None) -> np.ndarray:
    """Distorted pixel coordinates (N, 2) -> undistorted pixel coordinates (N, 2).

    ``P`` defaults to ``K`` (pixels of the ideal camera); pass ``P=np.eye(3)`` for normalised
    coordinates, or R1/P1 for rectified coordinates.

    Example
    -------
    >>> import numpy as np
    >>> K = np.array([[500., 0, 320], [0, 500, 240], [0, 0, 1]])
    >>> undistort_points([[320.0, 240.0]], K, np.zeros(5)).round(3).tolist()
    [[320.0, 240.0]]
    """
    pts = np.asarray(points_px, np.float64).reshape(-1, 1, 2)
    K = np.asarray(K, float)
    P = K if P is None else np.asarray(P, float)
    R = np.eye(3) if R is None else np.asarray(R, float)
    if pts.shape[0] == 0:
        return np.zeros((0, 2))
    out = cv2.undistortPointsIter(pts, K, np.asarray(dist, float), R, P, _POINT_CRITERIA)
    return out.reshape(-1, 2)


def distort_points(points_px, K, dist) -> np.ndarray:
    """Ideal (undistorted) pixel coordinates with camera K -> distorted pixel coordinates."""
    K = np.asarray(K, float)
    pts = np.asarray(points_px, np.float64).reshape(-1, 2)
    xn = (pts - K[:2, 2]) / np.diag(K)[:2]
    obj = np.column_stack([xn, np.ones(len(xn))])
    proj, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, np.asarray(dist, float))
    return proj.reshape(-1, 2)


def distortion_displacement(K, dist, image_size_px: tuple[int, int], *, step_px: int = 16,
                            K_ref=None) -> tuple[np.ndarray, np.ndarray]:
    """Undistortion displacement field on a pixel grid: (grid points (M, 2), displacement (M, 2)).

    The displacement is ``undistorted - distorted`` in pixels of ``K_ref`` (default ``K``),
    i.e. the correction a pixel at that place needs. Comparing two calibrations' fields on the
    same grid (and the same ``K_ref``) compares their full distortion models, independent of how
    the error is shared between K and the coefficients.
    """
    w, h = image_size_px
    xs = np.arange(0, w + 1e-9, step_px, dtype=float)
    ys = np.arange(0, h + 1e-9, step_px, dtype=float)
    xs[-1] = min(xs[-1], w - 1)
    ys[-1] = min(ys[-1], h - 1)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    K_ref = np.asarray(K, float) if K_ref is None else np.asarray(K_ref, float)
    und = undistort_points(grid, K, dist, P=K_ref)
    return grid, und - grid


def max_displacement_difference_px(K_a, dist_a, K_b, dist_b, image_size_px, *, step_px: int = 16,
                                   common_K: bool = False) -> float:
    """Largest difference (px) between two calibrations' undistortion displacement fields on a grid.

    ``common_K=False`` (distortion model only): each field is in its own camera's ideal pixels,
    ``undistort(p; K, dist) - p``, so an error shared with K (focal length, principal point) is
    not counted twice. ``common_K=True`` (whole model): both map pixels to ideal pixels of
    ``K_a``, so the result is the K + distortion disagreement, i.e. how far apart the two models
    place the ray of a pixel, in pixels (a 0.1 % focal length error alone gives ~0.4 px at the
    corners of a 640x480 image).
    """
    _, da = distortion_displacement(K_a, dist_a, image_size_px, step_px=step_px)
    _, db = distortion_displacement(K_b, dist_b, image_size_px, step_px=step_px,
                                    K_ref=K_a if common_K else None)
    return float(np.linalg.norm(da - db, axis=1).max())
