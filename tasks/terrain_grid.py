"""Terrain stages after registration: subsample -> detrend (thesis 7.3.3, 7.4.2, 7.5).

* subsample: every stereo cloud (``stereo``: clouds.zarr, samples.parquet, rectification.json),
  placed by its pose (``register``: transforms.npy; or ``poses: truth`` for simulated runs: the
  run's truth.parquet with the rig mount), onto one regular grid by the structured inverse-distance
  method (:mod:`dicvd.terrain.grid`). Writes ``grid.zarr`` (:mod:`storage.grid_store`) chunk by
  chunk along the track, holding only the clouds that reach a chunk, and ``track.parquet`` (per
  sample: DAQ time, camera centre and vehicle origin in the grid's frame) for detrend.
* detrend: the drift trend out of the grid (:mod:`dicvd.terrain.detrend`: ``poly2`` as the
  thesis, ``highpass``, or ``ins`` from the run's INS heights); the same ``grid.zarr`` layout with
  the detrended ``height_mm`` and the removed ``trend_mm``, and ``detrend.json``.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dicvd.errors import DicvdError
from dicvd.params import coerce_fields, param
from tasks.stage import stage

#: a grid wider than this across the track is not a road profile: the poses are wrong
MAX_WIDTH_MM = 20_000.0


@dataclass(frozen=True)
class SubsampleStageParams:
    """The structured IDW grid (:class:`dicvd.terrain.grid.IdwParams`) and where the poses come from."""

    step_mm: float = param(1.0, ge=0.05, le=1000)               # grid resolution (thesis: 1 mm)
    power: float = param(2.0, gt=0, le=16)                      # P of eq 7.7
    radius_mm: float = param(1.0, gt=0, le=1000)                # search radius R
    iterations: int = param(3, ge=0, le=10)                     # refinements of (i, j), eqs 7.12-7.13
    index_margin: int = param(1, ge=0, le=10)                   # extra rows/columns of the index window
    max_extrapolation_mm: float = param(50.0, ge=0, le=10_000)  # NaN beyond this from every cloud
    chunk_mm: float = param(1000.0, ge=10, le=100_000)          # grid chunk along the track
    poses: str = param("register", choices=("register", "truth"))  # truth: simulated runs, no register

    def __post_init__(self):
        coerce_fields(self)

    def idw(self):
        from dicvd.terrain.grid import IdwParams
        return IdwParams(self.step_mm, self.power, self.radius_mm, self.iterations, self.index_margin,
                         self.max_extrapolation_mm)


@dataclass(frozen=True)
class DetrendStageParams:
    """:class:`dicvd.terrain.detrend.DetrendParams`."""

    method: str = param("poly2", choices=("poly2", "highpass", "ins"))
    cutoff_wavelength_mm: float = param(10_000.0, gt=0, le=1e7)  # highpass and ins: half amplitude here

    def __post_init__(self):
        coerce_fields(self)


def _truth_sources(run: dict) -> list[Path]:
    return [Path(run["truth"])] if run.get("truth") else []


# ---------------------------------------------------------------------------------------------
# subsample
# ---------------------------------------------------------------------------------------------
def _poses(ctx, samples) -> tuple[np.ndarray, str]:
    """T_world_cloud (n, 4, 4) per sample of the stereo stage, and where they came from."""
    import pandas as pd
    from dicvd.terrain.grid import poses_from_trajectory
    from storage.tables import read_table
    if ctx.params.poses == "register":
        if "register" not in ctx.inputs:
            raise DicvdError(f"{ctx.campaign}/{ctx.run}: subsample.poses=register but the run has no register "
                             "stage; simulated runs can use --set subsample.poses=truth")
        d = ctx.input_dir("register")
        reg = read_table(d / "poses.parquet")
        T = np.load(d / "transforms.npy")
        if T.shape != (len(reg), 4, 4):
            raise DicvdError(f"{d / 'transforms.npy'}: shape {T.shape}, expected ({len(reg)}, 4, 4) as poses.parquet")
        by_sample = dict(zip(reg["sample"].astype(int), range(len(reg))))
        missing = [int(s) for s in samples["sample"] if int(s) not in by_sample]
        if missing:
            raise DicvdError(f"{ctx.campaign}/{ctx.run}: register has no pose for samples {missing[:5]} "
                             f"({len(missing)} of {len(samples)}); rerun register")
        return np.stack([T[by_sample[int(s)]] for s in samples["sample"]]), "register"
    truth_path = ctx.spec.get("truth")
    if not truth_path:
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: subsample.poses=truth needs the run's truth file "
                         "(runs[].truth: simulated runs); use poses=register for recorded runs")
    truth = pd.read_parquet(truth_path)
    need = {"frame", "x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg"}
    if not need <= set(truth.columns):
        raise DicvdError(f"{truth_path}: columns {sorted(need - set(truth.columns))} missing; "
                         "subsample.poses=truth needs the vehicle's true trajectory per frame")
    rig = json.loads((ctx.input_dir("calibrate") / "rig.json").read_text()) if "calibrate" in ctx.inputs else {}
    if not rig.get("mount"):
        raise DicvdError(f"{ctx.campaign}: subsample.poses=truth needs the camera mount; give rig.mount "
                         "{height_mm, rpy_deg} or a rig file with mount")
    rect = json.loads((ctx.input_dir("stereo") / "rectification.json").read_text())
    truth = truth.set_index("frame")
    frames = samples["frame"].astype(int).to_numpy()
    absent = sorted(set(frames) - set(truth.index))
    if absent:
        raise DicvdError(f"{truth_path}: no truth for frames {absent[:5]} of the stereo samples")
    tr = truth.loc[frames]
    # The truth's world: its first *stereo sample*'s ground frame, as register's (see poses_from_trajectory).
    T = poses_from_trajectory(tr["x_mm"], tr["y_mm"], tr["z_mm"], tr["roll_deg"], tr["pitch_deg"], tr["yaw_deg"],
                              rig["mount"], np.asarray(rect["R1"], float))
    return T, "truth"


def _vehicle_track(T: np.ndarray, mount: dict | None, R1) -> dict:
    """Camera centre and vehicle origin (when the mount is known) per sample, world frame (mm)."""
    cam = T[:, :3, 3]
    out = {"cam_x_mm": cam[:, 0], "cam_y_mm": cam[:, 1], "cam_z_mm": cam[:, 2]}
    if mount:
        from dicvd.mount import as_mount
        m = as_mount(mount)
        Rr = np.eye(3) if R1 is None else np.asarray(R1, float)
        # R_world_body = R_world_rect R1 R_body_cam^T; origin = centre - R_world_body t_body_cam
        Rwb = T[:, :3, :3] @ Rr @ m.R_body_cam.T
        o = cam - Rwb @ m.t_body_cam_mm
        out.update({"x_mm": o[:, 0], "y_mm": o[:, 1], "z_mm": o[:, 2]})
    return out


@stage("subsample", version="1", params=SubsampleStageParams, upstream=("stereo",),
       optional=("register", "calibrate"), sources=_truth_sources)
def subsample(ctx) -> dict:
    import pandas as pd
    import zarr
    from dicvd.terrain import grid as tg
    from storage.grid_store import GridWriter
    from storage.tables import read_table, write_table

    p = ctx.params
    idw = p.idw()
    sd = ctx.input_dir("stereo")
    samples = read_table(sd / "samples.parquet")
    xyz = zarr.open_group(str(sd / "clouds.zarr"), mode="r")["xyz_mm"]
    if xyz.shape[0] != len(samples):
        raise DicvdError(f"{sd / 'clouds.zarr'}: {xyz.shape[0]} clouds, {len(samples)} rows in samples.parquet")
    T, source = _poses(ctx, samples)
    t0 = time.perf_counter()

    # pass 1: each cloud's world bounds (the grid's extent and which clouds reach each chunk)
    bounds, skipped = {}, []
    for k in range(len(samples)):
        b = tg.cloud_bounds(xyz[k], T[k])
        if b is None or not (b[2] > b[0] and b[3] > b[1]):
            why = "no finite pose" if not np.all(np.isfinite(T[k])) else "no valid point"
            skipped.append(f"sample {int(samples['sample'].iloc[k])}: {why}")
            continue
        bounds[k] = b
        if ctx.progress:
            ctx.progress("bounds", k + 1, len(samples), "cloud")
    if not bounds:
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: no stereo sample has a usable cloud ({'; '.join(skipped[:3])}); "
                         "no grid can be made: see the stereo stage's valid pixels and register's poses")
    spec = tg.grid_covering(list(bounds.values()), idw.step_mm)
    if spec.ny * spec.step_mm > MAX_WIDTH_MM:
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: the clouds span {spec.ny * spec.step_mm / 1000:.1f} m across "
                         f"the track ({source} poses); a road grid is at most {MAX_WIDTH_MM / 1000:g} m wide: "
                         "check the poses (register) and the rig mount")
    chunk_nx = max(1, int(round(p.chunk_mm / idw.step_mm)))
    writer = GridWriter(ctx.out / "grid.zarr", spec.x0_mm, spec.y0_mm, spec.step_mm, spec.nx, spec.ny, chunk_nx,
                        attrs={"poses": source, "power": idw.power, "radius_mm": idw.radius_mm})

    # pass 2: chunk by chunk, with only the clouds that reach it (their models cached while they do)
    reach = idw.radius_mm + idw.max_extrapolation_mm
    cache: dict[int, tg.Cloud] = {}
    n_meas = n_extra = n_nan = 0
    n_chunks = math.ceil(spec.nx / chunk_nx)
    for ci, ix0 in enumerate(range(0, spec.nx, chunk_nx)):
        ix1 = min(ix0 + chunk_nx, spec.nx)
        lo = spec.x0_mm + ix0 * spec.step_mm - reach
        hi = spec.x0_mm + (ix1 - 1) * spec.step_mm + reach
        need = [k for k, b in bounds.items() if b[2] >= lo and b[0] <= hi]
        for k in list(cache):
            if k not in need and cache[k] is not None:
                del cache[k]
        for k in need:
            if k not in cache:
                try:
                    cache[k] = tg.organised_cloud(xyz[k], T[k], sample=int(samples["sample"].iloc[k]))
                except DicvdError as e:      # too few points for the index model: left out
                    skipped.append(str(e).removeprefix("organised_cloud: "))
                    del bounds[k]
                    cache[k] = None
        need = [k for k in need if cache.get(k) is not None]
        blk = tg.idw_block([cache[k] for k in need], spec, idw, ix0, ix1)
        writer.write(ix0, height_mm=blk.height_mm, count=blk.count, spread_mm=blk.spread_mm,
                     extrapolated=blk.extrapolated)
        fin = np.isfinite(blk.height_mm)
        n_extra += int(blk.extrapolated.sum())
        n_meas += int((fin & ~blk.extrapolated).sum())
        n_nan += int((~fin).sum())
        if ctx.progress:
            ctx.progress("grid", ci + 1, n_chunks, "chunk")
    took = time.perf_counter() - t0

    rig = json.loads((ctx.input_dir("calibrate") / "rig.json").read_text()) if "calibrate" in ctx.inputs else {}
    rect_path = sd / "rectification.json"
    R1 = json.loads(rect_path.read_text()).get("R1") if rect_path.exists() else None
    track = pd.DataFrame({"sample": samples["sample"].astype(int), "frame": samples["frame"].astype(int),
                          "t_s": samples["t_s"].astype(float), **_vehicle_track(T, rig.get("mount"), R1),
                          "used": [k in bounds for k in range(len(samples))]})
    write_table(track, ctx.out / "track.parquet", {c: "mm" for c in track.columns if c.endswith("_mm")} | {"t_s": "s"})
    n = spec.nx * spec.ny
    share_extra = n_extra / n
    # said by the runner on every run, Cached or not: the numbers they qualify are read every time
    warnings = [f"left out {w}" for w in skipped]
    if share_extra > 0.2:
        warnings.append(f"{100 * share_extra:.0f} % of the grid is extrapolated (nearest neighbour, outside every "
                        "cloud): the clouds do not cover the track; see the 'extrapolated' array")
    return {"nx": spec.nx, "ny": spec.ny, "step_mm": spec.step_mm, "x0_mm": spec.x0_mm, "y0_mm": spec.y0_mm,
            "length_m": spec.nx * spec.step_mm / 1000, "width_m": spec.ny * spec.step_mm / 1000,
            "clouds": len(bounds), "clouds_left_out": len(skipped), "poses": source,
            "measured_share": n_meas / n, "extrapolated_share": share_extra, "empty_share": n_nan / n,
            "grid_s": took, "console_warnings": warnings}


# ---------------------------------------------------------------------------------------------
# detrend
# ---------------------------------------------------------------------------------------------
def _ins_heights(ctx) -> tuple[np.ndarray, np.ndarray]:
    """INS heights of the vehicle (DAQ time s, mm) from ingest's reference/ins.parquet."""
    from storage.tables import read_table
    if "ingest" not in ctx.inputs:
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: detrend.method=ins needs the run's INS (ingest)")
    f = ctx.input_dir("ingest") / "reference" / "ins.parquet"
    if not f.exists():
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: detrend.method=ins but the run has no INS reference "
                         "(runs[].reference.ins with a z channel); use method poly2 or highpass")
    ins = read_table(f)
    if "z_m" not in ins.columns:
        raise DicvdError(f"{f}: no height channel z_m; map the INS height as reference.ins.channels.z "
                         "(a length unit), or use method poly2 or highpass")
    z = ins["z_m"].to_numpy(float) * 1000.0
    return ins["t_s"].to_numpy(float), z


@stage("detrend", version="1", params=DetrendStageParams, upstream=("subsample",), optional=("ingest",))
def detrend(ctx) -> dict:
    from dicvd.terrain import detrend as dt
    from storage.grid_store import GridReader, GridWriter
    from storage.tables import read_table

    p = dt.DetrendParams(ctx.params.method, ctx.params.cutoff_wavelength_mm)
    src = GridReader(ctx.input_dir("subsample") / "grid.zarr")
    ny = src.ny

    def rows():
        for ix0, b in src.blocks("height_mm", "extrapolated"):
            yield src.x_mm(ix0, ix0 + b["height_mm"].shape[0]), b["height_mm"], ~b["extrapolated"]

    doc: dict = {"method": p.method}
    if p.method == "poly2":
        fit = dt.poly2_fit(rows(), (src.x0_mm, src.x0_mm + (src.nx - 1) * src.step_mm))
        trend = lambda x: dt.poly2_trend(fit, x, ny)  # noqa: E731
        doc.update({"coefficients_mm": list(fit.coefficients_mm), "polynomial": "z_mm = c0 + c1 x_m + c2 x_m^2",
                    "nodes": fit.n_nodes, "rms_residual_mm": fit.rms_residual_mm})
    elif p.method == "highpass":
        hp = dt.highpass_trend(rows(), src.step_mm, ny, p)
        trend = hp
        doc.update({"cutoff_wavelength_mm": p.cutoff_wavelength_mm,
                    "filter": "zero-phase low-pass 1/(1+(cutoff/wavelength)^4) (smoothing spline) subtracted",
                    "block_mm": hp.block_nodes * src.step_mm})
    else:
        track = read_table(ctx.input_dir("subsample") / "track.parquet")
        if "z_mm" not in track.columns:
            raise DicvdError(f"{ctx.campaign}/{ctx.run}: detrend.method=ins needs the vehicle's track, which needs "
                             "the camera mount (rig.mount)")
        track = track[track["used"]]
        t_ins, z_ins = _ins_heights(ctx)
        xs, drift = dt.ins_drift(track["x_mm"], track["z_mm"], track["t_s"], t_ins, z_ins, p)

        def trend(x):
            # beyond the track's ends the drift is held at its end values
            return np.repeat(-np.interp(x, xs, drift)[:, None], ny, axis=1)
        doc.update({"cutoff_wavelength_mm": p.cutoff_wavelength_mm,
                    "drift_max_mm": float(np.max(np.abs(drift))), "ins_samples": int(t_ins.size)})

    out = GridWriter(ctx.out / "grid.zarr", src.x0_mm, src.y0_mm, src.step_mm, src.nx, ny, src.chunk_nx,
                     with_trend=True, attrs={**src.attrs, "detrend": p.method})
    ss = n = 0
    for ix0, b in src.blocks("height_mm", "count", "spread_mm", "extrapolated"):
        x = src.x_mm(ix0, ix0 + b["height_mm"].shape[0])
        tr = trend(x).astype(np.float64)
        h = b["height_mm"].astype(np.float64) - tr
        out.write(ix0, height_mm=h, trend_mm=np.where(np.isfinite(b["height_mm"]), tr, np.nan), count=b["count"],
                  spread_mm=b["spread_mm"], extrapolated=b["extrapolated"])
        meas = np.isfinite(h) & ~b["extrapolated"]
        ss += float(np.sum(h[meas] ** 2))
        n += int(meas.sum())
    doc["rms_detrended_mm"] = math.sqrt(ss / n) if n else float("nan")
    (ctx.out / "detrend.json").write_text(json.dumps(doc, indent=1))
    return doc
