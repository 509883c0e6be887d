"""Shared fixtures of the calibration tests: real OpenCV data paths and simulated target sets.

Simulated sets (``simcases``: the coverage view plan) are rendered once per session and shared.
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
    from tests.calib import simcases
    return simcases.chessboard_views()


@pytest.fixture(scope="session")
def sim_circles():
    from tests.calib import simcases
    return simcases.circles_views()


@pytest.fixture(scope="session")
def sim_stereo():
    from tests.calib import simcases
    return simcases.stereo_views()
