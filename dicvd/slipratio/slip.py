"""Slip ratio, road and tyre speed and the effective rolling radius (thesis section 6.2, eq. 6.9).

Per classified pair, with the road speed on the road plane in both methods: ``v_road_m_s``, the
road cluster mapped onto the road plane with the calibration and the camera's mount (no parallax
there; the thesis stayed in pixels).

``method: rotation`` (default): the tyre cluster's matches put on the tread cylinder (touching
the road at the contact point below the axle), its radius R and turn between the frames fitted
to their reprojection (:func:`dicvd.slipratio.geometry.tread_rotation`):
``v_tyre_m_s = R turn / dt``, the tread surface speed, which the rolling tread carries to the
contact patch. Every tread match counts, however far from the contact line: at the rig's speeds
the tread near the line leaves the view between two frames (it rolls under the tyre).

``method: pixels`` (the thesis): parallax compensation by a RANSAC line of road speed (px/s)
against image row through the road cluster, its first hypothesis the previous pair's line,
refitted by least squares on its inliers and evaluated at the contact row (``v_road_px_s``);
``v_tyre_px_s`` from the tyre cluster, its mean (``tyre: mean``) or a line against the row at the
contact row (``tyre: line``); the pixel scale cancels in the ratio, and
``v_tyre_m_s = v_road_m_s (1 + s)``. It holds where the tread's image speed does not change over
the window (the thesis' side view); on an oblique view it is biased by the tread's perspective.

Then ``slip_ratio = -(v_road - v_tyre) / v_road`` (eq. 6.9), ``rolling_radius_mm = v_tyre / omega``
with the wheel-speed channel over the pair, its trend (a centred moving average over ``trend_s``)
and the oscillation about it.

Every sample carries ``quality_ok`` and a ``reason``; a flagged sample is NaN, never a number.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from dicvd.params import coerce_fields, param
from dicvd.slipratio.classify import ROAD, TYRE
from dicvd.slipratio.geometry import road_points_mm, tread_rotation, undistort_px

__all__ = ["SlipParams", "slip_run", "ransac_line"]


@dataclass(frozen=True)
class SlipParams:
    """Slip settings (``--set slip.tyre=mean``)."""

    line_tol_px_s: float = param(0.02, gt=0, le=10)   # RANSAC inlier band, as a share of the median speed
    line_iters: int = param(100, ge=1, le=100000)
    min_line_inliers: int = param(6, ge=3, le=10000)
    method: str = param("rotation", choices=("rotation", "pixels"))   # see the module's docstring
    tyre: str = param("mean", choices=("mean", "line"))   # pixels method: the tyre cluster's mean or line
    tyre_radius_mm: float = param(float("nan"), gt=0, le=5000, nan="measurements.slip_ratio.tyre_radius_mm")
    fit_scale_px: float = param(0.5, gt=0, le=50)       # rotation fit: soft-l1 scale of the reprojection error
    min_tread_inliers: int = param(6, ge=4, le=10000)
    max_fit_rms_px: float = param(1.0, gt=0, le=100)    # the tread fit's reprojection RMS above this is flagged
    trend_s: float = param(0.25, gt=0, le=3600)        # rolling-radius trend: moving average over this
    max_abs_slip: float = param(1.0, gt=0, le=100)     # |s| above this is flagged (a wrong classification)
    seed: int = param(0, ge=0, le=2**31 - 1)

    def __post_init__(self):
        coerce_fields(self)


def ransac_line(y: np.ndarray, v: np.ndarray, tol: float, iters: int, rng, first=None):
    """Line ``v = a + b y`` by RANSAC (the first hypothesis ``first``), least squares on the inliers.

    Returns ``(a, b, inliers)`` or None when fewer than two distinct rows.
    """
    n = len(y)
    if n < 2 or np.ptp(y) <= 0:
        return None
    best = None
    hyps = [first] if first is not None else []
    for _ in range(iters):
        i, j = rng.choice(n, 2, replace=False)
        if y[i] != y[j]:
            b = (v[j] - v[i]) / (y[j] - y[i])
            hyps.append((v[i] - b * y[i], b))
    for a, b in hyps:
        inl = np.abs(v - (a + b * y)) < tol
        if best is None or inl.sum() > best[2].sum():
            best = (a, b, inl)
    if best is None or best[2].sum() < 2 or np.ptp(y[best[2]]) <= 0:
        return None
    inl = best[2]
    b, a = np.polyfit(y[inl], v[inl], 1)
    inl = np.abs(v - (a + b * y)) < tol       # one refinement with the least-squares line
    if inl.sum() >= 2 and np.ptp(y[inl]) > 0:
        b, a = np.polyfit(y[inl], v[inl], 1)
    return float(a), float(b), inl


def _trend(t: np.ndarray, x: np.ndarray, window_s: float) -> np.ndarray:
    """Centred moving average over ``window_s`` of the finite samples (pandas' time-based rolling)."""
    out = np.full(len(x), np.nan)
    ok = np.isfinite(x) & np.isfinite(t)
    if ok.sum() == 0:
        return out
    idx = np.nonzero(ok)[0]
    idx = idx[np.argsort(t[idx], kind="stable")]   # a change of span can put a sample before its predecessor
    s = pd.Series(x[idx], index=pd.to_timedelta(t[idx] - t[idx][0], unit="s"))
    out[idx] = s.rolling(pd.Timedelta(seconds=window_s), center=True, min_periods=1).mean().to_numpy()
    return out


def slip_run(classified: pd.DataFrame, labels: pd.DataFrame, K: np.ndarray, dist, mount,
             omega_rad_s: np.ndarray | None = None, params: SlipParams = SlipParams()) -> pd.DataFrame:
    """One sample per classified pair.

    Parameters
    ----------
    classified, labels : from :func:`dicvd.slipratio.classify.classify_run`
    K, dist, mount : calibration and contact-camera mount (road speed in m/s)
    omega_rad_s : (n_pairs,) wheel speed over each pair (NaN or None: no rolling radius)

    Returns
    -------
    DataFrame: ``pair, t_s, t0_s, t1_s, contact_row_px, v_road_px_s, v_tyre_px_s, slip_ratio,
    slip_pct, v_road_m_s, v_tyre_m_s, omega_rad_s, rolling_radius_mm, rolling_radius_trend_mm,
    rolling_radius_osc_mm, n_road, n_tyre, n_line_inliers, quality_ok, reason``.
    """
    p = params
    rng = np.random.default_rng(p.seed)
    groups = {j: g for j, g in labels.groupby("pair")} if len(labels) else {}
    prev_line = None
    prev_R = np.nan
    out = []
    om = np.full(len(classified), np.nan) if omega_rad_s is None else np.asarray(omega_rad_s, float)
    for k, c in enumerate(classified.itertuples(index=False)):
        rec = {"pair": c.pair, "t_s": c.t_s, "t0_s": c.t0_s, "t1_s": c.t1_s, "contact_row_px": c.contact_row_px,
               "v_road_px_s": np.nan, "v_tyre_px_s": np.nan, "slip_ratio": np.nan, "v_road_m_s": np.nan,
               "v_tyre_m_s": np.nan, "omega_rad_s": om[k], "rolling_radius_mm": np.nan,
               "n_road": c.n_road, "n_tyre": c.n_tyre, "n_line_inliers": 0, "tread_radius_mm": np.nan,
               "tread_rms_px": np.nan, "n_tread_inliers": 0, "reason": c.reason}
        g = groups.get(c.pair)
        if not c.quality_ok or g is None:
            out.append(rec)
            continue
        lab = g["label"].to_numpy(int)
        u0 = g[["ux0_px", "uy0_px"]].to_numpy(float)
        u1 = g[["ux1_px", "uy1_px"]].to_numpy(float)
        ym = 0.5 * (u0[:, 1] + u1[:, 1])      # a displacement is the velocity at the middle of its path
        v = g["speed_px_s"].to_numpy(float)
        r = lab == ROAD
        yc = float(undistort_px(np.array([[c.column_px, c.contact_row_px]]), K, dist)[0, 1])
        tol = p.line_tol_px_s * float(np.median(v[r]))
        fit = ransac_line(ym[r], v[r], tol, p.line_iters, rng, prev_line)
        if p.method == "rotation" and (fit is None or fit[2].sum() < p.min_line_inliers):
            # the line only gives the thesis' v_road_px_s here: the road speed comes from the plane
            fit = (np.nan, np.nan, np.ones(int(r.sum()), bool))
        if fit is None or fit[2].sum() < p.min_line_inliers:
            rec["reason"] = f"road line fit failed ({0 if fit is None else int(fit[2].sum())} inliers)"
            out.append(rec)
            continue
        a, b, inl = fit
        if np.isfinite(a):
            prev_line = (a, b)
        v_road = a + b * yc
        t = lab == TYRE
        dt = float(c.t1_s - c.t0_s)
        idx = np.nonzero(r)[0][inl]
        P0 = road_points_mm(u0[idx], K, None, mount)
        P1 = road_points_mm(u1[idx], K, None, mount)
        dP = np.nanmedian(P1 - P0, axis=0)       # the road's displacement on its plane
        v_road_m_s = float(np.hypot(*dP)) / dt / 1000.0 if np.all(np.isfinite(dP)) else np.nan
        rec["v_road_px_s"] = a + b * yc
        if p.method == "rotation":
            R0 = c.tread_radius_mm if np.isfinite(getattr(c, "tread_radius_mm", np.nan)) else (
                prev_R if np.isfinite(prev_R) else p.tyre_radius_mm)
            if not np.isfinite(R0) or not np.isfinite(v_road_m_s):
                rec["reason"] = "no tread radius to start the tread fit (give measurements.slip_ratio.tyre_radius_mm)"
                out.append(rec)
                continue
            fit = tread_rotation(u0[t], u1[t], K, mount, R0, v_road_m_s * 1000.0 * dt / R0, p.fit_scale_px)
            if fit is None or fit[2].sum() < p.min_tread_inliers:
                rec["reason"] = (f"tread rotation fit failed ({0 if fit is None else int(fit[2].sum())} inliers "
                                 f"of {int(t.sum())} tyre matches)")
                out.append(rec)
                continue
            R_fit, turn, tin, rms = fit
            if rms > p.max_fit_rms_px or tin.sum() < 0.5 * t.sum():
                rec["reason"] = (f"tread rotation fit: {rms:.2f} px RMS over {int(tin.sum())} of {int(t.sum())} tyre "
                                 f"matches (limit {p.max_fit_rms_px:g} px, half of them): they do not move as a rolling "
                                 "tread (textureless tread, or a wrong classification)")
                out.append(rec)
                continue
            prev_R = R_fit
            v_tyre_m_s = R_fit * turn / dt / 1000.0
            s = -(v_road_m_s - v_tyre_m_s) / v_road_m_s
            if abs(s) > p.max_abs_slip:
                rec["reason"] = f"slip ratio {s:+.2f} beyond +-{p.max_abs_slip:g}: a wrong classification?"
                out.append(rec)
                continue
            rec.update(v_tyre_px_s=np.nan, slip_ratio=s, v_road_m_s=v_road_m_s, v_tyre_m_s=v_tyre_m_s,
                       n_line_inliers=int(inl.sum()), tread_radius_mm=R_fit, tread_rms_px=rms,
                       n_tread_inliers=int(tin.sum()))
            if np.isfinite(om[k]) and om[k] > 0:
                rec["rolling_radius_mm"] = v_tyre_m_s * 1000.0 / om[k]
            out.append(rec)
            continue
        if p.tyre == "line":
            tfit = ransac_line(ym[t], v[t], p.line_tol_px_s * float(np.median(v[t])) * 5, p.line_iters, rng)
            v_tyre = tfit[0] + tfit[1] * yc if tfit is not None else np.nan
        else:
            v_tyre = float(np.mean(v[t]))
        if not (v_road > 0 and np.isfinite(v_tyre)):
            rec["reason"] = f"road speed at the contact row not positive ({v_road:.1f} px/s)"
            out.append(rec)
            continue
        s = -(v_road - v_tyre) / v_road
        if abs(s) > p.max_abs_slip:
            rec["reason"] = f"slip ratio {s:+.2f} beyond +-{p.max_abs_slip:g}: a wrong classification?"
            out.append(rec)
            continue
        rec.update(v_road_px_s=v_road, v_tyre_px_s=v_tyre, slip_ratio=s, v_road_m_s=v_road_m_s,
                   v_tyre_m_s=v_road_m_s * (1.0 + s), n_line_inliers=int(inl.sum()))
        if np.isfinite(om[k]) and om[k] > 0:
            rec["rolling_radius_mm"] = rec["v_tyre_m_s"] * 1000.0 / om[k]
        out.append(rec)
    df = pd.DataFrame(out)
    df["quality_ok"] = df["reason"].fillna("") == ""
    df.loc[~df["quality_ok"], ["v_road_px_s", "v_tyre_px_s", "slip_ratio", "v_road_m_s", "v_tyre_m_s",
                               "rolling_radius_mm", "tread_radius_mm"]] = np.nan
    df["slip_pct"] = 100.0 * df["slip_ratio"]
    df["rolling_radius_trend_mm"] = _trend(df["t_s"].to_numpy(float), df["rolling_radius_mm"].to_numpy(float),
                                           p.trend_s)
    df["rolling_radius_osc_mm"] = df["rolling_radius_mm"] - df["rolling_radius_trend_mm"]
    return df

