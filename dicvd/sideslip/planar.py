"""Planar slip-angle method (thesis section 5.2): direction of travel of the tracked ground features.

The camera looks down at the road; when the vehicle moves in the road plane all features move
in one direction with one speed. RANSAC with a one-feature model (the flow vector of a random
feature) finds the largest group moving together (within ``angle_tol_deg`` in direction and
``magnitude_tol`` in length); the model is then the *mean* of that group's flow (thesis 5.2.1).
The image velocity becomes the camera velocity with the mount height and the focal length,
then the vehicle velocity with the mount rotation; the slip angle is ``atan2(vy, vx)`` over
the full circle.

It assumes planar motion: roll, pitch and heave leak into the result (thesis fig. 5.4), which
the pose and stereo methods correct.

Example
-------
>>> flow = np.tile([[0.0, 12.0]], (50, 1)); flow[:5] = [[9.0, -3.0]]   # 10 % outliers
>>> mean, inl = direction_ransac(flow)
>>> np.round(mean, 6).tolist(), int(inl.sum())
([0.0, 12.0], 45)
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.sideslip.params import coerce_fields
from dicvd.sideslip.track import (KeyFrameOdometry, SamplingParams, TrackParams, TrackResult,
                                  _no_usable, direction_ransac, feed, track_run, undistort_px)
from dicvd.sideslip.vehicle import (SAMPLE_COLUMNS, Mount, camera_to_vehicle, empty_row, motion_row,
                                    rows_to_frame)

__all__ = ["PlanarParams", "direction_ransac", "planar_sample", "PlanarOdometry", "estimate_planar", "run_pipeline"]


@dataclass(frozen=True)
class PlanarParams:
    """Parameters of the planar method.

    Parameters
    ----------
    angle_tol_deg : float
        RANSAC inlier tolerance on the flow direction.
    magnitude_tol : float
        RANSAC inlier tolerance on the flow length, relative.
    min_px_tol : float
        Floor of the vector tolerance in pixels (tiny flows).
    n_hypotheses : int
        RANSAC iterations (one-point model; 64 find a 50 % inlier set with certainty).
    min_inliers : int
        Fewer inliers: flagged sample.
    seed : int
        RANSAC random stream (results are reproducible).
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
    track: TrackParams = field(default_factory=lambda: TrackParams(max_features=80, min_features=50))
    sampling: SamplingParams = field(default_factory=SamplingParams)

    def __post_init__(self) -> None:
        coerce_fields(self)
        if self.n_hypotheses < 1 or self.min_inliers < 1:
            raise DicvdError(f"PlanarParams: n_hypotheses and min_inliers must be >= 1, got "
                             f"{self.n_hypotheses}, {self.min_inliers}")


def planar_sample(pts0_px: np.ndarray, pts1_px: np.ndarray, t0_s: float, t1_s: float, K: np.ndarray,
                  dist: np.ndarray, mount: Mount, params: PlanarParams, rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    """One planar sample from the correspondences of an interval; ``(row, inliers)``."""
    p = params
    n = len(pts0_px)
    u0 = undistort_px(pts0_px, K, dist)
    u1 = undistort_px(pts1_px, K, dist)
    flow = u1 - u0
    mean, inl = direction_ransac(flow, p.angle_tol_deg, p.magnitude_tol, p.min_px_tol, p.n_hypotheses, rng)
    k = int(np.count_nonzero(inl))
    if k < p.min_inliers:
        return empty_row(t0_s, t1_s, f"too few inliers: {k} < {p.min_inliers}", n, k), inl
    dt = t1_s - t0_s
    # A ground point at depth Z moves by -f T / Z when the camera translates by T.
    z_m = mount.height_mm / 1000.0
    v_cam = np.array([-mean[0] * z_m / K[0, 0], -mean[1] * z_m / K[1, 1], 0.0]) / dt
    v_body, _ = camera_to_vehicle(v_cam, np.zeros(3), mount)
    resid = float(np.sqrt(np.mean(np.sum((flow[inl] - mean) ** 2, axis=1))))
    row = motion_row(t0_s, t1_s, v_body, np.full(3, np.nan), n_features=n, n_inliers=k, residual=resid,
                     flow_px=float(np.hypot(*mean)))
    row["vz_m_s"] = np.nan  # not observable from planar flow
    return row, inl


class PlanarOdometry(KeyFrameOdometry):
    """Planar method as a frame-by-frame pipeline (KISS-ICP style).

    Examples
    --------
    >>> odo = PlanarOdometry(np.array([[500., 0, 160], [0, 500, 120], [0, 0, 1]]), np.zeros(5), Mount(300.0))
    >>> odo.register_frame(np.zeros((240, 320), np.uint8), 0.0)["reason"][:11]
    'textureless'
    """

    columns = SAMPLE_COLUMNS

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
    df = rows_to_frame(list(feed(odo, frames, t_s, right_frames)), odo.columns)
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
