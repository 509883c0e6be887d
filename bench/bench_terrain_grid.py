"""Sub-sampling cost: the structured IDW grid (thesis eqs 7.6-7.13) against the KD-tree IDW, same run.

Clouds: full-size stereo-like organised clouds (640 x 480, the terrain scenario's 6 mm lens at
600 mm: ~0.56 mm point spacing, ~360 x 270 mm each) from the simulator's exact geometry over the
thesis sinusoid, with rig motion (roll, pitch, heave) and 10 % holes, one every 100 mm (about the
thesis' 50 % overlap). Both grids at 1 mm, R = 1 mm, P = 2, over the same nodes:

* structured: :func:`dicvd.terrain.grid.organised_cloud` per cloud (world points, index model,
  window, boundary) and :func:`dicvd.terrain.grid.idw_block` per 1 m chunk (the index-structured
  neighbour search, with the extrapolation of the nodes no point reaches), numba compiled
  beforehand;
* kdtree: the clouds' world points (numpy) and :func:`dicvd.terrain.grid.kdtree_idw` per chunk
  (scipy cKDTree over all points of the clouds reaching the rows, built in the timing: it is part
  of that method; no extrapolation).

Printed: ms per metre of track for each, the ratio (target: structured >= 3x faster), and the
largest difference between them where both are defined (the test's 1e-6 m). ``--stages`` also
times the subsample and detrend stages (on the same clouds written as a stereo stage output,
poses: truth) chunk by chunk, for the 10 m figure of issue 15 (frames to grid <= 60 s: add the
stereo and register stages' own benchmarks for that).

``--e2e METRES`` runs the pipeline from frames: ``dicvd sim terrain_profile`` (640 x 480, 6 mm
lenses, 600 mm up, the thesis sinusoid, 1 m/s at 20 fps, a calibrated stereo rig), ``dicvd campaign
run`` (ingest, calibrate, stereo with ``stereo.stride=2``: one sample per 100 mm), then subsample
(``poses: truth`` while register is not in the flow) and detrend; it prints each stage's time
(from the manifests), frames-to-grid (stereo + subsample + detrend; target <= 60 s for 10 m) and
the grid against truth_height.npz: RMS after a 2nd-degree polynomial of the error is taken out
(target <= 1 mm) and the sinusoid's amplitude on the centre line after detrending (60 mm, within 5 %).

Figures (shared 2-core VM at load 12-22, so ~6-11x slower than quiet; 2026-12-18): 1 m, 11 clouds:
structured 5.9 s/m vs KD-tree 46 s/m, 7.8x faster (7.2x before the per-cloud model was compiled,
when it was left out of the timing), equal to 1.6e-16 m; subsample stage 8.4 s/m, detrend 1 s.
--e2e 10: 201 frames -> 101 samples, stereo 335 s, subsample 108 s, detrend 2.2 s; grid 10416 x 417
(11 % extrapolated); error -0.05 mm mean, 0.28 mm RMS, 0.28 mm after the polynomial; amplitude
59.5 mm of 60. --e2e 3: 0.28 mm, amplitude 56.7 mm (poly2 over 1.7 wavelengths takes part of it).

Run: .venv/bin/python bench/bench_terrain_grid.py [--metres 2] [--stages] [--e2e 10]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from dicvd.terrain import grid as tg  # noqa: E402
from tests.terrain.grid_scenes import truth_scene  # noqa: E402


def clouds_for(metres: float, spacing_mm: float = 100.0):
    n = int(round(metres * 1000 / spacing_mm)) + 1
    rng = np.random.default_rng(0)
    sc = truth_scene(n_samples=n, spacing_mm=spacing_mm, width_px=640, height_px=480, pixel_size_um=5.6,
                     roll_deg=rng.normal(0, 1, n), pitch_deg=rng.normal(0, 1, n), heave_mm=rng.normal(0, 5, n),
                     hole_share=0.1, seed=0)
    return sc, [tg.organised_cloud(c, T, k) for k, (c, T) in enumerate(zip(sc.clouds_cam, sc.T_world_cam))]


def _world_points(sc):
    """What the KD-tree method needs of each cloud: its points in the world and their bounds (numpy)."""
    from types import SimpleNamespace
    out = []
    for c, T in zip(sc.clouds_cam, sc.T_world_cam):
        w = c.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
        ok = np.isfinite(w[..., 0])
        out.append(SimpleNamespace(xyz_mm=w, bounds_mm=(w[ok, 0].min(), w[ok, 1].min(), w[ok, 0].max(),
                                                        w[ok, 1].max())))
    return out


def bench_methods(metres: float) -> None:
    t0 = time.perf_counter()
    sc, clouds = clouds_for(metres)
    print(f"{len(clouds)} clouds of 640x480 over {metres:g} m (made in {time.perf_counter() - t0:.1f} s)")
    p = tg.IdwParams(step_mm=1.0, power=2.0, radius_mm=1.0)
    spec = tg.grid_covering(clouds, p.step_mm)
    length_m = spec.nx * spec.step_mm / 1000
    print(f"grid {spec.nx} x {spec.ny} nodes ({length_m:.2f} m x {spec.ny * spec.step_mm / 1000:.2f} m at 1 mm)")
    tg.idw_block(clouds, tg.GridSpec(spec.x0_mm, spec.y0_mm, 1.0, 5, 5), p)   # compile (cached on disk)
    # each method from the clouds as stereo gives them: its own per-cloud preparation is timed
    t = time.perf_counter()
    clouds = [tg.organised_cloud(c, T, k) for k, (c, T) in enumerate(zip(sc.clouds_cam, sc.T_world_cam))]
    ts = t_prep_s = time.perf_counter() - t
    t = time.perf_counter()
    world = _world_points(sc)
    tk = t_prep_k = time.perf_counter() - t
    chunk = 1000
    worst = 0.0
    n_ext = n_def = 0
    for ix0 in range(0, spec.nx, chunk):
        ix1 = min(ix0 + chunk, spec.nx)
        t = time.perf_counter()
        s = tg.idw_block(clouds, spec, p, ix0, ix1)
        ts += time.perf_counter() - t
        t = time.perf_counter()
        k = tg.kdtree_idw(world, spec, p, ix0, ix1)
        tk += time.perf_counter() - t
        both = np.isfinite(k.height_mm) & ~s.extrapolated
        worst = max(worst, float(np.max(np.abs(s.height_mm[both] - k.height_mm[both]), initial=0.0)))
        n_ext += int(s.extrapolated.sum())
        n_def += int(both.sum())
    print(f"structured IDW (cloud models {t_prep_s:.2f} s, + extrapolation): {ts:6.2f} s = "
          f"{1000 * ts / length_m:7.0f} ms/m")
    print(f"KD-tree IDW (reference; world points {t_prep_k:.2f} s):          {tk:6.2f} s = "
          f"{1000 * tk / length_m:7.0f} ms/m")
    print(f"structured is {tk / ts:.1f}x faster (target >= 3x); largest difference where both are defined "
          f"{worst * 1e-3:.1e} m over {n_def} nodes; {n_ext} nodes extrapolated")


def bench_stages(metres: float) -> None:
    import json
    import tempfile

    import pandas as pd
    import zarr

    from storage.store import Store
    from tasks import terrain_grid as tgr
    from tasks.stage import StageContext
    sc, clouds = clouds_for(metres)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        st = tmp / "stereo"
        st.mkdir()
        n = len(sc.clouds_cam)
        g = zarr.open_group(str(st / "clouds.zarr"), mode="w")
        a = g.create_array("xyz_mm", shape=(n, 480, 640, 3), chunks=(1, 480, 640, 3), dtype=np.float32)
        for k, c in enumerate(sc.clouds_cam):
            a[k] = c
        pd.DataFrame({"sample": np.arange(n), "frame": np.arange(n), "t_s": 0.1 * np.arange(n),
                      "valid_share": 0.9}).to_parquet(st / "samples.parquet")
        (st / "rectification.json").write_text(json.dumps({"R1": np.eye(3).tolist()}))
        pd.DataFrame({"frame": np.arange(n), "x_mm": sc.x_vehicle_mm, "y_mm": 0.0, "z_mm": sc.z_vehicle_mm,
                      "roll_deg": 0.0, "pitch_deg": 0.0, "yaw_deg": 0.0}).to_parquet(tmp / "truth.parquet")
        cal = tmp / "calibrate"
        cal.mkdir()
        (cal / "rig.json").write_text(json.dumps({"mount": {"height_mm": 600.0, "rpy_deg": [180, 0, -90]}}))
        store = Store(tmp)
        spec = {"name": "run01", "truth": str(tmp / "truth.parquet")}
        refs = {k: {"path": k, "run": "run01", "fingerprint": k} for k in ("stereo", "calibrate")}
        out = tmp / "subsample"
        out.mkdir()
        ctx = StageContext(store, "c", "run01", "subsample", tgr.SubsampleStageParams(poses="truth"), out, refs, spec)
        t = time.perf_counter()
        s = tgr.subsample(ctx)
        t_sub = time.perf_counter() - t
        out2 = tmp / "detrend"
        out2.mkdir()
        ctx2 = StageContext(store, "c", "run01", "detrend", tgr.DetrendStageParams(), out2,
                            {"subsample": {"path": "subsample", "run": "run01", "fingerprint": "s"}}, spec)
        t = time.perf_counter()
        tgr.detrend(ctx2)
        t_det = time.perf_counter() - t
        print(f"subsample stage over {s['length_m']:.2f} m ({n} clouds): {t_sub:.1f} s "
              f"({1000 * t_sub / s['length_m']:.0f} ms/m; grid {s['nx']} x {s['ny']}); detrend {t_det:.1f} s")


def bench_e2e(metres: float) -> None:
    import json
    import subprocess
    import tempfile

    import pandas as pd
    from scipy.interpolate import RegularGridInterpolator

    from storage.grid_store import GridReader
    from storage.store import Store
    from tasks import register_all
    from tasks import terrain_grid as tgr
    from tasks.stage import StageContext
    register_all()
    dicvd = [sys.executable, "-m", "flows.cli"]
    n_frames = int(round(metres * 20)) + 1          # 1 m/s at 20 fps
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, DICVD_STORE=str(tmp / "store"), PYTHONPATH=str(Path(__file__).resolve().parents[1]))
        t = time.perf_counter()
        subprocess.run(dicvd + ["sim", "terrain_profile", "--out", str(tmp / "sim"), "--seed", "1", "--set",
                                f"n_frames={n_frames}", "--set", "calib_views=12"], check=True, env=env,
                       stdout=subprocess.DEVNULL)
        t_sim = time.perf_counter() - t
        t = time.perf_counter()
        subprocess.run(dicvd + ["campaign", "run", str(tmp / "sim" / "campaign.yaml"), "--set", "stereo.stride=2"],
                       check=True, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t_campaign = time.perf_counter() - t
        st = Store(tmp / "store")
        camp = st.campaigns()[0]
        spec = json.loads((st.campaign_dir(camp) / "spec.json").read_text())["runs"][0]
        t_stereo = st.manifest(camp, "run01", "stereo")["timings"]["duration_s"]
        root = st.root.resolve()

        def ref(p):
            return {"path": str(Path(p).resolve().relative_to(root)), "run": "run01", "fingerprint": "bench"}
        sub, det = tmp / "store" / "sub", tmp / "store" / "det"
        sub.mkdir()
        det.mkdir()
        ctx = StageContext(st, camp, "run01", "subsample", tgr.SubsampleStageParams(poses="truth"), sub,
                           {"stereo": ref(st.stage_dir(camp, "run01", "stereo")),
                            "calibrate": ref(st.stage_dir(camp, "_rig", "calibrate"))}, spec)
        t = time.perf_counter()
        s = tgr.subsample(ctx)
        t_sub = time.perf_counter() - t
        ctx2 = StageContext(st, camp, "run01", "detrend", tgr.DetrendStageParams(), det, {"subsample": ref(sub)}, spec)
        t = time.perf_counter()
        tgr.detrend(ctx2)
        t_det = time.perf_counter() - t
        n_samples = len(pd.read_parquet(st.stage_dir(camp, "run01", "stereo") / "samples.parquet"))
        print(f"{metres:g} m, {n_frames} frames -> {n_samples} stereo samples (640x480): sim {t_sim:.0f} s, "
              f"campaign (ingest, calibrate, stereo, report) {t_campaign:.0f} s")
        print(f"stereo {t_stereo:.1f} s + subsample {t_sub:.1f} s + detrend {t_det:.1f} s = frames to grid "
              f"{t_stereo + t_sub + t_det:.1f} s (target <= 60 s for 10 m; register not included); "
              f"grid {s['nx']} x {s['ny']}, {100 * s['extrapolated_share']:.0f} % extrapolated")
        truth = pd.read_parquet(spec["truth"]).set_index("frame")
        first = int(pd.read_parquet(st.stage_dir(camp, "run01", "stereo") / "samples.parquet")["frame"].iloc[0])
        x0, y0 = truth.loc[first, ["x_mm", "y_mm"]]
        th = np.load(Path(spec["truth"]).with_name("truth_height.npz"))
        f = RegularGridInterpolator((th["y_mm"], th["x_mm"]), th["height_mm"].astype(float), bounds_error=False)
        for name, d in (("subsample", sub), ("detrend", det)):
            r = GridReader(d / "grid.zarr")
            h = r["height_mm"][:]
            gx, gy = np.meshgrid(r.x_mm() + x0, r.y_mm() + y0, indexing="ij")
            tz = f(np.stack([gy, gx], -1))
            meas = np.isfinite(h) & ~r["extrapolated"][:] & np.isfinite(tz)
            e = (h - tz)[meas]
            xx = np.broadcast_to(r.x_mm()[:, None], h.shape)[meas] / 1000
            res = e - np.polyval(np.polyfit(xx, e, 2), xx)
            line = f"{name}: error mean {np.mean(e):+.2f} mm, RMS {np.sqrt(np.mean(e ** 2)):.2f} mm; " \
                   f"after a 2nd-degree polynomial of the error: RMS {np.sqrt(np.mean(res ** 2)):.2f} mm"
            if name == "detrend":
                j = int(np.argmin(np.abs(r.y_mm())))
                ok = meas[:, j]
                xs = r.x_mm()[ok] + x0
                A = np.column_stack([np.sin(2 * np.pi * xs / 1800), np.cos(2 * np.pi * xs / 1800), np.ones(xs.size)])
                c, *_ = np.linalg.lstsq(A, h[ok, j], rcond=None)
                line += f"; sinusoid amplitude {np.hypot(c[0], c[1]):.1f} mm (60 mm true)"
            print(line)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--metres", type=float, default=2.0)
    ap.add_argument("--stages", action="store_true")
    ap.add_argument("--e2e", type=float, default=0.0, metavar="METRES")
    a = ap.parse_args()
    if a.e2e:
        bench_e2e(a.e2e)
        sys.exit(0)
    bench_methods(a.metres)
    if a.stages:
        bench_stages(a.metres)
