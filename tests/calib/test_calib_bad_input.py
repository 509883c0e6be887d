"""User errors: DicvdError naming the images and the fix; views without a detection skipped."""
from __future__ import annotations

import numpy as np
import pytest

from dicvd.calib import (MonoParams, TargetSpec, calibrate_mono_images, calibrate_stereo_images, detect_targets)
from dicvd.errors import DicvdError

SPEC = TargetSpec("chessboard", 9, 6, 25.0)


def blank(n=3, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(90, 110, (480, 640), dtype=np.uint8) for _ in range(n)]


def test_no_target_in_any_image():
    with pytest.raises(DicvdError, match=r"no chessboard 9x6 inner corners found in any of the 3 images \(view000"):
        calibrate_mono_images(blank(), SPEC)


def test_wrong_board_size_names_the_real_size(left_images):
    # Squares counted instead of inner corners: 10 x 7.
    with pytest.raises(DicvdError) as exc:
        calibrate_mono_images(left_images[:5], TargetSpec("chessboard", 10, 7, 25.0))
    msg = str(exc.value)
    assert "left01.jpg" in msg and "9x6" in msg and "cols=9, rows=6" in msg and "INNER" in msg


def test_too_few_views(left_images):
    with pytest.raises(DicvdError, match=r"only 2 of 2 images .*left01.jpg.*need at least 4"):
        calibrate_mono_images(left_images[:2], SPEC)


def test_too_few_views_configurable(left_images):
    with pytest.raises(DicvdError, match="need at least 20"):
        calibrate_mono_images(left_images, SPEC, MonoParams(min_views=20))


def test_different_left_right_counts(left_images, right_images):
    with pytest.raises(DicvdError, match=r"5 left \(left01.jpg.*4 right \(right01.jpg"):
        calibrate_stereo_images(left_images[:5], right_images[:4], SPEC)


def test_views_without_detection_are_skipped(left_images):
    imgs = list(left_images[:6]) + blank(2)
    names = [p.name for p in left_images[:6]] + ["empty1.png", "empty2.png"]
    cal = calibrate_mono_images(imgs, SPEC, names=names)
    assert cal.skipped_views == ("empty1.png", "empty2.png")
    assert cal.n_views == 6


def test_stereo_pairs_with_a_missing_detection_are_skipped(left_images, right_images):
    left = list(left_images[:6]) + blank(1)
    right = list(right_images[:6]) + [str(right_images[6])]
    st = calibrate_stereo_images(left, right, SPEC)
    assert st.skipped_views == ("left006/right07.jpg",)
    assert len(st.view_names) == 6


def test_unreadable_image(tmp_path, left_images):
    bad = tmp_path / "broken.jpg"
    bad.write_text("not an image")
    with pytest.raises(DicvdError, match=r"broken.jpg is not a readable image"):
        calibrate_mono_images(list(left_images[:4]) + [bad], SPEC)
    with pytest.raises(DicvdError, match=r"missing.jpg does not exist"):
        detect_targets([tmp_path / "missing.jpg"], SPEC)


def test_bad_target_spec():
    with pytest.raises(DicvdError, match="target type 'hexagons' is unknown"):
        TargetSpec("hexagons", 9, 6, 25.0)
    with pytest.raises(DicvdError, match="missing key 'cols'"):
        TargetSpec.from_dict({"type": "chessboard", "rows": 6, "square_mm": 25})
