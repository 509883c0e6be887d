"""Stereo 3D method (thesis section 5.4): tracked features with 3D points, Arun/Kabsch in RANSAC.

Features are tracked in the left camera as in the planar method. Each feature gets a 3D point
from a *sparse* left -> right match: pyramidal LK from the left to the right image started at
a disparity guess (the feature's previous depth, or the ground plane for new features; ~1.8 ms
instead of a 24-50 ms block-matching disparity map), checked against the epipolar geometry and
triangulated (``cv2.triangulatePoints`` on undistorted normalised coordinates with the rig's
R, T). The rigid motion between the 3D points of the key frame and of the current frame
(``P1 = R P0 + t``, eq. 5.19) is found by Arun's SVD method (eqs 5.20-5.25) inside RANSAC,
then refitted to all inliers; it gives the camera's translation in mm and rotation in deg,
so vx, vy, vz (m/s) and the roll/pitch/yaw rates (deg/s) in real-world units. A plane fitted
to the 3D points gives the roll and pitch angles and the ride height (thesis 5.7).

The Kabsch RANSAC is written by hand and vectorised: all hypotheses' SVDs in one batched
``np.linalg.svd`` and all residuals in one ``einsum`` (~1 ms); no maintained library offers
this in numpy (OpenCV's ``estimateAffine3D`` fits a general affine map; Open3D's RANSAC
registration works on feature-matched point clouds and is far slower).

Why a larger default sampling threshold (60 px): the rotation comes from ~0.1 mm point noise
over a ~0.3 m footprint, so its error per sample is fixed; the rate error is that divided by
the sample interval. 60 px (~35 mm of travel) keeps it well under 0.3 deg/s while samples
still come at 35-110 Hz at 10-40 km/h, far above the 1-2 Hz body modes.

Example
-------
>>> rng = np.random.default_rng(0)
>>> P = rng.normal(size=(60, 3)) * 100 + [0, 0, 300]
>>> R_true = cv2.Rodrigues(np.array([0.01, -0.02, 0.03]))[0]
>>> Q = P @ R_true.T + [5.0, -3.0, 1.0]; Q[:6] += 40.0          # 10 % outliers
>>> R, t, inl, rms = kabsch_ransac(P, Q, 1.0)
>>> bool(np.allclose(R, R_true, atol=1e-9)), np.round(t, 6).tolist(), int(inl.sum())
(True, [5.0, -3.0, 1.0], 54)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.sideslip.planar import run_pipeline
from dicvd.sideslip.pose import fit_plane
from dicvd.sideslip.track import (KeyFrameOdometry, SamplingParams, TrackParams, TrackResult, as_intrinsics,
                                  normalise_px)
from dicvd.sideslip.vehicle import STEREO_COLUMNS, Mount, as_mount, camera_to_vehicle, empty_row, motion_row

__all__ = ["StereoParams", "StereoGeometry", "as_stereo", "kabsch", "kabsch_ransac", "match_stereo",
           "ground_depth_mm", "StereoOdometry", "estimate_stereo", "plane_attitude"]


@dataclass(frozen=True)
class StereoParams:
    """Parameters of the stereo method.

    Parameters
    ----------
    threshold_mm : float
        RANSAC inlier distance ``||P1 - (R P0 + t)||``.
    n_hypotheses : int
        Kabsch RANSAC hypotheses (3-point samples), all evaluated at once.
    refine_iters : int
        Least-squares refits to all inliers after RANSAC (inliers re-taken each time).
    min_inliers : int
    epipolar_max_px : float
        Left-right matches whose triangulated point reprojects further than this are rejected.
    stereo_max_level : int
        Pyramid levels of the left -> right LK (the disparity guess is within a few pixels).
    rate_window_s : float
        Rates are the rotation over a window of this length around each sample
        (:func:`windowed_rates`); 0 gives each sample's own rotation / interval.
    seed : int
    track, sampling : TrackParams, SamplingParams
    """

    threshold_mm: float = 1.0
    n_hypotheses: int = 128
    refine_iters: int = 2
    min_inliers: int = 12
    epipolar_max_px: float = 0.5
    stereo_max_level: int = 2
    rate_window_s: float = 0.05
    seed: int = 0
    track: TrackParams = field(default_factory=lambda: TrackParams(max_features=100, min_features=60))
    sampling: SamplingParams = field(default_factory=lambda: SamplingParams(min_motion_px=60.0))


@dataclass(frozen=True, eq=False)
class StereoGeometry:
    """Calibrated stereo rig: ``X_right = R @ X_left + T`` (``cv2.stereoCalibrate``), T in mm."""

    K1: np.ndarray
    d1: np.ndarray
    K2: np.ndarray
    d2: np.ndarray
    R: np.ndarray
    T_mm: np.ndarray


def as_stereo(rig) -> StereoGeometry:
    """A :class:`StereoGeometry` from a sim ``StereoRig`` (``left``, ``right``, ``R``, ``t_mm``),
    a calibration (``left``/``right`` with ``K``/``dist``, ``R``, ``T``) or a StereoGeometry."""
    if isinstance(rig, StereoGeometry):
        return rig
    try:
        K1, d1 = as_intrinsics(rig.left)
        K2, d2 = as_intrinsics(rig.right)
        R = np.asarray(rig.R, dtype=np.float64).reshape(3, 3)
        T = np.asarray(getattr(rig, "t_mm", None) if hasattr(rig, "t_mm") else rig.T, dtype=np.float64).ravel()
    except AttributeError as e:
        raise DicvdError(f"stereo rig: expected left/right cameras with K and dist, R and T (mm): {e}") from None
    if T.shape != (3,) or not np.linalg.norm(T) > 0:
        raise DicvdError(f"stereo rig: T must be a non-zero 3-vector in mm, got {T.tolist()}")
    return StereoGeometry(K1, d1, K2, d2, R, T)


# ---------------------------------------------------------------------------------------------
# Arun / Kabsch
# ---------------------------------------------------------------------------------------------
def kabsch(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid motion ``Q ~ R P + t`` (Arun et al. 1987; thesis eqs 5.20-5.25).

    Batched: ``P``, ``Q`` of shape (..., N, 3) give ``R`` (..., 3, 3) and ``t`` (..., 3).
    A reflection (det < 0) is turned into the nearest rotation (eq. 5.24).

    Examples
    --------
    >>> P = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    >>> R, t = kabsch(P, P + [1.0, 2.0, 3.0])
    >>> np.round(R, 12).tolist() == np.eye(3).tolist(), np.round(t, 12).tolist()
    (True, [1.0, 2.0, 3.0])
    """
    P = np.asarray(P, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    cp = P.mean(axis=-2, keepdims=True)
    cq = Q.mean(axis=-2, keepdims=True)
    H = np.einsum("...ni,...nj->...ij", P - cp, Q - cq)  # eq. 5.21
    U, _, Vt = np.linalg.svd(H)
    V = np.swapaxes(Vt, -1, -2)
    d = np.sign(np.linalg.det(V @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    D = np.zeros(H.shape)
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    R = V @ D @ np.swapaxes(U, -1, -2)  # eqs 5.23 / 5.24
    t = cq[..., 0, :] - np.einsum("...ij,...j->...i", R, cp[..., 0, :])  # eq. 5.25
    return R, t


def kabsch_ransac(P: np.ndarray, Q: np.ndarray, threshold_mm: float, n_hypotheses: int = 128,
                  refine_iters: int = 2, rng: np.random.Generator | None = None):
    """Rigid motion ``Q ~ R P + t`` robust to outliers; ``(R, t, inliers, rms_mm)``.

    Draws ``n_hypotheses`` 3-point samples, solves them all with one batched :func:`kabsch`,
    scores all residuals ``||Q - (R P + t)||`` at once, keeps the hypothesis with the most
    points within ``threshold_mm`` and refits to its inliers (thesis 5.4.1).
    """
    P = np.asarray(P, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(Q, dtype=np.float64).reshape(-1, 3)
    n = len(P)
    if n < 3:
        return None, None, np.zeros(n, bool), np.nan
    rng = np.random.default_rng(0) if rng is None else rng
    # 3 distinct indices per hypothesis: the first 3 of a random permutation of each row
    idx = np.argpartition(rng.random((n_hypotheses, n)), 3, axis=1)[:, :3]
    R, t = kabsch(P[idx], Q[idx])
    res = np.linalg.norm(Q[None, :, :] - (np.einsum("hij,nj->hni", R, P) + t[:, None, :]), axis=2)
    inl = res <= threshold_mm
    best = int(np.argmax(inl.sum(axis=1)))
    inliers = inl[best]
    Rb, tb = R[best], t[best]
    for _ in range(max(1, refine_iters)):
        if inliers.sum() < 3:
            break
        Rb, tb = kabsch(P[inliers], Q[inliers])
        r = np.linalg.norm(Q - (P @ Rb.T + tb), axis=1)
        inliers = r <= threshold_mm
    r = np.linalg.norm(Q - (P @ Rb.T + tb), axis=1)
    rms = float(np.sqrt(np.mean(r[inliers] ** 2))) if inliers.any() else np.nan
    return Rb, tb, inliers, rms


# ---------------------------------------------------------------------------------------------
# Sparse stereo
# ---------------------------------------------------------------------------------------------
def ground_depth_mm(rays: np.ndarray, mount: Mount, plane: tuple | None = None) -> np.ndarray:
    """Depth guess (Z, mm) along camera rays (N, 3 with z = 1): a plane ``n . X = d`` in the
    camera frame if given, else the flat ground of the mount."""
    if plane is None:
        # ground z_body = 0: (R_body_cam X)_z + h = 0  ->  n = -row 3, d = h
        n, d = -mount.R_body_cam[2], mount.height_mm
    else:
        n, d = plane
    denom = rays @ n
    z = np.where(denom > 1e-6, d / np.maximum(denom, 1e-6), mount.height_mm)
    return z


def match_stereo(left: np.ndarray, right: np.ndarray, pts_px: np.ndarray, depth_mm: np.ndarray,
                 geo: StereoGeometry, params: StereoParams = StereoParams()) -> tuple[np.ndarray, np.ndarray]:
    """3D points (N, 3, mm, left camera frame) of left-image features; ``(X, ok)``.

    The right-image position predicted from ``depth_mm`` starts LK from left to right; the
    match is triangulated and kept when it reprojects within ``epipolar_max_px`` in both views.
    """
    n = len(pts_px)
    X = np.full((n, 3), np.nan)
    if n == 0:
        return X, np.zeros(0, bool)
    nl = normalise_px(pts_px, geo.K1, geo.d1)
    XL = np.column_stack([nl, np.ones(n)]) * np.asarray(depth_mm, dtype=np.float64)[:, None]
    rvec, _ = cv2.Rodrigues(geo.R)
    guess, _ = cv2.projectPoints(XL.reshape(-1, 1, 3), rvec, geo.T_mm, geo.K2, geo.d2)
    tp = params.track
    win = (tp.win_size_px, tp.win_size_px)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, tp.lk_iters, tp.lk_eps)
    pr, st, err = cv2.calcOpticalFlowPyrLK(left, right, np.ascontiguousarray(pts_px, np.float32).reshape(-1, 1, 2),
                                           guess.astype(np.float32), winSize=win, maxLevel=params.stereo_max_level,
                                           criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    pr = pr.reshape(-1, 2)
    ok = st.ravel() == 1
    err = err.ravel()
    if ok.any():
        ok &= err <= min(tp.max_lk_error, tp.lk_error_factor * max(float(np.median(err[ok])), 1.0))
    h, w = right.shape[:2]
    ok &= (pr[:, 0] >= 0) & (pr[:, 0] < w) & (pr[:, 1] >= 0) & (pr[:, 1] < h)
    if not ok.any():
        return X, ok
    nr = normalise_px(pr, geo.K2, geo.d2)
    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P1 = np.hstack([geo.R, geo.T_mm.reshape(3, 1)])
    Xh = cv2.triangulatePoints(P0, P1, nl.T.astype(np.float64), nr.T.astype(np.float64))
    Xt = (Xh[:3] / Xh[3]).T
    # epipolar check: reprojection of the triangulated point into both views (pixels)
    xr = Xt @ geo.R.T + geo.T_mm
    with np.errstate(invalid="ignore", divide="ignore"):
        el = np.hypot(*(Xt[:, :2] / Xt[:, 2:3] - nl).T) * geo.K1[0, 0]
        er = np.hypot(*(xr[:, :2] / xr[:, 2:3] - nr).T) * geo.K2[0, 0]
    ok &= (Xt[:, 2] > 0) & (xr[:, 2] > 0) & (el <= params.epipolar_max_px) & (er <= params.epipolar_max_px)
    X[ok] = Xt[ok]
    return X, ok


def plane_attitude(normal_cam: np.ndarray, mount: Mount) -> tuple[float, float]:
    """(roll_deg, pitch_deg) of the vehicle relative to the ground plane with camera-frame normal
    ``normal_cam`` (pointing from the camera towards the ground).

    The ground's up-normal in the vehicle frame is ``(-sin p, sin r cos p, cos r cos p)`` for
    ``R_world_body = Rz Ry(p) Rx(r)``.
    """
    u = -(mount.R_body_cam @ normal_cam)
    pitch = np.degrees(np.arcsin(np.clip(-u[0], -1.0, 1.0)))
    roll = np.degrees(np.arctan2(u[1], u[2]))
    return float(roll), float(pitch)


class StereoOdometry(KeyFrameOdometry):
    """Stereo 3D method as a frame-by-frame pipeline (KISS-ICP style).

    ``register_frame(left, t_s, right)``; each key feature carries its 3D point, matched once
    when the feature is new and carried over while it is tracked.
    """

    columns = STEREO_COLUMNS

    def __init__(self, geo: StereoGeometry, mount: Mount, params: StereoParams = StereoParams()):
        super().__init__(params.track, params.sampling)
        self.geo, self.mount, self.params = geo, mount, params
        self._rng = np.random.default_rng(params.seed)
        self.key_xyz = np.zeros((0, 3))
        self.key_right: np.ndarray | None = None
        self._plane: tuple | None = None  # last ground plane (camera frame), the depth guess of new features
        self._P1: np.ndarray | None = None

    def register_frame(self, image, t_s, right=None):
        if right is None:
            raise DicvdError("stereo: register_frame needs the right image too")
        return super().register_frame(image, t_s, right)

    def _depth_guess(self, pts_px: np.ndarray) -> np.ndarray:
        nl = normalise_px(pts_px, self.geo.K1, self.geo.d1)
        return ground_depth_mm(np.column_stack([nl, np.ones(len(nl))]), self.mount, self._plane)

    def on_key(self, image, right, kept):
        pts = self.tracker.key_pts
        xyz = np.full((len(pts), 3), np.nan)
        nk = len(kept)
        if nk and self._P1 is not None:
            xyz[:nk] = self._P1[kept]
        new = np.arange(nk, len(pts))
        if len(new):
            X, ok = match_stereo(image, right, pts[new], self._depth_guess(pts[new]), self.geo, self.params)
            xyz[new] = X
        self.key_xyz = xyz
        self.key_right = right
        self._P1 = None

    def estimate(self, res: TrackResult, t0_s: float, t1_s: float, image, right):
        p = self.params
        n = len(res)
        if res.tracker == "lk":
            P0 = self.key_xyz[res.index]
        else:  # SIFT matches are not key features: match them in the key pair now
            P0, _ = match_stereo(self.tracker.key_image, self.key_right, res.pts0, self._depth_guess(res.pts0),
                                 self.geo, p)
        # depth guess for the current frame: the point's key-frame depth (moves by vz dt only)
        z_guess = np.where(np.isfinite(P0[:, 2]), P0[:, 2], self._depth_guess(res.pts1))
        P1, ok1 = match_stereo(image, right, res.pts1, z_guess, self.geo, p)
        self._P1 = P1
        valid = np.isfinite(P0).all(axis=1) & ok1
        vidx = np.nonzero(valid)[0]
        inl = np.zeros(n, bool)
        if len(vidx) < p.min_inliers:
            return empty_row(t0_s, t1_s, f"too few 3D points: {len(vidx)} < {p.min_inliers} (stereo matching)",
                             n, 0), inl
        R, t, inl_v, rms = kabsch_ransac(P0[vidx], P1[vidx], p.threshold_mm, p.n_hypotheses, p.refine_iters,
                                         self._rng)
        k = int(inl_v.sum())
        inl[vidx[inl_v]] = True
        if R is None or k < p.min_inliers:
            return empty_row(t0_s, t1_s, f"too few inliers: {k} < {p.min_inliers} (3D RANSAC)", n, k), inl
        dt = t1_s - t0_s
        c1_mm = -R.T @ t  # camera 1 centre in camera 0 coordinates
        rvec, _ = cv2.Rodrigues(R.T)
        v_body, w_body = camera_to_vehicle(c1_mm / 1000.0 / dt, rvec.ravel() / dt, self.mount)
        # attitude and ride height from planes through the 3D points at both ends of the interval
        n0, d0, _ = fit_plane(P0[inl])
        n1, d1, _ = fit_plane(P1[inl])
        self._plane = (n1, d1)
        r0, p0 = plane_attitude(n0, self.mount)
        r1, p1 = plane_attitude(n1, self.mount)
        row = motion_row(t0_s, t1_s, v_body, w_body, n_features=n, n_inliers=k, residual=rms,
                         roll_deg=0.5 * (r0 + r1), pitch_deg=0.5 * (p0 + p1), height_mm=0.5 * (d0 + d1),
                         _rotvec=tuple(w_body * dt))
        return row, inl


def estimate_stereo(left, right, t_s, rig, mount, params: StereoParams = StereoParams()) -> pd.DataFrame:
    """Stereo 3D slip angle, velocities (m/s), rates (deg/s), roll/pitch (deg) and ride height (mm).

    Parameters
    ----------
    left, right : ndarray [N, H, W] uint8 or iterables of chunks (synchronised pairs)
    t_s : array_like (N,) or None (chunks of (frames, t_s))
    rig : sim ``StereoRig``, a stereo calibration (``left``, ``right``, ``R``, ``T``) or
        :class:`StereoGeometry`; T in mm
    mount : mounting of the left camera (see :class:`~dicvd.sideslip.vehicle.Mount`)
    params : StereoParams

    Returns
    -------
    DataFrame
        As :func:`dicvd.sideslip.planar.estimate_planar` plus ``roll_deg``, ``pitch_deg``
        (vehicle attitude relative to the ground plane under the camera) and ``height_mm``
        (distance of the left optical centre from that plane); ``residual`` is the RMS 3D
        inlier distance (mm).
    """
    odo = StereoOdometry(as_stereo(rig), as_mount(mount), params)
    df = run_pipeline(odo, left, t_s, right)
    if params.rate_window_s > 0:
        windowed_rates(df, params.rate_window_s)
    return df.drop(columns=["_rotvec"], errors="ignore")


def windowed_rates(df: pd.DataFrame, window_s: float) -> pd.DataFrame:
    """Replace each sample's rates by the rotation over a window of about ``window_s`` around it.

    The per-sample relative rotations (``_rotvec``, vehicle frame) are chained into an attitude
    track within each run of good samples; the rate at sample k is the rotation between the
    attitudes at the ends of the window divided by its duration. Why: the rotation of one
    sample carries a per-frame error of ~0.01 deg (the tilt of the 3D points' plane), divided
    by a few ms; chained rotations telescope (one frame's error enters two consecutive samples
    with opposite signs), so over a 50 ms window the error is divided by 50 ms instead. The
    window low-passes the rates at ~1 / window_s (20 Hz at 50 ms; body modes are 1-2 Hz).
    """
    if "_rotvec" not in df or not len(df):
        return df
    ok = df["quality_ok"].to_numpy()
    t0, t1 = df["t0_s"].to_numpy(), df["t1_s"].to_numpy()
    rv = np.array([np.asarray(v, float) if isinstance(v, tuple) else np.full(3, np.nan) for v in df["_rotvec"]])
    rates = df[["roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s"]].to_numpy().copy()
    i = 0
    n = len(df)
    while i < n:
        if not ok[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and ok[j + 1] and abs(t0[j + 1] - t1[j]) < 1e-9:
            j += 1
        # attitude at the sample boundaries of the run i..j: A[0] = I at t0[i], A[m+1] after sample m
        seg = range(i, j + 1)
        A = [np.eye(3)]
        for k in seg:
            A.append(A[-1] @ cv2.Rodrigues(rv[k])[0])  # body rotates by R_k in its own (current) frame
        tb = np.concatenate([[t0[i]], t1[i:j + 1]])
        for m, k in enumerate(seg):
            tc = 0.5 * (t0[k] + t1[k])
            a = int(np.searchsorted(tb, tc - window_s / 2, side="left"))
            b = int(np.searchsorted(tb, tc + window_s / 2, side="right")) - 1
            a, b = min(a, m), max(b, m + 1)
            a, b = max(a, 0), min(b, len(tb) - 1)
            R_ab = A[a].T @ A[b]
            # rotation vector in the frame at a; at 0.1 deg over a window the frame change is negligible
            w = cv2.Rodrigues(R_ab)[0].ravel() / (tb[b] - tb[a])
            rates[k] = np.degrees(w)
        i = j + 1
    df[["roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s"]] = rates
    return df
