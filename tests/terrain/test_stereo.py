"""dicvd.terrain.stereo: dense disparity and organised clouds, against ground truth.

* the real Middlebury Aloe pair (ground-truth disparity; ../shared/data/opencv-aloe-stereo)
  against OpenCV's plain SGBM with the same matching costs;
* rendered pairs of the terrain rig over each terrain variant against the renderer's depth, with
  tolerances from the rig's depth resolution (thesis eqs 4.15-4.16).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from dicvd.errors import DicvdError
from dicvd.rig import depth_resolution_canonical_mm
from dicvd.terrain import stereo as st
from tests.helpers import SHARED_DATA
from tests.terrain import stereo_truth as truth

ALOE = SHARED_DATA / "opencv-aloe-stereo"


def aloe_figures(d: np.ndarray, gt: np.ndarray) -> dict:
    """Share of pixels with an error above 1 and 2 px, median error, over the pixels with ground
    truth that the method returned (and their share: its density)."""
    known = gt > 0
    both = known & np.isfinite(d)
    e = np.abs(d[both] - gt[both])
    return {"density": both.sum() / known.sum(), "above_1px": float(np.mean(e > 1)),
            "above_2px": float(np.mean(e > 2)), "median_px": float(np.median(e))}


@pytest.fixture(scope="module")
def aloe():
    left = cv2.imread(str(ALOE / "aloeL.jpg"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(ALOE / "aloeR.jpg"), cv2.IMREAD_GRAYSCALE)
    gt = cv2.imread(str(ALOE / "aloeGT.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)  # 0 = unknown
    return left, right, gt


def fraction_shares(d: np.ndarray) -> tuple[float, float]:
    """Shares of disparities whose fractional part is within [-1/16, 1/16) of a whole and of a
    half pixel: 1/8 each for values spread evenly over the sub-pixel range (SGBM's 1/16 px steps
    included); values locked to whole pixels crowd the first."""
    f = (d[np.isfinite(d)] + 1 / 16) % 1.0
    return float(np.mean(f < 1 / 8)), float(np.mean((f >= 0.5) & (f < 5 / 8)))


def test_aloe_against_plain_sgbm(aloe):
    left, right, gt = aloe
    # ground truth 43..211 px: search 32..223
    p = st.SgbmParams(min_disparity_px=32, num_disparities_px=192)
    plain_d = st.plain_sgbm_px(left, right, p)
    unrefined = st.disparity_px(left, right, dataclasses.replace(p, subpixel_window_px=0))
    ours_d = st.refine_subpixel(left, right, unrefined, p.subpixel_window_px, p.subpixel_iters, p.subpixel_max_px)
    plain, ours = aloe_figures(plain_d, gt), aloe_figures(ours_d, gt)
    print(f"\nAloe plain SGBM: {plain}\nAloe dicvd:      {ours}\nAloe dicvd without the refinement: "
          f"{aloe_figures(unrefined, gt)}\nshares near a whole / a half pixel (1/8 each if spread evenly): "
          f"SGBM {fraction_shares(unrefined)}, refined {fraction_shares(ours_d)}")
    # the acceptance: no more wrong pixels (> 2 px) than plain SGBM, at no real loss of density
    assert ours["above_2px"] <= plain["above_2px"]
    assert ours["above_2px"] <= 0.5 * plain["above_2px"]      # measured 1.5 % against 6.0 %
    assert ours["density"] >= 0.95 * plain["density"]
    # the ground truth is in whole pixels, so exact sub-pixel values are 0.25 px off it in the
    # median; SGBM's values lean towards whole pixels and get closer to it (0.25 and 0.19 px) ...
    assert ours["median_px"] <= 0.4
    # ... which shows on real images too (measured 0.28 / 0.054; refined 0.14 / 0.11)
    whole, half = fraction_shares(unrefined)
    assert whole > 2 / 8 and half < 0.6 / 8
    whole, half = fraction_shares(ours_d)
    assert 0.8 / 8 < half and whole < 1.25 / 8


def render(variant):
    return truth.render_pair(variant, 320, 240, x_mm=300.0, seed=1)


@pytest.fixture(scope="module")
def pairs():
    return {}


def depth_check(pair, p: st.SgbmParams):
    xyz, grey, valid, _ = st.organised_cloud(pair.left, pair.right, pair.maps, p)
    e = truth.depth_errors_mm(xyz, valid, pair.maps.R1, pair.camera.K, pair.camera.dist, pair.depth_mm)
    z = float(np.median(pair.depth_mm))
    # eq 4.16: the depth step of one pixel of disparity at this depth
    step = depth_resolution_canonical_mm(z, truth.BASELINE_MM, truth.FOCAL_MM, truth.PIXEL_UM / 1000.0)
    return e, step, valid, grey


@pytest.mark.parametrize("variant", ["flat", "sinusoid", "belgian", "iso8608_B", "iso8608_C"])
def test_depth_against_the_renderer(variant, pairs):
    pair = pairs.setdefault(variant, render(variant))
    d0, n = st.disparity_range_px(pair.maps.focal_px, pair.maps.baseline_mm, 400.0, 900.0)
    e, step, valid, grey = depth_check(pair, st.SgbmParams(min_disparity_px=d0, num_disparities_px=n))
    med, rms = float(np.median(e)), float(np.sqrt(np.mean(e ** 2)))
    robust = 1.4826 * float(np.median(np.abs(e - med)))
    far = float(np.mean(np.abs(e) > step))
    print(f"\n{variant}: 1 px = {step:.2f} mm; valid {valid.mean():.3f}, bias {med:+.3f} mm, robust sd "
          f"{robust:.3f} mm, rms {rms:.3f} mm, beyond 1 px {far:.4f}")
    # the right camera sees about half of the left image at 320 px (disparity ~160 px)
    assert valid.mean() >= 0.4
    assert grey.dtype == np.uint8 and grey.shape == valid.shape
    # no bias beyond 1/20 px of disparity (SGBM alone: -0.9 mm = 0.24 px on the flat ground)
    assert abs(med) <= 0.05 * step
    # the spread of a quarter pixel, and at most 3 % of the points a pixel off (paving joints)
    assert robust <= 0.25 * step
    assert far <= 0.03


def test_subpixel_refinement_removes_pixel_locking(pairs):
    """Flat ground at 600 mm: SGBM's parabola values lean to whole pixels (the renderer's
    disparity is 159.57 px); the refinement takes the bias out."""
    pair = pairs.setdefault("flat", render("flat"))
    d0, n = st.disparity_range_px(pair.maps.focal_px, pair.maps.baseline_mm, 400.0, 900.0)
    raw, step, _, _ = depth_check(pair, st.SgbmParams(min_disparity_px=d0, num_disparities_px=n,
                                                      subpixel_window_px=0))
    refined, _, _, _ = depth_check(pair, st.SgbmParams(min_disparity_px=d0, num_disparities_px=n))
    print(f"\nflat: bias {np.median(raw):+.3f} mm (SGBM) -> {np.median(refined):+.3f} mm (refined)")
    assert abs(np.median(raw)) > 0.1 * step
    assert abs(np.median(refined)) < 0.05 * step


def test_left_right_check_keeps_only_agreeing_pixels():
    """A left pixel x with disparity d is kept when the right view's disparity at x - d (either
    neighbouring column) agrees within the tolerance; occluded (no right value), outside and
    disagreeing pixels are dropped."""
    d_left = np.array([[10.0, 10.4, 10.0, 10.0, 3.0, np.nan, 10.0]], np.float32)
    w = 40
    d_right = np.full((1, w), 10.0, np.float32)
    cols = np.arange(7) + 20
    d_left = np.pad(d_left, ((0, 0), (20, w - 27)), constant_values=np.nan)
    d_right[0, 20 - 10 + 2] = 13.0            # column 22's match disagrees by 3 px
    d_right[0, 20 - 10 + 3] = np.nan          # column 23's match is occluded in the right view
    out = st._left_right_check(d_left, d_right, 1.0)[0, cols]
    # kept: 20 (exact), 21 (10.4 vs 10 at columns 10.6 -> 10 and 11); dropped: 22, 23, 25 (NaN);
    # 24: d = 3 maps to column 21 where the right view says 10
    assert np.isfinite(out).tolist() == [True, True, False, False, False, False, True]
    edge = np.full((1, w), np.nan, np.float32)
    edge[0, 5] = 10.0                         # its match would be at column -5: outside
    assert np.isnan(st._left_right_check(edge, d_right, 1.0)[0, 5])


def test_bad_pairs_are_refused():
    a = np.zeros((40, 64), np.uint8)
    with pytest.raises(DicvdError, match="8-bit"):
        st.disparity_px(a.astype(np.uint16), a.astype(np.uint16), st.SgbmParams(num_disparities_px=16))
    with pytest.raises(DicvdError, match="one size"):
        st.disparity_px(a, a[:, :32], st.SgbmParams(num_disparities_px=16))
    with pytest.raises(DicvdError, match="multiple of 16"):
        st.SgbmParams(num_disparities_px=20)
    with pytest.raises(DicvdError, match="depth range"):
        st.disparity_range_px(800.0, 120.0, 900.0, 400.0)
    K = np.array([[800.0, 0, 160], [0, 800, 120], [0, 0, 1]])
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (320, 240), np.eye(3),
                                                np.array([0.0, -120.0, 0.0]))
    with pytest.raises(DicvdError, match="vertical"):
        st.rectify_maps(K, np.zeros(5), K, np.zeros(5), R1, R2, P1, P2, Q, (320, 240))
    pair = truth.Pair(a, a, a.astype(np.float32), None, None)
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(K, np.zeros(5), K, np.zeros(5), (320, 240), np.eye(3),
                                                np.array([-120.0, 0.0, 0.0]))
    maps = st.rectify_maps(K, np.zeros(5), K, np.zeros(5), R1, R2, P1, P2, Q, (320, 240))
    with pytest.raises(DicvdError, match="calibration is for 320x240"):
        st.organised_cloud(pair.left, pair.right, maps)


def test_sixteen_bit_frames_and_ply(tmp_path, pairs):
    import open3d as o3d
    pair = pairs.setdefault("sinusoid", render("sinusoid"))
    # 12-bit data in 16-bit words: scaled to 8 bits for matching, the same cloud
    wide = truth.Pair((pair.left.astype(np.uint16) * 16), (pair.right.astype(np.uint16) * 16), pair.depth_mm,
                      pair.camera, pair.maps)
    d0, n = st.disparity_range_px(pair.maps.focal_px, pair.maps.baseline_mm, 400.0, 900.0)
    p = st.SgbmParams(min_disparity_px=d0, num_disparities_px=n)
    e8, step, v8, _ = depth_check(pair, p)
    e16, _, v16, grey = depth_check(wide, p)
    assert abs(v16.mean() - v8.mean()) < 0.02 and abs(np.median(e16)) <= 0.05 * step
    xyz, grey, valid, _ = st.organised_cloud(pair.left, pair.right, pair.maps, p)
    n_pts = st.write_ply(tmp_path / "s.ply", xyz, grey, valid)
    back = o3d.io.read_point_cloud(str(tmp_path / "s.ply"))
    assert n_pts == int(valid.sum()) == len(back.points)
    np.testing.assert_allclose(np.asarray(back.points), xyz[valid], atol=1e-3)
    np.testing.assert_allclose(np.asarray(back.colors)[:, 0], grey[valid] / 255.0, atol=1 / 255)


def test_frames_with_a_bad_buffer_status_give_no_sample():
    ok = np.zeros(10, np.uint8)
    frames, out = st.select_frames(10, 1, 3, ok, ok)
    assert frames.tolist() == [1, 4, 7] and out.size == 0
    left, right = ok.copy(), ok.copy()
    left[4], right[7], right[8] = 1, 4, 2       # incomplete, a dropped frame's placeholder, a timeout
    frames, out = st.select_frames(10, 1, 3, left, right)
    assert frames.tolist() == [1] and out.tolist() == [4, 7]
    assert st.select_frames(10, 0, 1, left, right)[0].tolist() == [0, 1, 2, 3, 5, 6, 9]
