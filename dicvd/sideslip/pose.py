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

from dicvd.errors import DicvdError
from dicvd.sideslip.outliers import OutlierParams
from dicvd.sideslip.params import coerce_fields
from dicvd.sideslip.track import (KeyFrameOdometry, SamplingParams, TrackParams, TrackResult, direction_ransac,
                                  normalise_px, track_run)
from dicvd.sideslip.vehicle import (SAMPLE_COLUMNS, Mount, camera_to_vehicle, empty_row, fit_plane, mid_interval,
                                    motion_row)

__all__ = ["PoseParams", "relative_pose", "fit_plane", "pose_sample", "PoseOdometry", "estimate_pose"]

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
    max_normal_deg : float
        The ground plane of the triangulated inliers must be within this angle of the plane
        the mount says the camera looks at. Points on a plane satisfy *two* essential matrices
        (the true one and its planar twin, which swaps the roles of translation and plane
        normal: a vertical velocity as large as the forward one and ~4 deg of pitch per
        sample); when the robust estimator returns the twin, the true solution is recovered
        from the plane's homography (``cv2.decomposeHomographyMat``) and re-checked. 0
        disables the check.
    outliers : OutlierParams
        Samples far from their neighbours are flagged (:mod:`dicvd.sideslip.outliers`).
    track, sampling : TrackParams, SamplingParams
        The tracking this method is meant for. Why 60 px of flow per sample (planar: 10 px):
        the 5-point solution's error is a fixed fraction of a pixel per feature, so the
        direction of travel and above all the rotation improve with the baseline; at 10 px
        the slip RMS was 0.07 deg (5 km/h, 500 fps camera) and the rates tens of deg/s, at
        60 px 0.02-0.03 deg and a few deg/s, with samples still at 35-250 Hz.
    rate_window_s : float
        Roll/pitch/yaw rates over a window of at least this long around each sample (the
        homography rotations of consecutive samples chained, as the stereo method does; the
        window is in ``rate_t0_s``/``rate_t1_s``); 0: each sample's own rotation.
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
    max_normal_deg: float = 25.0
    seed: int = 0
    track: TrackParams = field(default_factory=TrackParams)
    sampling: SamplingParams = field(default_factory=lambda: SamplingParams(min_motion_px=60.0))
    rate_window_s: float = 0.05
    outliers: OutlierParams = field(default_factory=OutlierParams)

    def __post_init__(self) -> None:
        coerce_fields(self)
        if self.method not in _METHODS:
            raise DicvdError(f"PoseParams: method must be one of {sorted(_METHODS)}, got {self.method!r}")
        if not self.threshold_px > 0:
            raise DicvdError(f"PoseParams: threshold_px must be > 0, got {self.threshold_px!r}")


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


def pose_sample(pts0_px: np.ndarray, pts1_px: np.ndarray, t0_s: float, t1_s: float, K: np.ndarray,
                dist: np.ndarray, mount: Mount, params: PoseParams, rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    """One pose-method sample from the correspondences of an interval; ``(row, inliers)``."""
    p = params
    n = len(pts0_px)
    n0 = normalise_px(pts0_px, K, dist)
    n1 = normalise_px(pts1_px, K, dist)
    f = float(K[0, 0])
    keep = np.ones(n, bool)
    if p.prefilter:
        _, keep = direction_ransac((n1 - n0) * f, p.prefilter_angle_deg, p.prefilter_magnitude_tol, 0.5, 32, rng)
        if np.count_nonzero(keep) < p.min_inliers:
            keep = np.ones(n, bool)
    idx = np.nonzero(keep)[0]
    inl = np.zeros(n, bool)
    if len(idx) < 5:
        return empty_row(t0_s, t1_s, f"too few inliers: {len(idx)} < 5 (essential matrix)", n, 0), inl
    R, t, inl_sub, X0 = relative_pose(n0[idx], n1[idx], p, f)
    k = int(inl_sub.sum())
    inl[idx[inl_sub]] = True
    if R is None or k < p.min_inliers:
        return empty_row(t0_s, t1_s, f"too few inliers: {k} < {p.min_inliers} (essential matrix)", n, k), inl
    nrm, d, _ = fit_plane(X0[inl_sub])
    if not d > 0:
        return empty_row(t0_s, t1_s, "degenerate: ground plane through the camera", n, k), inl
    n_exp = -mount.R_body_cam[2]  # camera-frame normal of the nominal ground, pointing away from the camera
    cos_max = np.cos(np.radians(p.max_normal_deg))
    if p.max_normal_deg > 0 and nrm @ n_exp < cos_max:
        twin = _plane_twin(R, t, nrm, d, n_exp, cos_max, n0[idx], n1[idx], inl_sub, p)
        if twin is None:
            ang = float(np.degrees(np.arccos(np.clip(nrm @ n_exp, -1, 1))))
            return empty_row(t0_s, t1_s, f"degenerate: ground plane {ang:.0f} deg from the mount's "
                             f"(> {p.max_normal_deg:g})", n, k), inl
        R, t, inl_sub, X0, nrm, d = twin
        k = int(inl_sub.sum())
        inl = np.zeros(n, bool)
        inl[idx[inl_sub]] = True
        if k < p.min_inliers:
            return empty_row(t0_s, t1_s, f"too few inliers: {k} < {p.min_inliers} (essential matrix)", n, k), inl
    dt = t1_s - t0_s
    scale_m = mount.height_mm / 1000.0 / d  # metres per unit of |t|
    c1 = -R.T @ t  # camera 1 centre in camera 0 coordinates
    rvec, _ = cv2.Rodrigues(R.T)  # camera 1 axes relative to camera 0
    v_cam = c1 * scale_m / dt
    w_cam = rvec.ravel() / dt
    if p.lever_arm:
        v_body, w_body = camera_to_vehicle(v_cam, w_cam, mount)
    else:  # velocity of the camera itself
        v_body, w_body = mount.R_body_cam @ v_cam, mount.R_body_cam @ w_cam
    # The rates from the plane's homography (see _plane_rotation); the essential matrix's own
    # rotation only serves the lever arm above, where its error cancels against the translation's.
    w_h = _plane_rotation(n0[inl], n1[inl], n_exp)
    if w_h is not None:
        w_body = mount.R_body_cam @ w_h / dt
    # The displacement is seen in the vehicle frame at the start of the interval, the sample
    # stands for its middle: turn it by half the interval's yaw (and the chord to the arc).
    v_body = mid_interval(v_body, float(w_body[2]) * dt)
    # residual: RMS epipolar (Sampson) distance of the inliers, in pixels
    E = _skew(t) @ R
    x0 = np.column_stack([n0[inl], np.ones(k)])
    x1 = np.column_stack([n1[inl], np.ones(k)])
    Ex0, Etx1 = x0 @ E.T, x1 @ E
    num = np.einsum("ij,ij->i", x1, Ex0)
    den = Ex0[:, 0] ** 2 + Ex0[:, 1] ** 2 + Etx1[:, 0] ** 2 + Etx1[:, 1] ** 2
    resid = float(np.sqrt(np.mean(num ** 2 / np.maximum(den, 1e-30))) * f)
    row = motion_row(t0_s, t1_s, v_body, w_body, n_features=n, n_inliers=k, residual=resid,
                     _rotvec=tuple(w_body * dt))
    return row, inl


def _plane_rotation(n0: np.ndarray, n1: np.ndarray, n_exp: np.ndarray) -> np.ndarray | None:
    """Rotation vector (camera 1 axes relative to camera 0, camera frame, rad) from the ground
    plane's homography ``H = R + t n^T / d`` of the inliers, or None.

    Why not the essential matrix's rotation: on points of a plane every ``[t']x H`` satisfies the
    epipolar constraints, so E, and with it the split between rotation and translation, is
    ill-conditioned (roll/pitch rates 19 / 45 deg/s RMS at 20 km/h on flat asphalt for a true
    0). The homography is not: its third row carries the roll and pitch directly (1.2 / 3.4
    deg/s per sample), and chained over a rate window (:func:`~dicvd.sideslip.stereo.windowed_rates`)
    the per-frame errors telescope. ``cv2.findHomography`` (least squares and Levenberg-Marquardt
    on the inliers), ``cv2.decomposeHomographyMat``; the solution whose normal is nearest the
    mount's ground normal.
    """
    if len(n0) < 8:
        return None
    H, _ = cv2.findHomography(n0, n1, 0)
    if H is None:
        return None
    _, Rs, _, ns = cv2.decomposeHomographyMat(H, np.eye(3))
    i = int(np.argmax([float(np.ravel(nn) @ n_exp) for nn in ns]))
    rvec, _ = cv2.Rodrigues(Rs[i].T)
    rvec = rvec.ravel()
    # The rotation about the optical axis from the image similarity instead: the decomposition
    # couples it with the tilt of the fitted plane (t n^T / d), which biased the yaw rate by -6 %
    # at 40 km/h under 20 deg/s of cornering; the similarity's tangential flow is free of it.
    M, _ = cv2.estimateAffinePartial2D(n0.astype(np.float32), n1.astype(np.float32), method=cv2.LMEDS,
                                       refineIters=10)
    if M is not None:
        rvec[2] = -float(np.arctan2(M[1, 0], M[0, 0]))
    return rvec


class PoseOdometry(KeyFrameOdometry):
    """Pose method as a frame-by-frame pipeline (KISS-ICP style)."""

    columns = SAMPLE_COLUMNS
    method = "pose"

    def __init__(self, K: np.ndarray, dist: np.ndarray, mount: Mount, params: PoseParams = PoseParams()):
        super().__init__(params.track, params.sampling, K, dist, mount=mount)
        self.K, self.dist, self.mount, self.params = K, dist, mount, params
        self._est_rng = np.random.default_rng(params.seed)
        cv2.setRNGSeed(params.seed)

    def estimate(self, res: TrackResult, t0_s: float, t1_s: float, image, right):
        return pose_sample(res.pts0, res.pts1, t0_s, t1_s, self.K, self.dist, self.mount, self.params,
                           self._est_rng)


def _plane_twin(R, t, nrm, d, n_exp, cos_max, n0, n1, inl, params: PoseParams):
    """The other essential matrix of points on a plane: from the plane homography
    ``H = R + t n^T / d`` (the same for both solutions), its decomposition closest to the
    expected ground normal, then cheirality and triangulation again. None if none fits."""
    H = R + np.outer(t, nrm) / d
    _, Rs, ts, ns = cv2.decomposeHomographyMat(H, np.eye(3))
    score = [float(np.ravel(nn) @ n_exp) for nn in ns]
    i = int(np.argmax(score))
    if score[i] < cos_max or not np.linalg.norm(ts[i]) > 0:
        return None
    E = _skew(np.ravel(ts[i])) @ Rs[i]
    mask = inl.astype(np.uint8).reshape(-1, 1)
    _, R2, t2, m2, X = cv2.recoverPose(E, n0, n1, cameraMatrix=np.eye(3), distanceThresh=params.max_depth, mask=mask)
    inl2 = m2.ravel() > 0
    if inl2.sum() < 3:
        return None
    X0 = (X[:3] / X[3]).T
    nrm2, d2, _ = fit_plane(X0[inl2])
    if not d2 > 0 or nrm2 @ n_exp < cos_max:
        return None
    return R2, t2.ravel(), inl2, X0, nrm2, d2


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def estimate_pose(frames, t_s, camera, mount, params: PoseParams = PoseParams()) -> pd.DataFrame:
    """Pose-method slip angle, scaled velocities and roll/pitch/yaw rates from one camera.

    Parameters and output as :func:`dicvd.sideslip.planar.estimate_planar`; here ``vz_m_s``
    and the rates are measured too, and ``residual`` is the RMS Sampson distance (px).
    The velocities are scaled with the nominal mount height (thesis 5.3).
    """
    from dicvd.sideslip.estimate import estimate_from_tracks

    intervals, tracks = track_run(frames, t_s, camera, params.track, params.sampling, mount=mount)
    return estimate_from_tracks("pose", intervals, tracks, camera, mount, params)
