"""The camera's slip against the traditional one (thesis section 6.3) and against simulator truth.

* traditional slip, eq. 6.1: ``S = -(V - omega R_e) / V`` with the wheel speed omega (encoder or
  speed channel), the rolling radius R_e (the wheel sensor's or profiler's channel, else the
  camera's rolling-radius trend) and the road speed V (GPS or Correvit), each from its own file
  and clock, already on the DAQ clock (ingest applied each sensor's offset or sync), evaluated
  at the camera's sample times;
* the lag between the camera's slip and the traditional one, by cross-correlation of the
  detrended series on the camera's (even) sample grid, with the reason when it is not found;
* errors against the truth of a simulated run.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

__all__ = ["traditional_slip", "slip_lag", "truth_errors"]


def _at(chans: dict, name: str, t: np.ndarray) -> np.ndarray:
    if name not in chans:
        return np.full(len(t), np.nan)
    ts, v = chans[name]
    ok = np.isfinite(ts) & np.isfinite(v)
    if ok.sum() < 2:
        return np.full(len(t), np.nan)
    out = np.interp(t, ts[ok], v[ok])
    out[(t < ts[ok][0]) | (t > ts[ok][-1])] = np.nan
    return out


def traditional_slip(samples: pd.DataFrame, chans: dict, min_speed_m_s: float = 0.5) -> pd.DataFrame:
    """Eq. 6.1 at the camera's sample times, with the brake pressure and the longitudinal force.

    ``chans``: name -> (t_s, values) on the DAQ clock: ``wheel_speed`` (rad/s), ``road_speed``
    (m/s), ``rolling_radius`` (mm), ``force`` (N), ``brake_pressure``.
    """
    t = samples["t_s"].to_numpy(float)
    omega = _at(chans, "wheel_speed", t)
    v = _at(chans, "road_speed", t)
    radius = _at(chans, "rolling_radius", t)
    source = np.where(np.isfinite(radius), "rolling_radius channel", "camera trend")
    cam_r = samples["rolling_radius_trend_mm"].to_numpy(float)
    radius = np.where(np.isfinite(radius), radius, cam_r)
    v_tyre = omega * radius / 1000.0
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(v > min_speed_m_s, -(v - v_tyre) / v, np.nan)
    return pd.DataFrame({"t_s": t, "omega_rad_s": omega, "road_speed_m_s": v, "rolling_radius_mm": radius,
                         "radius_source": source, "v_tyre_trad_m_s": v_tyre, "slip_trad": s,
                         "slip_trad_pct": 100 * s, "brake_pressure": _at(chans, "brake_pressure", t),
                         "fx_N": _at(chans, "force", t)})


def slip_lag(samples: pd.DataFrame, trad: pd.DataFrame, max_lag_s: float) -> dict:
    """Lag of the traditional slip behind the camera's (s, positive: traditional later), by
    cross-correlating the detrended series where both are good; ``reason`` when not found."""
    order = np.argsort(samples["t_s"].to_numpy(float), kind="stable")
    t = samples["t_s"].to_numpy(float)[order]
    a = samples["slip_ratio"].to_numpy(float)[order]
    b = trad["slip_trad"].to_numpy(float)[order]
    ok = np.isfinite(a) & np.isfinite(b)
    out = {"lag_s": None, "corr": None, "n": int(ok.sum()), "reason": ""}
    if ok.sum() < 10:
        out["reason"] = f"too few samples where both are good ({int(ok.sum())} < 10)"
        return out
    dt = float(np.median(np.diff(t)))
    i0, i1 = np.nonzero(ok)[0][[0, -1]]
    tt = t[i0:i1 + 1]
    grid = np.arange(tt[0], tt[-1] + dt / 2, dt)
    ai = np.interp(grid, t[ok], a[ok])
    bi = np.interp(grid, t[ok], b[ok])
    ai = ai - np.polyval(np.polyfit(grid, ai, 1), grid)
    bi = bi - np.polyval(np.polyfit(grid, bi, 1), grid)
    if ai.std() == 0 or bi.std() == 0:
        out["reason"] = "a slip series is a straight line: no lag to find"
        return out
    nmax = int(min(max_lag_s / dt, len(grid) // 3))
    best = None
    for k in range(-nmax, nmax + 1):
        x, y = (ai[:len(ai) - k], bi[k:]) if k >= 0 else (ai[-k:], bi[:len(bi) + k])
        c = float(np.corrcoef(x, y)[0, 1])
        if best is None or c > best[1]:
            best = (k, c)
    out["lag_s"], out["corr"] = best[0] * dt, best[1]
    if abs(best[0]) == nmax:
        out["reason"] = "the correlation peaks at the search bound"
    elif best[1] < 0.5:
        out["reason"] = f"weak correlation ({best[1]:.2f})"
    return out


def truth_errors(samples: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Errors of the good samples against the truth averaged over each pair (frames k, k+1)."""
    tt = truth["t_s"].to_numpy(float)

    def pair_mean(col):
        v = truth[col].to_numpy(float)
        return 0.5 * (np.interp(samples["t0_s"], tt, v) + np.interp(samples["t1_s"], tt, v))

    good = samples["quality_ok"].to_numpy(bool)
    s_true = pair_mean("slip_ratio")
    v_true = pair_mean("v_road_m_s")
    r_true = pair_mean("rolling_radius_mm")
    row_true = pair_mean("contact_row_px") if "contact_row_px" in truth else np.full(len(samples), np.nan)
    e_s = (samples["slip_ratio"].to_numpy(float) - s_true)[good] * 100
    e_v = (samples["v_road_m_s"].to_numpy(float) / v_true - 1)[good] * 100
    e_row = (samples["contact_row_px"].to_numpy(float) - row_true)[good]
    r = samples["rolling_radius_mm"].to_numpy(float)[good]
    rt = r_true[good]
    fin = np.isfinite(r)
    # the change of R_e over the run, about its mean (its absolute level carries the wheel-speed
    # channel's and the scale's bias)
    e_dr = (r[fin] - r[fin].mean()) - (rt[fin] - rt[fin].mean()) if fin.sum() else np.array([np.nan])

    def rms(x):
        x = x[np.isfinite(x)]
        return float(np.sqrt(np.mean(x ** 2))) if len(x) else float("nan")

    def worst(x):
        x = x[np.isfinite(x)]
        return float(np.max(np.abs(x))) if len(x) else float("nan")

    return pd.DataFrame([{
        "samples": len(samples), "good": int(good.sum()),
        "slip_rms_pct_points": rms(e_s), "slip_bias_pct_points": float(np.nanmean(e_s)) if len(e_s) else np.nan,
        "v_road_rms_error_pct": rms(e_v), "v_road_max_error_pct": worst(e_v),
        "contact_row_rms_error_px": rms(e_row), "contact_row_max_error_px": worst(e_row),
        "rolling_radius_change_max_error_mm": worst(e_dr),
        "rolling_radius_bias_mm": float(np.mean(r[fin] - rt[fin])) if fin.sum() else np.nan}])
