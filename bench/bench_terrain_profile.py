"""Terrain end to end: simulated stereo frames -> clouds -> grid -> detrend -> road metrics -> CRG,
with the time of each step and the accuracy against the surface the frames were rendered from.

Default: the real Belgian block of the ASAM OpenCRG samples as the terrain (``surface: crg``),
9 m at 1 m/s (the CRG is 10 m long), 640x480 stereo at 20 fps, every 2nd frame a stereo sample
(90 samples), the grid at 1 mm. Prints:

* timings: ingest + calibrate + stereo (the campaign run, Prefect), subsample, detrend, profile,
  the CRG export; "frames to exported grid" = all of them but calibrate;
* height RMS of the grid against the surface over the measured nodes (raw and after a
  2nd-degree polynomial along x, the detrend's own model);
* the displacement PSD of the centre-line profile against the surface's, per octave over
  0.5-20 cycles/m (ratio of the octave's power);
* Belgian paving (``--surface belgian``): the PSD peaks against 1 / 136.6 mm and 2 / 136.6 mm;
  ISO 8608 roads (``--surface iso8608_B``): the class read off the profile.

The registration is the simulator's truth (``subsample.poses=truth``) unless ``--register``,
which needs the register stage.

Figures (2026-12-18, shared 2-core VM at load 14-17, i.e. ~8x slower than quiet): Belgian block,
180 frames 640x480 (8.9 m, 90 stereo samples), grid 9287 x 410 at 1 mm, 88 % of it measured:
height RMS 0.474 mm raw, 0.459 mm after a poly2 along x (bias +0.12 mm); PSD per octave
0.5-1 / 1-2 / 2-4 / 4-8 / 8-16 / 16-20 cycles/m: 0.993 / 1.002 / 1.004 / 0.994 / 0.996 / 0.961 of
the CRG's (worst 3.9 %); IRI of the 8.9 m centre line 77.23 m/km vs 77.89 on the CRG's own line;
time: ingest 13.9 s, calibrate 26.6, stereo 268, subsample 180, detrend 0.4, profile 25.7, CRG 1.3
(frames to exported grid 464 s under that load). ``--surface belgian --width 320 --height 240``
(dicvd's paving, 8.9 m): PSD peaks 7.3217 / 14.6453 cycles/m against 7.3206 / 14.6413 (+0.014 % /
+0.028 %); height RMS 1.59 mm after the poly2 (the setts' 10 mm joints at 320 px); ISO 8608 C, as the
paving's own truth profile is classed (its B base plus the setts' relief in the band).
``--surface iso8608_B`` (320x240, 8.9 m): classed B, Gd(n0) 4.52e-5 m^3 against 4.77e-5 on the true
line; PSD within 4 % per octave up to 4 cycles/m, above that the stereo noise floor of a smooth road
(1.2x / 1.5x / 2x at 4-8 / 8-16 / 16-20 cycles/m); height RMS 0.78 mm after the poly2.

Run: .venv/bin/python bench/bench_terrain_profile.py [--frames 180] [--surface crg|belgian|iso8608_B|iso8608_C]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
BELGIAN_CRG = Path("/work/shared/data/opencrg-samples/crg-bin/belgian_block.crg")


def run_stage(store, name, params, inputs, spec, module):
    from tasks.stage import StageContext
    cls = {"subsample": module.SubsampleStageParams, "detrend": module.DetrendStageParams}.get(name)
    if name == "profile":
        from tasks.terrain_profile import ProfileParams as cls
    out = store.root / "bench" / name
    out.mkdir(parents=True, exist_ok=True)
    refs = {k: {"path": str(v.relative_to(store.root)), "run": "run01", "stage": k, "fingerprint": k}
            for k, v in inputs.items()}
    ctx = StageContext(store, spec["_campaign"], "run01", name, cls(**params), out, refs, spec)
    fn = {"subsample": getattr(module, "subsample", None), "detrend": getattr(module, "detrend", None)}.get(name)
    if name == "profile":
        from tasks.terrain_profile import profile as fn
    t0 = time.perf_counter()
    summary = fn(ctx)
    return out, summary, time.perf_counter() - t0


def surface_of(kind: str, seed: int):
    from dicvd.sim import heightfield as hf
    from dicvd.sim.scenarios import _surface
    if kind == "crg":
        return hf.crg_surface(BELGIAN_CRG)
    return _surface(kind, seed)[0]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=180)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--surface", default="crg")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--step-mm", type=float, default=1.0)
    ap.add_argument("--keep", default=None, help="work folder to keep (default: a temporary one)")
    a = ap.parse_args()

    from dicvd.terrain import profile as pr
    from storage.grid_store import GridReader
    from storage.store import Store
    from tasks import terrain_grid as tgr

    work = Path(a.keep or tempfile.mkdtemp(prefix="bench-terrain-"))
    sim, store_root = work / "sim", work / "store"
    env = {**os.environ, "PYTHONPATH": str(REPO), "DICVD_PROGRESS": "0"}
    dicvd = [sys.executable, "-m", "flows.cli"]
    sets = [f"n_frames={a.frames}", f"width_px={a.width}", f"height_px={a.height}", "calib_views=12"]
    sets += [f"surface=crg {BELGIAN_CRG}"] if a.surface == "crg" else [f"variant={a.surface}"]
    t0 = time.perf_counter()
    if not (sim / "campaign.yaml").exists():
        subprocess.run(dicvd + ["sim", "terrain_profile", "--out", str(sim), "--seed", str(a.seed)]
                       + [x for s in sets for x in ("--set", s)], check=True, env=env, cwd=REPO)
    t_sim = time.perf_counter() - t0
    t0 = time.perf_counter()
    subprocess.run(dicvd + ["--store", str(store_root), "campaign", "run", str(sim / "campaign.yaml"), "--set",
                            f"stereo.stride={a.stride}"], check=True, env=env, cwd=REPO)
    t_campaign = time.perf_counter() - t0
    store = Store(store_root)
    camp = "sim-terrain-profile"
    ingest_s = json.loads((store.stage_dir(camp, "run01", "ingest") / "manifest.json").read_text())
    stereo_m = json.loads((store.stage_dir(camp, "run01", "stereo") / "manifest.json").read_text())
    cal_m = json.loads((store.stage_dir(camp, "_rig", "calibrate") / "manifest.json").read_text())
    dur = {k: m.get("timings", {}).get("duration_s", float("nan")) for k, m in
           (("ingest", ingest_s), ("stereo", stereo_m), ("calibrate", cal_m))}
    spec = {"name": "run01", "truth": str(sim / "run01" / "truth.parquet"), "_campaign": camp}
    stereo_dir = store.stage_dir(camp, "run01", "stereo")
    cal_dir = store.stage_dir(camp, "_rig", "calibrate")
    sub_out, sub_sum, t_sub = run_stage(store, "subsample", {"poses": "truth", "step_mm": a.step_mm},
                                        {"stereo": stereo_dir, "calibrate": cal_dir}, spec, tgr)
    det_out, det_sum, t_det = run_stage(store, "detrend", {}, {"subsample": sub_out}, spec, tgr)
    # the profile stage reads the detrend output as its "detrend" input
    prof_out, prof_sum, t_prof = run_stage(store, "profile", {}, {"detrend": det_out}, spec, tgr)
    t0 = time.perf_counter()
    from dicvd.terrain import crg as crgio
    g = GridReader(det_out / "grid.zarr")
    h_det = g["height_mm"][:]
    crgio.write_grid_crg(work / "road.crg", h_det, x0_mm=g.x0_mm, y0_mm=g.y0_mm, step_mm=g.step_mm)
    t_crg = time.perf_counter() - t0

    # accuracy against the surface, in the grid's frame (the first stereo sample's ground frame)
    samples = pd.read_parquet(stereo_dir / "samples.parquet")
    truth = pd.read_parquet(spec["truth"]).set_index("frame")
    first = truth.loc[int(samples["frame"].iloc[0])]
    surface = surface_of(a.surface, a.seed)
    rs = GridReader(sub_out / "grid.zarr")
    h = rs["height_mm"][:].astype(float)
    ext = rs["extrapolated"][:]
    gx, gy = np.meshgrid(rs.x_mm(), rs.y_mm(), indexing="ij")
    z_true = np.asarray(surface.height_mm(gx + first["x_mm"], gy + first["y_mm"]), float)
    ok = np.isfinite(h) & ~ext
    e = (h - z_true)[ok]
    xx = gx[ok] / 1000.0
    c = np.polyfit(xx, e, 2)
    rms_raw = float(np.sqrt(np.mean(e ** 2)))
    rms_det = float(np.sqrt(np.mean((e - np.polyval(c, xx)) ** 2)))

    prof = pd.read_parquet(prof_out / "profiles.parquet")
    y_line = float(prof["y_mm"].iloc[0])
    trend_line = np.interp(y_line, rs.y_mm(), np.arange(rs.ny))  # column position of the line
    x_m = prof["x_m"].to_numpy()
    t_line = np.asarray(surface.height_mm(x_m * 1000.0 + first["x_mm"], np.full(x_m.size, y_line + first["y_mm"])))
    meas = prof["height_mm"].to_numpy()
    okp = np.isfinite(meas)
    a0, a1 = np.flatnonzero(okp)[[0, -1]]
    sl = slice(a0, a1 + 1)
    m_line = pd.Series(meas[sl]).interpolate().to_numpy()
    psd_seg = float(min(5.0, (a1 - a0) * g.step_mm / 1000.0))
    n1, g1 = pr.displacement_psd(m_line, g.step_mm, segment_m=psd_seg)
    n2, g2 = pr.displacement_psd(t_line[sl], g.step_mm, segment_m=psd_seg)
    ob_m, ob_t = pr.octave_bands(n1, g1, 0.5, 20.0), pr.octave_bands(n2, g2, 0.5, 20.0)
    ratio = ob_m["power_mm2"] / ob_t["power_mm2"]

    print(f"\nwork folder: {work}")
    print(f"surface {a.surface}, {a.frames} frames {a.width}x{a.height}, stride {a.stride}: {len(samples)} stereo "
          f"samples over {(samples['t_s'].iloc[-1] - samples['t_s'].iloc[0]):.1f} s; grid {rs.nx} x {rs.ny} at "
          f"{rs.step_mm:g} mm; line y = {y_line:g} mm ({trend_line:.1f} columns in)")
    print(f"time (s): sim {t_sim:.1f} (not counted); campaign run {t_campaign:.1f} wall: ingest {dur['ingest']:.1f}, "
          f"calibrate {dur['calibrate']:.1f}, stereo {dur['stereo']:.1f}; subsample {t_sub:.1f}, detrend {t_det:.1f}, "
          f"profile {t_prof:.1f}, CRG export {t_crg:.1f}")
    print(f"frames to exported grid (ingest + stereo + subsample + detrend + CRG): "
          f"{dur['ingest'] + dur['stereo'] + t_sub + t_det + t_crg:.1f} s")
    print(f"height error over {ok.sum()} measured nodes ({ok.mean():.0%} of the grid): RMS {rms_raw:.3f} mm raw, "
          f"{rms_det:.3f} mm after a poly2 along x; bias {np.mean(e):+.3f} mm")
    print("PSD per octave, measured / surface power:")
    for (_, r), q in zip(ob_m.iterrows(), ratio):
        print(f"  {r['n_lo_cyc_m']:6.2f}-{r['n_hi_cyc_m']:6.2f} cycles/m ({int(r['points'])} bins): {q:.3f}")
    print(f"PSD octaves 0.5-20 cycles/m: worst {np.nanmax(np.abs(ratio - 1)):.1%} off")
    if a.surface == "belgian":
        pk = pr.psd_peaks(n1, g1, band_cyc_m=(4.0, 20.0), n_peaks=2)
        want = np.array([1000.0, 2000.0]) / 136.6
        print(f"paving PSD peaks: {pk} cycles/m vs {want} ({(pk / want - 1) * 100} %)")
    print(f"profile stage: {prof_sum}")


if __name__ == "__main__":
    main()
