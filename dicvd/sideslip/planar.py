"""Planar slip-angle method (thesis section 5.2): direction of travel of the tracked ground features.

The camera looks down at the road; when the vehicle moves in the road plane the ground moves
in the image as a rigid 2D motion: a translation (the direction of travel) and, while the
vehicle yaws, a rotation about the optical axis. The thesis' RANSAC takes one feature's flow
as the model and averages the group moving with it (within ``angle_tol_deg`` and
``magnitude_tol``; :func:`direction_ransac`). That model has no rotation: under a yaw rate the
flow turns across the image (0.27 deg of yaw per sample at 20 deg/s and 1.5 km/h is 1.9 px at
400 px from the centre on a 10 px flow), the 2 deg test keeps only the features near the drawn
one, and their mean carries the rotation's flow at their place (cornering at 1-2 km/h: -2.3 deg
of bias; the 0.05 s slip transitions of a gimbal test at 1 km/h: 0.18 deg RMS). So here the
RANSAC model is the 2D similarity of the ground points (``cv2.estimateAffinePartial2D``, two
points per hypothesis, least-squares refinement on the inliers), with the old test's tolerance
as a distance. From it: the camera's displacement over the ground, expressed in the camera axes
at the *middle* of the interval (rotated by half the yaw, so it is the direction of the mean
velocity the interval stands for), and the yaw rate. The image motion becomes the camera
velocity with the mount height and the focal length, then the vehicle velocity with the mount
rotation; the slip angle is ``atan2(vy, vx)`` over the full circle.

It assumes planar motion: roll, pitch and heave leak into the result (thesis fig. 5.4), which
the pose and stereo methods correct. Roll and pitch rates are not measured (NaN).

Example
-------
>>> flow = np.tile([[0.0, 12.0]], (50, 1)); flow[:5] = [[9.0, -3.0]]   # 10 % outliers
>>> mean, inl = direction_ransac(flow)
>>> np.round(mean, 6).tolist(), int(inl.sum())
([0.0, 12.0], 45)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.sideslip.outliers import OutlierParams
from dicvd.sideslip.params import coerce_fields
from dicvd.sideslip.track import (KeyFrameOdometry, SamplingParams, TrackParams, TrackResult,
                                  _no_usable, direction_ransac, feed, normalise_px, track_run)
from dicvd.sideslip.vehicle import (SAMPLE_COLUMNS, Mount, camera_to_vehicle, empty_row, motion_row,
                                    rows_to_frame, slip_angle_deg, contiguous_runs)

__all__ = ["PlanarParams", "direction_ransac", "planar_sample", "PlanarOdometry", "estimate_planar", "run_pipeline"]


@dataclass(frozen=True)
class PlanarParams:
    """Parameters of the planar method.

    Parameters
    ----------
    angle_tol_deg, magnitude_tol : float
        RANSAC inlier tolerance, as the thesis' direction and relative length tolerances of a
        flow vector: a feature agrees with the ground's motion when its residual is within
        ``|median flow| * hypot(magnitude_tol, sin(angle_tol_deg))`` (0.6 px on 10 px).
    min_px_tol : float
        Floor of that tolerance in pixels (tiny flows).
    n_hypotheses : int
        RANSAC iterations (two-point similarity model; 64 find a 50 % inlier set with
        certainty 1 - 1e-8).
    min_inliers : int
        Fewer inliers: flagged sample.
    seed : int
        RANSAC random stream (results are reproducible).
    yaw_window_s : float
        Each sample's yaw is taken over a window of at least this long around it
        (:func:`smooth_yaw`); 0: its own.
    outliers : OutlierParams
        Samples far from their neighbours are flagged (:mod:`dicvd.sideslip.outliers`).
    track, sampling : TrackParams, SamplingParams
        The tracking this method is meant for (:func:`estimate_planar` tracks with them;
        :func:`~dicvd.sideslip.estimate.estimate_from_tracks` ignores them). 80 features
        (50 before corners are detected again) rather than the tracker's 120: the one-feature
        direction RANSAC needs far fewer, and planar tracks every frame from 20 km/h on
        (~25 % faster; the acceptance errors are unchanged, 60 features were worse on rough
        ground).
    """

    angle_tol_deg: float = 2.0
    magnitude_tol: float = 0.05
    min_px_tol: float = 0.3
    n_hypotheses: int = 64
    min_inliers: int = 12
    seed: int = 0
    yaw_window_s: float = 0.02
    outliers: OutlierParams = field(default_factory=OutlierParams)
    track: TrackParams = field(default_factory=lambda: TrackParams(max_features=80, min_features=50))
    sampling: SamplingParams = field(default_factory=SamplingParams)

    def __post_init__(self) -> None:
        coerce_fields(self)
        if self.n_hypotheses < 1 or self.min_inliers < 1:
            raise DicvdError(f"PlanarParams: n_hypotheses and min_inliers must be >= 1, got "
                             f"{self.n_hypotheses}, {self.min_inliers}")


def planar_sample(pts0_px: np.ndarray, pts1_px: np.ndarray, t0_s: float, t1_s: float, K: np.ndarray,
                  dist: np.ndarray, mount: Mount, params: PlanarParams, rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    """One planar sample from the correspondences of an interval; ``(row, inliers)``.

    ``rng`` is unused (OpenCV's RANSAC draws from its own fixed seed per call, so the result is
    reproducible); it is kept for the common estimator signature.
    """
    p = params
    n = len(pts0_px)
    f = float(K[0, 0])
    # undistorted, isotropic pixel coordinates about the principal point (normalised * f)
    q0 = normalise_px(pts0_px, K, dist) * f
    q1 = normalise_px(pts1_px, K, dist) * f
    flow = q1 - q0
    if n < 2:
        return empty_row(t0_s, t1_s, f"too few inliers: {n} < {p.min_inliers}", n, 0), np.zeros(n, bool)
    tol = max(p.min_px_tol, float(np.median(np.hypot(flow[:, 0], flow[:, 1])))
              * float(np.hypot(p.magnitude_tol, np.sin(np.radians(p.angle_tol_deg)))))
    M, mask = cv2.estimateAffinePartial2D(q0.astype(np.float32), q1.astype(np.float32), method=cv2.RANSAC,
                                          ransacReprojThreshold=tol, maxIters=int(p.n_hypotheses),
                                          confidence=0.999, refineIters=10)
    inl = np.zeros(n, bool) if mask is None else mask.ravel().astype(bool)
    k = int(np.count_nonzero(inl))
    if M is None or k < p.min_inliers:
        return empty_row(t0_s, t1_s, f"too few inliers: {k} < {p.min_inliers}", n, k), inl
    phi = float(np.arctan2(M[1, 0], M[0, 0]))
    scale = float(np.hypot(M[0, 0], M[1, 0]))
    mean_flow, centroid = flow[inl].mean(axis=0), q0[inl].mean(axis=0)
    dt = t1_s - t0_s
    v_body, w_body = planar_velocity(mean_flow, centroid, scale, phi, dt, f, mount)
    resid_v = q1[inl] - (q0[inl] @ M[:, :2].T + M[:, 2])
    resid = float(np.sqrt(np.mean(np.sum(resid_v ** 2, axis=1))))
    # Only the yaw is seen by a planar fit, and on rough ground it takes up the roll and pitch
    # (6 deg/s RMS on the paving ride): not reported; smoothed over the yaw window
    # (:func:`smooth_yaw`) it serves the displacement's frame and the heading within the run.
    row = motion_row(t0_s, t1_s, v_body, np.full(3, np.nan), n_features=n, n_inliers=k, residual=resid,
                     flow_px=float(np.hypot(*mean_flow)), _rotvec=(np.nan, np.nan, float(w_body[2] * dt)),
                     _planar=(float(mean_flow[0]), float(mean_flow[1]), float(centroid[0]), float(centroid[1]),
                              scale, phi))
    row["vz_m_s"] = np.nan  # not observable from planar flow
    return row, inl


def planar_velocity(mean_flow_px, centroid_px, scale: float, phi_rad: float, dt_s: float, f_px: float,
                    mount: Mount) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle velocity and angular velocity of one planar sample from its similarity
    ``q1 = s R(phi) q0 + t`` (pixels about the principal point), given by the inliers' mean flow
    and centroid (``t = mean_flow - (R - I) centroid``).

    The scale ``s`` is left out (taken as 1): a heave zooms about the principal point only for a
    camera looking straight down, and on the paving ride removing ``(s - 1) centroid`` biased the
    slip by +0.02 deg; the thesis' planar method ignores heave too.

    Camera 1 sits over the ground point ``-R(-phi) t / s`` of frame 0, its axes turned by
    ``-phi`` about the optical axis; the displacement is taken in the axes at the middle of the
    interval (turned by ``-phi / 2``) and the chord lengthened to the arc.
    """
    m, cen = np.asarray(mean_flow_px, float), np.asarray(centroid_px, float)
    t = m - (_rot2(phi_rad) - np.eye(2)) @ cen
    c1 = -_rot2(-phi_rad) @ t
    d_mid = _rot2(0.5 * phi_rad) @ c1
    arc = 1.0 if phi_rad == 0 else (0.5 * phi_rad) / np.sin(0.5 * phi_rad)
    z_m = mount.height_mm / 1000.0
    v_cam = np.array([d_mid[0], d_mid[1], 0.0]) * (z_m / f_px) * arc / dt_s
    w_cam = np.array([0.0, 0.0, -phi_rad]) / dt_s
    return camera_to_vehicle(v_cam, w_cam, mount)


def smooth_yaw(df: pd.DataFrame, window_s: float, f_px: float, mount: Mount) -> pd.DataFrame:
    """Planar samples again with the yaw of each taken over a window of at least ``window_s``
    around it (whole contiguous samples, as the rate windows of
    :func:`~dicvd.sideslip.stereo.windowed_rates`): the total rotation over the window divided
    by its duration, times the sample's own interval.

    Why: on rough ground the similarity's rotation also takes up the ride's roll and pitch
    (6 deg/s RMS of yaw-rate noise on the paving ride at 20 km/h), and a sample's yaw enters its
    velocity's direction through the rotation about the features' centroid and the half-yaw
    frame (slip 0.054 deg RMS against 0.020 for the rotation-free mean flow, at 60 px). Real yaw
    rates change slowly against a 20 ms window; the noise of 10 samples averages down. A sample
    whose own yaw rate departs from its window's by more than 3 robust standard deviations of the
    run's departures (at least 1 deg/s) keeps its own: the yaw changed within the window (a slip
    transition of the gimbal test, 150 deg/s within 50 ms), and the window would blur it.
    """
    from dicvd.sideslip.stereo import _rate_window

    if "_planar" not in df or len(df) < 2 or not window_s > 0:
        return df
    ok = df["quality_ok"].to_numpy(bool).copy()
    geo = [v if isinstance(v, tuple) else None for v in df["_planar"]]
    ok &= np.array([g is not None for g in geo])
    t0, t1 = df["t0_s"].to_numpy(float), df["t1_s"].to_numpy(float)
    v = df[["vx_m_s", "vy_m_s"]].to_numpy(float).copy()
    rot = list(df["_rotvec"])
    for i, j in contiguous_runs(ok, t0, t1):
        tb = np.concatenate([[t0[i]], t1[i:j + 1]])
        dts = np.diff(tb)
        phi = np.array([geo[k][5] for k in range(i, j + 1)])
        cum = np.concatenate([[0.0], np.cumsum(phi)])
        wins = [_rate_window(tb, m, window_s) for m in range(len(phi))]
        smooth = np.array([(cum[b] - cum[a]) / (tb[b] - tb[a]) for a, b in wins])
        # a sample whose own yaw rate departs from the window's beyond the run's scatter keeps its
        # own: the yaw changed within the window (a slip transition), it is not noise
        dev = phi / dts - smooth
        sig = 1.4826 * float(np.median(np.abs(dev - np.median(dev)))) if len(dev) >= 5 else 0.0
        own = np.abs(dev) > max(3.0 * sig, np.radians(1.0))
        for m, k in enumerate(range(i, j + 1)):
            phi_k = phi[m] if own[m] else smooth[m] * dts[m]
            mx, my, cx, cy, sc, _ = geo[k]
            vb, wb = planar_velocity((mx, my), (cx, cy), sc, phi_k, tb[m + 1] - tb[m], f_px, mount)
            v[k] = vb[:2]
            rot[k] = (np.nan, np.nan, float(wb[2] * (tb[m + 1] - tb[m])))
    df["vx_m_s"], df["vy_m_s"] = v[:, 0], v[:, 1]
    df["speed_m_s"] = np.hypot(v[:, 0], v[:, 1])
    df["slip_angle_deg"] = slip_angle_deg(v[:, 0], v[:, 1])
    df["_rotvec"] = rot
    return df


def _rot2(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s], [s, c]])


class PlanarOdometry(KeyFrameOdometry):
    """Planar method as a frame-by-frame pipeline (KISS-ICP style).

    Examples
    --------
    >>> odo = PlanarOdometry(np.array([[500., 0, 160], [0, 500, 120], [0, 0, 1]]), np.zeros(5), Mount(300.0))
    >>> odo.register_frame(np.zeros((240, 320), np.uint8), 0.0)["reason"][:11]
    'textureless'
    """

    columns = SAMPLE_COLUMNS
    method = "planar"

    def __init__(self, K: np.ndarray, dist: np.ndarray, mount: Mount, params: PlanarParams = PlanarParams()):
        super().__init__(params.track, params.sampling, K, dist, mount=mount)
        self.K, self.dist, self.mount, self.params = K, dist, mount, params
        self._est_rng = np.random.default_rng(params.seed)

    def estimate(self, res: TrackResult, t0_s: float, t1_s: float, image, right):
        return planar_sample(res.pts0, res.pts1, t0_s, t1_s, self.K, self.dist, self.mount, self.params,
                             self._est_rng)


def run_pipeline(odo: KeyFrameOdometry, frames, t_s, right_frames=None) -> pd.DataFrame:
    """Feed frames (stack or chunks) through a frame-by-frame pipeline and collect its samples
    (the live route; :func:`estimate_planar` goes through the track table instead)."""
    from dicvd.sideslip.estimate import finish_samples

    df = rows_to_frame(list(feed(odo, frames, t_s, right_frames)), odo.columns)
    df = finish_samples(odo.method, df, odo.params, odo.mount, float(odo.K[0, 0]) if odo.K is not None else None)
    if odo.n_frames < 2:
        raise DicvdError(f"side-slip: {odo.n_frames} frame(s); need at least 2 overlapping frames")
    if not df["quality_ok"].any():
        raise _no_usable(odo.n_frames, list(df["reason"]))
    return df


def estimate_planar(frames, t_s, camera, mount, params: PlanarParams = PlanarParams()) -> pd.DataFrame:
    """Planar slip angle and speed from a ground-facing camera.

    Parameters
    ----------
    frames : ndarray [N, H, W] uint8, or iterable of [n, H, W] chunks (or of (chunk, t_s) pairs)
    t_s : array_like (N,) or None
        Frame times on the DAQ time base.
    camera : object with ``K`` and ``dist`` (sim ``Camera``, a calibration) or ``(K, dist)``
    mount : :class:`~dicvd.sideslip.vehicle.Mount`, dict (rig.yaml ``mount``) or object with
        ``height_mm`` and ``rpy_deg``
    params : PlanarParams

    Returns
    -------
    DataFrame
        One row per sample: ``t_s`` (mid-interval), ``t0_s``, ``t1_s``, ``vx_m_s``,
        ``vy_m_s``, ``vz_m_s`` (NaN), ``speed_m_s``, ``slip_angle_deg``, rates (NaN),
        ``flow_px``, ``n_features``, ``n_inliers``, ``residual`` (px), ``tracker``,
        ``quality_ok``, ``reason``. Flagged samples have NaN values and a reason.

    Raises
    ------
    DicvdError
        Bad input, or no usable sample in the whole run.

    Examples
    --------
    >>> estimate_planar(np.zeros((3, 48, 64), np.uint8), [0, .01, .02], (np.eye(3) * 50, None), Mount(300))
    Traceback (most recent call last):
    ...
    dicvd.errors.DicvdError: side-slip: no usable sample in 3 frames ({'textureless': 3}); check exposure/focus, the texture of the road, or lower sampling.min_motion_px
    """
    from dicvd.sideslip.estimate import estimate_from_tracks

    intervals, tracks = track_run(frames, t_s, camera, params.track, params.sampling, mount=mount)
    return estimate_from_tracks("planar", intervals, tracks, camera, mount, params)
