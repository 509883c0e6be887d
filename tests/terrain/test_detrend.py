"""Drift removal (thesis 7.4.2 / 7.5): the 2nd-degree polynomial, the high-pass alternative and the
INS constraint, each on grids read in chunks, against known drifts."""
from __future__ import annotations

import numpy as np
import pytest

from dicvd.errors import DicvdError
from dicvd.terrain import detrend as dt

STEP = 2.0
X = np.arange(0.0, 12_000.0, STEP)          # 12 m along the track
Y = np.arange(-100.0, 101.0, 20.0)
ROAD = 60.0 * np.sin(2 * np.pi * X / 1800.0)[:, None] + 0.02 * Y[None, :]  # the sinusoid, a lateral slope
DRIFT = (5.0 - 3.0 * X / 1000 + 0.8 * (X / 1000) ** 2)[:, None]           # mm; the drift a 2nd-degree fit removes


def _chunks(h, use=None, n=1000):
    use = np.isfinite(h) if use is None else use
    for a in range(0, h.shape[0], n):
        yield X[a:a + n], h[a:a + n], use[a:a + n]


def test_poly2_is_the_least_squares_fit_chunk_by_chunk():
    h = ROAD + DRIFT
    fit = dt.poly2_fit(_chunks(h), (X[0], X[-1]))
    ref = np.polyfit(np.repeat(X / 1000, Y.size), h.ravel(), 2)[::-1]   # numpy on the whole grid
    np.testing.assert_allclose(fit.coefficients_mm, ref, rtol=1e-9, atol=1e-9)
    assert fit.n_nodes == h.size


def test_poly2_removes_a_quadratic_drift_exactly():
    rng = np.random.default_rng(1)
    rough = rng.normal(0.0, 2.0, (X.size, Y.size))
    rough -= np.polyval(np.polyfit(np.repeat(X / 1000, Y.size), rough.ravel(), 2), X / 1000)[:, None]
    fit = dt.poly2_fit(_chunks(rough + DRIFT), (X[0], X[-1]))
    np.testing.assert_allclose(fit.coefficients_mm, [5.0, -3.0, 0.8], atol=1e-9)
    detr = rough + DRIFT - dt.poly2_trend(fit, X, Y.size)
    np.testing.assert_allclose(detr, rough, atol=1e-9)
    assert abs(fit.rms_residual_mm - float(np.sqrt(np.mean(rough ** 2)))) < 1e-6


def test_poly2_leaves_out_what_is_not_measured():
    h = ROAD + DRIFT
    use = np.ones(h.shape, bool)
    use[:500] = False
    h2 = h.copy()
    h2[:500] = 1e4           # extrapolated nonsense must not move the fit
    h2[600:700, 3] = np.nan
    a = dt.poly2_fit(_chunks(h2, use), (X[0], X[-1]))
    keep = use & np.isfinite(h2)
    ref = np.polyfit(np.broadcast_to(X[:, None] / 1000, h.shape)[keep], h2[keep], 2)[::-1]
    np.testing.assert_allclose(a.coefficients_mm, ref, rtol=1e-8, atol=1e-8)


def test_poly2_refuses_a_grid_without_measured_nodes():
    h = np.full((10, 3), np.nan)
    with pytest.raises(DicvdError, match="0 measured nodes"):
        dt.poly2_fit([(X[:10], h, np.ones(h.shape, bool))], (X[0], X[9]))


def test_highpass_keeps_the_road_and_removes_long_drift():
    """40 m of a 60 mm x 1800 mm sinusoid with a drift of 100 m wavelength (80 mm) and a 200 mm gap:
    away from the ends (a cut-off wavelength), the 10 m high-pass keeps the sinusoid's amplitude
    within 2 % (its response at 1.8 m: 1 - 1e-3) and leaves < 1 mm RMS of the drift."""
    x = np.arange(0.0, 40_000.0, 4.0)
    h = 60.0 * np.sin(2 * np.pi * x / 1800.0)[:, None] + 80.0 * np.sin(2 * np.pi * x / 100_000.0 + 0.3)[:, None] \
        + np.zeros((1, 3))
    h[3000:3050, :] = np.nan            # a gap along every line
    p = dt.DetrendParams("highpass", cutoff_wavelength_mm=10_000.0)
    chunks = ((x[a:a + 777], h[a:a + 777], np.isfinite(h[a:a + 777])) for a in range(0, x.size, 777))
    hp = dt.highpass_trend(chunks, 4.0, 3, p)
    assert hp.block_nodes == 125
    detr = h - hp(x)
    assert np.isnan(detr[3000:3050]).all() and np.isfinite(detr[:3000]).all()
    mid = (x > 10_000) & (x < 30_000) & np.isfinite(detr[:, 1])
    A = np.column_stack([np.sin(2 * np.pi * x[mid] / 1800), np.cos(2 * np.pi * x[mid] / 1800)])
    c, *_ = np.linalg.lstsq(A, detr[mid, 1], rcond=None)
    assert abs(np.hypot(*c) - 60.0) < 0.02 * 60.0
    resid = detr[mid, 1] - A @ c
    assert float(np.sqrt(np.mean(resid ** 2))) < 1.0


def test_highpass_on_a_run_shorter_than_the_cutoff_removes_each_line_mean():
    h = ROAD[:1000] + 7.0
    p = dt.DetrendParams("highpass", cutoff_wavelength_mm=1e6)
    hp = dt.highpass_trend([(X[:1000], h, np.isfinite(h))], STEP, Y.size, p)
    np.testing.assert_allclose(hp(X[:1000]), np.broadcast_to(h.mean(axis=0), h.shape), atol=1e-9)


def test_ins_heights_restore_the_long_wavelengths():
    """The registration's track drifts 150 mm over 12 m (quadratic); the INS heights (15 mm white
    noise at 100 Hz, a 1 m/s run) give that drift back within 4 mm (~4 sigma of the INS noise
    low-passed at 5 s: ~1 mm), but for a constant (the INS datum at the start: that noise there)."""
    rng = np.random.default_rng(0)
    t = 0.05 * np.arange(241)                        # 20 Hz samples, 1 m/s
    x = 1000.0 * t
    z_true = 600.0 + 60.0 * np.sin(2 * np.pi * x / 1800)
    drift = 150.0 * (x / x[-1]) ** 2
    t_ins = np.arange(-1.0, 13.0, 0.01)
    z_ins = 3.0e5 + 600.0 + 60.0 * np.sin(2 * np.pi * 1000.0 * t_ins / 1800) + rng.normal(0, 15.0, t_ins.size)
    xs, d = dt.ins_drift(x, z_true + drift, t, t_ins, z_ins, dt.DetrendParams("ins", cutoff_wavelength_mm=5000.0))
    want = -(150.0 * (xs / x[-1]) ** 2)            # the correction: minus the drift, zero at the start
    assert d[0] == 0.0
    e = d - want
    assert abs(float(np.mean(e))) < 15.0
    assert float(np.max(np.abs(e - np.mean(e)))) < 4.0


def test_ins_outside_the_run_is_refused():
    t = np.arange(10.0)
    with pytest.raises(DicvdError, match="does not cover the run's samples"):
        dt.ins_drift(t * 100, t, t, t + 100.0, t, dt.DetrendParams("ins"))


def test_bad_detrend_parameters_are_refused():
    with pytest.raises(DicvdError, match="method"):
        dt.DetrendParams("poly3")
    with pytest.raises(DicvdError, match="cutoff_wavelength_mm"):
        dt.DetrendParams("highpass", cutoff_wavelength_mm=-1.0)
