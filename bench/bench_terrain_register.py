"""Registration (the register stage's algorithm) at 640x480 on one core, and its accuracy per
simulated terrain variant over >= 5 m.

1. Throughput: samples/s of :func:`dicvd.terrain.register.register_run` (chain every sample, ICP at
   50 % overlap) on dense SGBM clouds of rendered stereo pairs (exact rectification), against
   Open3D's own point-to-plane ICP between consecutive clouds started from the identity (no
   chain seed), in the same run on the same clouds, with the accuracy each reaches.
2. Accuracy: ``dicvd sim terrain_profile`` (variants flat, sinusoid, belgian, iso8608_B, iso8608_C;
   12 calibration views) through ``dicvd campaign run`` (calibrate -> ingest -> stereo -> register),
   the register stage's ``truth_errors.parquet``: position drift (% of distance), roll / pitch max
   error (deg), height RMS (mm). ``--no-dist`` also runs them with the lenses' distortion set to 0.

Usage: bench/bench_terrain_register.py [--quick] [--variants flat,sinusoid] [--metres 5] [--no-dist]
"""
from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")      # one core (Open3D, BLAS)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
cv2.setNumThreads(1)


def clouds_640(n: int, variant: str = "belgian"):
    """``n`` SGBM clouds at 640x480 along ``variant``, 100 mm apart (1 m/s, 10 fps), with truth."""
    from dicvd.calib.stereo import stereo_rectify
    from dicvd.sim import motion as mo
    from dicvd.sim.camera import Camera, StereoRig
    from dicvd.sim.ground import Imaging, render_stereo
    from dicvd.terrain.stereo import SgbmParams, disparity_range_px, organised_cloud, rectify_maps
    from tests.terrain import stereo_truth as st
    W, H = 640, 480
    cam = Camera.from_lens(6.0, 7.5, W, H, **st.DIST)
    rig = StereoRig.canonical(cam, 120.0)
    surf, tex = st.surface(variant, 0)
    mount = mo.Mount(600.0, (180.0, 0.0, -90.0))
    t = 0.02 + np.arange(n) * 0.1
    motion = mo.body_response(mo.straight_run(mo.constant_speed(3.6), 0.0), surf.height_mm, t[-1] + 0.2, t_start_s=0.0)
    tr = motion.sample(t)
    R1, R2, P1, P2, Q, _, _ = stereo_rectify(cam.K, cam.dist, cam.K, cam.dist, (W, H), rig.R, rig.t_mm)
    maps = rectify_maps(cam.K, cam.dist, cam.K, cam.dist, R1, R2, P1, P2, Q, (W, H))
    d0, nd = disparity_range_px(maps.focal_px, maps.baseline_mm, 400, 900)
    sp = SgbmParams(min_disparity_px=d0, num_disparities_px=nd)
    out = []
    for k, pose in enumerate(mo.camera_poses(tr, mount)):
        fl, fr = render_stereo(rig, pose, surf, tex, imaging=Imaging(supersample=2), seed=k)
        xyz, grey, _, _ = organised_cloud(fl.image, fr.image, maps, sp)
        out.append((k, k, float(t[k]), xyz, grey))
    truth = pd.DataFrame({"t_s": t, "x_mm": tr.position_mm[:, 0], "y_mm": tr.position_mm[:, 1],
                          "z_mm": tr.position_mm[:, 2], "roll_deg": tr.roll_deg, "pitch_deg": tr.pitch_deg,
                          "yaw_deg": tr.yaw_deg})
    return out, truth, P1[:, :3], R1


def throughput(n: int) -> None:
    import open3d as o3d
    from dicvd.terrain import register as reg
    samples, truth, K, R1 = clouds_640(n)
    mount = {"height_mm": 600.0, "rpy_deg": [180.0, 0.0, -90.0]}
    t0 = time.perf_counter()
    poses, T = reg.register_run(samples, mount, reg.RegisterParams(), K=K, R_rect=R1)
    t_chain = time.perf_counter() - t0
    ref = reg.reference_poses(truth, truth["t_s"])
    _, summ = reg.pose_errors(poses, ref, "truth")
    summ = summ.set_index("quantity")
    # Open3D's own ICP, consecutive clouds from the identity (no seed): the same strides, a
    # correspondence distance that can reach 100 mm of motion, then the same fine levels
    ip = reg.IcpParams()
    T_tot = [np.eye(4)]
    t0 = time.perf_counter()
    for k in range(1, n):
        tgt = reg.prepare_target(reg.strided(samples[k - 1][3], ip.target_stride), ip)
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(reg.strided(samples[k][3], ip.source_stride)))
        Tk = np.eye(4)
        for d in (120.0, 30.0, 8.0, 2.0, 1.0):
            Tk = np.asarray(o3d.pipelines.registration.registration_icp(
                src, tgt, d, Tk, o3d.pipelines.registration.TransformationEstimationPointToPlane(),
                o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=30)).transformation)
        T_tot.append(T_tot[-1] @ Tk)
    t_icp = time.perf_counter() - t0
    T_vc = reg.mount_transform(mount, R1)
    rows = []
    for k, Tt in enumerate(T_tot):
        Twv = T_vc @ Tt @ reg.invert(T_vc)
        rows.append({"sample": k, "t_s": samples[k][2], "method": "icp", "x_m": Twv[0, 3] / 1e3,
                     "y_m": Twv[1, 3] / 1e3, "z_m": Twv[2, 3] / 1e3, **dict(zip(("roll_deg", "pitch_deg", "yaw_deg"),
                                                                              reg.euler_deg(Twv[:3, :3])))})
    _, s2 = reg.pose_errors(pd.DataFrame(rows), ref, "truth")
    s2 = s2.set_index("quantity")
    print(f"640x480 Belgian paving, {n} samples 100 mm apart, one core:")
    print(f"  register_run (chain + ICP at 50 % overlap): {n / t_chain:6.2f} samples/s; drift "
          f"{summ.loc['position drift', 'max_abs']:.3f} %, pitch max {summ.loc['pitch', 'max_abs']:.3f} deg; "
          f"methods {poses['method'].value_counts().to_dict()}")
    print(f"  Open3D ICP from the identity (no seed):     {(n - 1) / t_icp:6.2f} samples/s; drift "
          f"{s2.loc['position drift', 'max_abs']:.3f} %, pitch max {s2.loc['pitch', 'max_abs']:.3f} deg")
    print(f"  ratio: {(n / t_chain) / ((n - 1) / t_icp):.2f}x")


def accuracy(variants, metres: float, dist: bool, size=(640, 480)) -> pd.DataFrame:
    rows = []
    for v in variants:
        with tempfile.TemporaryDirectory() as tmp:
            fps = 10.0 if size[1] >= 480 else 20.0            # ~70 % overlap between samples
            n = int(round(metres * fps)) + 1                   # 1 m/s
            sets = ["--set", f"variant={v}", "--set", f"n_frames={n}", "--set", f"fps={fps}", "--set", "calib_views=12",
                    "--set", f"width_px={size[0]}", "--set", f"height_px={size[1]}"]
            if not dist:
                sets += ["--set", "dist=[0, 0, 0, 0, 0]"]
            env = dict(os.environ, PYTHONPATH=str(REPO))
            exe = str(Path(sys.executable).parent / "dicvd")
            t0 = time.perf_counter()
            subprocess.run([exe, "sim", "terrain_profile", "--out", f"{tmp}/sim", *sets], check=True, env=env,
                           stdout=subprocess.DEVNULL)
            r = subprocess.run([exe, "--store", f"{tmp}/store", "campaign", "run", f"{tmp}/sim/campaign.yaml"],
                               env=env, capture_output=True, text=True)
            if r.returncode != 0:
                print(r.stdout[-2000:], r.stderr[-2000:])
                rows.append({"variant": v, "distortion": dist, "error": "run failed"})
                continue
            d = next(Path(f"{tmp}/store/campaigns").glob("*/runs/run01/stages/register"))
            t = pd.read_parquet(d / "truth_errors.parquet").set_index("quantity")
            poses = pd.read_parquet(d / "poses.parquet")
            rows.append({"variant": v, "distortion": dist, "size": f"{size[0]}x{size[1]}", "samples": len(poses),
                         "distance_m": float(t.loc["position drift", "distance_m"]),
                         "drift_pct": float(t.loc["position drift", "max_abs"]),
                         "roll_max_deg": float(t.loc["roll", "max_abs"]),
                         "pitch_max_deg": float(t.loc["pitch", "max_abs"]),
                         "height_rms_mm": float(t.loc["height", "rms"]),
                         "methods": poses["method"].value_counts().to_dict(),
                         "wall_s": round(time.perf_counter() - t0, 1)})
            print(rows[-1], flush=True)
    return pd.DataFrame(rows)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="throughput on 6 samples, accuracy on 1 m of flat")
    ap.add_argument("--variants", default="flat,sinusoid,belgian,iso8608_B,iso8608_C")
    ap.add_argument("--metres", type=float, default=5.0)
    ap.add_argument("--no-dist", action="store_true", help="also without lens distortion")
    ap.add_argument("--no-dist-only", action="store_true", help="only without lens distortion")
    ap.add_argument("--size", default="640x480", help="accuracy runs' image size (WxH)")
    ap.add_argument("--skip-throughput", action="store_true")
    a = ap.parse_args()
    if not a.skip_throughput:
        throughput(6 if a.quick else 12)
    variants = ["flat"] if a.quick else a.variants.split(",")
    metres = 1.0 if a.quick else a.metres
    size = tuple(int(v) for v in a.size.split("x"))
    res = [] if a.no_dist_only else [accuracy(variants, metres, True, size)]
    if a.no_dist or a.no_dist_only:
        res.append(accuracy(variants, metres, False, size))
    table = pd.concat(res, ignore_index=True)
    pd.set_option("display.width", 200)
    print("\nregister accuracy against the simulator's truth (acceptance: drift <= 0.5 %, roll/pitch <= 0.1 deg, "
          "height <= 1 mm RMS):")
    print(table.to_string(index=False))
