"""Single-camera calibration (thesis section 3.4): K and lens distortion from target views.

Wraps ``cv2.calibrateCameraExtended`` (Zhang's method + Levenberg-Marquardt) so the result
carries per-view reprojection errors and parameter standard deviations, and skips views
without a detection (listed in ``Calibration.skipped_views``).

Distortion is OpenCV's (k1, k2, p1, p2, k3), the thesis' eqs 3.21-3.22; k3 is fixed at 0
unless ``MonoParams(k3=True)`` (wide-angle lenses).

Example
-------
>>> from dicvd.calib import TargetSpec, calibrate_mono_images        # doctest: +SKIP
>>> cal = calibrate_mono_images(sorted(Path("calib/left").glob("*.png")),
...                             TargetSpec("chessboard", 9, 6, 25.0))  # doctest: +SKIP
>>> cal.rms_px, cal.K[0, 0]                                         # doctest: +SKIP
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dicvd.calib.targets import (Detection, DetectionParams, TargetSpec, _as_gray, detect_targets, object_points,
                                 refine_points_fronto_parallel, require_detections)
from dicvd.errors import DicvdError

__all__ = ["MonoParams", "Calibration", "calibrate_mono", "calibrate_mono_images", "mono_flags",
           "STD_INTRINSIC_NAMES"]

# Order of OpenCV's stdDeviationsIntrinsics (18 values).
STD_INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6",
                       "s1", "s2", "s3", "s4", "tau_x", "tau_y")
_N_DIST = 5


@dataclass(frozen=True)
class MonoParams:
    """Mono calibration settings.

    Parameters
    ----------
    k3 : bool
        Estimate k3 (else fixed at 0; k1, k2, p1, p2 always estimated).
    fix_aspect_ratio : bool
        Force fx = fy (OpenCV's sample used this for the published result).
    zero_tangent : bool
        Fix p1 = p2 = 0.
    fix_principal_point : bool
        Keep (cx, cy) at the image centre.
    min_views : int
        Fewest views with a detection (the thesis' minimum is 2, eq 3.35; distortion needs more,
        OpenCV recommends 10-20 views).
    exclude_outliers : bool
        Flag outlier views (see :func:`dicvd.calib.report.flag_outlier_views`), drop them and
        calibrate once more, as long as ``min_views`` remain.
    refine_passes : int
        When the images are given: passes of fronto-parallel point refinement
        (:func:`dicvd.calib.targets.refine_points_fronto_parallel`, Datta et al. 2009), each
        followed by a new calibration; 0 keeps the detector's points (OpenCV's own procedure).
        On rendered 4 mm-lens views it takes the chessboard corner error from 0.030-0.036 px to
        0.014-0.016 px RMS and circle centres from 0.049 to 0.010 px (no centroid bias), and halves
        the principal point's standard deviation; the second pass settles what the first changed.
    max_iter, eps : termination of the Levenberg-Marquardt refinement.
    """

    k3: bool = False
    fix_aspect_ratio: bool = False
    zero_tangent: bool = False
    fix_principal_point: bool = False
    min_views: int = 4
    exclude_outliers: bool = False
    refine_passes: int = 2
    max_iter: int = 100
    eps: float = 1e-10


def mono_flags(params: MonoParams) -> int:
    """OpenCV ``calibrateCamera`` flags for ``params``."""
    flags = 0
    if not params.k3:
        flags |= cv2.CALIB_FIX_K3
    if params.fix_aspect_ratio:
        flags |= cv2.CALIB_FIX_ASPECT_RATIO
    if params.zero_tangent:
        flags |= cv2.CALIB_ZERO_TANGENT_DIST
    if params.fix_principal_point:
        flags |= cv2.CALIB_FIX_PRINCIPAL_POINT
    return flags


@dataclass(frozen=True, eq=False)
class Calibration:
    """A calibrated camera.

    Attributes
    ----------
    image_size_px : (width, height)
    K : (3, 3) camera matrix [px]
    dist : (5,) k1, k2, p1, p2, k3
    rms_px : overall RMS reprojection error (OpenCV's return value)
    per_view_rms_px : (n,) RMS error of each used view
    std_intrinsics : dict name -> standard deviation (fx, fy, cx, cy in px, distortion unitless)
    rvecs, tvecs : (n, 3) target->camera pose of each used view (tvecs in mm)
    view_names : names of the used views
    image_points_px : (n, N, 2) detected points of the used views (for reports)
    skipped_views : views without a detection
    excluded_views : views dropped as outliers before the final calibration
    target : the TargetSpec
    flags : OpenCV flags used
    methods : detector per used view
    """

    image_size_px: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    rms_px: float
    per_view_rms_px: np.ndarray
    std_intrinsics: dict
    rvecs: np.ndarray
    tvecs: np.ndarray
    view_names: tuple[str, ...]
    image_points_px: np.ndarray
    target: TargetSpec
    skipped_views: tuple[str, ...] = ()
    excluded_views: tuple[str, ...] = ()
    flags: int = 0
    methods: tuple[str, ...] = ()

    @property
    def n_views(self) -> int:
        return len(self.view_names)

    @property
    def focal_px(self) -> tuple[float, float]:
        return float(self.K[0, 0]), float(self.K[1, 1])

    def object_points(self) -> np.ndarray:
        return object_points(self.target)

    def to_dict(self) -> dict:
        """Plain-python dict in OpenCV's ``calibration.cpp`` key layout (plus dicvd extras)."""
        n = self.n_views
        return {
            "nframes": n,
            "image_width": int(self.image_size_px[0]),
            "image_height": int(self.image_size_px[1]),
            "board_type": self.target.kind,
            "board_width": int(self.target.cols),
            "board_height": int(self.target.rows),
            "square_size": float(self.target.square_mm),
            "square_size_unit": "mm",
            "flags": int(self.flags),
            "camera_matrix": np.asarray(self.K, float).tolist(),
            "distortion_coefficients": np.asarray(self.dist, float).ravel().tolist(),
            "avg_reprojection_error": float(self.rms_px),
            "per_view_reprojection_errors": np.asarray(self.per_view_rms_px, float).ravel().tolist(),
            "extrinsic_parameters": np.hstack([np.reshape(self.rvecs, (n, 3)),
                                               np.reshape(self.tvecs, (n, 3))]).tolist() if n else [],
            "std_deviations_intrinsics": {k: float(v) for k, v in self.std_intrinsics.items()},
            "view_names": list(self.view_names),
            "skipped_views": list(self.skipped_views),
            "excluded_views": list(self.excluded_views),
            "detection_methods": list(self.methods),
            "image_points": np.asarray(self.image_points_px, float).round(4).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "calibration") -> "Calibration":
        """Inverse of :meth:`to_dict`; only camera_matrix, distortion_coefficients, image size needed."""
        try:
            K = np.asarray(d["camera_matrix"], float).reshape(3, 3)
            dist = np.zeros(_N_DIST)
            dd = np.asarray(d["distortion_coefficients"], float).ravel()
            dist[: min(_N_DIST, dd.size)] = dd[:_N_DIST]
            size = (int(d["image_width"]), int(d["image_height"]))
        except KeyError as exc:
            raise DicvdError(f"{source}: missing key {exc.args[0]!r} (need camera_matrix, "
                             "distortion_coefficients, image_width, image_height)") from None
        if "board_type" in d or "board_width" in d:
            target = TargetSpec(d.get("board_type", "chessboard"), int(d.get("board_width", 2)),
                                int(d.get("board_height", 2)), float(d.get("square_size", 1.0)))
        else:
            target = TargetSpec("chessboard", 2, 2, 1.0)
        ext = np.asarray(d.get("extrinsic_parameters", []), float).reshape(-1, 6)
        n = ext.shape[0]
        names = tuple(d.get("view_names", [f"view{k:03d}" for k in range(n)]))
        pts = np.asarray(d.get("image_points", []), np.float32)
        if pts.size == 0:
            pts = np.zeros((0, target.n_points, 2), np.float32)
        return cls(image_size_px=size, K=K, dist=dist, rms_px=float(d.get("avg_reprojection_error", np.nan)),
                   per_view_rms_px=np.asarray(d.get("per_view_reprojection_errors", []), float),
                   std_intrinsics=dict(d.get("std_deviations_intrinsics", {})),
                   rvecs=ext[:, :3].copy(), tvecs=ext[:, 3:].copy(), view_names=names, image_points_px=pts,
                   target=target, skipped_views=tuple(d.get("skipped_views", [])),
                   excluded_views=tuple(d.get("excluded_views", [])), flags=int(d.get("flags", 0)),
                   methods=tuple(d.get("detection_methods", [])))


def _calibrate_points(obj: np.ndarray, img_pts: list[np.ndarray], image_size, params: MonoParams):
    flags = mono_flags(params)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, params.max_iter, params.eps)
    K0 = np.eye(3)  # aspect ratio 1 when fix_aspect_ratio (OpenCV reads fx/fy from the guess)
    rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
        [obj] * len(img_pts), [p.reshape(-1, 1, 2) for p in img_pts], tuple(image_size), K0,
        np.zeros(_N_DIST), flags=flags, criteria=crit)
    std = {n: float(v) for n, v in zip(STD_INTRINSIC_NAMES, np.ravel(std_in))}
    std = {k: v for k, v in std.items() if k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")}
    return (float(rms), K, np.ravel(dist)[:_N_DIST].copy(), np.reshape(rvecs, (-1, 3)),
            np.reshape(tvecs, (-1, 3)), std, np.ravel(per_view).copy(), flags)


def calibrate_mono(detections: Sequence[Detection], target: TargetSpec, params: MonoParams = MonoParams(), *,
                   images: Sequence | None = None, camera: str = "camera") -> Calibration:
    """Calibrate one camera from target detections.

    Views without a detection are skipped and listed; raises DicvdError when fewer than
    ``params.min_views`` remain. ``images`` (the images of ``detections``, same order) let the
    error suggest the right board size and enable the corner refinement (``params.refine_passes``).

    Example
    -------
    >>> dets = detect_targets(paths, spec)           # doctest: +SKIP
    >>> cal = calibrate_mono(dets, spec)             # doctest: +SKIP
    """
    found, skipped = require_detections(detections, target, min_views=params.min_views, images=images,
                                        camera=camera)
    size = found[0].image_size_px
    obj = object_points(target)
    pts = [d.corners_px for d in found]
    names = [d.name for d in found]
    methods = [d.method for d in found]
    src = [i for i, d in enumerate(detections) if d.found]  # index of each used view in ``images``
    rms, K, dist, rv, tv, std, pve, flags = _calibrate_points(obj, pts, size, params)
    excluded: list[str] = []
    if params.exclude_outliers:
        from dicvd.calib.report import flag_outlier_views  # report imports mono: import here
        bad = flag_outlier_views(pve, rms)
        if bad.any() and (~bad).sum() >= params.min_views:
            excluded = [n for n, b in zip(names, bad) if b]
            keep = ~bad
            pts = [p for p, k in zip(pts, keep) if k]
            names = [n for n, k in zip(names, keep) if k]
            methods = [m for m, k in zip(methods, keep) if k]
            src = [i for i, k in zip(src, keep) if k]
            rms, K, dist, rv, tv, std, pve, flags = _calibrate_points(obj, pts, size, params)
    if params.refine_passes > 0 and images is not None:
        grays = [_as_gray(images[i]) for i in src]
        for _ in range(int(params.refine_passes)):
            pts = [refine_points_fronto_parallel(g, target, K, dist, r, t, p)
                   for g, r, t, p in zip(grays, rv, tv, pts)]
            rms, K, dist, rv, tv, std, pve, flags = _calibrate_points(obj, pts, size, params)
    return Calibration(image_size_px=tuple(size), K=K, dist=dist, rms_px=rms, per_view_rms_px=pve,
                       std_intrinsics=std, rvecs=rv, tvecs=tv, view_names=tuple(names),
                       image_points_px=np.stack(pts).astype(np.float32), target=target,
                       skipped_views=tuple(skipped), excluded_views=tuple(excluded), flags=flags,
                       methods=tuple(methods))


def calibrate_mono_images(images: Sequence[np.ndarray | str | Path], target: TargetSpec,
                          params: MonoParams = MonoParams(), *, names: Sequence[str] | None = None,
                          detection: DetectionParams = DetectionParams(), camera: str = "camera",
                          progress=None) -> Calibration:
    """Detect the target in ``images`` (arrays or paths) and calibrate.

    Example
    -------
    >>> cal = calibrate_mono_images(["l01.png", "l02.png", ...], TargetSpec("chessboard", 9, 6, 25.0))  # doctest: +SKIP
    """
    images = list(images)
    dets = detect_targets(images, target, names=names, params=detection, progress=progress,
                          label=f"{camera} target views")
    return calibrate_mono(dets, target, params, images=images, camera=camera)
