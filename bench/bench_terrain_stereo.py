"""Benchmark of the terrain stereo stage: samples/s at 640x480 on one core, against plain OpenCV SGBM
in the same run, with the accuracy each buys.

* ours (dicvd.terrain.stereo.organised_cloud with the stage's defaults): rectification, SGBM over
  the full width (padded), the right view's own SGBM for the left-right check, uniqueness and
  speckle filters, dense sub-pixel refinement, reprojection; also with the refinement off and
  with the left-right check off, to show what each costs;
* plain OpenCV: rectification, ``cv2.StereoSGBM`` with the same range, window and penalties and
  its filters off (OpenCV's defaults), ``cv2.reprojectImageTo3D``.

Pairs: the terrain rig of ``dicvd sim terrain_profile`` (6 mm lenses, 120 mm baseline, 600 mm
up) over the sinusoid and Belgian paving at 640x480, depth against the renderer's; the disparity
range from the stage's default depth range (400-900 mm). Then the real Middlebury Aloe pair
(1282x1110) against its ground-truth disparity. Also the cost of storing a sample (zarr, zstd).

samples/s = stereo pairs turned into clouds per second of compute on one core (cv2.setNumThreads(1),
rendering excluded), the best of ``--repeat`` runs. Prints figures, asserts nothing.
Usage: ``python bench/bench_terrain_stereo.py [--repeat 3] [--no-aloe]``.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from dicvd.rig import depth_resolution_canonical_mm  # noqa: E402
from dicvd.terrain import stereo as st  # noqa: E402
from tests.terrain import stereo_truth as truth  # noqa: E402


def timed(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def plain_cloud(left, right, maps, p):
    rl, rr = st.rectify_pair(left, right, maps)
    d = st.plain_sgbm_px(rl, rr, p)
    xyz = st.reproject(d, maps.Q)
    return xyz, rl, np.isfinite(xyz).all(axis=2), d


def depth_figures(pair, xyz, valid):
    e = truth.depth_errors_mm(xyz, valid, pair.maps.R1, pair.camera.K, pair.camera.dist, pair.depth_mm)
    step = depth_resolution_canonical_mm(float(np.median(pair.depth_mm)), truth.BASELINE_MM, truth.FOCAL_MM,
                                         truth.PIXEL_UM / 1000.0)
    return (f"valid {valid.mean():.3f}  bias {np.median(e):+.3f} mm  rms {np.sqrt(np.mean(e ** 2)):.3f} mm  "
            f"beyond 1 px ({step:.2f} mm) {np.mean(np.abs(e) > step):.4f}")


def aloe_figures(d, gt):
    known = gt > 0
    both = known & np.isfinite(d)
    e = np.abs(d[both] - gt[both])
    return (f"density {both.sum() / known.sum():.3f}  >1 px {np.mean(e > 1):.4f}  >2 px {np.mean(e > 2):.4f}  "
            f"median {np.median(e):.3f} px")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--no-aloe", action="store_true")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print("terrain stereo, 640x480, one core (cv2.setNumThreads(1)), best of", args.repeat)
    for variant in ("sinusoid", "belgian"):
        pair = truth.render_pair(variant, 640, 480, x_mm=300.0, seed=1)
        d0, n = st.disparity_range_px(pair.maps.focal_px, pair.maps.baseline_mm, 400.0, 900.0)
        ours = st.SgbmParams(min_disparity_px=d0, num_disparities_px=n)
        runs = {
            "plain OpenCV SGBM": lambda p=ours: plain_cloud(pair.left, pair.right, pair.maps, p),
            "dicvd (stage defaults)": lambda p=ours: st.organised_cloud(pair.left, pair.right, pair.maps, p),
            "dicvd, refinement off": lambda p=replace(ours, subpixel_window_px=0):
                st.organised_cloud(pair.left, pair.right, pair.maps, p),
            "dicvd, left-right check off": lambda p=replace(ours, lr_max_diff_px=-1):
                st.organised_cloud(pair.left, pair.right, pair.maps, p),
        }
        print(f"\n{variant}: disparities {d0}..{d0 + n - 1} px ({n})")
        base = None
        for name, fn in runs.items():
            t, (xyz, grey, valid, _) = timed(fn, args.repeat)
            base = base or t
            print(f"  {name:28s} {1.0 / t:6.2f} samples/s ({t * 1000:6.0f} ms, {t / base:4.2f}x plain)  "
                  f"{depth_figures(pair, xyz, valid)}")
        with tempfile.TemporaryDirectory() as tmp:
            import zarr
            from storage.frames import _compressors
            g = zarr.open_group(str(Path(tmp) / "c.zarr"), mode="w")
            h, w = valid.shape
            a = g.create_array("xyz_mm", shape=(4, h, w, 3), chunks=(1, h, w, 3), dtype="float32",
                               fill_value=float("nan"), compressors=_compressors("zstd"))
            t, _ = timed(lambda: a.__setitem__(0, xyz), args.repeat)
            size = sum(f.stat().st_size for f in (Path(tmp) / "c.zarr" / "xyz_mm").rglob("*") if f.is_file())
            print(f"  storing a sample's xyz_mm (zstd): {t * 1000:.0f} ms, {size / 1e6:.2f} MB "
                  f"(raw {xyz.nbytes / 1e6:.2f} MB)")

    if args.no_aloe:
        return
    ddir = REPO.parent / "shared" / "data" / "opencv-aloe-stereo"
    left = cv2.imread(str(ddir / "aloeL.jpg"), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(ddir / "aloeR.jpg"), cv2.IMREAD_GRAYSCALE)
    gt = cv2.imread(str(ddir / "aloeGT.png"), cv2.IMREAD_UNCHANGED).astype(np.float32)
    p = st.SgbmParams(min_disparity_px=32, num_disparities_px=192)
    print(f"\nMiddlebury Aloe {left.shape[1]}x{left.shape[0]}, disparities 32..223, against the ground truth "
          "(whole pixels; 0 = unknown)")
    for name, fn in (("plain OpenCV SGBM", lambda: st.plain_sgbm_px(left, right, p)),
                     ("dicvd (stage defaults)", lambda: st.disparity_px(left, right, p)),
                     ("dicvd, refinement off", lambda: st.disparity_px(left, right, replace(p, subpixel_window_px=0))),
                     ("dicvd, left-right check off", lambda: st.disparity_px(left, right, replace(p, lr_max_diff_px=-1))),
                     ("plain OpenCV SGBM, mode hh", lambda: st.plain_sgbm_px(left, right, replace(p, mode="hh"))),
                     ("dicvd, mode hh", lambda: st.disparity_px(left, right, replace(p, mode="hh")))):
        t, d = timed(fn, 1)
        print(f"  {name:28s} {aloe_figures(d, gt)}  ({t:.1f} s)")


if __name__ == "__main__":
    main()
