"""Drift removal of the terrain grid (thesis 7.4.2 "Flat surface" and 7.5).

The registration chain drifts (relative motion only), and a cloud's curvature error makes the
drift grow non-linearly along the track. Three ways to take it out, each on a grid that does not
fit in memory (the grid is read in chunks along x, twice):

* ``poly2`` (the thesis): a 2nd-degree polynomial of the along-track position fitted through
  every measured node of the surface (least squares; extrapolated nodes left out), subtracted.
  The fit uses x scaled to [-1, 1] (a 1 km run at 1 mm stays well conditioned); the coefficients
  are given in mm per metre**k of x.
* ``highpass`` (the profilers' usual): each lateral line of the grid filtered along the track by
  a zero-phase high-pass at the cut-off wavelength: the removed low-pass part has the response
  ``1 / (1 + (lambda_c / lambda)**4)`` (a 2nd-order Butterworth run forward and backward: half
  the amplitude at the cut-off). It is realised as scipy's cubic smoothing spline with the
  penalty that gives this response (:func:`lowpass`), which needs no padding at the ends of a
  run (the forward-backward IIR filter's end transients reach a cut-off wavelength into it). The
  low-pass is computed on block means of the line (blocks of 1/20 of the cut-off wavelength)
  and interpolated back to every node, so it never holds a whole line at full resolution. Gaps
  along a line are bridged by the spline; nodes without a height stay NaN.
* ``ins``: slow GPS/INS heights constrain the long wavelengths (7.5): the difference between the
  INS height of the vehicle and the height the registration gives it, low-passed along the track
  at the cut-off wavelength, is the drift; it is anchored at the start of the run (zero there) and
  added to the grid. Wavelengths above the cut-off then come from the INS (its accuracy), below
  it from the cameras; nothing of the road is removed.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
from numpy.polynomial import Polynomial

from dicvd.errors import DicvdError

__all__ = ["DetrendParams", "lowpass", "Poly2Fit", "poly2_fit", "poly2_trend", "HighpassTrend", "highpass_trend",
           "ins_drift", "METHODS"]

METHODS = ("poly2", "highpass", "ins")


@dataclass(frozen=True)
class DetrendParams:
    """method : poly2 (thesis), highpass or ins; cutoff_wavelength_mm : of highpass and ins."""

    method: str = "poly2"
    cutoff_wavelength_mm: float = 10_000.0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise DicvdError(f"DetrendParams.method: one of {list(METHODS)}, got {self.method!r}")
        v = self.cutoff_wavelength_mm
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise DicvdError(f"DetrendParams.cutoff_wavelength_mm: must be a finite number > 0, got {v!r}")


def lowpass(x_mm: np.ndarray, z: np.ndarray, cutoff_wavelength_mm: float) -> np.ndarray:
    """Zero-phase low-pass of z(x) on evenly spaced x with the response 1 / (1 + (lambda_c / lambda)**4).

    A cubic smoothing spline (scipy.interpolate.make_smoothing_spline): with sample spacing h the
    penalty lam = 1 / (h (2 pi / lambda_c)**4) gives exactly that response away from the ends, and
    the spline's natural ends need no padding. Fewer than 5 samples: their mean.
    """
    from scipy.interpolate import make_smoothing_spline
    x, z = np.asarray(x_mm, float), np.asarray(z, float)
    if x.size < 5:
        return np.full(x.shape, float(np.mean(z)))
    h = float(np.mean(np.diff(x)))
    lam = 1.0 / (h * (2.0 * np.pi / float(cutoff_wavelength_mm)) ** 4)
    return make_smoothing_spline(x, z, lam=lam)(x)


# ---------------------------------------------------------------------------------------------
# poly2: the thesis' 2nd-degree polynomial along the track
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Poly2Fit:
    """``trend_mm(x) = c0 + c1 x_m + c2 x_m**2`` (x in metres of the grid's frame)."""

    coefficients_mm: tuple          # (c0 mm, c1 mm/m, c2 mm/m^2)
    n_nodes: int
    rms_residual_mm: float

    def __call__(self, x_mm: np.ndarray) -> np.ndarray:
        xm = np.asarray(x_mm, dtype=np.float64) / 1000.0
        c0, c1, c2 = self.coefficients_mm
        return c0 + xm * (c1 + xm * c2)


def poly2_fit(blocks: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], x_range_mm: tuple[float, float]) -> Poly2Fit:
    """Least-squares 2nd-degree polynomial of height against x through every node given.

    blocks : (x_mm (n,), height_mm (n, ny), use (n, ny) bool) per chunk of grid rows.
    x_range_mm : the grid's x extent (the scaling of x to [-1, 1]).
    Normal equations accumulated in float64 over the chunks (the grid is never whole in memory).
    """
    lo, hi = (float(v) for v in x_range_mm)
    half = max(0.5 * (hi - lo), 1e-9)
    mid = 0.5 * (hi + lo)
    M = np.zeros((3, 3))
    v = np.zeros(3)
    zz = 0.0
    n = 0
    for x, h, use in blocks:
        u = (np.asarray(x, float) - mid) / half
        ok = use & np.isfinite(h)
        k = ok.sum(axis=1).astype(float)                  # nodes per row
        hz = np.where(ok, h, 0.0).astype(np.float64)
        s0 = hz.sum(axis=1)
        up = np.vstack([np.ones_like(u), u, u * u, u ** 3, u ** 4])
        for a in range(3):
            for b in range(3):
                M[a, b] += float(np.dot(up[a + b], k))
            v[a] += float(np.dot(up[a], s0))
        zz += float(np.sum(hz * hz))
        n += int(k.sum())
    if n < 3:
        raise DicvdError(f"detrend poly2: {n} measured nodes, too few to fit a 2nd-degree polynomial")
    try:
        c = np.linalg.solve(M, v)
    except np.linalg.LinAlgError:
        raise DicvdError("detrend poly2: the measured nodes do not span the track (all at one x); "
                         "use method highpass or a longer run") from None
    resid2 = max(zz - 2 * float(c @ v) + float(c @ M @ c), 0.0)
    poly = Polynomial(c, domain=[(lo - 0.0) / 1000.0, (hi - 0.0) / 1000.0], window=[-1, 1]).convert()
    coef = np.zeros(3)
    coef[:len(poly.coef)] = poly.coef
    return Poly2Fit(tuple(float(a) for a in coef), n, math.sqrt(resid2 / n))


def poly2_trend(fit: Poly2Fit, x_mm: np.ndarray, ny: int) -> np.ndarray:
    """The trend of the rows x_mm on every lateral node, (n, ny)."""
    return np.repeat(fit(x_mm)[:, None], ny, axis=1)


# ---------------------------------------------------------------------------------------------
# highpass: the removed low-pass part, per lateral line, from block means
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HighpassTrend:
    """The low-pass part of every lateral line at block centres; evaluated at any x by linear
    interpolation (the low-pass is smooth on the block scale)."""

    x_centres_mm: np.ndarray   # (nb,)
    lowpass_mm: np.ndarray     # (nb, ny), NaN on lines with no height at all
    block_nodes: int

    def __call__(self, x_mm: np.ndarray) -> np.ndarray:
        x = np.asarray(x_mm, float)
        out = np.empty((x.size, self.lowpass_mm.shape[1]))
        for j in range(self.lowpass_mm.shape[1]):
            col = self.lowpass_mm[:, j]
            out[:, j] = np.interp(x, self.x_centres_mm, col) if np.isfinite(col).all() else np.nan
        return out


def block_nodes_for(cutoff_wavelength_mm: float, step_mm: float) -> int:
    """Block length for the low-pass: 1/20 of the cut-off wavelength (>= 1 node)."""
    return max(1, int(cutoff_wavelength_mm / 20.0 / step_mm))


def highpass_trend(blocks: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]], step_mm: float, ny: int,
                   params: DetrendParams) -> HighpassTrend:
    """The low-pass (removed) part of each lateral line, from chunks (x_mm, height_mm, use) of rows
    in order along x: block means of ``block_nodes_for`` rows, low-passed (see :func:`lowpass`)."""
    nb = block_nodes_for(params.cutoff_wavelength_mm, step_mm)
    sums, cnts, centres = [], [], []
    carry_x, carry_h, carry_u = None, None, None
    for x, h, use in blocks:
        x, h, use = np.asarray(x, float), np.asarray(h, float), np.asarray(use, bool)
        if carry_x is not None:
            x, h, use = np.concatenate([carry_x, x]), np.vstack([carry_h, h]), np.vstack([carry_u, use])
        full = (x.size // nb) * nb
        if full:
            ok = use[:full] & np.isfinite(h[:full])
            hz = np.where(ok, h[:full], 0.0).reshape(-1, nb, ny)
            sums.append(hz.sum(axis=1))
            cnts.append(ok.reshape(-1, nb, ny).sum(axis=1))
            centres.append(x[:full].reshape(-1, nb).mean(axis=1))
        carry_x, carry_h, carry_u = x[full:], h[full:], use[full:]
    if carry_x is not None and carry_x.size:
        ok = carry_u & np.isfinite(carry_h)
        sums.append(np.where(ok, carry_h, 0.0).sum(axis=0, keepdims=True))
        cnts.append(ok.sum(axis=0, keepdims=True))
        centres.append(np.array([carry_x.mean()]))
    if not sums:
        raise DicvdError("detrend highpass: the grid has no rows")
    S, C, xc = np.vstack(sums), np.vstack(cnts), np.concatenate(centres)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = S / C
    low = np.full(means.shape, np.nan)
    for j in range(ny):
        col = means[:, j]
        good = np.isfinite(col)
        if good.sum() >= 5:
            # the spline bridges gaps; its penalty assumes the blocks' even spacing, kept by weighting
            # the missing blocks 0 (a tiny weight: the solver needs positive weights)
            from scipy.interpolate import make_smoothing_spline
            h = float(nb * step_mm)
            lam = 1.0 / (h * (2.0 * np.pi / params.cutoff_wavelength_mm) ** 4)
            w = np.where(good, 1.0, 1e-9)
            low[:, j] = make_smoothing_spline(xc, np.where(good, col, 0.0), w=w, lam=lam)(xc)
        elif good.any():
            low[:, j] = float(np.mean(col[good]))
    return HighpassTrend(xc, low, nb)


# ---------------------------------------------------------------------------------------------
# ins: slow INS/GPS heights set the long wavelengths
# ---------------------------------------------------------------------------------------------
def ins_drift(track_x_mm: np.ndarray, track_z_mm: np.ndarray, t_track_s: np.ndarray, t_ins_s: np.ndarray,
              z_ins_mm: np.ndarray, params: DetrendParams, spacing_mm: float = 10.0
              ) -> tuple[np.ndarray, np.ndarray]:
    """The registration's height drift along the track, from INS heights.

    track_x_mm, track_z_mm, t_track_s : the vehicle origin's along-track position and height per
        sample from the poses the grid was made with (world frame), and their DAQ times.
    t_ins_s, z_ins_mm : the INS heights of the vehicle origin on the DAQ clock (any datum).
    Returns (x_mm, drift_mm) on a regular x spacing: ``z_ins - z_track`` low-passed along x at the
    cut-off wavelength, zero at the first sample. The grid's corrected height is
    ``height + drift(x)`` (the trend removed is ``-drift``).
    """
    tx, tz, tt = (np.asarray(a, float) for a in (track_x_mm, track_z_mm, t_track_s))
    ti, zi = np.asarray(t_ins_s, float), np.asarray(z_ins_mm, float)
    ok = np.isfinite(ti) & np.isfinite(zi)
    ti, zi = ti[ok], zi[ok]
    if tt.size < 2 or ti.size < 2:
        raise DicvdError(f"detrend ins: {ti.size} INS heights and {tt.size} samples; need at least 2 of each")
    inside = (ti >= tt.min()) & (ti <= tt.max())
    if inside.sum() < 2:
        raise DicvdError(f"detrend ins: the INS record ({ti.min():.2f}-{ti.max():.2f} s on the DAQ clock) does "
                         f"not cover the run's samples ({tt.min():.2f}-{tt.max():.2f} s); check the INS sync")
    order = np.argsort(tt)
    tt, tx, tz = tt[order], tx[order], tz[order]
    # the INS heights at its own rate where the run is, against the track interpolated to them
    t = np.concatenate([[tt[0]], ti[inside], [tt[-1]]])
    z_ins = np.interp(t, ti, zi)
    diff = z_ins - np.interp(t, tt, tz)
    x = np.interp(t, tt, tx)
    if not np.all(np.diff(tx) > 0):
        raise DicvdError("detrend ins: the track does not move forward along x at every sample; "
                         "the INS drift needs a monotonic track")
    xs = np.arange(x[0], x[-1] + spacing_mm, spacing_mm)
    # mean of the INS differences per regular x bin (many INS samples per bin at walking speed)
    d = lowpass(xs, np.interp(xs, x, diff), params.cutoff_wavelength_mm)
    return xs, d - d[0]
