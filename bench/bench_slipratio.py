"""Benchmark of the slip-ratio tracker: frames per second at 640x480 on one core, and accuracy.

The same simulated runs (``dicvd sim slip_ratio_brake``: the thesis' braking ramp 0 -> -30 % at
20 km/h with a 100 Hz camera ahead of the tyre, the same behind it, 5 km/h, and 60 km/h at
500 Hz) through three trackers, timed in the same run:

* ``lk`` (the default): corners in the window, LK on frame k+1 warped by the predicted road
  homography and by the predicted wheel turn on the tread cylinder, the pair's span grown at low
  speed (dicvd.slipratio.track);
* ``sift``: the thesis' tracker, SIFT key points in the window matched into a band of the next
  frame (brute force, ratio test, cross-check), selectable with ``track_contact.method=sift``;
* naive OpenCV: SIFT on every whole frame + a brute-force matcher with Lowe's ratio test on
  every consecutive pair (timing baseline; its matches are not classified).

fps = frames of footage tracked per second of compute (rendering and the classify / slip
stages excluded; cv2 on one thread). Accuracy per tracker through classify and slip against
the truth: slip RMS (%-points), V_road RMS and worst (%), contact row RMS and worst (px), the
change of R_e (worst, mm), good samples. Prints figures, asserts nothing.

Usage: ``python bench/bench_slipratio.py [--frames 130] [--out DIR]``.
"""
from __future__ import annotations

import argparse
import glob
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.slipratio.scenes import process, simulate  # noqa: E402
from dicvd.slipratio.track import TrackParams  # noqa: E402


def scenes(n: int) -> dict:
    ramp = {"slip_max": -0.3, "brake_start_s": 0.1, "brake_ramp_s": (n - 20) / 100.0}
    short = max(30, n // 3)
    return {
        "front 20 km/h 100 Hz, 0 -> -30 %": dict(n_frames=n, **ramp),
        "behind 20 km/h 100 Hz, 0 -> -30 %": dict(n_frames=n, camera_side="behind", **ramp),
        "front 5 km/h 100 Hz": dict(n_frames=short, speed_km_h=5.0, slip_max=-0.3, brake_start_s=0.0,
                                    brake_ramp_s=short / 100.0),
        "front 60 km/h 500 Hz": dict(n_frames=short, speed_km_h=60.0, fps=500.0, exposure_ms=0.05, slip_max=-0.3,
                                     brake_start_s=0.0, brake_ramp_s=0.2),
    }


def naive_fps(out: Path) -> float:
    imgs = [cv2.imread(f, 0) for f in sorted(glob.glob(str(out / "run01/cam0/*.png")))]
    sift = cv2.SIFT_create()
    bf = cv2.BFMatcher(cv2.NORM_L2)
    t0 = time.perf_counter()
    prev = None
    for img in imgs:
        k, d = sift.detectAndCompute(img, None)
        if prev is not None and d is not None and prev[1] is not None:
            m = bf.knnMatch(prev[1], d, k=2)
            [x[0] for x in m if len(x) == 2 and x[0].distance < 0.8 * x[1].distance]
        prev = (k, d)
    return len(imgs) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=130)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    import scipy.optimize  # noqa: F401  (imported before the timing)
    root = args.out or Path(tempfile.mkdtemp(prefix="bench-slip-"))
    print(f"slip-ratio tracker at 640x480, one core; runs in {root}")
    hdr = (f"{'scene':36s} {'tracker':6s} {'fps':>6s} {'x naive':>8s} {'slip RMS pp':>11s} {'V_road RMS %':>12s} "
           f"{'V_road max %':>12s} {'row RMS px':>10s} {'row max px':>10s} {'dR_e max mm':>11s} {'good':>7s}")
    print(hdr)
    for name, ov in scenes(args.frames).items():
        out = root / name.split(",")[0].replace(" ", "_").replace("/", "")
        if not (out / "campaign.yaml").exists():
            simulate(out, **ov)
        base = naive_fps(out)
        print(f"{name:36s} {'naive':6s} {base:6.1f} {1.0:8.2f}")
        for method in ("lk", "sift"):
            samples, truth, pairs, err = process(out, track=TrackParams(method=method))
            fps = len(truth) / pairs.attrs["track_s"]      # the tracking alone
            print(f"{name:36s} {method:6s} {fps:6.1f} {fps / base:8.2f} {err['slip_rms_pct_points']:11.3f} "
                  f"{err['v_road_rms_error_pct']:12.3f} {err['v_road_max_error_pct']:12.3f} "
                  f"{err['contact_row_rms_error_px']:10.2f} {err['contact_row_max_error_px']:10.2f} "
                  f"{err['rolling_radius_change_max_error_mm']:11.2f} {int(err['good']):4d}/{int(err['samples'])}",
                  flush=True)


if __name__ == "__main__":
    main()
