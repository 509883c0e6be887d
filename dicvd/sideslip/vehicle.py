"""Camera-to-vehicle transform, slip angle and offset calibration from a zero-slip segment.

Every estimator measures the motion of the *camera* (OpenCV frame: x right, y down, z along
the optical axis). This module turns it into the motion of the *vehicle origin* in the vehicle
frame (x forward, y left, z up) with the rig's mounting transform, and computes the slip angle
``atan2(vy, vx)`` over the full circle (no folding: 60 deg and -120 deg come out as such).

The mount follows the rig.yaml / campaign-spec convention (and :class:`dicvd.sim.motion.Mount`):
``height_mm`` above the ground, ``rpy_deg`` rotating camera axes into vehicle axes
(``R_body_cam = Rz(yaw) Ry(pitch) Rx(roll)``), optional ``x_mm``/``y_mm`` offsets of the
optical centre from the vehicle origin. The default ``(180, 0, -90)`` looks straight down with
the top of the image pointing forward.

Example
-------
>>> m = Mount(300.0)
>>> v, w = camera_to_vehicle(np.array([0.0, -10.0, 0.0]), np.zeros(3), m)   # camera moving image-up
>>> np.round(v, 9).tolist(), float(slip_angle_deg(v[0], v[1]))
([10.0, 0.0, 0.0], 0.0)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.mount import Mount, as_mount, rotation_rpy_deg  # noqa: F401 -- re-exported

__all__ = [
    "Mount",
    "as_mount",
    "rotation_rpy_deg",
    "camera_to_vehicle",
    "slip_angle_deg",
    "wrap_deg",
    "OffsetCalibration",
    "calibrate_offset",
    "apply_offset",
    "SAMPLE_COLUMNS",
    "STEREO_COLUMNS",
    "empty_row",
    "fit_plane",
    "mid_interval",
]


def camera_to_vehicle(v_cam_m_s: np.ndarray, omega_cam_rad_s: np.ndarray, mount: Mount):
    """Camera velocity and angular velocity (camera frame) -> vehicle-origin velocity and rates (vehicle frame).

    The camera point moves with ``v_origin + omega x r_cam``; removing the lever-arm term makes
    the slip angle that of the vehicle origin even when roll and pitch swing the camera
    (thesis fig. 5.4). With ``omega = 0`` (planar method) it is a plain rotation.

    Returns
    -------
    v_body_m_s, omega_body_rad_s : ndarray (3,)
    """
    R = mount.R_body_cam
    w = R @ np.asarray(omega_cam_rad_s, dtype=float)
    v = R @ np.asarray(v_cam_m_s, dtype=float) - np.cross(w, mount.t_body_cam_m)
    return v, w


def mid_interval(v_start_m_s: np.ndarray, yaw_rad: float) -> np.ndarray:
    """A displacement velocity seen in the vehicle frame at the start of an interval, in the
    frame at its middle: turned by minus half the interval's yaw ``yaw_rad``, the chord
    lengthened to the arc. Why: a sample stands for the middle of its interval; taken in the
    start frame the slip was biased by ``+omega dt / 2`` while cornering.

    Examples
    --------
    >>> np.round(mid_interval(np.array([1.0, 0.0, 0.0]), np.radians(2.0)), 6).tolist()
    [0.999898, -0.017453, 0.0]
    """
    v = np.asarray(v_start_m_s, dtype=float)
    h = 0.5 * float(yaw_rad)
    if not np.isfinite(h) or h == 0.0:
        return v
    c, s = np.cos(-h), np.sin(-h)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]) * (h / np.sin(h))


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


def contiguous_runs(ok, t0_s, t1_s):
    """Runs ``(i, j)`` (inclusive) of good samples each starting where the previous one ended.

    The mid-interval heading, planar yaw window and stereo rate window are formed over such runs:
    a flagged sample or a gap in time ends one.

    Examples
    --------
    >>> list(contiguous_runs([True, True, False, True], [0, 1, 2, 3], [1, 2, 3, 4]))
    [(0, 1), (3, 3)]
    """
    ok = np.asarray(ok, bool)
    i, n = 0, len(ok)
    while i < n:
        if not ok[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and ok[j + 1] and abs(t0_s[j + 1] - t1_s[j]) < 1e-9:
            j += 1
        yield i, j
        i = j + 1


def slip_angle_deg(vx_m_s, vy_m_s):
    """``degrees(atan2(vy, vx))`` in (-180, 180], positive to the left; NaN where the speed is 0.

    Examples
    --------
    >>> round(float(slip_angle_deg(-0.5, -0.8660254037844386)), 9)
    -120.0
    """
    vx = np.asarray(vx_m_s, dtype=float)
    vy = np.asarray(vy_m_s, dtype=float)
    out = np.degrees(np.arctan2(vy, vx))
    return np.where(np.hypot(vx, vy) > 0, out, np.nan)


def wrap_deg(a_deg):
    """Wrap angles to (-180, 180].

    Examples
    --------
    >>> wrap_deg(np.array([190.0, -180.0, 540.0])).tolist()
    [-170.0, 180.0, 180.0]
    """
    a = np.asarray(a_deg, dtype=float)
    w = np.mod(a + 180.0, 360.0) - 180.0
    return np.where(w == -180.0, 180.0, w)


# ---------------------------------------------------------------------------------------------
# Sample rows
# ---------------------------------------------------------------------------------------------
SAMPLE_COLUMNS = ("t_s", "t0_s", "t1_s", "vx_m_s", "vy_m_s", "vz_m_s", "speed_m_s", "slip_angle_deg",
                  "roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s", "flow_px", "n_features", "n_inliers",
                  "residual", "tracker", "quality_ok", "reason")
STEREO_COLUMNS = SAMPLE_COLUMNS[:11] + ("roll_deg", "pitch_deg", "height_mm") + SAMPLE_COLUMNS[11:]
#: What each sample column means, written into every samples table's metadata
#: (``read_table(path).attrs["meta"]["columns"]``) so the file says it, not only the README.
COLUMN_DOCS = {
    "t_s": "middle of the sample interval [t0_s, t1_s], DAQ clock",
    "vx_m_s": "velocity of the vehicle origin (the mount's reference point on the ground) along x, forward, "
              "in the vehicle frame at the sample's mean heading; mean over the interval",
    "vy_m_s": "the same along y, to the left: vy > 0 is a velocity to the left of the heading",
    "vz_m_s": "the same along z, up (NaN for planar: not observable)",
    "slip_angle_deg": "atan2(vy, vx), positive to the left, over the full circle",
    "roll_rate_deg_s": "body angular velocity about x (positive lowers the right side), over the rate window",
    "pitch_rate_deg_s": "body angular velocity about y (positive lowers the nose), over the rate window",
    "yaw_rate_deg_s": "body angular velocity about z (positive turns left)",
    "roll_deg": "stereo: roll of the rig relative to the plane fitted through the tracked ground points in view "
                "(about the camera's footprint), not to gravity; on paving it follows the setts' local surface",
    "pitch_deg": "stereo: pitch relative to that local ground plane (as roll_deg)",
    "height_mm": "stereo: height of the vehicle origin's camera mount over that local ground plane",
    "quality_ok": "False: every value NaN, the reason says why",
}
_VALUE_COLUMNS = ("vx_m_s", "vy_m_s", "vz_m_s", "speed_m_s", "slip_angle_deg", "roll_rate_deg_s",
                  "pitch_rate_deg_s", "yaw_rate_deg_s", "roll_deg", "pitch_deg", "height_mm")


def empty_row(t0_s: float, t1_s: float, reason: str, n_features: int = 0, n_inliers: int = 0,
              flow_px: float = np.nan, tracker: str = "") -> dict:
    """A flagged sample: every measured value NaN, ``quality_ok`` False and why."""
    row = {"t_s": 0.5 * (t0_s + t1_s), "t0_s": t0_s, "t1_s": t1_s, "flow_px": flow_px, "n_features": n_features,
           "n_inliers": n_inliers, "residual": np.nan, "tracker": tracker, "quality_ok": False, "reason": reason}
    row.update({c: np.nan for c in _VALUE_COLUMNS})
    return row


def motion_row(t0_s: float, t1_s: float, v_body_m_s, omega_body_rad_s, **extra) -> dict:
    """A good sample from the vehicle-frame velocity (m/s) and angular velocity (rad/s)."""
    v = np.asarray(v_body_m_s, dtype=float)
    w = np.degrees(np.asarray(omega_body_rad_s, dtype=float))
    row = {"t_s": 0.5 * (t0_s + t1_s), "t0_s": t0_s, "t1_s": t1_s, "vx_m_s": v[0], "vy_m_s": v[1],
           "vz_m_s": v[2], "speed_m_s": float(np.hypot(v[0], v[1])), "slip_angle_deg": float(slip_angle_deg(v[0], v[1])),
           "roll_rate_deg_s": w[0], "pitch_rate_deg_s": w[1], "yaw_rate_deg_s": w[2], "quality_ok": True, "reason": ""}
    row.update(extra)
    return row


def rows_to_frame(rows: list[dict], columns=SAMPLE_COLUMNS) -> pd.DataFrame:
    extra = [k for k in (rows[0] if rows else {}) if k.startswith("_")]
    df = pd.DataFrame(rows, columns=list(columns) + extra)
    for c in columns:
        if c in ("tracker", "reason"):
            df[c] = df[c].fillna("").astype(str)
        elif c == "quality_ok":
            df[c] = df[c].fillna(False).astype(bool)
        elif c in ("n_features", "n_inliers"):
            df[c] = df[c].fillna(0).astype(np.int64)
        else:
            df[c] = df[c].astype(float)
    return df


# ---------------------------------------------------------------------------------------------
# Offset calibration
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class OffsetCalibration:
    """Mount misalignment found on a zero-slip segment (thesis 5.2: straight line, level road).

    Attributes
    ----------
    slip_offset_deg : float
        Mean measured slip angle over the segment: the yaw misalignment of the camera.
    pitch_offset_deg : float
        ``atan2(mean vz, mean vx)``: the pitch misalignment (vertical velocity leaking from vx).
    n_samples : int
    std_deg : float
        Spread of the slip angle over the segment.
    """

    slip_offset_deg: float = 0.0
    pitch_offset_deg: float = 0.0
    n_samples: int = 0
    std_deg: float = float("nan")


def calibrate_offset(samples: pd.DataFrame, t_start_s: float | None = None, t_end_s: float | None = None,
                     min_samples: int = 3) -> OffsetCalibration:
    """Offsets from the good samples of a zero-slip segment ``[t_start_s, t_end_s]``.

    The slip offset is the direction of the mean velocity vector (robust to speed changes and
    well defined on the full circle), not the mean of the angles.

    Examples
    --------
    >>> df = pd.DataFrame({"t_s": [0.0, 1.0, 2.0], "vx_m_s": [1.0, 2.0, 1.0], "vy_m_s": [0.01, 0.02, 0.01],
    ...                    "vz_m_s": [0.0, 0.0, 0.0], "slip_angle_deg": [0.57, 0.57, 0.57], "quality_ok": True})
    >>> round(calibrate_offset(df).slip_offset_deg, 3)
    0.573
    """
    sel = samples["quality_ok"].astype(bool).to_numpy()
    t = samples["t_s"].to_numpy()
    if t_start_s is not None:
        sel &= t >= t_start_s
    if t_end_s is not None:
        sel &= t <= t_end_s
    seg = samples[sel]
    if len(seg) < min_samples:
        raise DicvdError(f"calibrate_offset: only {len(seg)} good samples in the zero-slip segment "
                         f"[{t_start_s}, {t_end_s}] s (need {min_samples}); choose a longer straight segment")
    vx, vy = seg["vx_m_s"].to_numpy().mean(), seg["vy_m_s"].to_numpy().mean()
    off = float(np.degrees(np.arctan2(vy, vx)))
    pitch = 0.0
    if "vz_m_s" in seg and np.isfinite(seg["vz_m_s"]).all():
        pitch = float(np.degrees(np.arctan2(seg["vz_m_s"].to_numpy().mean(), vx)))
    std = float(np.std(wrap_deg(seg["slip_angle_deg"].to_numpy() - off)))
    return OffsetCalibration(off, pitch, int(len(seg)), std)


def apply_offset(samples: pd.DataFrame, cal: OffsetCalibration) -> pd.DataFrame:
    """Rotate the velocities (and rates) by the calibrated misalignment; returns a new frame.

    A yaw misalignment rotates vx/vy (and roll/pitch rates) about z; the slip angle is
    recomputed from the rotated velocities, so it stays correct over the full circle.
    """
    out = samples.copy()
    a = np.radians(-cal.slip_offset_deg)
    c, s = np.cos(a), np.sin(a)
    vx, vy = out["vx_m_s"].to_numpy(), out["vy_m_s"].to_numpy()
    out["vx_m_s"], out["vy_m_s"] = c * vx - s * vy, s * vx + c * vy
    if cal.pitch_offset_deg and "vz_m_s" in out:
        b = np.radians(cal.pitch_offset_deg)
        vx2, vz = out["vx_m_s"].to_numpy(), out["vz_m_s"].to_numpy()
        # rotate about y so that the mean velocity of the segment is level
        out["vx_m_s"], out["vz_m_s"] = np.cos(b) * vx2 + np.sin(b) * vz, -np.sin(b) * vx2 + np.cos(b) * vz
    if "roll_rate_deg_s" in out:
        p, q = out["roll_rate_deg_s"].to_numpy(), out["pitch_rate_deg_s"].to_numpy()
        out["roll_rate_deg_s"], out["pitch_rate_deg_s"] = c * p - s * q, s * p + c * q
    out["slip_angle_deg"] = slip_angle_deg(out["vx_m_s"].to_numpy(), out["vy_m_s"].to_numpy())
    out["speed_m_s"] = np.hypot(out["vx_m_s"].to_numpy(), out["vy_m_s"].to_numpy())
    return out
