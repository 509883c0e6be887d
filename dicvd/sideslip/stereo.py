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
``np.linalg.svd`` and all residuals in one matrix product (~0.5 ms at 300 points); no maintained library offers
this in numpy (OpenCV's ``estimateAffine3D`` fits a general affine map; Open3D's RANSAC
registration works on feature-matched point clouds and is far slower).

Why a larger default sampling threshold (60 px): the rotation comes from ~0.1 mm point noise
over a ~0.3 m footprint, so its error per sample is fixed; the rate error is that divided by
the sample interval. 60 px (~35 mm of travel) keeps samples at 35-110 Hz at 10-40 km/h, far
above the 1-2 Hz body modes, and :func:`windowed_rates` divides the chained rotation by a 50 ms
window.

Rates on Belgian paving (ride gain 5, 20 km/h, 400 features, ~175 3D inliers, Cauchy-weighted
refit; RMS against the body rate over each rate window, measured against the simulator's truth):
0.14/0.10/0.01 deg/s roll/pitch/yaw on the 80 ms test clip and, on 240 ms clips, 0.11-0.21 /
0.15-0.28 / 0.04-0.10 over seeds 0-8 (pooled 0.18/0.22/0.07); at 10 km/h <= 0.16/0.22/0.06
(seeds 0-1), at 40 km/h up to 0.29/0.43/0.16 (samples every 2 frames, 12 per window: more
steps in the chain; sampling at 100 or 140 px did not help). The step that got pitch there
(it was 0.22-0.52 on seeds 0-6) is the float sub-pixel refinement of the left -> right matches
(:func:`dicvd.sideslip._subpixel.refine_matches`, ``TrackParams.stereo_refine_iters``): OpenCV's
LK left a disparity error whose mean followed the sub-pixel phase of the disparity (0.001 to
0.044 px, i.e. ~0.07 mm of depth), and as the body heaves the disparities sweep through those
phases, so the 3D point cloud tilted from frame to frame. The remaining error is the per-point
stereo noise (~0.07 px of disparity, ~0.1 mm of depth, on the low-contrast sett tops) that does
not telescope in the chained rotations because points enter and leave along the direction of
travel (hence pitch > roll); with the true depth at the tracked pixels the same clips give
~0.01/0.13/0.06, that part from the frame-to-frame tracks. Measured and not adopted: a two-frame
stereo bundle adjustment (reprojection error in the four views) instead of Kabsch (worse: 0.48
worst pitch), a run-level generalised Procrustes over the features' repeated 3D observations
(pitch mean 0.21 -> 0.20, roll 0.18 -> 0.14: not worth the complexity), the same refinement on
the frame-to-frame tracks (no gain in the rates), Gaussian-weighted windows, 11 or 21 px stereo
windows, pre-smoothing the images.

Flat asphalt at 20 km/h gives 0.06-0.15/0.19-0.53/0.14-0.17 deg/s (seeds 0-3, 80 ms). The pitch
error is not a bias (its sign changes with the seed): it is mostly the simulator's aliasing.
The clips point-sample the texture (``Imaging`` ``supersample=1``), which leaves each left ->
right match a deterministic depth error that depends on the texture under the feature and on
where the pixel grid samples it (0.045 of the 0.053 mm per point without sensor noise, 0.026 mm
at supersample 4); it changes as the feature moves, so it does not cancel in the chained
rotations. At supersample 2 the same clips gave pitch 0.03-0.17 deg/s at 20 km/h (before the
refinement). The yaw bias (-0.05..-0.17 deg/s at 20 km/h) is not from the stereo match: it stays
with the true 3D points at the tracked pixels, the frame-to-frame tracks carry a rotation about
the optical axis of ~-1.5e-5 rad per sample, and its sign follows the slip's.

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
from dicvd.sideslip.outliers import OutlierParams
from dicvd.sideslip.params import coerce_fields
from dicvd.sideslip.stereomatch import (StereoGeometry, as_stereo, ground_depth_mm, kabsch, kabsch_ransac,
                                        match_stereo)
from dicvd.sideslip.track import KeyFrameOdometry, SamplingParams, TrackParams, TrackResult, track_run
from dicvd.sideslip.vehicle import (STEREO_COLUMNS, Mount, camera_to_vehicle, empty_row, fit_plane, mid_interval,
                                    motion_row, contiguous_runs)

__all__ = ["StereoParams", "StereoGeometry", "as_stereo", "kabsch", "kabsch_ransac", "match_stereo",
           "ground_depth_mm", "stereo_sample", "StereoOdometry", "estimate_stereo", "plane_attitude",
           "windowed_rates"]


@dataclass(frozen=True)
class StereoParams:
    """Parameters of the stereo method.

    Parameters
    ----------
    threshold_mm : float
        RANSAC inlier distance ``||P1 - (R P0 + t)||``. 0.5 mm: on Belgian paving the 3D errors
        have heavy tails (stereo depth error 0.47 mm median, 4 mm at the 90th percentile) and a
        1 mm threshold let them into the rotation (rough-ground rate RMS roll/pitch/yaw
        1.88/1.55/1.31 -> 0.47/1.03/1.03 deg/s); flat ground residuals are ~0.06 mm.
    n_hypotheses : int
        Kabsch RANSAC hypotheses (3-point samples), all evaluated at once. 64: with 30-50 %
        outliers the chance that none is outlier-free is < 1e-4, and the refits decide the
        result (the rates of the nine paving clips are identical with 32, 64 or 128; 128 cost
        ~20 % more estimation time).
    refine_iters : int
        Least-squares refits to all inliers after RANSAC (inliers re-taken each time).
    min_inliers : int
    robust_mm : float
        Scale of the Cauchy weights ``1 / (1 + (r / robust_mm)^2)`` of three reweighted refits
        to the inliers (0: plain least squares). 0.2 mm: on Belgian paving (8 clips, seeds
        0-6) the roll/pitch/yaw rate RMS over the clips went from 0.19/0.36/0.10 to
        0.19/0.33/0.08 deg/s, the worst pitch from 0.63 to 0.52 (measured against truth).
    rate_window_s : float
        Rates are the rotation over a window of this length around each sample
        (:func:`windowed_rates`, which records the window in ``rate_t0_s``/``rate_t1_s``); 0 gives
        each sample's own rotation / interval.
    seed : int
    outliers : OutlierParams
        Samples far from their neighbours are flagged (:mod:`dicvd.sideslip.outliers`).
    track, sampling : TrackParams, SamplingParams
        The tracking this method is meant for (:func:`estimate_stereo` tracks with them, left ->
        right matching included; :func:`~dicvd.sideslip.estimate.estimate_from_tracks` ignores them).
        400 features (300 kept): the rates' error is the per-frame tilt of the 3D points' depth
        errors (~0.1 mm each on Belgian paving, only ~55 % of the features get a 3D point on
        the sett tops), which falls as 1/sqrt(N): on paving (ride gain 5, 20 km/h, 240 ms clips,
        seeds 0-4) the worst roll/pitch rate RMS went from 0.40/0.64 deg/s (200 features, ~80
        3D inliers) to 0.25/0.47 (~175 inliers). 100 -> 200 features took the slip RMS from
        0.055-0.08 to 0.034 deg.
    """

    threshold_mm: float = 0.5
    n_hypotheses: int = 64
    refine_iters: int = 2
    min_inliers: int = 12
    robust_mm: float = 0.2
    rate_window_s: float = 0.05
    outliers: OutlierParams = field(default_factory=OutlierParams)
    seed: int = 0
    track: TrackParams = field(default_factory=lambda: TrackParams(max_features=400, min_features=300))
    sampling: SamplingParams = field(default_factory=lambda: SamplingParams(min_motion_px=60.0))

    def __post_init__(self) -> None:
        coerce_fields(self)
        if not self.threshold_mm > 0:
            raise DicvdError(f"StereoParams: threshold_mm must be > 0, got {self.threshold_mm!r}")
        if self.n_hypotheses < 1 or self.min_inliers < 3:
            raise DicvdError(f"StereoParams: need n_hypotheses >= 1 and min_inliers >= 3, got "
                             f"{self.n_hypotheses}, {self.min_inliers}")


# ---------------------------------------------------------------------------------------------
# Arun / Kabsch
# ---------------------------------------------------------------------------------------------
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


def stereo_sample(P0: np.ndarray, P1: np.ndarray, t0_s: float, t1_s: float, mount: Mount, params: StereoParams,
                  rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    """One stereo sample from the 3D points (N, 3, mm, NaN where unmatched) of an interval's
    features in the key and the tracked frame; ``(row, inliers)``. The row carries ``_rotvec``
    (the vehicle-frame rotation of the interval) for :func:`windowed_rates`."""
    p = params
    P0 = np.asarray(P0, dtype=np.float64).reshape(-1, 3)
    P1 = np.asarray(P1, dtype=np.float64).reshape(-1, 3)
    n = len(P0)
    valid = np.isfinite(P0).all(axis=1) & np.isfinite(P1).all(axis=1)
    vidx = np.nonzero(valid)[0]
    inl = np.zeros(n, bool)
    if len(vidx) < p.min_inliers:
        return empty_row(t0_s, t1_s, f"too few 3D points: {len(vidx)} < {p.min_inliers} (stereo matching)",
                         n, 0), inl
    R, t, inl_v, rms = kabsch_ransac(P0[vidx], P1[vidx], p.threshold_mm, p.n_hypotheses, p.refine_iters, rng)
    k = int(inl_v.sum())
    inl[vidx[inl_v]] = True
    if R is None or k < p.min_inliers:
        return empty_row(t0_s, t1_s, f"too few inliers: {k} < {p.min_inliers} (3D RANSAC)", n, k), inl
    if p.robust_mm > 0:
        # the depth errors have heavy tails (p90 / median ~3): Cauchy-weighted refits (IRLS)
        A, B = P0[inl], P1[inl]
        for _ in range(3):
            r = np.linalg.norm(B - (A @ R.T + t), axis=1)
            R, t = kabsch(A, B, 1.0 / (1.0 + (r / p.robust_mm) ** 2))
    dt = t1_s - t0_s
    c1_mm = -R.T @ t  # camera 1 centre in camera 0 coordinates
    rvec, _ = cv2.Rodrigues(R.T)
    v_body, w_body = camera_to_vehicle(c1_mm / 1000.0 / dt, rvec.ravel() / dt, mount)
    v_body = mid_interval(v_body, float(w_body[2]) * dt)
    # attitude and ride height from planes through the 3D points at both ends of the interval
    n0, d0, _ = fit_plane(P0[inl])
    n1, d1, _ = fit_plane(P1[inl])
    r0, p0 = plane_attitude(n0, mount)
    r1, p1 = plane_attitude(n1, mount)
    row = motion_row(t0_s, t1_s, v_body, w_body, n_features=n, n_inliers=k, residual=rms,
                     roll_deg=0.5 * (r0 + r1), pitch_deg=0.5 * (p0 + p1), height_mm=0.5 * (d0 + d1),
                     _rotvec=tuple(w_body * dt))
    return row, inl


class StereoOdometry(KeyFrameOdometry):
    """Stereo 3D method as a frame-by-frame pipeline (KISS-ICP style).

    ``register_frame(left, t_s, right)``; the tracker gives each feature its 3D point in the
    key frame (carried over from the previous interval's end, matched where new) and in the
    tracked frame. Rates are per sample here; :func:`estimate_stereo` windows them.
    """

    columns = STEREO_COLUMNS
    method = "stereo"

    def __init__(self, geo: StereoGeometry, mount: Mount, params: StereoParams = StereoParams()):
        super().__init__(params.track, params.sampling, geo.K1, geo.d1, geo, mount)
        self.geo, self.mount, self.params = geo, mount, params
        self._est_rng = np.random.default_rng(params.seed)

    def estimate(self, res: TrackResult, t0_s: float, t1_s: float, image, right):
        return stereo_sample(res.xyz0, res.xyz1, t0_s, t1_s, self.mount, self.params, self._est_rng)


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
        inlier distance (mm); ``rate_t0_s``, ``rate_t1_s`` the window the rates cover
        (:func:`windowed_rates`; absent with ``rate_window_s=0``).
    """
    from dicvd.sideslip.estimate import estimate_from_tracks

    geo = as_stereo(rig)
    intervals, tracks = track_run(left, t_s, (geo.K1, geo.d1), params.track, params.sampling, right=right, rig=geo,
                                  mount=mount)
    return estimate_from_tracks("stereo", intervals, tracks, (geo.K1, geo.d1), mount, params, rig=geo)


def _rate_window(tb_s: np.ndarray, m: int, window_s: float) -> tuple[int, int]:
    """Boundaries ``(a, b)`` (indices into the sample boundaries ``tb_s`` of a run) of the rate
    window of sample ``m`` (``tb_s[m]`` to ``tb_s[m + 1]``): the shortest run of whole samples
    around it that spans at least ``window_s``, grown on the side whose next boundary is nearer
    the sample's centre. At the ends of a run it grows inwards instead of being cut short (a
    window cut to half its length doubles the rate error); a run shorter than ``window_s`` is
    one window.

    Examples
    --------
    >>> tb = np.arange(8) * 0.01
    >>> _rate_window(tb, 3, 0.04), _rate_window(tb, 0, 0.04), _rate_window(tb, 6, 0.04)
    ((2, 6), (0, 4), (3, 7))
    """
    tc = 0.5 * (tb_s[m] + tb_s[m + 1])
    a, b = m, m + 1
    last = len(tb_s) - 1
    while tb_s[b] - tb_s[a] < window_s * (1 - 1e-9) and (a > 0 or b < last):
        if a > 0 and (b == last or tc - tb_s[a - 1] <= tb_s[b + 1] - tc):
            a -= 1
        else:
            b += 1
    return a, b


def windowed_rates(df: pd.DataFrame, window_s: float) -> pd.DataFrame:
    """Replace each sample's rates by the rotation over a window of about ``window_s`` around it.

    The per-sample relative rotations (``_rotvec``, vehicle frame) are chained into an attitude
    track within each run of good samples; the rate at sample k is the rotation between the
    attitudes at the ends of the window (whole samples spanning at least ``window_s``,
    :func:`_rate_window`) divided by its duration. Why: the rotation of one
    sample carries a per-frame error of ~0.01 deg (the tilt of the 3D points' plane), divided
    by a few ms; chained rotations telescope (one frame's error enters two consecutive samples
    with opposite signs), so over a 50 ms window the error is divided by 50 ms instead. The
    window low-passes the rates at ~1 / window_s (20 Hz at 50 ms; body modes are 1-2 Hz).

    The window each rate covers is stored in ``rate_t0_s``/``rate_t1_s`` (within the run of
    good samples around it; NaN for flagged samples): a rate is the
    mean body angular velocity over that window, not over ``[t0_s, t1_s]``, and must be compared
    with a reference (gyro, INS, simulator truth) over the same window. On the simulated pave ride
    the body rate changes within a 50 ms window (the ride spline has broadband content), so the
    interval mean differs from the window mean by ~0.3-0.7 deg/s RMS even for exact 3D points.
    """
    if "_rotvec" not in df or not len(df):
        return df
    ok = df["quality_ok"].to_numpy()
    t0, t1 = df["t0_s"].to_numpy(), df["t1_s"].to_numpy()
    rv = np.array([np.asarray(v, float) if isinstance(v, tuple) else np.full(3, np.nan) for v in df["_rotvec"]])
    rates = df[["roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s"]].to_numpy().copy()
    win = np.column_stack([t0, t1]).astype(float)
    win[~ok] = np.nan
    for i, j in contiguous_runs(ok, t0, t1):
        # attitude at the sample boundaries of the run i..j: A[0] = I at t0[i], A[m+1] after sample m
        seg = range(i, j + 1)
        A = [np.eye(3)]
        for k in seg:
            A.append(A[-1] @ cv2.Rodrigues(rv[k])[0])  # body rotates by R_k in its own (current) frame
        tb = np.concatenate([[t0[i]], t1[i:j + 1]])
        for m, k in enumerate(seg):
            a, b = _rate_window(tb, m, window_s)
            R_ab = A[a].T @ A[b]
            # rotation vector in the frame at a; at 0.1 deg over a window the frame change is negligible
            w = cv2.Rodrigues(R_ab)[0].ravel() / (tb[b] - tb[a])
            rates[k] = np.degrees(w)
            win[k] = tb[a], tb[b]
    df[["roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s"]] = rates
    df["rate_t0_s"], df["rate_t1_s"] = win[:, 0], win[:, 1]
    return df
