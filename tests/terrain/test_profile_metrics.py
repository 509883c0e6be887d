"""Road metrics (dicvd.terrain.profile) against real data and exactly known surfaces.

* IRI on the real road profile of Sroubek, Sorel & Zak (2021), against the authors' own output
  (ASTM E1926 / Sayers' algorithm, their iri.py run unmodified; see the data's PROVENANCE.txt).
* PSD peaks of dicvd's simulated Belgian paving at its brick and joint pitch, and the ISO 8608
  class of simulated class B and C roads, on the truth surfaces (exact heights).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dicvd.errors import DicvdError
from dicvd.sim import heightfield as hf
from dicvd.terrain import profile as pr

SOREL = Path("/work/shared/data/iri-profile-sorel")


def _reference(name: str) -> np.ndarray:
    return np.loadtxt(SOREL / "reference_output" / name)


@pytest.fixture(scope="module")
def profile_1():
    d = np.loadtxt(SOREL / "profile_1.txt")
    return d[:, 0], d[:, 1]


@pytest.mark.parametrize("segment_m, ref", [(20.0, "out_p1_seg20_m0.txt"), (100.0, "out_p1_seg100_m0.txt")])
def test_iri_real_profile_matches_the_authors_output(profile_1, segment_m, ref):
    """Every 20 m and 100 m segment within 0.5 % of the reference (measured: 0.015 % and 0.003 %)."""
    x, h = profile_1
    want = _reference(ref)
    got = pr.iri(x, h, segment_m=segment_m, start_m=478.5)
    got = got[got["complete"]]
    assert len(got) == len(want)
    np.testing.assert_allclose(got["start_m"], want[:, 0], atol=1e-9)
    np.testing.assert_allclose(got["end_m"], want[:, 1], atol=1e-9)
    np.testing.assert_allclose(got["iri_m_km"], want[:, 2], rtol=0.005)
    if segment_m == 20.0:
        assert got["iri_m_km"].iloc[0] == pytest.approx(3.6309, rel=0.005)


def test_iri_moving_average_and_units():
    """Units and the 250 mm average: a profile sampled 4x finer (linear in between) gives the IRI
    of the 0.25 m profile it was made from, and heights in m give m/km."""
    d = np.loadtxt(SOREL / "profile_1.txt")
    x, h = d[:801, 0], d[:801, 1]   # 200 m
    coarse = pr.iri(x, h, segment_m=100.0)["iri_m_km"].to_numpy()
    xf = np.arange(x[0], x[-1] + 1e-9, 0.0625)
    fine = pr.iri(xf, np.interp(xf, x, h), segment_m=100.0)
    # the linear interpolation adds no roughness; the moving average's half-base shift changes little
    np.testing.assert_allclose(fine["iri_m_km"].to_numpy()[:2], coarse[:2], rtol=0.03)
    # 1 mm of height change per m over any wavelength: scale the profile, IRI scales with it
    np.testing.assert_allclose(pr.iri(x, 2 * h, segment_m=100.0)["iri_m_km"], 2 * coarse, rtol=1e-9)


def test_iri_refuses_what_it_cannot_measure():
    x = np.arange(0.0, 30.0, 0.25)
    h = np.zeros_like(x)
    h[40] = np.nan
    with pytest.raises(DicvdError, match="NaN heights .*x = 10 m"):
        pr.iri(x, h)
    d = np.loadtxt(SOREL / "profile_2.txt")   # the authors' irregularly sampled copy
    with pytest.raises(DicvdError, match="regular step"):
        pr.iri(d[:, 0], d[:, 1])
    with pytest.raises(DicvdError, match="start_m"):
        pr.iri(x, np.zeros_like(x), start_m=0.1)


def _truth_profile(road, length_mm=40_000.0, spacing_mm=2.0, y_mm=30.0):
    return road.profile_mm(length_mm, spacing_mm, y_mm=y_mm)


def test_belgian_paving_psd_peaks_at_brick_and_joint_pitch():
    """The two PSD peaks of the simulated paving (1 / 136.6 mm and 2 / 136.6 mm) within 2 %."""
    road = hf.belgian_paving(seed=3)
    _, h = _truth_profile(road, length_mm=20_000.0)
    n, g = pr.displacement_psd(h, 2.0, segment_m=5.0)
    peaks = pr.psd_peaks(n, g, band_cyc_m=(4.0, 20.0), n_peaks=2)
    want = np.array([1000.0 / road.layout.pitch_x_mm, 2000.0 / road.layout.pitch_x_mm])
    np.testing.assert_allclose(peaks, want, rtol=0.02)


@pytest.mark.parametrize("road_class", ["B", "C"])
def test_iso8608_class_of_simulated_roads(road_class):
    """A 100 m profile of dicvd's ISO 8608 class B / C road is classed B / C, its Gd(n0) within
    a factor 1.5 of the class mean (the class is a factor 4 wide)."""
    road = hf.iso8608_road(road_class, seed=5)
    _, h = _truth_profile(road, length_mm=100_000.0, spacing_mm=20.0)
    n, g = pr.displacement_psd(h, 20.0, segment_m=20.0)
    cls, gd0 = pr.iso8608_class(n, g)
    assert cls == road_class
    assert gd0 == pytest.approx(pr.ISO8608_GD0_M3[road_class], rel=0.5)


def test_octave_bands_hold_the_profile_variance():
    """Parseval: the octave powers of a sum of two sines are their mean squares, in their bands."""
    x = np.arange(0.0, 40_000.0, 1.0)
    h = 3.0 * np.sin(2 * np.pi * x / 1000.0 * 0.75) + 1.0 * np.sin(2 * np.pi * x / 1000.0 * 6.0)
    n, g = pr.displacement_psd(h, 1.0, segment_m=8.0, detrend=False)
    bands = pr.octave_bands(n, g, 0.5, 20.0)
    p = dict(zip(bands["n_lo_cyc_m"], bands["power_mm2"]))
    assert p[0.5] == pytest.approx(4.5, rel=0.02)
    assert p[4.0] == pytest.approx(0.5, rel=0.02)
    assert bands["n_hi_cyc_m"].iloc[-1] == 20.0


def test_profile_along_interpolates_between_columns_and_lines_are_named_honestly():
    h = np.tile(np.arange(5.0), (3, 1))             # height = column index
    np.testing.assert_allclose(pr.profile_along(h, y0_mm=-20.0, step_mm=10.0, y_mm=-5.0), 1.5)
    with pytest.raises(DicvdError, match="outside the grid"):
        pr.profile_along(h, -20.0, 10.0, 25.0)
    lines, note = pr.choose_lines(-180.0, 180.0, (-800.0, 800.0))
    assert lines == [0.0] and "centre line" in note
    lines, note = pr.choose_lines(-180.0, 900.0, (-800.0, 800.0))
    assert lines == [800.0] and "-800.0" in note
    with pytest.raises(DicvdError, match="lines_y_mm"):
        pr.choose_lines(-180.0, 180.0, (), lines_y_mm=(200.0,))


def test_fill_gaps_only_short_inner_holes():
    h = np.array([np.nan, 1.0, np.nan, 3.0, np.nan, np.nan, np.nan, 7.0, np.nan])
    out, filled = pr.fill_gaps(h, max_gap=2)
    np.testing.assert_array_equal(filled, [0, 0, 1, 0, 0, 0, 0, 0, 0])
    assert out[2] == 2.0 and np.isnan(out[5]) and np.isnan(out[0]) and np.isnan(out[-1])
