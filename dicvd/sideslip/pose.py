"""Pose method (thesis section 5.3): 5-point essential matrix in RANSAC, cheirality, scaled motion.

Between the key frame and the current frame the tracked features give the essential matrix
(``cv2.findEssentialMat``, Nister/Stewenius 5-point solver in a RANSAC loop, on undistorted
normalised coordinates); ``cv2.recoverPose`` picks the one of the four (R, t) decompositions
that puts the points in front of both cameras (cheirality, thesis eqs 5.13-5.18) and
triangulates them. The translation is known only in direction; its scale comes from the
known camera height over the ground: a plane is fitted to the triangulated inliers and its
distance from the camera (in units of |t|) is set equal to the mount height. The
translational velocity is therefore *scaled* (thesis 5.3: correct while the ride height is
the nominal one); the rotation rates are not.

Why the USAC variant of RANSAC by default: the ground is (near) planar, where the 5-point
solver returns the true essential matrix together with a spurious one; OpenCV's classic
``cv2.RANSAC`` often keeps the spurious one on road scenes (0 points then pass the cheirality
test), while ``cv2.USAC_MAGSAC`` (local optimisation and a final least-squares polish) finds
the true one. The classic variant is available (``method="ransac"``) for comparison.

Example
-------
>>> p = PoseParams(); p.method, p.threshold_px
('magsac', 0.5)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd

from dicvd.sideslip.planar import direction_ransac, run_pipeline
from dicvd.sideslip.track import KeyFrameOdometry, SamplingParams, TrackParams, TrackResult, as_intrinsics, normalise_px
from dicvd.sideslip.vehicle import SAMPLE_COLUMNS, Mount, as_mount, camera_to_vehicle, empty_row, motion_row

__all__ = ["PoseParams", "relative_pose", "fit_plane", "PoseOdometry", "estimate_pose"]

_METHODS = {"magsac": cv2.USAC_MAGSAC, "usac": cv2.USAC_DEFAULT, "usac_accurate": cv2.USAC_ACCURATE,
            "ransac": cv2.RANSAC, "lmeds": cv2.LMEDS}


@dataclass(frozen=True)
class PoseParams:
    """Parameters of the pose method.

    Parameters
    ----------
    method : {"magsac", "usac", "usac_accurate", "ransac", "lmeds"}
        Robust estimator of ``cv2.findEssentialMat``.
    threshold_px : float
        Inlier threshold (epipolar distance, pixels); stricter than the planar method's
        (thesis 5.3, fig. 5.5).
    prob : float
        RANSAC confidence.
    max_iters : int
    prefilter : bool
        Drop gross outliers with the cheap one-point direction RANSAC first (wide
        tolerances), so the 5-point RANSAC needs few iterations.
    prefilter_angle_deg, prefilter_magnitude_tol : float
    min_inliers : int
        Fewer points passing RANSAC and cheirality: flagged sample.
    max_depth : float
        ``recoverPose`` distance threshold in units of |t| (points farther are "at infinity").
    lever_arm : bool
        Report the vehicle-origin velocity (remove omega x r of the mount); the ground point
        under the camera is what the images see best.
    track, sampling : TrackParams, SamplingParams
    """

    method: str = "magsac"
    threshold_px: float = 0.5
    prob: float = 0.999
    max_iters: int = 200
    prefilter: bool = True
    prefilter_angle_deg: float = 8.0
    prefilter_magnitude_tol: float = 0.25
    min_inliers: int = 15
    max_depth: float = 1.0e4
    lever_arm: bool = True
    seed: int = 0
    track: TrackParams = field(default_factory=TrackParams)
    sampling: SamplingParams = field(default_factory=SamplingParams)


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Least-squares plane ``n . X = d`` through (N, 3) points; ``(n, d, rms)``, ``d >= 0``.

    Examples
    --------
    >>> n, d, rms = fit_plane(np.array([[0, 0, 5.0], [1, 0, 5], [0, 1, 5], [1, 1, 5]]))
    >>> np.round(n, 9).tolist(), round(d, 9), round(rms, 9)
    ([0.0, 0.0, 1.0], 5.0, 0.0)
    """
    X = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = X.mean(axis=0)
    _, s, vt = np.linalg.svd(X - c, full_matrices=False)
    n = vt[2]
    d = float(n @ c)
    if d < 0:  # orient the normal away from the camera, so d is the camera's distance
        n, d = -n, -d
    return n, d, float(s[2] / np.sqrt(len(X)))


def relative_pose(n0: np.ndarray, n1: np.ndarray, params: PoseParams = PoseParams(), f_px: float = 500.0):
    """Essential matrix in RANSAC + cheirality on normalised coordinates (N, 2).

    Returns
    -------
    R, t_unit, inliers, X0 : ndarray or None
        ``x1 = R x0 + t`` (OpenCV convention, camera 0 -> camera 1 coordinates), the unit
        translation, the points passing RANSAC and cheirality, and their triangulated
        positions in camera 0 (units of |t|). ``R`` is None when no essential matrix was found.
    """
    thr = params.threshold_px / f_px
    E, mask = cv2.findEssentialMat(n0, n1, np.eye(3), _METHODS[params.method], params.prob, thr, params.max_iters)
    if E is None or E.shape[0] < 3:
        return None, None, np.zeros(len(n0), bool), None
    # Classic RANSAC/LMedS may return several stacked 3x3 solutions: keep the one most points pass.
    best = None
    for k in range(E.shape[0] // 3):
        n_ok, R, t, m2, X = cv2.recoverPose(E[3 * k:3 * k + 3], n0, n1, cameraMatrix=np.eye(3),
                                            distanceThresh=params.max_depth, mask=mask.copy())
        if best is None or n_ok > best[0]:
            best = (n_ok, R, t, m2, X)
    n_ok, R, t, m2, X = best
    inl = m2.ravel() > 0
    X0 = (X[:3] / X[3]).T
    return R, t.ravel(), inl, X0


class PoseOdometry(KeyFrameOdometry):
    """Pose method as a frame-by-frame pipeline (KISS-ICP style)."""

    columns = SAMPLE_COLUMNS

    def __init__(self, K: np.ndarray, dist: np.ndarray, mount: Mount, params: PoseParams = PoseParams()):
        super().__init__(params.track, params.sampling)
        self.K, self.dist, self.mount, self.params = K, dist, mount, params
        self._rng = np.random.default_rng(params.seed)
        cv2.setRNGSeed(params.seed)

    def estimate(self, res: TrackResult, t0_s: float, t1_s: float, image, right):
        p = self.params
        n0 = normalise_px(res.pts0, self.K, self.dist)
        n1 = normalise_px(res.pts1, self.K, self.dist)
        f = float(self.K[0, 0])
        keep = np.ones(len(n0), bool)
        if p.prefilter:
            _, keep = direction_ransac((n1 - n0) * f, p.prefilter_angle_deg, p.prefilter_magnitude_tol, 0.5, 32,
                                       self._rng)
            if np.count_nonzero(keep) < p.min_inliers:
                keep = np.ones(len(n0), bool)
        idx = np.nonzero(keep)[0]
        R, t, inl_sub, X0 = relative_pose(n0[idx], n1[idx], p, f)
        inl = np.zeros(len(n0), bool)
        inl[idx[inl_sub]] = True
        k = int(inl_sub.sum())
        if R is None or k < p.min_inliers:
            return empty_row(t0_s, t1_s, f"too few inliers: {k} < {p.min_inliers} (essential matrix)",
                             len(res), k), inl
        nrm, d, _ = fit_plane(X0[inl_sub])
        if not d > 0:
            return empty_row(t0_s, t1_s, "degenerate: ground plane through the camera", len(res), k), inl
        dt = t1_s - t0_s
        scale_m = self.mount.height_mm / 1000.0 / d  # metres per unit of |t|
        c1 = -R.T @ t  # camera 1 centre in camera 0 coordinates
        rvec, _ = cv2.Rodrigues(R.T)  # camera 1 axes relative to camera 0
        v_cam = c1 * scale_m / dt
        w_cam = rvec.ravel() / dt
        if p.lever_arm:
            v_body, w_body = camera_to_vehicle(v_cam, w_cam, self.mount)
        else:  # velocity of the camera itself
            v_body, w_body = self.mount.R_body_cam @ v_cam, self.mount.R_body_cam @ w_cam
        # residual: RMS epipolar (Sampson) distance of the inliers, in pixels
        E = _skew(t) @ R
        x0 = np.column_stack([n0[inl], np.ones(k)])
        x1 = np.column_stack([n1[inl], np.ones(k)])
        Ex0, Etx1 = x0 @ E.T, x1 @ E
        num = np.einsum("ij,ij->i", x1, Ex0)
        den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
        resid = float(np.sqrt(np.mean(num ** 2 / np.maximum(den, 1e-30))) * f)
        row = motion_row(t0_s, t1_s, v_body, w_body, n_features=len(res), n_inliers=k, residual=resid)
        return row, inl


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def estimate_pose(frames, t_s, camera, mount, params: PoseParams = PoseParams()) -> pd.DataFrame:
    """Pose-method slip angle, scaled velocities and roll/pitch/yaw rates from one camera.

    Parameters and output as :func:`dicvd.sideslip.planar.estimate_planar`; here ``vz_m_s``
    and the rates are measured too, and ``residual`` is the RMS Sampson distance (px).
    The velocities are scaled with the nominal mount height (thesis 5.3).
    """
    K, dist = as_intrinsics(camera)
    odo = PoseOdometry(K, dist, as_mount(mount), params)
    return run_pipeline(odo, frames, t_s)
