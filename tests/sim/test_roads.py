"""Road height fields: ISO 8608 classes, Belgian paving PSD peaks, sinusoid, raster consistency."""

import numpy as np
import pytest
from scipy.signal import find_peaks

from dicvd.errors import DicvdError
from dicvd.sim import heightfield as hf


@pytest.mark.parametrize("road_class", ["A", "B", "C", "D", "F"])
def test_iso8608_road_psd_falls_in_its_class(road_class):
    road = hf.iso8608_road(road_class, seed=7)
    x, h = road.profile_mm(250_000.0, 25.0, y_mm=300.0)
    n, g = hf.displacement_psd(h, 25.0)
    cls, gd0 = hf.iso8608_class(n, g)
    assert cls == road_class
    # and close to the class mean, not just inside the factor-4 class band
    assert abs(np.log2(gd0 / hf.ISO8608_GD0_M3[road_class])) < 0.25
    # the slope is the ISO waviness w = 2
    sel = (n > 0.05) & (n < 2.0)
    w = -np.polyfit(np.log(n[sel]), np.log(g[sel]), 1)[0]
    assert abs(w - 2.0) < 0.15


def test_iso_classifier_boundaries():
    n = np.geomspace(0.02, 2.0, 50)
    for gd0, cls in [(20e-6, "A"), (40e-6, "B"), (127e-6, "B"), (129e-6, "C"), (300e-6, "C"), (1e-3, "D"), (1.0, "H")]:
        assert hf.iso8608_class(n, gd0 * (n / 0.1) ** -2)[0] == cls


def test_belgian_paving_psd_peaks_at_brick_frequencies():
    road = hf.belgian_paving(seed=3)
    x, h = road.profile_mm(40_000.0, 2.0, y_mm=20.0)
    n, g = hf.displacement_psd(h, 2.0, segment_m=20.0)
    band = (n > 4.0) & (n < 30.0)
    nb, gb = n[band], g[band]
    pk, _ = find_peaks(np.log(gb), prominence=1.0)
    top = nb[pk[np.argsort(gb[pk])[::-1][:2]]]
    assert np.min(np.abs(top - 7.32)) < 0.1 and np.min(np.abs(top - 14.65)) < 0.1, top
    # bricks and joints are centimetre-scale relief, on a low-frequency undulation
    assert 5.0 < np.ptp(road.bricks_mm(x, np.full_like(x, 20.0))) < 40.0


def test_sinusoid_is_the_thesis_terrain():
    s = hf.sinusoid()
    x = np.linspace(0, 3600, 3601)
    h = s.height_mm(x, np.zeros_like(x))
    assert h.max() == pytest.approx(60.0, abs=1e-6) and h.min() == pytest.approx(-60.0, abs=1e-6)
    assert x[np.argmax(h)] == pytest.approx(450.0) and s.height_mm(1800.0, 0.0) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("road", [hf.iso8608_road("C", seed=1), hf.belgian_paving(seed=1), hf.sinusoid()],
                         ids=["iso", "paving", "sinusoid"])
def test_raster_matches_pointwise_and_is_reproducible(road):
    g = road.raster(1000.0, -200.0, 0.5, 64, 48)
    xx, yy = np.meshgrid(1000.0 + 0.5 * np.arange(64), -200.0 + 0.5 * np.arange(48))
    assert np.abs(g - road.height_mm(xx, yy)).max() < 1e-3
    lo, hi = road.bounds_mm
    assert lo <= g.min() and g.max() <= hi


def test_roads_reproducible_from_seed():
    x = np.linspace(0, 1e5, 1000)
    a = hf.iso8608_road("B", seed=2).height_mm(x, 0 * x)
    assert np.array_equal(a, hf.iso8608_road("B", seed=2).height_mm(x, 0 * x))
    assert not np.array_equal(a, hf.iso8608_road("B", seed=3).height_mm(x, 0 * x))


@pytest.mark.parametrize("call, word", [
    (lambda: hf.iso8608_road("Z"), "road_class"),
    (lambda: hf.iso8608_road("B", n_min_cyc_m=-1.0), "n_min_cyc_m"),
    (lambda: hf.sinusoid(wavelength_mm=0.0), "wavelength_mm"),
    (lambda: hf.sinusoid(amplitude_mm=-3.0), "amplitude_mm"),
    (lambda: hf.displacement_psd(np.zeros(100), 0.0), "spacing_mm"),
])
def test_bad_road_parameters(call, word):
    with pytest.raises(DicvdError, match=word):
        call()


def test_smooth_sum_rastered_coarse_within_its_bound():
    # Belgian paving's base undulation (< 1 cycle/m) is evaluated every few 0.5 mm cells and
    # interpolated; the bound is rigorous, so the raster stays within RASTER_TOL_MM of the sum.
    base = hf.belgian_paving(seed=3).base
    c = base.coarse_factor(0.5)
    assert c > 1
    x0, y0, n = 5432.1, -777.7, 300
    g = base.raster(x0, y0, 0.5, n, n - 37)
    xx, yy = np.meshgrid(x0 + 0.5 * np.arange(n), y0 + 0.5 * np.arange(n - 37))
    assert np.abs(g - base.height_mm(xx, yy)).max() < hf.CosineSum.RASTER_TOL_MM
    # a rough ISO road at its own raster step is too curved for that: evaluated exactly
    iso = hf.iso8608_road("C", seed=1)
    assert iso.coarse_factor(iso.raster_mm) == 1
