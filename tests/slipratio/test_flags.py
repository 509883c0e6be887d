"""A wrong classification never silently yields a slip value: textureless tread, a hidden contact
line and a passing shadow are flagged (NaN with the reason); the frames around them stay good."""
from __future__ import annotations

import numpy as np
import pytest

from tests.slipratio.scenes import process, simulate


def test_textureless_tread_is_flagged(tmp_path):
    out = simulate(tmp_path / "sim", n_frames=6, tread="plain")
    samples, *_ = process(out)
    assert not samples["quality_ok"].any()
    assert samples["slip_ratio"].isna().all() and samples["v_tyre_m_s"].isna().all()
    assert samples["reason"].str.contains("tyre cluster too small|tread rotation fit|no contact line").all(), \
        samples["reason"].tolist()


@pytest.fixture(scope="module")
def disturbed(tmp_path_factory):
    out = simulate(tmp_path_factory.mktemp("dist") / "sim", n_frames=14, hidden_frames=[4], shadow_frames=[9])
    return process(out)


def _touching(samples, pairs, frame):
    return (pairs["frame0"] <= frame) & (pairs["frame1"] >= frame)


def test_hidden_contact_line_is_flagged(disturbed):
    samples, truth, pairs, _ = disturbed
    hit = _touching(samples, pairs, 4).to_numpy()
    assert hit.any()
    assert not samples.loc[hit, "quality_ok"].any(), samples.loc[hit, "reason"].tolist()
    assert samples.loc[hit, "slip_ratio"].isna().all()


def test_passing_shadow_is_flagged(disturbed):
    samples, truth, pairs, _ = disturbed
    hit = _touching(samples, pairs, 9).to_numpy()
    assert not samples.loc[hit, "quality_ok"].any(), samples.loc[hit, "reason"].tolist()
    assert samples.loc[hit, "reason"].str.contains("brightness changed").any()
    # the undisturbed pairs are measured, and right
    clean = ~(hit | _touching(samples, pairs, 4).to_numpy())
    assert samples.loc[clean, "quality_ok"].all(), samples.loc[clean, "reason"].tolist()
    s_true = np.interp(samples.loc[clean, "t_s"], truth["t_s"], truth["slip_ratio"])
    assert np.abs(samples.loc[clean, "slip_ratio"] - s_true).max() < 0.01
