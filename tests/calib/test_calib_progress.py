"""Calibration from target images reports its progress (one step per view), like every stage over a second."""
from __future__ import annotations

from dicvd.calib import TargetSpec
from dicvd.calib.mono import MonoParams, calibrate_mono_images
from dicvd.calib.stereo import StereoParams, calibrate_stereo_images

BOARD = TargetSpec("chessboard", 9, 6, 25.0)


def _recorder():
    calls = []

    def progress(label, done, total, unit="frame"):
        calls.append((label, done, total, unit))
    return calls, progress


def test_mono_calibration_reports_each_view(left_images):
    calls, progress = _recorder()
    cal = calibrate_mono_images(left_images, BOARD, MonoParams(refine_passes=0), camera="left",
                                progress=progress)
    n = len(left_images)
    assert calls == [("left target views", k, n, "view") for k in range(1, n + 1)]
    assert cal.n_views >= 10          # the progress callback changes nothing of the result


def test_stereo_calibration_reports_both_cameras(left_images, right_images):
    calls, progress = _recorder()
    calibrate_stereo_images(left_images, right_images, BOARD,
                            StereoParams(mono=MonoParams(refine_passes=0)), progress=progress)
    n = len(left_images)
    assert [c[1] for c in calls if c[0] == "left target views"] == list(range(1, n + 1))
    assert [c[1] for c in calls if c[0] == "right target views"] == list(range(1, n + 1))
    assert {c[2] for c in calls} == {n} and {c[3] for c in calls} == {"view"}
