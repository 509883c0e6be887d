"""Road metrics from a terrain grid: longitudinal profiles, displacement PSD and ISO 8608 class, IRI.

What a road engineer reads off a measured surface (thesis section 7.4; ISO 8608; ASTM E1926):

* :func:`profile_along` -- the longitudinal profile along a line y = const of a height grid
  (the wheel tracks by default, see :func:`choose_lines`), linear across the grid's columns.
* :func:`displacement_psd` -- the one-sided displacement PSD Gd(n) by Welch (scipy), in m^3
  (m^2 per cycle/m), comparable with ISO 8608; :func:`iso8608_class` fits Gd(n0) with the
  waviness w = 2 and gives the class A-H; :func:`octave_bands` sums the PSD per octave;
  :func:`psd_peaks` finds the dominant spatial frequencies (Belgian paving: brick and joint
  pitch, 7.32 and 14.65 cycles/m in the thesis).
* :func:`iri` -- the International Roughness Index per segment: the quarter-car "golden car"
  (k1 = 653, k2 = 63.3, c = 6 1/s^2, mu = 0.15 per unit sprung mass, 80 km/h) driven by the profile
  slope after the 250 mm moving average, ASTM E1926: the state-transition matrices of the exact
  discretisation (scipy.linalg.expm), the 11 m initial slope, the state carried from one segment
  to the next; IRI = mean |z_s' - z_u'| over the segment, in m/km (= mm/m).

All functions are pure (numpy in, numpy / pandas out); heights in mm along the grid, spatial
frequencies in cycles/m, PSD in m^3, distances in m where the quantity is a road metric.

ISO 8608 (1995, 2016): Gd(n) = Gd(n0) (n / n0)^-w, n0 = 0.1 cycles/m, w = 2; class A has the
geometric mean Gd(n0) = 16e-6 m^3 and each class is 4x the one before; the class limits are the
geometric midpoints (A < 32e-6 <= B < 128e-6 <= C < 512e-6 ...).

Examples
--------
>>> x = np.arange(0.0, 100.0, 0.25)
>>> h = np.zeros_like(x)                      # a perfectly flat road
>>> iri(x, h, segment_m=20.0)["iri_m_km"].max()
0.0
"""

from __future__ import annotations

import functools

import math
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import linalg, signal

from dicvd.errors import DicvdError

__all__ = [
    "GOLDEN_CAR",
    "GoldenCar",
    "ISO8608_GD0_M3",
    "ISO8608_N0_CYC_M",
    "ISO8608_LIMITS_M3",
    "choose_lines",
    "displacement_psd",
    "iri",
    "iso8608_class",
    "octave_bands",
    "profile_along",
    "psd_peaks",
    "fill_gaps",
    "LineMetrics",
    "line_metrics",
]

ISO8608_N0_CYC_M = 0.1
#: geometric-mean Gd(n0) of each ISO 8608 class, m^3 (= m^2 / (cycles/m))
ISO8608_GD0_M3 = {c: 16e-6 * 4 ** i for i, c in enumerate("ABCDEFGH")}
#: upper limit of Gd(n0) of classes A ... G (H is open above), m^3
ISO8608_LIMITS_M3 = {c: 32e-6 * 4 ** i for i, c in enumerate("ABCDEFG")}


# ---------------------------------------------------------------------------------------------
# Profiles
# ---------------------------------------------------------------------------------------------
def profile_along(height_mm, y0_mm: float, step_mm: float, y_mm: float) -> np.ndarray:
    """Heights (nx,) along the line y = ``y_mm`` of a grid ``height_mm`` (nx, ny).

    Column j of the grid is at y = y0 + j step; the profile interpolates linearly between the two
    columns around ``y_mm`` (NaN where either is NaN).

    Raises
    ------
    DicvdError
        If the line lies outside the grid's columns.
    """
    h = np.asarray(height_mm)
    if h.ndim != 2:
        raise DicvdError(f"profile_along: height_mm must be a 2-D grid (nx, ny), got shape {h.shape}")
    ny = h.shape[1]
    f = (float(y_mm) - float(y0_mm)) / float(step_mm)
    if not -1e-9 <= f <= ny - 1 + 1e-9:
        raise DicvdError(f"profile_along: the line y = {y_mm:g} mm is outside the grid "
                         f"(y {y0_mm:g} .. {y0_mm + (ny - 1) * step_mm:g} mm)")
    j = int(np.clip(np.floor(f), 0, max(ny - 2, 0)))
    w = f - j
    if ny == 1 or w <= 1e-12:
        return np.asarray(h[:, j], dtype=float)
    return (1.0 - w) * np.asarray(h[:, j], float) + w * np.asarray(h[:, j + 1], float)


def choose_lines(y_min_mm: float, y_max_mm: float, wheel_tracks_y_mm, lines_y_mm=()) -> tuple[list[float], str]:
    """The lateral positions to take profiles along, and a note when they are not the ones asked.

    ``lines_y_mm`` (if given) are taken as they are (a line outside the grid is an error);
    otherwise the ``wheel_tracks_y_mm`` inside [y_min, y_max]; when no wheel track lies on the
    measured strip (a rig narrower than the track width), the strip's centre line, with a note
    saying so -- a profile is never reported under the name of a line it was not taken along.
    """
    lo, hi = float(y_min_mm), float(y_max_mm)
    if lines_y_mm:
        bad = [y for y in lines_y_mm if not lo <= float(y) <= hi]
        if bad:
            raise DicvdError(f"profile.lines_y_mm: {bad} outside the measured strip y {lo:g} .. {hi:g} mm")
        return [float(y) for y in lines_y_mm], ""
    inside = [float(y) for y in wheel_tracks_y_mm if lo <= float(y) <= hi]
    if inside:
        left_out = [float(y) for y in wheel_tracks_y_mm if float(y) not in inside]
        note = (f"wheel tracks at y = {left_out} mm are outside the measured strip (y {lo:g} .. {hi:g} mm)"
                if left_out else "")
        return inside, note
    centre = round(0.5 * (lo + hi), 3)
    return [centre], (f"no wheel track (y = {list(map(float, wheel_tracks_y_mm))} mm) lies on the measured strip "
                      f"(y {lo:g} .. {hi:g} mm): profile taken along the strip's centre line y = {centre:g} mm")


def fill_gaps(h, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation over NaN runs of at most ``max_gap`` samples inside the profile.

    Returns (heights, filled mask). Longer gaps and NaN at the ends stay NaN: a metric over them
    would be made up.
    """
    h = np.asarray(h, float).copy()
    bad = ~np.isfinite(h)
    filled = np.zeros(h.size, bool)
    if not bad.any() or bad.all():
        return h, filled
    idx = np.flatnonzero(~bad)
    # runs of NaN between two valid samples
    edges = np.diff(np.concatenate(([0], bad.view(np.int8), [0])))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    for a, b in zip(starts, ends):
        if a == 0 or b == h.size or b - a > max_gap:
            continue
        filled[a:b] = True
    h[filled] = np.interp(np.flatnonzero(filled), idx, h[idx])
    return h, filled


# ---------------------------------------------------------------------------------------------
# PSD and ISO 8608
# ---------------------------------------------------------------------------------------------
def displacement_psd(profile_mm, spacing_mm: float, *, segment_m: float = 20.0, detrend: str = "linear"):
    """One-sided displacement PSD of a road profile (Welch, Hann window, 50 % overlap).

    Parameters
    ----------
    profile_mm : array
        Heights along the track, equally spaced, finite.
    spacing_mm : float
        Sample spacing.
    segment_m : float
        Welch segment length (sets the frequency resolution 1 / segment_m cycles/m); a profile
        shorter than that is one segment.
    detrend : str
        Per segment, as :func:`scipy.signal.welch` ("linear", "constant", False).

    Returns
    -------
    n_cyc_m : ndarray
        Spatial frequencies, cycles/m (DC dropped).
    gd_m3 : ndarray
        PSD in m^3 (m^2 per cycle/m), comparable with ISO 8608's Gd(n).
    """
    h = np.asarray(profile_mm, float) / 1000.0
    if h.ndim != 1 or h.size < 16:
        raise DicvdError(f"displacement_psd: profile_mm must be a 1-D profile of >= 16 samples, got shape {h.shape}")
    if not np.all(np.isfinite(h)):
        raise DicvdError(f"displacement_psd: the profile has {int((~np.isfinite(h)).sum())} NaN/inf samples; "
                         "fill or cut them first")
    if not spacing_mm > 0:
        raise DicvdError(f"displacement_psd: spacing_mm must be positive, got {spacing_mm!r}")
    fs = 1000.0 / spacing_mm  # samples per metre
    nperseg = int(min(h.size, max(16, round(segment_m * fs))))
    n, g = signal.welch(h, fs=fs, window="hann", nperseg=nperseg, detrend=detrend, scaling="density")
    return n[1:], g[1:]


def iso8608_class(n_cyc_m, gd_m3, *, band_cyc_m: tuple[float, float] = (0.011, 2.83), waviness: float = 2.0):
    """Classify a displacement PSD into ISO 8608 A-H.

    Fits Gd(n0) with the waviness fixed (least squares in log space over ``band_cyc_m``, the
    standard's classification band) and returns ``(class_letter, gd0_m3)``; class limits are the
    geometric midpoints between class means (A < 32e-6 <= B < 128e-6 <= C ...).

    Raises
    ------
    DicvdError
        Fewer than 3 PSD points in the band (the profile is too short for the band).
    """
    n = np.asarray(n_cyc_m, float)
    g = np.asarray(gd_m3, float)
    sel = (n >= band_cyc_m[0]) & (n <= band_cyc_m[1]) & (g > 0)
    if sel.sum() < 3:
        raise DicvdError(f"iso8608_class: fewer than 3 PSD points in band {band_cyc_m} cycles/m; "
                         "use a longer profile or a finer segment")
    # log Gd(n) = log Gd0 - w log(n / n0): mean of the residual is the LS estimate of log Gd0
    log_gd0 = float(np.mean(np.log(g[sel]) + waviness * np.log(n[sel] / ISO8608_N0_CYC_M)))
    gd0 = float(np.exp(log_gd0))
    k = int(np.clip(np.floor(np.log(gd0 / 32e-6) / np.log(4.0)) + 1, 0, 7))
    return "ABCDEFGH"[k], gd0


def octave_bands(n_cyc_m, gd_m3, lo_cyc_m: float = 0.5, hi_cyc_m: float = 20.0) -> pd.DataFrame:
    """The PSD summed per octave from ``lo_cyc_m`` up to ``hi_cyc_m`` (the last band may be short).

    Columns: ``n_lo_cyc_m``, ``n_hi_cyc_m``, ``n_centre_cyc_m`` (geometric), ``points`` (PSD bins in
    the band), ``power_mm2`` (the band's height variance, integral of Gd dn, mm^2) and ``gd_mean_m3``.
    Bands are half-open [lo, hi); bins are Welch's, so a band needs the resolution to hold bins.
    """
    n = np.asarray(n_cyc_m, float)
    g = np.asarray(gd_m3, float)
    if not 0 < lo_cyc_m < hi_cyc_m:
        raise DicvdError(f"octave_bands: need 0 < lo < hi, got {lo_cyc_m!r}, {hi_cyc_m!r}")
    dn = float(np.median(np.diff(n))) if n.size > 1 else 0.0
    rows = []
    a = float(lo_cyc_m)
    while a < hi_cyc_m * (1 - 1e-9):
        b = min(2.0 * a, float(hi_cyc_m))
        sel = (n >= a) & (n < b)
        rows.append({"n_lo_cyc_m": a, "n_hi_cyc_m": b, "n_centre_cyc_m": math.sqrt(a * b), "points": int(sel.sum()),
                     "power_mm2": float(g[sel].sum() * dn * 1e6),
                     "gd_mean_m3": float(g[sel].mean()) if sel.any() else float("nan")})
        a = b
    return pd.DataFrame(rows)


def psd_peaks(n_cyc_m, gd_m3, band_cyc_m: tuple[float, float] = (2.0, 30.0), n_peaks: int = 2,
              min_prominence: float = 1.0) -> np.ndarray:
    """The ``n_peaks`` most prominent peaks of a PSD inside ``band_cyc_m``, in cycles/m, ascending.

    Peaks are found on log Gd (scipy.signal.find_peaks, prominence in natural-log units, so 1.0 is
    a peak e-times above its surroundings) and located to a fraction of a bin by a parabola
    through the log PSD at the peak and its two neighbours (exact for a Gaussian-shaped peak, which
    a Hann-windowed periodic component nearly is).
    """
    n = np.asarray(n_cyc_m, float)
    g = np.asarray(gd_m3, float)
    with np.errstate(divide="ignore"):
        lg = np.log(np.where(g > 0, g, np.nan))
    lg = np.where(np.isfinite(lg), lg, np.nanmin(lg) if np.isfinite(lg).any() else 0.0)
    idx, props = signal.find_peaks(lg, prominence=min_prominence)
    keep = (n[idx] >= band_cyc_m[0]) & (n[idx] <= band_cyc_m[1])
    idx, prom = idx[keep], props["prominences"][keep]
    idx = idx[np.argsort(prom)[::-1][:int(n_peaks)]]
    out = []
    for i in idx:
        if 0 < i < n.size - 1:
            y0, y1, y2 = lg[i - 1], lg[i], lg[i + 1]
            den = y0 - 2 * y1 + y2
            d = 0.5 * (y0 - y2) / den if den < 0 else 0.0
            out.append(n[i] + float(np.clip(d, -0.5, 0.5)) * (n[i + 1] - n[i - 1]) / 2)
        else:
            out.append(n[i])
    return np.sort(np.asarray(out, float))


# ---------------------------------------------------------------------------------------------
# IRI (ASTM E1926)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GoldenCar:
    """The reference quarter car of the IRI (Sayers 1986; ASTM E1926), per unit sprung mass."""

    k1: float = 653.0        # tyre stiffness / sprung mass, 1/s^2
    k2: float = 63.3         # suspension stiffness / sprung mass, 1/s^2
    c: float = 6.0           # damping / sprung mass, 1/s
    mu: float = 0.15         # unsprung / sprung mass
    speed_km_h: float = 80.0

    def matrices(self, dx_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(ST, PR): z_i = ST z_{i-1} + PR s_i for one step of ``dx_m`` with input slope s_i.

        The state z = (z_s', z_s'', z_u', z_u'') is the quarter car's response to the profile
        slope (the car is linear, so slopes in give slopes out). The discretisation holds the
        input constant over the step, as ASTM E1926 does: ST = expm(A dt), PR = A^-1 (ST - I) B.
        """
        k1, k2, c, mu = self.k1, self.k2, self.c, self.mu
        a = np.array([[0.0, 1.0, 0.0, 0.0],
                      [-k2, -c, k2, c],
                      [0.0, 0.0, 0.0, 1.0],
                      [k2 / mu, c / mu, -(k1 + k2) / mu, -c / mu]])
        b = np.array([0.0, 0.0, 0.0, k1 / mu])
        dt = float(dx_m) / (self.speed_km_h / 3.6)
        st = linalg.expm(a * dt)
        pr = np.linalg.solve(a, (st - np.eye(4)) @ b)
        return st, pr


GOLDEN_CAR = GoldenCar()


@functools.lru_cache(maxsize=1)
def _rectified_slope_kernel():
    """The compiled IRI recursion, built on first use: importing this module (the simulator's
    height fields re-export its PSD helpers) must not import numba."""
    from numba import njit
    return njit(cache=True)(_rectified_slope)


def _rectified_slope(st, pr, z0, slope):  # pragma: no cover - compiled by _rectified_slope_kernel
    """|z_s' - z_u'| after each step of z_i = ST z_(i-1) + PR s_i.

    Hand-written (compiled with numba): the standard's recursion is four states over every
    sample, and a dicvd grid profile is 1 mm -- a million steps per km, ~4 s as a numpy loop and
    ~10 ms compiled. scipy.signal.dlsim is the same Python loop; a transfer-function filter
    (lfilter) would need the poles, which sit within 1e-3 of 1 at 1 mm steps, as polynomial
    coefficients -- ill-conditioned.
    """
    z = z0.copy()
    out = np.empty(slope.size)
    t = np.empty(4)
    for i in range(slope.size):
        for r in range(4):
            t[r] = st[r, 0] * z[0] + st[r, 1] * z[1] + st[r, 2] * z[2] + st[r, 3] * z[3] + pr[r] * slope[i]
        z[:] = t
        out[i] = abs(z[0] - z[2])
    return out


def iri(x_m, h_m, *, segment_m: float = 100.0, start_m: float | None = None, base_m: float = 0.25,
        init_m: float = 11.0, car: GoldenCar = GOLDEN_CAR) -> pd.DataFrame:
    """International Roughness Index per segment of a longitudinal profile (ASTM E1926).

    Parameters
    ----------
    x_m : array
        Distances along the profile, m, equally spaced (within 1e-5 of the step), increasing.
    h_m : array
        Elevations, m, finite (``fill_gaps`` first; a metric is never computed across a hole).
    segment_m : float
        Segment length (20 m and 100 m are the usual reporting intervals).
    start_m : float, optional
        Start of the first segment (a sample position); default the first sample.
    base_m : float
        Moving-average base length: the slope input is (h[i+k] - h[i]) / (k dx) with
        k = max(1, round(base_m / dx)), ASTM E1926's 250 mm tyre-envelope average.
    init_m : float
        The car starts on the slope of the profile over the first ``init_m`` (ASTM: 11 m,
        0.5 s at 80 km/h), at rest relative to it.

    Returns
    -------
    DataFrame
        One row per segment: ``start_m``, ``end_m``, ``iri_m_km``, ``complete`` (False for the
        shorter remainder at the end, reported when it holds at least one step).

    Raises
    ------
    DicvdError
        Irregular spacing, NaN heights, a start outside the profile or off the samples, a profile
        shorter than one step.

    Notes
    -----
    The car runs through the whole profile from ``start_m`` (its state carries from one segment
    to the next, so a segment's IRI does not depend on where the report splits the road); the IRI
    of a segment is the mean of |z_s' - z_u'| over its steps, in m/m x 1000 = m/km.
    """
    x = np.asarray(x_m, float)
    h = np.asarray(h_m, float)
    if x.ndim != 1 or x.shape != h.shape or x.size < 2:
        raise DicvdError(f"iri: x_m and h_m must be 1-D of the same length >= 2, got {x.shape} and {h.shape}")
    if not np.all(np.isfinite(h)):
        k = int(np.flatnonzero(~np.isfinite(h))[0])
        raise DicvdError(f"iri: the profile has NaN heights (first at x = {x[k]:g} m); fill or cut them first")
    dxs = np.diff(x)
    dx = float(np.median(dxs))
    if not dx > 0 or np.max(np.abs(dxs - dx)) > 1e-5 * dx:
        raise DicvdError(f"iri: the profile must be sampled at a regular step (median {dx:g} m, steps "
                         f"{dxs.min():g} .. {dxs.max():g} m); resample it first")
    if not segment_m > 0:
        raise DicvdError(f"iri: segment_m must be positive, got {segment_m!r}")
    i0 = 0
    if start_m is not None:
        f = (float(start_m) - x[0]) / dx
        i0 = int(round(f))
        if abs(f - i0) > 1e-6 or not 0 <= i0 < x.size - 1:
            raise DicvdError(f"iri: start_m = {start_m!r} must be a sample position inside the profile "
                             f"({x[0]:g} .. {x[-2]:g} m, step {dx:g} m)")
    # the 250 mm moving average, applied as ASTM E1926 does: the slope over k samples
    k = max(1, int(round(base_m / dx)))
    hs = h[i0:]
    if hs.size < k + 1:
        raise DicvdError(f"iri: the profile ({(hs.size - 1) * dx:g} m from the start) is shorter than the "
                         f"moving-average base {base_m:g} m")
    slope = (hs[k:] - hs[:-k]) / (k * dx)          # slope of the step ending at sample i + 1 (i = 0 ..)
    n_steps = slope.size
    # initial state: the profile's slope over the first init_m (or what there is), car at rest on it
    i_init = min(int(round(init_m / dx)), hs.size - 1)
    s0 = (hs[i_init] - hs[0]) / (i_init * dx)
    st, pr = car.matrices(dx)
    rs = _rectified_slope_kernel()(st, pr, np.array([s0, 0.0, s0, 0.0]), np.ascontiguousarray(slope))
    per_seg = max(1, int(round(segment_m / dx)))
    rows = []
    for a in range(0, n_steps, per_seg):
        b = min(a + per_seg, n_steps)
        rows.append({"start_m": float(x[i0] + a * dx), "end_m": float(x[i0] + b * dx),
                     "iri_m_km": float(rs[a:b].mean() * 1000.0), "complete": b - a == per_seg})
    return pd.DataFrame(rows, columns=["start_m", "end_m", "iri_m_km", "complete"])


# ---------------------------------------------------------------------------------------------
# One line of a grid: everything the profile stage reports
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LineMetrics:
    """The metrics of one longitudinal profile.

    profile : DataFrame x_m, height_mm (NaN where not measured), filled (interpolated over a
        short hole), extrapolated (a node the grid extrapolated: left out of the metrics).
    psd : DataFrame n_cyc_m, gd_m3 (Welch over the longest continuous piece).
    octaves : :func:`octave_bands` of that PSD.
    iri : DataFrame of :func:`iri` per continuous piece (``piece`` column), ``flag`` saying
        why a row is not a full segment.
    iso_class, gd0_m3 : ISO 8608 class and fitted Gd(n0); ``iso_note`` when it cannot be given.
    notes : what the reader must know (holes, pieces, profile shorter than a segment).
    """

    profile: pd.DataFrame
    psd: pd.DataFrame
    octaves: pd.DataFrame
    iri: pd.DataFrame
    iso_class: str
    gd0_m3: float
    iso_note: str
    notes: tuple


def _pieces(finite: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate(([0], finite.view(np.int8), [0])))
    return [(int(a), int(b)) for a, b in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1))
            if b - a >= min_len]


def line_metrics(x_m, height_mm, *, extrapolated=None, max_gap_mm: float = 50.0, iri_segment_m: float = 20.0,
                 psd_segment_m: float = 5.0, min_piece_m: float = 1.0) -> LineMetrics:
    """Profile, PSD, ISO 8608 class and IRI of one line of a terrain grid.

    Heights the grid extrapolated are not measurements: they are left out (NaN); holes up to
    ``max_gap_mm`` are bridged linearly (``filled``); the profile then falls into continuous
    pieces, and no metric is computed across a hole: IRI per piece (the car starts afresh on
    each, ASTM's 11 m lead-in slope), PSD over the longest piece.

    Raises
    ------
    DicvdError
        When no piece of at least ``min_piece_m`` (and 16 samples) is left.
    """
    x = np.asarray(x_m, float)
    h = np.asarray(height_mm, float).copy()
    ext = np.zeros(h.size, bool) if extrapolated is None else np.asarray(extrapolated, bool)
    h[ext] = np.nan
    dx_m = float(np.median(np.diff(x))) if x.size > 1 else 0.0
    if not dx_m > 0:
        raise DicvdError(f"line_metrics: the profile needs >= 2 increasing positions, got {x.size}")
    h_f, filled = fill_gaps(h, int(np.floor(max_gap_mm / (dx_m * 1000.0) + 1e-9)))
    profile = pd.DataFrame({"x_m": x, "height_mm": h_f, "filled": filled, "extrapolated": ext})
    pieces = _pieces(np.isfinite(h_f), max(16, int(np.ceil(min_piece_m / dx_m))))
    if not pieces:
        raise DicvdError(f"line_metrics: no continuous stretch of at least {min_piece_m:g} m on this line "
                         f"({int(np.isfinite(h_f).sum())} of {h.size} nodes measured)")
    notes = []
    if ext.any():
        notes.append(f"{int(ext.sum())} extrapolated nodes left out")
    if filled.any():
        notes.append(f"{int(filled.sum())} nodes bridged over holes <= {max_gap_mm:g} mm")
    used = sum(b - a for a, b in pieces)
    if len(pieces) > 1 or used < h.size:
        notes.append(f"{len(pieces)} continuous piece(s) over {used * dx_m:.2f} of {h.size * dx_m:.2f} m")
    rows = []
    for k, (a, b) in enumerate(pieces):
        seg = iri(x[a:b], h_f[a:b] / 1000.0, segment_m=iri_segment_m)
        seg.insert(0, "piece", k)
        length = b - a
        seg["flag"] = np.where(seg["complete"], "", f"shorter than {iri_segment_m:g} m")
        if (length - 1) * dx_m < 11.0:
            seg["flag"] = [f + ("; " if f else "") + "lead-in slope over less than 11 m" for f in seg["flag"]]
        rows.append(seg)
    iri_df = pd.concat(rows, ignore_index=True)
    a, b = max(pieces, key=lambda p: p[1] - p[0])
    n, g = displacement_psd(h_f[a:b], dx_m * 1000.0, segment_m=psd_segment_m)
    psd = pd.DataFrame({"n_cyc_m": n, "gd_m3": g})
    octaves = octave_bands(n, g, 0.5, min(20.0, 0.5 / dx_m))
    try:
        cls, gd0 = iso8608_class(n, g)
        iso_note = ""
        if n[0] > 0.1:
            iso_note = (f"Gd(n0) extrapolated from {n[0]:.2g}-2.83 cycles/m with w = 2: the stretch "
                        f"({(b - a) * dx_m:.1f} m, Welch {psd_segment_m:g} m) does not reach n0 = 0.1 cycles/m")
    except DicvdError as e:
        cls, gd0, iso_note = "", float("nan"), str(e)
    return LineMetrics(profile, psd, octaves, iri_df, cls, gd0, iso_note, tuple(notes))
