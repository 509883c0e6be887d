"""Estimation from stored tracks: the second step of track -> estimate (-> compare).

:func:`dicvd.sideslip.track.track_run` turns the frames into two tables (sample intervals and
the correspondences of each good interval, with 3D points for a stereo rig); the expensive
image work ends there. :func:`estimate_from_tracks` runs one method on those tables, so new
estimator parameters (RANSAC thresholds, hypotheses, rate window) rerun in milliseconds per
sample without touching the frames. ``estimate_planar``/``estimate_pose``/``estimate_stereo``
are these two steps in a row.

Example
-------
>>> import numpy as np, pandas as pd
>>> K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
>>> rng = np.random.default_rng(0)
>>> p0 = rng.uniform(50, 400, (40, 2))
>>> iv = pd.DataFrame({"sample": [0], "frame0": [0], "frame1": [1], "t0_s": [0.0], "t1_s": [0.01],
...                    "n_features": [40], "flow_px": [20.0], "tracker": ["lk"], "quality_ok": [True], "reason": [""]})
>>> tr = pd.DataFrame({"sample": 0, "x0_px": p0[:, 0], "y0_px": p0[:, 1], "x1_px": p0[:, 0], "y1_px": p0[:, 1] + 20})
>>> df = estimate_from_tracks("planar", iv, tr, (K, None), {"height_mm": 300})
>>> round(float(df["speed_m_s"].iloc[0]), 6), round(float(df["slip_angle_deg"].iloc[0]), 6) + 0.0
(1.2, 0.0)
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.sideslip.camera import as_intrinsics
from dicvd.sideslip.outliers import flag_outliers
from dicvd.sideslip.planar import PlanarParams, planar_sample
from dicvd.sideslip.pose import PoseParams, pose_sample
from dicvd.sideslip.stereo import StereoParams, as_stereo, stereo_sample, windowed_rates
from dicvd.sideslip.track import INTERVAL_COLUMNS, XYZ_COLUMNS, SamplingParams, TrackParams
from dicvd.sideslip.vehicle import (SAMPLE_COLUMNS, STEREO_COLUMNS, as_mount, empty_row, rows_to_frame,
                                    slip_angle_deg, contiguous_runs)

__all__ = ["METHODS", "PARAMS", "estimate_from_tracks", "finish_samples", "mean_heading", "method_params",
           "tracking_params"]

#: the side-slip methods, in the order of the thesis (5.2, 5.3, 5.4)
METHODS = ("planar", "pose", "stereo")
#: parameter dataclass of each method
PARAMS = {"planar": PlanarParams, "pose": PoseParams, "stereo": StereoParams}

_NEEDED_INTERVALS = ("sample", "t0_s", "t1_s", "quality_ok", "reason")
_NEEDED_TRACKS = ("sample", "x0_px", "y0_px", "x1_px", "y1_px")


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise DicvdError(f"side-slip method {method!r} unknown; use one of {list(METHODS)}")


def method_params(method: str, params=None):
    """The parameters of ``method``: ``params`` itself (its dataclass), a mapping of plain field
    values, or None for the defaults.

    Examples
    --------
    >>> method_params("pose", {"threshold_px": "0.8"}).threshold_px
    0.8
    """
    _check_method(method)
    cls = PARAMS[method]
    if params is None:
        return cls()
    if isinstance(params, cls):
        return params
    if isinstance(params, dict):
        return cls(**params)
    raise DicvdError(f"side-slip method {method!r}: params must be a {cls.__name__} (or a dict of its fields), "
                     f"got {type(params).__name__}")


def tracking_params(method: str, params=None) -> tuple[TrackParams, SamplingParams]:
    """``(TrackParams, SamplingParams)`` the method is meant to be tracked with (its defaults:
    e.g. the stereo method samples at 60 px, planar at 10 px)."""
    p = method_params(method, params)
    return p.track, p.sampling


def finish_samples(method: str, df: pd.DataFrame, params, mount=None, f_px: float | None = None) -> pd.DataFrame:
    """What needs a sample's neighbours, after the per-sample estimates (both the table route and
    the frame-by-frame one): the planar yaw window (with ``mount`` and the focal length
    ``f_px``), the outliers (:func:`~dicvd.sideslip.outliers.flag_outliers`), the mean heading,
    the rate windows (pose, stereo); the private columns are dropped."""
    from dicvd.sideslip.planar import smooth_yaw

    if "_rotvec" not in df.columns:
        df["_rotvec"] = None
    if method == "planar" and mount is not None and f_px:
        smooth_yaw(df, params.yaw_window_s, f_px, mount)
    flag_outliers(df, params.outliers)
    mean_heading(df)
    if method in ("stereo", "pose") and params.rate_window_s > 0:
        windowed_rates(df, params.rate_window_s)
    return df.drop(columns=[c for c in df.columns if c.startswith("_")])


def mean_heading(df: pd.DataFrame) -> pd.DataFrame:
    """Turn each sample's velocity from the vehicle frame at the middle of its interval (half its
    yaw, which the estimators apply) to the frame of its *mean* heading.

    Why: a sample's truth is the mean body-frame velocity over its interval; while the yaw rate
    changes within it (the 0.05 s slip transitions of a gimbal test: 150 deg/s of yaw within a
    20 ms sample at 1 km/h), the heading at the middle of the rotation differs from the mean
    heading by up to 0.7 deg. The yaw of contiguous good samples (``_rotvec[2]``, rad) gives
    the heading at the sample boundaries; a monotone cubic through them
    (``scipy.interpolate.PchipInterpolator``) gives the mean over each interval. A steady yaw
    rate changes nothing (the interpolant is a line).
    """
    from scipy.interpolate import PchipInterpolator

    if "_rotvec" not in df or len(df) < 2:
        return df
    ok = df["quality_ok"].to_numpy(bool).copy()
    t0, t1 = df["t0_s"].to_numpy(float), df["t1_s"].to_numpy(float)
    yaw = np.array([float(v[2]) if isinstance(v, tuple) else np.nan for v in df["_rotvec"]])
    ok &= np.isfinite(yaw)
    vx, vy = df["vx_m_s"].to_numpy(float).copy(), df["vy_m_s"].to_numpy(float).copy()
    for i, j in contiguous_runs(ok, t0, t1):
        if j > i:
            tb = np.concatenate([[t0[i]], t1[i:j + 1]])
            psi = np.concatenate([[0.0], np.cumsum(yaw[i:j + 1])])
            f = PchipInterpolator(tb, psi)
            for m, k in enumerate(range(i, j + 1)):
                mean = float(f.integrate(tb[m], tb[m + 1])) / (tb[m + 1] - tb[m])
                d = mean - 0.5 * (psi[m] + psi[m + 1])
                c, s = np.cos(-d), np.sin(-d)
                vx[k], vy[k] = c * vx[k] - s * vy[k], s * vx[k] + c * vy[k]
    df["vx_m_s"], df["vy_m_s"] = vx, vy
    df["slip_angle_deg"] = slip_angle_deg(vx, vy)
    return df


def _check_tables(method: str, intervals: pd.DataFrame, tracks: pd.DataFrame) -> None:
    miss = [c for c in _NEEDED_INTERVALS if c not in intervals.columns]
    if miss:
        raise DicvdError(f"side-slip {method}: intervals table lacks {miss}; it must come from track_run "
                         f"(columns {list(INTERVAL_COLUMNS)})")
    miss = [c for c in _NEEDED_TRACKS if c not in tracks.columns]
    if miss:
        raise DicvdError(f"side-slip {method}: tracks table lacks {miss}; it must come from track_run")
    if method == "stereo":
        miss = [c for c in XYZ_COLUMNS if c not in tracks.columns]
        if miss:
            raise DicvdError(f"side-slip stereo: the tracks have no 3D points ({miss} missing); track the run "
                             "with the right frames and the stereo rig (track_run(..., right=, rig=))")


def estimate_from_tracks(method: str, intervals: pd.DataFrame, tracks: pd.DataFrame, camera, mount, params=None,
                         rig=None) -> pd.DataFrame:
    """Per-interval samples of ``method`` from the tables of :func:`~dicvd.sideslip.track.track_run`.

    Parameters
    ----------
    method : {"planar", "pose", "stereo"}
    intervals, tracks : DataFrame
        From ``track_run`` (or read back from Parquet).
    camera : object with ``K``/``dist`` or ``(K, dist)``
        The camera the tracks come from (left camera of a stereo rig; may be None for stereo
        when ``rig`` is given).
    mount : Mount, dict ``{height_mm, rpy_deg, xyz_mm}`` or object with ``height_mm``/``rpy_deg``
    params : PlanarParams / PoseParams / StereoParams, dict of their fields, or None (defaults)
        Only the estimator's fields are used (``track``/``sampling`` are the tracking's).
    rig : stereo rig, optional
        Only used for the left intrinsics when ``camera`` is None.

    Returns
    -------
    DataFrame
        One row per interval (flagged intervals as NaN rows with their reason), the columns of
        ``estimate_planar`` / ``estimate_pose`` / ``estimate_stereo``.

    Raises
    ------
    DicvdError
        Unknown method, wrong params type, stereo without 3D points, malformed tables, or no
        usable sample at all.
    """
    _check_method(method)
    p = method_params(method, params)
    _check_tables(method, intervals, tracks)
    m = as_mount(mount)
    if method != "stereo":
        K, dist = as_intrinsics(camera)
    iv = intervals.sort_values("sample", kind="stable").reset_index(drop=True)
    tr = tracks.sort_values("sample", kind="stable")
    samples = tr["sample"].to_numpy()
    xy0 = tr[["x0_px", "y0_px"]].to_numpy(np.float64)
    xy1 = tr[["x1_px", "y1_px"]].to_numpy(np.float64)
    if method == "stereo":
        xyz = tr[list(XYZ_COLUMNS)].to_numpy(np.float64)
    rng = np.random.default_rng(p.seed)
    if method == "pose":
        cv2.setRNGSeed(p.seed)
    get = lambda c, default: iv[c].to_numpy() if c in iv.columns else np.full(len(iv), default)  # noqa: E731
    n_feat, flow, trk = get("n_features", 0), get("flow_px", np.nan), get("tracker", "")
    rows = []
    for k, (s, t0, t1, ok, reason) in enumerate(zip(iv["sample"].to_numpy(), iv["t0_s"].to_numpy(float),
                                                    iv["t1_s"].to_numpy(float), iv["quality_ok"].to_numpy(bool),
                                                    iv["reason"].astype(str).to_numpy())):
        a, b = np.searchsorted(samples, s, "left"), np.searchsorted(samples, s, "right")
        if not ok or b == a:
            why = reason if not ok else "no tracks stored for this interval"
            rows.append(empty_row(t0, t1, why, n_features=int(n_feat[k]), flow_px=float(flow[k]),
                                  tracker=str(trk[k])))
            continue
        if method == "planar":
            row, _ = planar_sample(xy0[a:b], xy1[a:b], t0, t1, K, dist, m, p, rng)
        elif method == "pose":
            row, _ = pose_sample(xy0[a:b], xy1[a:b], t0, t1, K, dist, m, p, rng)
        else:
            row, _ = stereo_sample(xyz[a:b, :3], xyz[a:b, 3:], t0, t1, m, p, rng)
        row.setdefault("flow_px", float(flow[k]))
        row["tracker"] = str(trk[k])
        rows.append(row)
    cols = STEREO_COLUMNS if method == "stereo" else SAMPLE_COLUMNS
    df = rows_to_frame(rows, cols)
    df = finish_samples(method, df, p, m, float(K[0, 0]) if method != "stereo" else None)
    if len(df) and not df["quality_ok"].any():
        counts = df["reason"].str.split(":").str[0].value_counts().to_dict()
        raise DicvdError(f"side-slip {method}: no usable sample from {len(df)} intervals ({counts}); "
                         f"check the {type(p).__name__} thresholds (e.g. min_inliers) or the tracking")
    if not len(df):
        raise DicvdError(f"side-slip {method}: the intervals table is empty; track the run first")
    return df
