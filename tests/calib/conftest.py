"""Shared fixtures of the calibration tests: real OpenCV data paths and simulated target sets.

Simulated sets are rendered once per session (a few seconds) and shared by the tests.
"""
from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
OPENCV_STEREO = REPO.parent / "shared" / "data" / "opencv-stereo-chessboard"


@pytest.fixture(scope="session")
def opencv_stereo_dir() -> Path:
    if not OPENCV_STEREO.is_dir():
        pytest.skip(f"real data not found at {OPENCV_STEREO} (needs shared/ beside the repo)")
    return OPENCV_STEREO


@pytest.fixture(scope="session")
def left_images(opencv_stereo_dir) -> list[Path]:
    return sorted(opencv_stereo_dir.glob("left*.jpg"))


@pytest.fixture(scope="session")
def right_images(opencv_stereo_dir) -> list[Path]:
    return sorted(opencv_stereo_dir.glob("right*.jpg"))


@pytest.fixture(scope="session")
def sim_chessboard():
    from dicvd.calib.targets import TargetSpec
    from dicvd.sim.targets import simulate_mono_views
    return simulate_mono_views(TargetSpec("chessboard", 11, 8, 15.0), n_views=14, seed=2, blur_sigma_px=1.0)


@pytest.fixture(scope="session")
def sim_circles():
    from dicvd.calib.targets import TargetSpec
    from dicvd.sim.targets import simulate_mono_views
    return simulate_mono_views(TargetSpec("circles", 9, 7, 18.0), n_views=20, seed=1, blur_sigma_px=1.0)


@pytest.fixture(scope="session")
def sim_stereo():
    from dicvd.calib.targets import TargetSpec
    from dicvd.sim.targets import simulate_stereo_views
    return simulate_stereo_views(TargetSpec("circles", 9, 7, 18.0), n_views=14, seed=5, blur_sigma_px=1.0)
