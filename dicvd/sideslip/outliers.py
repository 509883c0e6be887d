"""Flag samples that disagree with their neighbours (side-slip outliers).

A sample can pass every per-sample gate (enough RANSAC inliers, a plausible plane) and still be
wrong: on concrete, pose kept a sample at 2.50 deg slip for a true 5 deg with the speed 12 % high
(19 of 23 inliers agreeing on a wrong motion), and one with a 91 deg/s yaw rate at 19 km/h
between samples at 0. The vehicle cannot do that between two samples a few milliseconds apart,
so each good sample is compared with its good neighbours (a Hampel filter: the median of up to
two good samples on each side) in slip angle, speed and, where measured, yaw rate. It is
flagged when it is off that median by more than the largest of

* a floor (``slip_tol_deg``, ``speed_tol`` relative, ``yaw_rate_tol_deg_s``);
* ``n_sigma`` times the run's own scatter about such medians (1.4826 MAD), so noisy runs
  (rough ground, low texture) are not thinned out;
* half the range of the neighbours, so a fast but real change (a slip transition of the gimbal
  test, 150 deg/s) is not taken for a spike.

A sample with a single neighbour is checked against the physical limit on the speed change,
``max_accel_m_s2``, when the change also exceeds the tolerances above.

Example
-------
>>> import pandas as pd
>>> df = pd.DataFrame({"t_s": np.arange(7) * 0.01, "slip_angle_deg": [5, 5, 5, 2.5, 5, 5, 5.0],
...                    "speed_m_s": [5, 5, 5, 5.6, 5, 5, 5.0], "quality_ok": True, "reason": ""})
>>> flag_outliers(df, OutlierParams())["quality_ok"].tolist()
[True, True, True, False, True, True, True]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from dicvd.params import coerce_fields, param

__all__ = ["OutlierParams", "flag_outliers"]

_VALUES = ("vx_m_s", "vy_m_s", "vz_m_s", "speed_m_s", "slip_angle_deg", "roll_rate_deg_s", "pitch_rate_deg_s",
           "yaw_rate_deg_s", "roll_deg", "pitch_deg", "height_mm")


@dataclass(frozen=True)
class OutlierParams:
    """Parameters of :func:`flag_outliers` (see the module docstring).

    Parameters
    ----------
    enabled : bool
    slip_tol_deg, speed_tol, yaw_rate_tol_deg_s : float
        Floors of the tolerance (speed: relative).
    n_sigma : float
        Tolerance in robust standard deviations of the run's residuals.
    max_accel_m_s2 : float
        Largest speed change per second between a run's end sample and its neighbour.
    max_gap_s : float
        Neighbours farther apart in time (between sample centres) are not used.
    """

    enabled: bool = param(True)
    slip_tol_deg: float = param(0.5, gt=0, le=180)
    speed_tol: float = param(0.03, gt=0, le=10)
    yaw_rate_tol_deg_s: float = param(10.0, gt=0, le=10_000)
    n_sigma: float = param(6.0, gt=0, le=1000)
    max_accel_m_s2: float = param(20.0, gt=0, le=10_000)
    max_gap_s: float = param(0.1, gt=0, le=3600)

    def __post_init__(self) -> None:
        coerce_fields(self)


def _robust_sigma(r: np.ndarray) -> float:
    r = r[np.isfinite(r)]
    if len(r) < 5:
        return 0.0
    return float(1.4826 * np.median(np.abs(r - np.median(r))))


def flag_outliers(df: pd.DataFrame, params: OutlierParams = OutlierParams()) -> pd.DataFrame:
    """Flag (in place, and return) the good samples of ``df`` that disagree with their neighbours:
    ``quality_ok`` False, values NaN, ``reason`` ``"outlier: ..."``."""
    p = params
    if not p.enabled or len(df) < 2:
        return df
    good = np.flatnonzero(df["quality_ok"].to_numpy(bool))
    if len(good) < 2:
        return df
    t = df["t_s"].to_numpy(float)[good]
    series = {"slip": (df["slip_angle_deg"].to_numpy(float)[good], p.slip_tol_deg, "deg", False),
              "speed": (df["speed_m_s"].to_numpy(float)[good], p.speed_tol, "m/s", True)}
    if "yaw_rate_deg_s" in df and np.isfinite(df["yaw_rate_deg_s"].to_numpy(float)[good]).all():
        series["yaw rate"] = (df["yaw_rate_deg_s"].to_numpy(float)[good], p.yaw_rate_tol_deg_s, "deg/s", False)
    n = len(good)
    # neighbours: up to two good samples on each side, centres within max_gap_s of the next
    near = np.r_[False, np.diff(t) <= p.max_gap_s]          # sample k joined to k - 1
    run_id = np.cumsum(~near)
    nb = []
    for k in range(n):
        idx = [j for j in (k - 2, k - 1, k + 1, k + 2) if 0 <= j < n and run_id[j] == run_id[k]]
        nb.append(idx)
    reasons: dict[int, str] = {}
    for name, (x, floor, unit, relative) in series.items():
        ref = np.full(n, np.nan)
        span = np.zeros(n)
        for k in range(n):
            if len(nb[k]) >= 2:
                v = x[nb[k]]
                if name == "slip":   # angles: about the sample, over the full circle
                    v = x[k] + (v - x[k] + 180.0) % 360.0 - 180.0
                ref[k], span[k] = np.median(v), np.ptp(v)
        r = x - ref
        if name == "slip":
            r = (r + 180.0) % 360.0 - 180.0
        scale = np.abs(ref) if relative else np.ones(n)
        with np.errstate(invalid="ignore", divide="ignore"):
            sigma = _robust_sigma(r / scale)
        tol = np.maximum(max(floor, p.n_sigma * sigma) * scale, 0.5 * span)
        for k in np.flatnonzero(np.abs(np.nan_to_num(r)) > tol):
            others = ", ".join(f"{v:.3g}" for v in x[nb[k]])
            reasons.setdefault(k, f"outlier: {name} {x[k]:.3g} {unit} is {r[k]:+.3g} {unit} from the median of "
                                  f"its neighbours ({others}; tolerance {tol[k]:.3g})")
        if name == "speed":
            # a sample with a single neighbour: against a physically possible speed change
            for k in range(n):
                if len(nb[k]) == 1:
                    j = nb[k][0]
                    dv = x[k] - x[j]
                    acc = abs(dv) / max(abs(t[k] - t[j]), 1e-9)
                    if acc > p.max_accel_m_s2 and abs(dv) > max(floor, p.n_sigma * sigma) * abs(x[j]):
                        reasons.setdefault(k, f"outlier: speed {x[k]:.3g} m/s changes by {dv:+.3g} m/s from its "
                                              f"neighbour ({acc:.0f} m/s^2 > max_accel_m_s2 {p.max_accel_m_s2:g})")
    if reasons:
        rows = df.index[good[list(reasons)]]
        cols = [c for c in _VALUES if c in df]
        df.loc[rows, cols] = np.nan
        df.loc[rows, "quality_ok"] = False
        df.loc[rows, "reason"] = [reasons[k] for k in reasons]
    return df
