"""Procedural textures: seeded, world-space, evaluable anywhere, aligned with the paving height field."""

import numpy as np
import pytest

from dicvd.errors import DicvdError
from dicvd.sim import heightfield, textures

MAKERS = [textures.asphalt, textures.concrete, textures.speckle, textures.belgian_paving, textures.tyre_tread]


@pytest.mark.parametrize("make", MAKERS, ids=lambda f: f.__name__)
def test_seeded_reproducible_and_in_range(make):
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-5e4, 5e4, 2000), rng.uniform(-5e3, 5e3, 2000)
    a = make(3).sample(x, y)
    b = make(3).sample(x, y)
    c = make(4).sample(x, y)
    assert a.dtype == np.float32 and np.all((a >= 0) & (a <= 1))
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.std() > 0.03  # has contrast to track


def test_world_space_and_continuous():
    tex = textures.asphalt(1)
    # same point -> same value whatever else is sampled with it (no dependence on the grid or origin)
    x = np.array([1234.56, -98765.4321, 0.125])
    y = np.array([-7.5, 3210.0, 0.0])
    single = np.array([tex.sample(x[i:i + 1], y[i:i + 1])[0] for i in range(3)])
    assert np.allclose(tex.sample(x, y), single, atol=2e-4)
    # continuous at sub-texel steps: bilinear lookups, no jumps
    xs = 100.0 + np.arange(200) * 0.01
    v = tex.sample(xs, np.zeros_like(xs))
    assert np.abs(np.diff(v)).max() < 0.05


def test_far_from_origin_keeps_sub_texel_precision():
    tex = textures.speckle(0, dot_mm=2.0)
    x = np.linspace(0.0, 20.0, 400)
    near = tex.sample(x + 2 * 512.0 * 2 / 8 * 2048 / 512, np.zeros_like(x))  # whole tile periods away
    period = 2048 * 2.0 / 8
    far = tex.sample(x + 400 * period, np.zeros_like(x))
    assert np.abs(near - far).max() < 1e-3


def test_speckle_coverage():
    v = textures.speckle(2, dot_mm=3.0, coverage=0.5).sample(*np.meshgrid(np.arange(0, 400, 0.7), np.arange(0, 300, 0.7)))
    assert 0.4 < (v < 0.5).mean() < 0.6


def test_paving_texture_joints_match_height_field_joints():
    tex = textures.belgian_paving(5)
    road = heightfield.belgian_paving(5, base_class=None)
    xx, yy = np.meshgrid(np.arange(0, 1000, 1.0), np.arange(0, 500, 1.0))
    joint_h = road.height_mm(xx, yy) < -5.0
    joint_t = tex.sample(xx, yy) < 0.2
    agree = (joint_h == joint_t).mean()
    assert joint_h.mean() > 0.1 and agree > 0.95


def test_tread_periodic_in_circumference():
    t = textures.tyre_tread(1, circumference_mm=1979.2, width_mm=195.0)
    s = np.linspace(0, 300, 500)
    w = np.full_like(s, 80.0)
    assert np.abs(t.sample(s, w) - t.sample(s + 1979.2, w)).max() < 2e-3


@pytest.mark.parametrize("call, word", [
    (lambda: textures.asphalt(texel_mm=0.0), "texel_mm"),
    (lambda: textures.asphalt(coverage=1.5), "coverage"),
    (lambda: textures.speckle(dot_mm=-1.0), "dot_mm"),
    (lambda: textures.tyre_tread(circumference_mm=0.0), "circumference_mm"),
    (lambda: textures.PavingLayout(joint_mm=50.0), "joint_mm"),
])
def test_bad_texture_parameters(call, word):
    with pytest.raises(DicvdError, match=word):
        call()
