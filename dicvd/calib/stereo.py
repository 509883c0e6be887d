"""Stereo calibration and rectification (thesis section 3.5).

Each camera is first calibrated alone from all of its own views (a view where only one camera
sees the whole target still helps that camera's intrinsics); ``cv2.stereoCalibrateExtended``
then estimates the right-from-left pose (R, T; X_right = R X_left + T, T in mm), E and F from
the views both cameras detected, keeping the mono intrinsics fixed (OpenCV's advice for
well-calibrated cameras) unless ``StereoParams(refine_intrinsics=True)``. ``cv2.stereoRectify``
gives R1, R2, P1, P2, Q.

Example
-------
>>> st = calibrate_stereo_images(left_paths, right_paths, TargetSpec("chessboard", 9, 6, 25.0))  # doctest: +SKIP
>>> st.baseline_mm, st.rms_px                                                                   # doctest: +SKIP
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dicvd.calib.mono import Calibration, MonoParams, calibrate_mono, mono_flags
from dicvd.calib.targets import (Detection, DetectionParams, TargetSpec, _name_list, detect_targets,
                                 object_points)
from dicvd.errors import DicvdError

__all__ = ["StereoParams", "StereoCalibration", "calibrate_stereo", "calibrate_stereo_images",
           "stereo_rectify", "pair_detections"]


@dataclass(frozen=True)
class StereoParams:
    """Stereo calibration settings.

    Parameters
    ----------
    mono : MonoParams
        Settings of each camera's own calibration (``mono.min_views`` also bounds the pairs).
    refine_intrinsics : bool
        Let stereoCalibrate refine K and distortion of both cameras (USE_INTRINSIC_GUESS)
        instead of fixing them at the mono results.
    alpha : float
        stereoRectify free scaling: 0 keeps only valid pixels, 1 keeps all source pixels, -1 OpenCV default.
    zero_disparity : bool
        CALIB_ZERO_DISPARITY: principal points equal in the rectified views.
    """

    mono: MonoParams = MonoParams()
    refine_intrinsics: bool = False
    alpha: float = 0.0
    zero_disparity: bool = True
    max_iter: int = 100
    eps: float = 1e-10


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """A calibrated stereo rig (OpenCV conventions: X_right = R X_left + T, mm).

    ``per_view_rms_px`` is (n, 2): left and right RMS of each pair; ``view_names`` the left
    names of the pairs used; ``skipped_views`` pairs where either camera missed the target;
    ``excluded_views`` pairs dropped as outliers (``StereoParams(mono=MonoParams(exclude_outliers=True))``).
    ``left_points_px``/``right_points_px`` are the detections of the pairs used.
    """

    left: Calibration
    right: Calibration
    R: np.ndarray
    T: np.ndarray
    E: np.ndarray
    F: np.ndarray
    R1: np.ndarray
    R2: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    rms_px: float
    per_view_rms_px: np.ndarray
    view_names: tuple[str, ...]
    left_points_px: np.ndarray
    right_points_px: np.ndarray
    skipped_views: tuple[str, ...] = ()
    excluded_views: tuple[str, ...] = ()
    roi1: tuple[int, int, int, int] = (0, 0, 0, 0)
    roi2: tuple[int, int, int, int] = (0, 0, 0, 0)
    flags: int = 0

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    @property
    def image_size_px(self) -> tuple[int, int]:
        return self.left.image_size_px

    def to_dict(self) -> dict:
        """Dict in OpenCV's stereo_calib.cpp layout (M1, D1, M2, D2 / R, T, R1, R2, P1, P2, Q) + extras."""
        f = lambda a: np.asarray(a, float).tolist()  # noqa: E731
        return {
            "image_width": int(self.image_size_px[0]),
            "image_height": int(self.image_size_px[1]),
            "M1": f(self.left.K), "D1": f(np.ravel(self.left.dist)),
            "M2": f(self.right.K), "D2": f(np.ravel(self.right.dist)),
            "R": f(self.R), "T": f(np.ravel(self.T)), "E": f(self.E), "F": f(self.F),
            "R1": f(self.R1), "R2": f(self.R2), "P1": f(self.P1), "P2": f(self.P2), "Q": f(self.Q),
            "roi1": list(map(int, self.roi1)), "roi2": list(map(int, self.roi2)),
            "rms": float(self.rms_px), "baseline_mm": self.baseline_mm, "flags": int(self.flags),
            "per_view_reprojection_errors": f(self.per_view_rms_px),
            "view_names": list(self.view_names), "skipped_views": list(self.skipped_views),
            "excluded_views": list(self.excluded_views),
            "left_points": np.asarray(self.left_points_px, float).round(4).tolist(),
            "right_points": np.asarray(self.right_points_px, float).round(4).tolist(),
            "left": self.left.to_dict(), "right": self.right.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict, *, source: str = "stereo calibration") -> "StereoCalibration":
        """Inverse of :meth:`to_dict`; needs M1, D1, M2, D2, R, T and the image size."""
        try:
            size = (int(d["image_width"]), int(d["image_height"]))

            def cam(k, dk, key):
                if key in d:
                    return Calibration.from_dict(d[key], source=f"{source}[{key}]")
                return Calibration.from_dict({"camera_matrix": d[k], "distortion_coefficients": d[dk],
                                              "image_width": size[0], "image_height": size[1]}, source=source)

            left, right = cam("M1", "D1", "left"), cam("M2", "D2", "right")
            R = np.asarray(d["R"], float).reshape(3, 3)
            T = np.asarray(d["T"], float).reshape(3, 1)
        except KeyError as exc:
            raise DicvdError(f"{source}: missing key {exc.args[0]!r} (need M1, D1, M2, D2, R, T, "
                             "image_width, image_height)") from None
        if all(k in d for k in ("R1", "R2", "P1", "P2", "Q")):
            R1, R2, P1, P2, Q = (np.asarray(d[k], float) for k in ("R1", "R2", "P1", "P2", "Q"))
            roi1, roi2 = tuple(d.get("roi1", (0, 0, 0, 0))), tuple(d.get("roi2", (0, 0, 0, 0)))
        else:
            R1, R2, P1, P2, Q, roi1, roi2 = stereo_rectify(left.K, left.dist, right.K, right.dist, size, R, T)
        E = np.asarray(d["E"], float) if "E" in d else _essential(R, T)
        F = np.asarray(d["F"], float) if "F" in d else _fundamental(E, left.K, right.K)
        pl = np.asarray(d.get("left_points", []), np.float32)
        pr = np.asarray(d.get("right_points", []), np.float32)
        return cls(left=left, right=right, R=R, T=T, E=E, F=F, R1=R1, R2=R2, P1=P1, P2=P2, Q=Q,
                   rms_px=float(d.get("rms", np.nan)),
                   per_view_rms_px=np.asarray(d.get("per_view_reprojection_errors", []), float).reshape(-1, 2),
                   view_names=tuple(d.get("view_names", [])), left_points_px=pl, right_points_px=pr,
                   skipped_views=tuple(d.get("skipped_views", [])),
                   excluded_views=tuple(d.get("excluded_views", [])), roi1=roi1, roi2=roi2,
                   flags=int(d.get("flags", 0)))


def nominal_geometry(baseline_mm: float, toe_in_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """R, T (OpenCV: ``X_right = R X_left + T``, mm) of a side-by-side rig: the right camera
    ``baseline_mm`` along the left camera's x axis, each camera turned by half of ``toe_in_deg``
    about its own y axis towards the other (the rig file's ``stereo`` section).

    Examples
    --------
    >>> R, T = nominal_geometry(120.0)
    >>> np.allclose(R, np.eye(3)), T.ravel().tolist()
    (True, [-120.0, 0.0, 0.0])
    """
    a = np.radians(float(toe_in_deg)) / 2.0

    def ry(x: float) -> np.ndarray:
        return np.array([[np.cos(x), 0.0, np.sin(x)], [0.0, 1.0, 0.0], [-np.sin(x), 0.0, np.cos(x)]])
    # camera -> rig (the untoed left frame): left turned towards +x, right towards -x, at +baseline
    R_rig_left, R_rig_right = ry(a), ry(-a)
    R = R_rig_right.T @ R_rig_left
    T = -R_rig_right.T @ np.array([float(baseline_mm), 0.0, 0.0])
    return R, T.reshape(3, 1)


def _essential(R, T):
    t = np.ravel(T)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


def _fundamental(E, K1, K2):
    F = np.linalg.inv(K2).T @ E @ np.linalg.inv(K1)
    return F / F[2, 2] if abs(F[2, 2]) > 1e-12 else F


def stereo_rectify(K1, D1, K2, D2, image_size, R, T, *, alpha: float = 0.0, zero_disparity: bool = True):
    """``cv2.stereoRectify`` -> (R1, R2, P1, P2, Q, roi1, roi2)."""
    flags = cv2.CALIB_ZERO_DISPARITY if zero_disparity else 0
    R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(np.asarray(K1, float), np.asarray(D1, float),
                                                      np.asarray(K2, float), np.asarray(D2, float),
                                                      tuple(image_size), np.asarray(R, float),
                                                      np.asarray(T, float).reshape(3, 1), flags=flags, alpha=alpha)
    return R1, R2, P1, P2, Q, tuple(map(int, roi1)), tuple(map(int, roi2))


def _consistent_order(left: np.ndarray, right: np.ndarray, target: TargetSpec) -> np.ndarray:
    """Reverse the right corners when the detector numbered the grid from the other end.

    Chessboards and symmetric grids look the same turned by 180 deg, so a detector may number
    them from opposite corners in the two images; the pair would then give a wrong R, T. For
    a near-parallel rig the first-to-last corner vector points the same way in both images.
    """
    if target.kind == "acircles":
        return right
    vl = left[-1] - left[0]
    vr = right[-1] - right[0]
    return right[::-1].copy() if float(vl @ vr) < 0 else right


def pair_detections(left: Sequence[Detection], right: Sequence[Detection], target: TargetSpec):
    """Pairs where both cameras found the target -> (left pts, right pts, names, skipped names)."""
    if len(left) != len(right):
        raise DicvdError(f"stereo calibration needs the same number of left and right images, got "
                         f"{len(left)} left ({_name_list([d.name for d in left])}) and {len(right)} right "
                         f"({_name_list([d.name for d in right])}); give one right image per left image, in the same order")
    pl, pr, names, skipped = [], [], [], []
    for dl, dr in zip(left, right):
        if dl.found and dr.found:
            pl.append(dl.corners_px)
            pr.append(_consistent_order(dl.corners_px, dr.corners_px, target))
            names.append(dl.name)
        else:
            skipped.append(f"{dl.name}/{dr.name}")
    return pl, pr, names, skipped


def _with_points(detections: Sequence[Detection], cal: Calibration) -> list[Detection]:
    """The detections with the points ``cal`` used for its views (by name; unused views unchanged)."""
    used = dict(zip(cal.view_names, cal.image_points_px))
    out = []
    for d in detections:
        p = used.get(d.name) if d.found else None
        out.append(d if p is None else replace(d, corners_px=np.asarray(p, np.float32)))
    return out


def calibrate_stereo(left: Sequence[Detection], right: Sequence[Detection], target: TargetSpec,
                     params: StereoParams = StereoParams(), *, left_images: Sequence | None = None,
                     right_images: Sequence | None = None) -> StereoCalibration:
    """Calibrate a stereo rig from per-camera detections of simultaneous views (same order).

    Raises DicvdError for different view counts, or when too few pairs show the target
    in both images (the skipped pairs are named).
    """
    pl, pr, names, skipped = pair_detections(left, right, target)
    if left and left[0].image_size_px != right[0].image_size_px:
        raise DicvdError(f"left images are {left[0].image_size_px} px and right images {right[0].image_size_px} px; "
                         "stereo rectification here needs both cameras at the same resolution")
    cal_l = calibrate_mono(left, target, params.mono, images=left_images, camera="left camera")
    cal_r = calibrate_mono(right, target, params.mono, images=right_images, camera="right camera")
    # The pairs use the points the mono calibrations used (refined, see MonoParams.refine_passes).
    pl, pr, names, skipped = pair_detections(_with_points(left, cal_l), _with_points(right, cal_r), target)
    if len(names) < params.mono.min_views:
        raise DicvdError(f"the target was found in both images of only {len(names)} pairs "
                         f"({_name_list(names)}); need at least {params.mono.min_views}: add views where both "
                         f"cameras see the whole target (skipped pairs: {_name_list(skipped)})")
    size = cal_l.image_size_px
    obj = object_points(target)
    flags = cv2.CALIB_USE_INTRINSIC_GUESS | mono_flags(params.mono) if params.refine_intrinsics \
        else cv2.CALIB_FIX_INTRINSIC
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, params.max_iter, params.eps)

    def run(pl, pr):
        return cv2.stereoCalibrateExtended(
            [obj] * len(pl), [p.reshape(-1, 1, 2) for p in pl], [p.reshape(-1, 1, 2) for p in pr],
            cal_l.K.copy(), cal_l.dist.copy(), cal_r.K.copy(), cal_r.dist.copy(), size, np.eye(3),
            np.zeros((3, 1)), flags=flags, criteria=crit)

    excluded: list[str] = []
    if params.mono.exclude_outliers:
        # Pairs holding a view the mono step dropped as an outlier go too.
        bad_names = set(cal_l.excluded_views)
        right_of = {dl.name: dr.name for dl, dr in zip(left, right)}
        bad_names |= {n for n in names if right_of.get(n) in set(cal_r.excluded_views)}
        keep = [n not in bad_names for n in names]
        if sum(keep) >= params.mono.min_views:
            excluded = [n for n, k in zip(names, keep) if not k]
            pl, pr, names = ([x for x, k in zip(seq, keep) if k] for seq in (pl, pr, names))
    out = run(pl, pr)
    if params.mono.exclude_outliers:
        from dicvd.calib.report import flag_outlier_views
        pair_err = np.sqrt(np.mean(np.asarray(out[-1], float).reshape(-1, 2) ** 2, axis=1))
        bad = flag_outlier_views(pair_err, out[0])
        if bad.any() and (~bad).sum() >= params.mono.min_views:
            excluded += [n for n, b in zip(names, bad) if b]
            pl, pr, names = ([x for x, b in zip(seq, bad) if not b] for seq in (pl, pr, names))
            out = run(pl, pr)
    rms, K1, D1, K2, D2, R, T, E, F, _rvecs, _tvecs, per_view = out
    if params.refine_intrinsics:
        cal_l = replace(cal_l, K=K1, dist=np.ravel(D1)[:5].copy())
        cal_r = replace(cal_r, K=K2, dist=np.ravel(D2)[:5].copy())
    R1, R2, P1, P2, Q, roi1, roi2 = stereo_rectify(cal_l.K, cal_l.dist, cal_r.K, cal_r.dist, size, R, T,
                                                   alpha=params.alpha, zero_disparity=params.zero_disparity)
    return StereoCalibration(left=cal_l, right=cal_r, R=R, T=T.reshape(3, 1), E=E, F=F, R1=R1, R2=R2, P1=P1,
                             P2=P2, Q=Q, rms_px=float(rms), per_view_rms_px=np.asarray(per_view, float).reshape(-1, 2),
                             view_names=tuple(names), left_points_px=np.stack(pl).astype(np.float32),
                             right_points_px=np.stack(pr).astype(np.float32), skipped_views=tuple(skipped),
                             excluded_views=tuple(excluded), roi1=roi1, roi2=roi2, flags=int(flags))


def calibrate_stereo_images(left_images: Sequence[np.ndarray | str | Path],
                            right_images: Sequence[np.ndarray | str | Path], target: TargetSpec,
                            params: StereoParams = StereoParams(), *, left_names: Sequence[str] | None = None,
                            right_names: Sequence[str] | None = None,
                            detection: DetectionParams = DetectionParams(),
                            progress=None) -> StereoCalibration:
    """Detect the target in simultaneous left/right images (same order) and calibrate the rig.

    Example
    -------
    >>> st = calibrate_stereo_images(sorted(glob("left*.jpg")), sorted(glob("right*.jpg")),
    ...                              TargetSpec("chessboard", 9, 6, 25.0))   # doctest: +SKIP
    """
    left_images, right_images = list(left_images), list(right_images)
    if len(left_images) != len(right_images):
        ln = left_names or [Path(p).name if isinstance(p, (str, Path)) else f"left{k:03d}" for k, p in enumerate(left_images)]
        rn = right_names or [Path(p).name if isinstance(p, (str, Path)) else f"right{k:03d}" for k, p in enumerate(right_images)]
        raise DicvdError(f"stereo calibration needs the same number of left and right images, got "
                         f"{len(left_images)} left ({_name_list(ln)}) and {len(right_images)} right "
                         f"({_name_list(rn)}); give one right image per left image, in the same order")
    if left_names is None:
        left_names = [Path(p).name if isinstance(p, (str, Path)) else f"left{k:03d}" for k, p in enumerate(left_images)]
    if right_names is None:
        right_names = [Path(p).name if isinstance(p, (str, Path)) else f"right{k:03d}" for k, p in enumerate(right_images)]
    dl = detect_targets(left_images, target, names=left_names, params=detection, progress=progress,
                        label="left target views")
    dr = detect_targets(right_images, target, names=right_names, params=detection, progress=progress,
                        label="right target views")
    return calibrate_stereo(dl, dr, target, params, left_images=left_images, right_images=right_images)
