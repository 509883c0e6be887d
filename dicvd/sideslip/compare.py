"""Comparison with the reference sensors: Correvit (speed, slip angle) and INS (attitude, rates).

Thesis 5.5: the camera methods and the Correvit S-HR are compared per slip set point with the
RMS, mean and standard deviation of the slip angle (table 5.1) and their errors against the
set point (figs 5.16-5.17); the slip-angle oscillation on Belgian paving is related to the
vertical velocity by their power spectral densities (fig. 5.14).

Inputs are DataFrames with a ``t_s`` column on the DAQ time base:

* camera methods: the output of ``estimate_planar`` / ``estimate_pose`` / ``estimate_stereo``;
* Correvit: ``t_s``, ``speed_m_s``, ``slip_angle_deg`` (:func:`correvit_frame` converts the
  raw km/h + angle log of ``dicvd.sim.sensors.correvit``);
* INS: ``t_s`` and any of ``roll_deg``, ``pitch_deg``, ``roll_rate_deg_s``,
  ``pitch_rate_deg_s``, ``yaw_rate_deg_s``, ``vz_m_s`` (:func:`ins_frame`).

A reference reading stamped ``t`` describes the vehicle at ``t - lag_s`` (processing delay);
:func:`estimate_lag` finds ``lag_s`` by cross-correlating the speeds.

Example
-------
>>> t = np.arange(0, 4, 0.004); v = 5 + np.sin(2 * np.pi * 0.7 * t)
>>> round(estimate_lag(t, v, t, 5 + np.sin(2 * np.pi * 0.7 * (t - 0.012))), 3)
0.012
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import signal

from dicvd.errors import DicvdError
from dicvd.sideslip.params import coerce_fields
from dicvd.sideslip.vehicle import wrap_deg

__all__ = ["correvit_frame", "ins_frame", "LagEstimate", "find_lag", "estimate_lag", "resample_reference",
           "segments_from_setpoints", "CompareParams", "Comparison", "compare", "table_5_1", "slip_vz_psd",
           "truth_errors"]

KMH = 3.6


def correvit_frame(data: pd.DataFrame, clock_offset_s: float = 0.0, time_column: str = "t") -> pd.DataFrame:
    """Correvit log (``t`` sensor clock, ``v`` km/h, ``angle`` deg) -> ``t_s``, ``speed_m_s``, ``slip_angle_deg``.

    Examples
    --------
    >>> correvit_frame(pd.DataFrame({"t": [0.0], "v": [36.0], "angle": [2.0]}), 0.5).values.tolist()
    [[0.5, 10.0, 2.0]]
    """
    for c in (time_column, "v", "angle"):
        if c not in data:
            raise DicvdError(f"correvit: no column {c!r}; columns are {list(data.columns)}")
    return pd.DataFrame({"t_s": data[time_column].to_numpy(float) + clock_offset_s,
                         "speed_m_s": data["v"].to_numpy(float) / KMH,
                         "slip_angle_deg": data["angle"].to_numpy(float)})


def ins_frame(data: pd.DataFrame, clock_offset_s: float = 0.0, time_column: str = "t") -> pd.DataFrame:
    """INS log (``t``, ``roll``, ``pitch``, ``yaw``, ``*_rate``, ``vx``..) -> unit-suffixed columns on DAQ time."""
    if time_column not in data:
        raise DicvdError(f"ins: no column {time_column!r}; columns are {list(data.columns)}")
    out = {"t_s": data[time_column].to_numpy(float) + clock_offset_s}
    for src, dst in (("roll", "roll_deg"), ("pitch", "pitch_deg"), ("yaw", "yaw_deg"),
                     ("roll_rate", "roll_rate_deg_s"), ("pitch_rate", "pitch_rate_deg_s"),
                     ("yaw_rate", "yaw_rate_deg_s"), ("vx", "vx_m_s"), ("vy", "vy_m_s"), ("vz", "vz_m_s")):
        if src in data:
            out[dst] = data[src].to_numpy(float)
    return pd.DataFrame(out)


def _check_time(df: pd.DataFrame, name: str, min_n: int = 2) -> np.ndarray:
    if "t_s" not in df:
        raise DicvdError(f"{name}: no 't_s' column (DAQ time base); columns are {list(df.columns)}")
    t = df["t_s"].to_numpy(float)
    if len(t) < min_n or np.any(np.diff(t) <= 0):
        raise DicvdError(f"{name}: 't_s' must hold >= {min_n} strictly increasing times")
    return t


def _interp(t_new, t, x):
    """Linear interpolation that keeps NaN gaps (a sample next to a NaN becomes NaN)."""
    x = np.asarray(x, float)
    good = np.isfinite(x)
    if good.sum() < 2:
        return np.full(np.shape(t_new), np.nan)
    y = np.interp(t_new, t[good], x[good], left=np.nan, right=np.nan)
    # drop values interpolated across a gap in the reference (blanked Correvit angle)
    frac_bad = np.interp(t_new, t, (~good).astype(float), left=1.0, right=1.0)
    return np.where(frac_bad > 0, np.nan, y)


@dataclass(frozen=True)
class LagEstimate:
    """Result of :func:`find_lag`.

    Attributes
    ----------
    lag_s : float
        The lag found (NaN when none could be found).
    ok : bool
        False when the correlation does not determine the lag: ``reason`` says why.
    reason : str
    peak_corr : float
        Correlation of the linearly detrended signals at the peak (1 = same shape).
    """

    lag_s: float
    ok: bool
    reason: str = ""
    peak_corr: float = float("nan")


def find_lag(t_method_s, x_method, t_ref_s, x_ref, max_lag_s: float = 0.1, dt_s: float | None = None,
             min_corr: float = 0.5) -> LagEstimate:
    """Lag (s) of the reference behind the method, ``x_ref(t) ~ x_method(t - lag)``, and whether
    the signals determine it.

    Both signals are interpolated onto one uniform grid (``dt_s``: the reference's median
    step) and correlated over the overlap at every lag within ``+-max_lag_s``; the peak is
    refined by a parabola through its neighbours. Each overlap is detrended (least-squares
    line removed) before the Pearson correlation: a straight line shifted in time is still a
    straight line, so a linear speed ramp correlates perfectly at *every* lag and its peak is
    decided by the noise (it came out at the search bound, 0.1 s for a true 4 ms). Only the
    variation beyond a line carries the lag. The lag is not determined (``ok`` False) when

    * the signals are too short or constant;
    * the detrended signals correlate by less than ``min_corr`` at the peak (the variation
      within the window is noise: a ramp or a steady speed), or
    * the peak lies at the search bound (the true lag may be beyond it) or is not a maximum.
    """
    tm, xm = np.asarray(t_method_s, float), np.asarray(x_method, float)
    tr, xr = np.asarray(t_ref_s, float), np.asarray(x_ref, float)
    okm, okr = np.isfinite(xm) & np.isfinite(tm), np.isfinite(xr) & np.isfinite(tr)
    tm, xm, tr, xr = tm[okm], xm[okm], tr[okr], xr[okr]
    if len(tm) < 4 or len(tr) < 4:
        return LagEstimate(np.nan, False, f"need at least 4 finite samples in both signals (have {len(tm)} "
                           f"and {len(tr)})")
    dt = float(np.median(np.diff(tr))) if dt_s is None else float(dt_s)
    lo, hi = max(tm[0], tr[0]), min(tm[-1], tr[-1])
    if hi - lo < 4 * max_lag_s:
        return LagEstimate(np.nan, False, f"overlap {max(hi - lo, 0.0):.3f} s too short for +-{max_lag_s} s "
                           "of lag")
    g = np.arange(lo, hi, dt)
    a = np.interp(g, tm, xm)
    b = np.interp(g, tr, xr)
    if not (np.std(a) > 0 and np.std(b) > 0):
        return LagEstimate(np.nan, False, "a signal is constant (no speed change to correlate); drive a "
                           "speed change or give the lag")
    kmax = int(np.ceil(max_lag_s / dt))
    lags = np.arange(-kmax, kmax + 1)
    c = np.empty(len(lags))
    for i, L in enumerate(lags):
        x, y = (a[:len(a) - L], b[L:]) if L >= 0 else (a[-L:], b[:len(b) + L])
        # Pearson over the overlap only (a raw correlation sum shrinks with the overlap and
        # would pull the peak towards zero lag), after scipy's linear detrend.
        x, y = signal.detrend(x), signal.detrend(y)
        c[i] = np.dot(x, y) / max(np.sqrt(np.dot(x, x) * np.dot(y, y)), 1e-300)
    k = int(np.argmax(c))
    peak = float(c[k])
    if peak < min_corr:
        return LagEstimate(np.nan, False, f"flat correlation: beyond a straight-line trend the signals "
                           f"correlate by only {peak:.2f} (< {min_corr:g}) at best; the speed varies too little "
                           "within the window (a linear ramp or a steady speed) to find a lag", peak)
    if k == 0 or k == len(c) - 1:
        return LagEstimate(np.nan, False, f"correlation peak at the search bound ({lags[k] * dt:+.3f} s of "
                           f"+-{max_lag_s:g} s): the lag is not bracketed", peak)
    den = c[k - 1] - 2 * c[k] + c[k + 1]
    if not den < 0:
        return LagEstimate(np.nan, False, "flat correlation peak (no curvature)", peak)
    off = 0.5 * (c[k - 1] - c[k + 1]) / den
    return LagEstimate(float((lags[k] + off) * dt), True, "", peak)


def estimate_lag(t_method_s, x_method, t_ref_s, x_ref, max_lag_s: float = 0.1, dt_s: float | None = None,
                 min_corr: float = 0.5) -> float:
    """Lag (s) of the reference behind the method: ``x_ref(t) ~ x_method(t - lag)``
    (:func:`find_lag`); raises :class:`~dicvd.errors.DicvdError` with the reason when the
    signals do not determine it."""
    r = find_lag(t_method_s, x_method, t_ref_s, x_ref, max_lag_s, dt_s, min_corr)
    if not r.ok:
        raise DicvdError(f"estimate_lag: {r.reason}")
    return r.lag_s


def resample_reference(ref: pd.DataFrame, t_s, lag_s: float = 0.0, columns=None) -> pd.DataFrame:
    """Reference values for the vehicle at times ``t_s`` (read at ``t_s + lag_s``)."""
    tr = _check_time(ref, "reference")
    cols = [c for c in ref.columns if c != "t_s"] if columns is None else [c for c in columns if c in ref]
    tq = np.asarray(t_s, float) + lag_s
    return pd.DataFrame({c: _interp(tq, tr, ref[c].to_numpy(float)) for c in cols})


def segments_from_setpoints(levels, hold_s: float, transition_s: float, t0_s: float = 0.0,
                            margin_s: float = 0.0) -> pd.DataFrame:
    """Set-point segments (``segment``, ``setpoint_deg``, ``t_start_s``, ``t_end_s``) of a set-point run.

    Examples
    --------
    >>> segments_from_setpoints([0, 2], 1.0, 0.5).values.tolist()
    [['0 deg', 0.0, 0.0, 1.0], ['2 deg', 2.0, 1.5, 2.5]]
    """
    rows = []
    for i, lv in enumerate(levels):
        a = t0_s + i * (hold_s + transition_s)
        rows.append({"segment": f"{lv:g} deg", "setpoint_deg": float(lv), "t_start_s": a + margin_s,
                     "t_end_s": a + hold_s - margin_s})
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class CompareParams:
    """Parameters of :func:`compare`.

    Parameters
    ----------
    estimate_lag : bool
        Estimate each reference's lag by cross-correlating speeds (Correvit) / yaw rates
        (INS); otherwise use ``correvit_lag_s`` / ``ins_lag_s``. Where the signals do not
        determine the lag (:func:`find_lag`: a linear ramp, a steady speed, a peak at the
        bound, a short run) the configured lag is used and the lags table says why.
    max_lag_s : float
    correvit_lag_s, ins_lag_s : float
        Lag beyond the reference's clock offset (which ingest has already applied).
    min_lag_corr : float
        Least correlation of the detrended signals at the peak for a lag to count as found.
    """

    estimate_lag: bool = True
    max_lag_s: float = 0.1
    correvit_lag_s: float = 0.0
    ins_lag_s: float = 0.0
    min_lag_corr: float = 0.5

    def __post_init__(self) -> None:
        coerce_fields(self)


@dataclass(frozen=True, eq=False)
class Comparison:
    """Results of :func:`compare`.

    Attributes
    ----------
    table : DataFrame
        Long format: one row per (segment, source) with ``n``, ``slip_rms_deg``,
        ``slip_mean_deg``, ``slip_std_deg`` (table 5.1), ``slip_rms_error_deg``,
        ``slip_mean_error_deg`` (figs 5.16-5.17, against the set point),
        ``speed_mean_m_s``, ``speed_error_pct`` and ``speed_rms_error_m_s`` (against the
        Correvit speed; NaN for the Correvit itself).
    lags : DataFrame
        ``source``, ``reference``, ``lag_s`` (the lag used), ``estimated`` (found by
        correlation) and ``reason`` (why the configured lag was used instead; empty when found
        or not asked for). The table's method rows carry the Correvit lag as ``lag_s`` and
        that reason as ``lag_note``.
    aligned : dict of DataFrame
        Per method: its samples with ``ref_speed_m_s``, ``ref_slip_angle_deg`` (Correvit at
        the same vehicle times) and ``ins_*`` columns.
    ins_errors : DataFrame
        Per method and INS quantity: ``rms_error``, ``mean_error``, ``n``.
    """

    table: pd.DataFrame
    lags: pd.DataFrame
    aligned: dict = field(default_factory=dict)
    ins_errors: pd.DataFrame = field(default_factory=pd.DataFrame)


def _stats(x: np.ndarray, setpoint: float) -> dict:
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"n": 0, "slip_rms_deg": np.nan, "slip_mean_deg": np.nan, "slip_std_deg": np.nan,
                "slip_rms_error_deg": np.nan, "slip_mean_error_deg": np.nan}
    e = wrap_deg(x - setpoint)
    return {"n": int(len(x)), "slip_rms_deg": float(np.sqrt(np.mean(x ** 2))), "slip_mean_deg": float(np.mean(x)),
            "slip_std_deg": float(np.std(x)), "slip_rms_error_deg": float(np.sqrt(np.mean(e ** 2))),
            "slip_mean_error_deg": float(np.mean(e))}


def _lag(params: CompareParams, configured_s: float, key: str, tm, xm, tr, xr, what: str):
    """``(lag_s, estimated, reason)``: the correlation's lag when it is determined, else the
    configured one with the reason (also when the run is too short to correlate)."""
    if not params.estimate_lag:
        return configured_s, False, ""
    r = find_lag(tm, xm, tr, xr, params.max_lag_s, min_corr=params.min_lag_corr)
    if r.ok:
        return r.lag_s, True, ""
    return configured_s, False, f"{what} lag not found ({r.reason}); used {key}={configured_s:g}"


def compare(methods: dict, correvit: pd.DataFrame | None = None, ins: pd.DataFrame | None = None,
            segments: pd.DataFrame | None = None, params: CompareParams = CompareParams()) -> Comparison:
    """Align the camera methods with the Correvit and the INS, and tabulate per segment.

    Parameters
    ----------
    methods : dict name -> DataFrame
        Camera-method samples (flagged samples are ignored).
    correvit, ins : DataFrame or None
        References on the DAQ time base (see the module docstring).
    segments : DataFrame or None
        ``segment``, ``setpoint_deg``, ``t_start_s``, ``t_end_s`` (e.g.
        :func:`segments_from_setpoints`); None: the whole run, set point = NaN.
    params : CompareParams

    Returns
    -------
    Comparison
    """
    if not methods:
        raise DicvdError("compare: no camera method given")
    good = {}
    for name, df in methods.items():
        # a short run may give a method one sample: it is still compared (its lag falls back)
        _check_time(df, f"method {name!r}", min_n=1)
        g = df[df["quality_ok"].astype(bool)] if "quality_ok" in df else df
        if len(g) < 1:
            raise DicvdError(f"compare: method {name!r} has no good sample; nothing to compare")
        good[name] = g.reset_index(drop=True)
    if segments is None:
        t_lo = min(g["t_s"].iloc[0] for g in good.values())
        t_hi = max(g["t_s"].iloc[-1] for g in good.values())
        segments = pd.DataFrame([{"segment": "run", "setpoint_deg": np.nan, "t_start_s": t_lo, "t_end_s": t_hi}])
    lag_rows, aligned, ins_rows = [], {}, []
    for name, g in good.items():
        a = g.copy()
        if correvit is not None:
            _check_time(correvit, "correvit")
            lag, found, why = _lag(params, params.correvit_lag_s, "compare.correvit_lag_s", g["t_s"],
                                   g["speed_m_s"], correvit["t_s"], correvit["speed_m_s"], "speed")
            lag_rows.append({"source": name, "reference": "correvit", "lag_s": lag, "estimated": found, "reason": why})
            r = resample_reference(correvit, g["t_s"], lag, ["speed_m_s", "slip_angle_deg"])
            a["ref_speed_m_s"], a["ref_slip_angle_deg"] = r["speed_m_s"].to_numpy(), r["slip_angle_deg"].to_numpy()
        if ins is not None:
            _check_time(ins, "ins")
            if "yaw_rate_deg_s" in ins and "yaw_rate_deg_s" in g and np.isfinite(g["yaw_rate_deg_s"]).any():
                lag, found, why = _lag(params, params.ins_lag_s, "compare.ins_lag_s", g["t_s"], g["yaw_rate_deg_s"],
                                       ins["t_s"], ins["yaw_rate_deg_s"], "yaw rate")
            else:   # the planar method measures no rates: nothing to correlate
                lag, found = params.ins_lag_s, False
                why = "no yaw rate to correlate" if params.estimate_lag else ""
            lag_rows.append({"source": name, "reference": "ins", "lag_s": lag, "estimated": found, "reason": why})
            r = resample_reference(ins, g["t_s"], lag)
            for c in r.columns:
                a[f"ins_{c}"] = r[c].to_numpy()
                if c in g and np.isfinite(g[c]).any():
                    e = (g[c].to_numpy() - r[c].to_numpy())
                    e = e[np.isfinite(e)]
                    ins_rows.append({"source": name, "quantity": c, "n": int(len(e)),
                                     "rms_error": float(np.sqrt(np.mean(e ** 2))) if len(e) else np.nan,
                                     "mean_error": float(np.mean(e)) if len(e) else np.nan})
        aligned[name] = a
    cv_lag = {r["source"]: {"lag_s": r["lag_s"], "lag_note": r["reason"]} for r in lag_rows
              if r["reference"] == "correvit"}
    rows = []
    for _, seg in segments.iterrows():
        t0, t1, sp = float(seg["t_start_s"]), float(seg["t_end_s"]), float(seg["setpoint_deg"])
        for name, a in aligned.items():
            sel = (a["t_s"] >= t0) & (a["t_s"] <= t1)
            s = a[sel]
            row = {"segment": seg["segment"], "setpoint_deg": sp, "source": name,
                   **_stats(s["slip_angle_deg"].to_numpy(float), sp),
                   "speed_mean_m_s": float(s["speed_m_s"].mean()) if len(s) else np.nan,
                   "speed_error_pct": np.nan, "speed_rms_error_m_s": np.nan, **cv_lag.get(name, {})}
            if "ref_speed_m_s" in s and len(s):
                e = (s["speed_m_s"] - s["ref_speed_m_s"]).to_numpy(float)
                ok = np.isfinite(e)
                if ok.any():
                    row["speed_error_pct"] = float(100 * np.mean(e[ok]) / np.mean(s["ref_speed_m_s"].to_numpy()[ok]))
                    row["speed_rms_error_m_s"] = float(np.sqrt(np.mean(e[ok] ** 2)))
            rows.append(row)
        if correvit is not None:
            tc = correvit["t_s"].to_numpy(float)
            sel = (tc >= t0) & (tc <= t1)
            cv = correvit[sel]
            rows.append({"segment": seg["segment"], "setpoint_deg": sp, "source": "correvit",
                         **_stats(cv["slip_angle_deg"].to_numpy(float), sp),
                         "speed_mean_m_s": float(cv["speed_m_s"].mean()) if len(cv) else np.nan,
                         "speed_error_pct": np.nan, "speed_rms_error_m_s": np.nan})
    table = pd.DataFrame(rows)
    if "lag_note" in table:
        table["lag_note"] = table["lag_note"].fillna("")
    return Comparison(table, pd.DataFrame(lag_rows, columns=["source", "reference", "lag_s", "estimated", "reason"]),
                      aligned, pd.DataFrame(ins_rows, columns=["source", "quantity", "n", "rms_error", "mean_error"]))


def table_5_1(table: pd.DataFrame, order=None) -> pd.DataFrame:
    """Wide table as thesis table 5.1: rows = set points, columns = (source, RMS / Mean / STD).

    Examples
    --------
    >>> t = pd.DataFrame({"segment": ["0 deg"] * 2, "setpoint_deg": [0.0] * 2, "source": ["correvit", "planar"],
    ...                   "slip_rms_deg": [2.3, 0.9], "slip_mean_deg": [0.4, -0.4], "slip_std_deg": [2.3, 0.8]})
    >>> table_5_1(t).columns.tolist()[:3]
    [('correvit', 'RMS'), ('correvit', 'Mean'), ('correvit', 'STD')]
    """
    t = table.rename(columns={"slip_rms_deg": "RMS", "slip_mean_deg": "Mean", "slip_std_deg": "STD"})
    wide = t.pivot_table(index="setpoint_deg", columns="source", values=["RMS", "Mean", "STD"], sort=False)
    wide = wide.swaplevel(0, 1, axis=1)
    srcs = list(dict.fromkeys(t["source"])) if order is None else list(order)
    if "correvit" in srcs:  # the reference first, as in the thesis
        srcs = ["correvit"] + [s for s in srcs if s != "correvit"]
    cols = [(s, k) for s in srcs for k in ("RMS", "Mean", "STD") if (s, k) in wide.columns]
    return wide[cols]


def slip_vz_psd(samples: pd.DataFrame, fs_hz: float | None = None, nperseg: int | None = None) -> pd.DataFrame:
    """PSDs of slip angle and vertical velocity, their cross-spectrum and coherence (fig. 5.14).

    The variable-frequency samples are interpolated onto a uniform grid at ``fs_hz`` (default:
    the median sample rate), the means removed, and ``scipy.signal.welch`` / ``csd`` /
    ``coherence`` applied.

    Returns
    -------
    DataFrame
        ``f_hz``, ``slip_psd_deg2_hz``, ``vz_psd_m2_s2_hz``, ``csd_abs``, ``coherence``.
    """
    g = samples[samples["quality_ok"].astype(bool)] if "quality_ok" in samples else samples
    g = g[np.isfinite(g["slip_angle_deg"]) & np.isfinite(g["vz_m_s"])]
    if len(g) < 16:
        raise DicvdError(f"slip_vz_psd: {len(g)} samples with both slip angle and vz; need >= 16 "
                         "(the planar method does not measure vz: use pose or stereo)")
    t = g["t_s"].to_numpy(float)
    fs = float(1.0 / np.median(np.diff(t))) if fs_hz is None else float(fs_hz)
    grid = np.arange(t[0], t[-1], 1.0 / fs)
    slip = np.interp(grid, t, g["slip_angle_deg"].to_numpy(float))
    vz = np.interp(grid, t, g["vz_m_s"].to_numpy(float))
    n = len(grid) if nperseg is None else int(nperseg)
    n = min(n, len(grid), 256 if nperseg is None else n)
    f, ps = signal.welch(slip, fs, nperseg=n, detrend="constant")
    _, pv = signal.welch(vz, fs, nperseg=n, detrend="constant")
    _, pc = signal.csd(slip, vz, fs, nperseg=n, detrend="constant")
    _, co = signal.coherence(slip, vz, fs, nperseg=n, detrend="constant")
    return pd.DataFrame({"f_hz": f, "slip_psd_deg2_hz": ps, "vz_psd_m2_s2_hz": pv, "csd_abs": np.abs(pc),
                         "coherence": co})


def _cumulative_mean(t: np.ndarray, x: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean of the piecewise-linear ``x(t)`` over each ``[a, b]`` (exact trapezoid integral)."""
    F = np.concatenate([[0.0], np.cumsum(0.5 * (x[1:] + x[:-1]) * np.diff(t))])

    def integral(q):
        i = np.clip(np.searchsorted(t, q, "right") - 1, 0, len(t) - 2)
        h = q - t[i]
        slope = (x[i + 1] - x[i]) / (t[i + 1] - t[i])
        return F[i] + h * (x[i] + 0.5 * slope * h)

    return (integral(b) - integral(a)) / np.maximum(b - a, 1e-12)


def truth_errors(name: str, samples: pd.DataFrame, truth: pd.DataFrame) -> list[dict]:
    """Errors of a method's good samples against a simulated run's exact motion.

    ``truth`` is the scenario's ``truth.parquet``: one row per frame, ``t_s`` the frame's time on
    the DAQ clock (the middle of its exposure), ``vx_m_s``, ``vy_m_s``, ``speed_m_s`` (vehicle
    frame) and optionally ``setpoint_deg`` (NaN while moving between set points). Each sample is
    compared with the truth averaged over its own interval ``[t0_s, t1_s]`` (a camera measures the
    mean motion between its two frames), integrating the linearly interpolated truth. Why not
    the mean of the truth rows between the two frames' indices: those were found with a 1 ns
    tolerance, and frame times from the DAQ's trigger edges sit a fraction of a DAQ sample off
    the truth's, which shifted the window by a frame and read the truth half a frame late
    (on a 25 km/h/s ramp at 200 fps: -1.28 % speed error for an unbiased +0.05 %).

    Returns rows ``source``, ``part`` ("whole run", "held set points"), ``n``,
    ``slip_rms_error_deg``, ``slip_bias_deg``, ``speed_error_pct``.
    """
    good = samples[samples["quality_ok"].astype(bool)] if "quality_ok" in samples else samples
    t = truth["t_s"].to_numpy(float)
    a, b = good["t0_s"].to_numpy(float), good["t1_s"].to_numpy(float)
    mean = {k: _cumulative_mean(t, truth[k].to_numpy(float), a, b) for k in ("vx_m_s", "vy_m_s", "speed_m_s")}
    slip_true = np.degrees(np.arctan2(mean["vy_m_s"], mean["vx_m_s"]))
    e = wrap_deg(good["slip_angle_deg"].to_numpy(float) - slip_true)
    ev = good["speed_m_s"].to_numpy(float) - mean["speed_m_s"]
    held = np.ones(len(good), bool)
    if "setpoint_deg" in truth:
        # held: no frame between the two (nearest) frames of the interval is in a transition
        moving = np.r_[0.0, np.cumsum(~np.isfinite(truth["setpoint_deg"].to_numpy(float)))]
        mid = 0.5 * (t[1:] + t[:-1])
        i0, i1 = np.searchsorted(mid, a), np.searchsorted(mid, b) + 1
        held = (moving[i1] - moving[i0]) == 0
    rows = []
    for label, sel in (("whole run", np.ones(len(good), bool)), ("held set points", held)):
        if sel.any():
            rows.append({"source": name, "part": label, "n": int(sel.sum()),
                         "slip_rms_error_deg": float(np.sqrt(np.mean(e[sel] ** 2))),
                         "slip_bias_deg": float(np.mean(e[sel])),
                         "speed_error_pct": float(100 * np.mean(ev[sel]) / np.mean(mean["speed_m_s"][sel]))})
    return rows
