"""register: every stereo sample's pose by the thesis' registration chain (thesis 7.3, eqs 7.1-7.5).

Reads the stereo stage's organised clouds (``clouds.zarr``, ``samples.parquet``,
``rectification.json``), the mount (calibrate) and the references (ingest); the algorithm is
:mod:`dicvd.terrain.register`. Outputs:

* ``poses.parquet``: one row per sample: ``sample, frame, t_s`` (DAQ clock), ``x_m, y_m, z_m,
  roll_deg, pitch_deg, yaw_deg`` (the vehicle origin in the world frame = the first sample's
  vehicle frame: x forward, y left, z up), ``method`` (``chain``, ``chain+icp``, ``fpfh+icp``,
  ``none``), ``fitness``, ``rmse_mm`` (ICP's inlier share and RMSE; the chain's Kabsch RMS on
  chain rows), ``n_tracks``, ``n_inliers``, ``overlap`` (with the key sample), ``height_mm`` (the
  left optical centre's height above the ground below it, levelled by the INS at the first sample
  when there is one), ``ground_distance_mm`` (its perpendicular distance to that ground plane),
  ``ground_roll_deg``, ``ground_pitch_deg`` (the vehicle's attitude relative to it), ``reason``.
* ``transforms.npy``: ``T_world_cam`` per sample (n x 4 x 4, mm): the cloud (rectified left camera
  frame) -> world transform; NaN for ``none`` rows.
* ``ins_errors.parquet`` / ``truth_errors.parquet`` (+ ``*_samples.parquet`` per sample): the poses
  against the INS on the DAQ clock and against a simulated run's truth: roll, pitch, yaw, position
  as travelled since the first sample, height, drift per distance travelled.
* ``trajectory.png``: the trajectory, attitude and height with the references.
"""
from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from dicvd.errors import DicvdError
from dicvd.params import coerce_fields, param
from tasks.report import report_sections
from tasks.stage import console, stage


def _nested(cls: str):
    return param(factory=dict, nested=f"dicvd.terrain.register:{cls}")


@dataclass(frozen=True)
class RegisterStageParams:
    """The chain's choices (dicvd.terrain.register.RegisterParams) and the INS lag.

    ``--set register.overlap=0.6``, ``--set 'register.icp={max_distance_mm: 3}'``,
    ``--set 'register.fpfh={attempts: 5}'``, ``--set register.use_icp=false`` (chain only).
    """

    overlap: float = param(0.5, gt=0, lt=1)              # ICP once the key sample's overlap is down to this
    use_icp: bool = param(True)
    ground_radius_mm: float = param(40.0, gt=0, le=10_000)
    seed: int = param(0, ge=0)
    chain: dict = _nested("ChainParams")
    icp: dict = _nested("IcpParams")
    fpfh: dict = _nested("FpfhParams")
    ins_lag_s: float = param(0.0, ge=-10, le=10)         # INS read at t + lag (beyond ingest's clock offset)

    def __post_init__(self):
        coerce_fields(self)

    def algorithm(self):
        from dicvd.terrain.register import ChainParams, FpfhParams, IcpParams, RegisterParams
        return RegisterParams(overlap=self.overlap, use_icp=self.use_icp, ground_radius_mm=self.ground_radius_mm,
                              seed=self.seed, chain=ChainParams(**self.chain), icp=IcpParams(**self.icp),
                              fpfh=FpfhParams(**self.fpfh))


def _resolved(p: RegisterStageParams, run: dict) -> dict:
    import dataclasses
    return dataclasses.asdict(p.algorithm())


_UNITS = {"t_s": "s", "x_m": "m", "y_m": "m", "z_m": "m", "roll_deg": "deg", "pitch_deg": "deg", "yaw_deg": "deg",
          "rmse_mm": "mm", "height_mm": "mm", "ground_distance_mm": "mm", "ground_roll_deg": "deg",
          "ground_pitch_deg": "deg"}


def _mount(ctx) -> dict:
    cal_dir = ctx.input_dir("calibrate")
    mount = json.loads((cal_dir / "rig.json").read_text()).get("mount") if (cal_dir / "rig.json").exists() else None
    if not mount:
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: register needs the left camera's mount (the world frame is the "
                         "first sample's vehicle frame); give rig.mount {height_mm, rpy_deg} or a rig file with mount")
    return mount


def _ins(ctx):
    from storage.tables import read_table
    path = ctx.input_dir("ingest") / "reference" / "ins.parquet"
    if not path.exists():
        return None
    ins = read_table(path)
    need = {"t_s", "roll_deg", "pitch_deg", "yaw_deg"}
    return ins if need <= set(ins.columns) else None


# v1: chain (LK + Kabsch RANSAC) every sample, point-to-plane ICP by overlap, ISS+FPFH+RANSAC+ICP fallback
@stage("register", version="1", params=RegisterStageParams, upstream=("stereo", "ingest", "calibrate"),
       spec_keys=("truth",), resolved=_resolved)
def register(ctx) -> dict:
    import pandas as pd
    import zarr
    from dicvd.mount import rotation_rpy_deg
    from dicvd.terrain import register as reg
    from storage.tables import read_table, write_table

    p = ctx.params
    rp = p.algorithm()
    where = f"{ctx.campaign}/{ctx.run}"
    sdir = ctx.input_dir("stereo")
    samples = read_table(sdir / "samples.parquet")
    rect = json.loads((sdir / "rectification.json").read_text())
    R1 = np.asarray(rect["R1"], float)
    K = np.asarray(rect["P1"], float)[:, :3]
    g = zarr.open_group(str(sdir / "clouds.zarr"), mode="r")
    xyz_a, grey_a = g["xyz_mm"], g["grey"]
    if xyz_a.shape[0] != len(samples):
        raise DicvdError(f"{where}: stereo's clouds.zarr holds {xyz_a.shape[0]} samples but samples.parquet "
                         f"{len(samples)}; recompute it: dicvd run {ctx.campaign} {ctx.run} --stage stereo --force")
    mount = _mount(ctx)
    ins = _ins(ctx)
    R_level = None
    if ins is not None:
        from dicvd.sideslip.compare import resample_reference
        a = resample_reference(ins, [float(samples["t_s"].iloc[0])], p.ins_lag_s,
                               ["roll_deg", "pitch_deg"]).iloc[0]
        if np.isfinite(a["roll_deg"]) and np.isfinite(a["pitch_deg"]):
            R_level = rotation_rpy_deg(float(a["roll_deg"]), float(a["pitch_deg"]), 0.0)
    n = len(samples)

    def stream():
        for i, row in enumerate(samples.itertuples()):
            yield int(row.sample), int(row.frame), float(row.t_s), xyz_a[i], grey_a[i]

    def progress(done):
        if ctx.progress:
            ctx.progress("", done, n, "sample")

    poses, T = reg.register_run(stream(), mount, rp, K=K, R_rect=R1, R_level=R_level, progress=progress)
    write_table(poses, ctx.out / "poses.parquet", {c: u for c, u in _UNITS.items() if c in poses})
    np.save(ctx.out / "transforms.npy", T)

    tables, per_sample, refs = [], {}, {}
    if ins is not None and {"x_m", "y_m", "z_m"} <= set(ins.columns):
        ref = reg.reference_poses(ins, poses["t_s"], p.ins_lag_s)
        err, summ = reg.pose_errors(poses, ref, "ins")
        tables.append(summ)
        per_sample["ins"], refs["ins"] = err, ref
    elif ins is not None:
        console(f"  {ctx.run} register: warning: the INS file has no x, y, z: attitude only is compared")
    truth_path = ctx.spec.get("truth")
    if truth_path:
        truth = read_table(truth_path).set_index("frame")
        missing = sorted(set(poses["frame"]) - set(truth.index))
        if missing:
            raise DicvdError(f"{where}: truth file {truth_path} has no rows for frames {missing[:5]}")
        rows = truth.loc[poses["frame"].to_numpy()].reset_index()
        ref = reg.reference_poses(rows, rows["t_s"])
        err, summ = reg.pose_errors(poses, ref, "truth")
        # ride height in the truth's levelled frame (the registration's world is the first sample's
        # vehicle frame, tilted by the vehicle's attitude then)
        k0 = int(np.flatnonzero(poses["method"].ne("none").to_numpy())[0]) if poses["method"].ne("none").any() else 0
        R_lv = rotation_rpy_deg(float(rows["roll_deg"].iloc[k0]), float(rows["pitch_deg"].iloc[k0]), 0.0)
        T_vc = reg.mount_transform(mount, R1)
        hts = np.full(n, np.nan)
        L = np.eye(4)
        L[:3, :3] = R_lv
        for i in range(n):
            if np.isfinite(T[i]).all():
                hts[i] = reg.ground_attitude(xyz_a[i], L @ T[i], T_vc[:3, :3], rp.ground_radius_mm)[0]
        err["height_mm"] = hts
        err["height_error_mm"] = hts - rows["ride_height_mm"].to_numpy(float)
        summ = pd.concat([summ, pd.DataFrame([reg.height_errors(hts, rows["ride_height_mm"], "truth")])],
                         ignore_index=True)
        tables.append(summ)
        per_sample["truth"], refs["truth"] = err, ref
    for name, err in per_sample.items():
        write_table(err, ctx.out / f"{name}_samples.parquet")
    for t in tables:
        write_table(t, ctx.out / f"{t['reference'].iloc[0]}_errors.parquet")

    fig = reg.plot_trajectory(poses, refs, f"{ctx.campaign} / {ctx.run}")
    fig.savefig(ctx.out / "trajectory.png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)

    methods = poses["method"].value_counts().to_dict()
    none = poses[poses["method"].eq("none")]
    warnings = []
    if len(none):
        warnings.append(f"{len(none)} of {n} samples have no pose (first: sample {int(none['sample'].iloc[0])}: "
                        f"{none['reason'].iloc[0]})")
    refused = poses[poses["reason"].str.startswith("ICP refused")]
    if len(refused):
        warnings.append(f"{len(refused)} ICP corrections refused, the chain's pose kept (first: sample "
                        f"{int(refused['sample'].iloc[0])}: {refused['reason'].iloc[0]})")
    for msg in warnings:
        console(f"  {ctx.run} register: warning: {msg}")
    summary = {"samples": n, "methods": {str(k): int(v) for k, v in methods.items()},
               "distance_m": float(np.nansum(np.linalg.norm(np.diff(poses[["x_m", "y_m", "z_m"]].to_numpy(float),
                                                                      axis=0), axis=1))),
               "height_levelled_by": "ins" if R_level is not None else "first sample's vehicle frame",
               "warnings": warnings}
    for t in tables:
        for r in t.itertuples():
            summary[f"{r.reference} {r.quantity} {'rms' if np.isfinite(r.rms) else 'max'} ({r.unit})"] = \
                float(r.rms if np.isfinite(r.rms) else r.max_abs)
    return summary


@report_sections("register")
def _register_sections(ctx) -> list:
    from dicvd.report import Section
    from storage.tables import read_table
    d = ctx.input_dir("register")
    out = []
    poses = read_table(d / "poses.parquet")
    counts = poses["method"].value_counts().to_dict()
    figs = [(d / "trajectory.png").read_bytes()] if (d / "trajectory.png").exists() else []
    out.append(Section("Terrain: registration (thesis 7.3)", items={f"poses by {k}": int(v) for k, v in counts.items()},
                       figures=figs,
                       text="every sample's pose: chain = LK + Kabsch RANSAC, chain+icp = point-to-plane ICP at the "
                            "wanted overlap, fpfh+icp = ISS/FPFH/RANSAC fallback; none = no pose (reason in "
                            "poses.parquet)"))
    for name, title in (("truth", "against the simulated truth"), ("ins", "against the INS (DAQ clock)")):
        f = d / f"{name}_errors.parquet"
        if f.exists():
            out.append(Section(f"Terrain: registration {title}", tables=[read_table(f)],
                               text="changes since the first sample (positions as travelled, in the first sample's "
                                    "vehicle frame); drift: position error at the last pose per distance travelled"))
    return out
