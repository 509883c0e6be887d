"""Side-slip stages: track -> estimate -> compare (thesis chapter 5).

* track: features tracked with variable-frequency sampling; ``intervals.parquet`` (one row per
  sample interval, flagged ones with their reason) and ``tracks.parquet`` (the correspondences,
  with 3D points for a stereo rig). The expensive image work happens only here.
* estimate: each method (planar, pose, stereo) from the stored tracks, so new estimator
  parameters rerun in seconds; ``samples_<method>.parquet``.
* compare: against the Correvit / INS from ingest (and the truth file of a simulated run), per
  set point as thesis table 5.1, with the slip-angle / vertical-velocity PSD (fig 5.14).

How each method treats lens distortion: tracking runs on the raw frames and the tracked
*points* are undistorted (dicvd.calib point undistortion), which is equivalent for sparse
features and ~10x cheaper than remapping every frame.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from dicvd.errors import DicvdError
from dicvd.params import ParamError, coerce_fields, param
from tasks.stage import console, stage


def _sideslip():
    import dicvd.sideslip as ss
    return ss


def _load_rig(ctx):
    """Calibration (mono or stereo) and mount from the calibrate stage; refuses to guess."""
    from dicvd.calib.io import load_calibration
    cal_dir = ctx.input_dir("calibrate")
    if not (cal_dir / "calibration.json").exists():
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: side-slip needs camera intrinsics; give rig.calibration "
                         "(target images or a file) or K in the rig file")
    cal = load_calibration(cal_dir / "calibration.json")
    mount = json.loads((cal_dir / "rig.json").read_text())["mount"]
    if not mount:
        raise DicvdError(f"{ctx.campaign}: side-slip needs the camera mount; give rig.mount "
                         "{height_mm, rpy_deg} or a rig file with mount")
    return cal, mount


_TRACKING = ("track", "sampling")


def _per_method(method: str, cls: str, stage: str):
    """A mapping of one method's settings: its tracking ones for the track stage, the rest for estimate."""
    hint = (f"estimator settings go under estimate.{method}" if stage == "track" else
            f"tracking settings belong to the track stage (--set 'track.{method}={{sampling: {{...}}}}')")
    return param(factory=dict, nested=f"dicvd.sideslip:{cls}",
                 **({"only": _TRACKING} if stage == "track" else {"exclude": _TRACKING}), hint=hint)


@dataclass(frozen=True)
class TrackStageParams:
    """Tracking settings per method, over the method's own defaults (planar samples at 10 px of
    flow, pose and stereo at 60 px): ``--set 'track.pose={sampling: {min_motion_px: 40}}'``.
    Methods whose tracking settings are equal are tracked once."""

    planar: dict = _per_method("planar", "PlanarParams", "track")
    pose: dict = _per_method("pose", "PoseParams", "track")
    stereo: dict = _per_method("stereo", "StereoParams", "track")

    def __post_init__(self):
        coerce_fields(self)


@dataclass(frozen=True)
class EstimateStageParams:
    """Estimator settings per method (``--set 'estimate.pose={threshold_px: 0.8}'``) and the
    zero-slip segment [offset_t0_s, offset_t1_s] for the offset calibration (NaN: none)."""

    planar: dict = _per_method("planar", "PlanarParams", "estimate")
    pose: dict = _per_method("pose", "PoseParams", "estimate")
    stereo: dict = _per_method("stereo", "StereoParams", "estimate")
    # DAQ times: any finite time (Parquet timestamps give seconds since 1970)
    offset_t0_s: float = param(float("nan"), ge=-1e12, le=1e12, nan="no offset calibration")
    offset_t1_s: float = param(float("nan"), ge=-1e12, le=1e12, nan="no offset calibration")
    # relief under the camera (from planar's residual, dicvd.sideslip.ground) above which planar is not trusted
    max_relief_mm: float = param(3.0, gt=0, le=1000)

    def __post_init__(self):
        coerce_fields(self)
        given = [k for k in ("offset_t0_s", "offset_t1_s") if np.isfinite(getattr(self, k))]
        if len(given) == 1:
            missing = ({"offset_t0_s", "offset_t1_s"} - set(given)).pop()
            raise ParamError((missing,), f"missing: {given[0]} is given, the zero-slip segment needs both "
                                         "ends", prefix="EstimateStageParams.")
        if given and not self.offset_t1_s > self.offset_t0_s:
            raise ParamError(("offset_t1_s",), f"must be after offset_t0_s ({self.offset_t0_s:g} s), got "
                                               f"{self.offset_t1_s:g}", prefix="EstimateStageParams.")


@dataclass(frozen=True)
class CompareStageParams:
    estimate_lag: bool = param(True)                     # find each reference's lag by cross-correlation
    max_lag_s: float = param(0.1, gt=0, le=10)           # lags searched: within +- this
    correvit_lag_s: float = param(0.0, ge=-10, le=10)
    ins_lag_s: float = param(0.0, ge=-10, le=10)
    segment_margin_s: float = param(0.05, ge=0, le=60)   # set-point segments from truth: trimmed at both ends
    min_lag_corr: float = param(0.5, gt=0, le=1)         # least detrended correlation for a lag to count as found

    def __post_init__(self):
        coerce_fields(self)


def methods_for(run: dict) -> list[str]:
    ss = _sideslip()
    stereo = "right" in run["frames"]
    wanted = run.get("measurements", {}).get("sideslip", {}).get("methods")
    methods = list(wanted) if wanted else (["planar", "pose", "stereo"] if stereo else ["planar", "pose"])
    for m in methods:
        if m not in ss.METHODS:
            raise DicvdError(f"runs[{run['name']}].measurements.sideslip.methods: {m!r} unknown; "
                             f"use {list(ss.METHODS)}")
        if m == "stereo" and not stereo:
            raise DicvdError(f"run {run['name']!r}: the stereo method needs frames.right")
    return methods


def _tracking(method: str, overrides: dict):
    bad = set(overrides) - {"track", "sampling"}
    if bad:
        raise DicvdError(f"track.{method}: {sorted(bad)} are not tracking settings; give track: {{...}} and "
                         f"sampling: {{...}} here, estimator settings under estimate.{method}")
    return _sideslip().tracking_params(method, overrides or None)


def _resolved_tracking(p, run: dict) -> dict:
    return {m: [dataclasses.asdict(x) for x in _tracking(m, getattr(p, m))] for m in methods_for(run)}


def _resolved_estimators(p, run: dict) -> dict:
    ss = _sideslip()
    return {m: dataclasses.asdict(ss.method_params(m, dict(getattr(p, m)) or None)) for m in methods_for(run)}


# v4: a frame predicted not to overlap the key frame (a gap between bursts) starts a new key frame
# v5: a pair without a prediction starts LK from the phase-correlation shift (runs that start at speed)
@stage("track", version="5", params=TrackStageParams, upstream=("ingest", "calibrate"),
       spec_keys=("frames", "measurements"), resolved=_resolved_tracking)
def track(ctx) -> dict:
    from storage.frames import FrameStore, frame_times_s
    from storage.tables import write_table
    ss = _sideslip()
    cal, mount = _load_rig(ctx)
    fs = FrameStore(ctx.input_dir("ingest") / "frames.zarr")
    t_s = frame_times_s(fs.meta("left"), ctx.spec.get("fps"), f"{ctx.run}/frames")
    stereo = "right" in fs.cameras
    camera = cal.left if stereo else cal
    groups: dict = {}      # (TrackParams, SamplingParams) -> methods tracked with them
    for method in methods_for(ctx.spec):
        groups.setdefault(_tracking(method, getattr(ctx.params, method)), []).append(method)
    summary, index = {}, {}
    for g, ((tp, sp), methods) in enumerate(groups.items()):
        chunks = _counted((c for _, c in fs.iter_chunks("left")), ctx, "+".join(methods), len(t_s))
        right = (c for _, c in fs.iter_chunks("right")) if stereo and "stereo" in methods else None
        intervals, tracks = ss.track_run(chunks, t_s, camera, tp, sp, right=right,
                                         rig=cal if right is not None else None, mount=mount)
        write_table(intervals, ctx.out / f"intervals_{g}.parquet", _units(intervals))
        write_table(tracks, ctx.out / f"tracks_{g}.parquet", _units(tracks))
        ok = intervals["quality_ok"].astype(bool)
        summary[f"group {g}"] = {
            "methods": methods, "intervals": len(intervals), "good_intervals": int(ok.sum()), "tracks": len(tracks),
            "flagged": intervals.loc[~ok, "reason"].str.split(":").str[0].value_counts().to_dict()}
        index.update({m: g for m in methods})
    (ctx.out / "groups.json").write_text(json.dumps(index, indent=1))
    return {"frames": len(t_s), "stereo": stereo, **summary}


# v4: the verdict on the ground under the camera (ground.json; a warning when planar runs over rough ground)
@stage("estimate", version="4", params=EstimateStageParams, upstream=("track", "calibrate"),
       spec_keys=("measurements", "frames"), resolved=_resolved_estimators)
def estimate(ctx) -> dict:
    from storage.tables import read_table, write_table
    ss = _sideslip()
    cal, mount = _load_rig(ctx)
    p = ctx.params
    groups = json.loads((ctx.input_dir("track") / "groups.json").read_text())
    tracked_with = ctx.store.manifest(ctx.campaign, ctx.run, "track")["params"]
    stereo = hasattr(cal, "R1")
    summary, all_samples = {}, {}
    methods = methods_for(ctx.spec)
    for k, method in enumerate(methods):
        _step(ctx, "", k, len(methods), "method")
        overrides = dict(getattr(p, method))
        if {"track", "sampling"} & set(overrides):
            raise DicvdError(f"estimate.{method}: tracking settings belong to the track stage "
                             f"(--set 'track.{method}={{sampling: {{...}}}}')")
        # the method's tracking settings as tracked, so its parameters are complete and consistent
        track_p, sampling_p = _tracking(method, tracked_with.get(method, {}))
        params = ss.method_params(method, {**overrides, "track": track_p, "sampling": sampling_p})
        g = groups[method]
        intervals = read_table(ctx.input_dir("track") / f"intervals_{g}.parquet")
        tracks = read_table(ctx.input_dir("track") / f"tracks_{g}.parquet")
        samples = ss.estimate_from_tracks(method, intervals, tracks, cal.left if stereo else cal, mount,
                                          params, rig=cal if stereo else None)
        if np.isfinite(p.offset_t0_s) and np.isfinite(p.offset_t1_s):
            samples = ss.apply_offset(samples, ss.calibrate_offset(samples, p.offset_t0_s, p.offset_t1_s))
        write_table(samples, ctx.out / f"samples_{method}.parquet", _units(samples),
                    meta={"method": method, "columns": {c: d for c, d in ss.COLUMN_DOCS.items() if c in samples}})
        all_samples[method] = samples
        good = samples[samples["quality_ok"].astype(bool)]
        summary[method] = {"samples": len(samples), "good": len(good),
                           "slip_angle_mean_deg": float(good["slip_angle_deg"].mean()) if len(good) else None,
                           "speed_mean_m_s": float(good["speed_m_s"].mean()) if len(good) else None}
    _step(ctx, "", len(methods), len(methods), "method")
    # planar over rough ground is told, whatever else ran (the runner prints the warning, also when Cached)
    ground = ss.assess_ground(all_samples, mount["height_mm"], p.max_relief_mm)
    (ctx.out / "ground.json").write_text(json.dumps(ground, indent=1))
    summary["ground"] = {k: v for k, v in ground.items() if k != "message"}
    if ground["message"]:
        summary["console_warnings"] = [ground["message"]]
    return summary


def _step(ctx, label: str, done: int, total: int, unit: str) -> None:
    if ctx.progress:
        ctx.progress(label, done, total, unit)


def _counted(chunks, ctx, label: str, n_frames: int):
    """The frame chunks, reporting the frames handed on so far: the tracker takes the next chunk
    when it has done the last, so this is the track stage's progress."""
    done = 0
    for c in chunks:
        _step(ctx, label, done, n_frames, "frame")
        yield c
        done += len(c)
    _step(ctx, label, done, n_frames, "frame")


def _units(df) -> dict:
    from storage.tables import units_by_suffix
    return units_by_suffix(df.columns, {"_s": "s", "_m_s": "m/s", "_deg": "deg", "_deg_s": "deg/s", "_mm": "mm",
                                        "_px": "px"})


def _segments(ctx, params: CompareStageParams):
    """Set-point segments from a simulated run's truth, or the spec's measurements.sideslip.segments."""
    import pandas as pd
    spec_segments = ctx.spec.get("measurements", {}).get("sideslip", {}).get("segments")
    if spec_segments:
        return pd.DataFrame([{"segment": s.get("name", f"{s['setpoint_deg']:g} deg"), **s} for s in spec_segments])
    truth = ctx.spec.get("truth")
    if truth:
        from storage.tables import read_table
        t = read_table(truth)
        if "setpoint_deg" in t:
            # one segment per run of frames held at one set point (transitions are NaN)
            sp = t["setpoint_deg"].to_numpy(float)
            run_id = np.cumsum(np.r_[True, (sp[1:] != sp[:-1]) & ~(np.isnan(sp[1:]) & np.isnan(sp[:-1]))])
            rows = []
            for _, g in t.groupby(run_id):
                v = float(g["setpoint_deg"].iloc[0])
                a, b = g["t_s"].iloc[0], g["t_s"].iloc[-1]
                margin = min(params.segment_margin_s, 0.2 * (b - a))   # short holds keep 60 %
                t0, t1 = a + margin, b - margin
                if np.isfinite(v) and t1 > t0:
                    rows.append({"segment": f"{v:g} deg", "setpoint_deg": v, "t_start_s": t0, "t_end_s": t1})
            return pd.DataFrame(rows) if rows else None
    return None


# v4: ground.json (the estimate's verdict on the ground, for the report)
@stage("compare", version="4", params=CompareStageParams, upstream=("estimate", "ingest"),
       spec_keys=("measurements", "truth"))
def compare(ctx) -> dict:
    import pandas as pd
    from storage.tables import read_table, write_table
    ss = _sideslip()
    from dicvd.sideslip import plots
    from dicvd.sideslip.compare import slip_vz_psd, table_5_1, truth_errors
    p = ctx.params
    est = ctx.input_dir("estimate")
    methods = {f.stem.removeprefix("samples_"): read_table(f) for f in sorted(est.glob("samples_*.parquet"))}
    ref_dir = ctx.input_dir("ingest") / "reference"
    correvit = read_table(ref_dir / "correvit.parquet") if (ref_dir / "correvit.parquet").exists() else None
    ins = read_table(ref_dir / "ins.parquet") if (ref_dir / "ins.parquet").exists() else None
    if correvit is not None:
        need = {"t_s", "speed_m_s", "slip_angle_deg"}
        if not need <= set(correvit.columns):
            raise DicvdError(f"reference.correvit: map channels speed and slip_angle (have {list(correvit.columns)})")
    _step(ctx, "", 0, 2, "step")
    segments = _segments(ctx, p)
    cp = ss.CompareParams(estimate_lag=p.estimate_lag, max_lag_s=p.max_lag_s, correvit_lag_s=p.correvit_lag_s,
                          ins_lag_s=p.ins_lag_s, min_lag_corr=p.min_lag_corr)
    # a lag the signals do not determine (a ramp, a steady speed, a short run) falls back to the
    # configured one; the lags table, the comparison table and the console say so
    cmp = ss.compare(methods, correvit, ins, segments, cp)
    notes = [f"{r.source} vs {r.reference}: {r.reason}" for r in cmp.lags.itertuples() if r.reason]
    for n in notes:
        if not n.endswith("no yaw rate to correlate"):   # the planar method measures no rates: no news
            console(f"  {ctx.run} compare: warning: {n}")
    lag_note = "; ".join(notes)
    write_table(cmp.table, ctx.out / "comparison.parquet", _units(cmp.table))
    write_table(cmp.lags, ctx.out / "lags.parquet", {"lag_s": "s"})
    write_table(cmp.ins_errors, ctx.out / "ins_errors.parquet")
    wide = table_5_1(cmp.table)
    wide.columns = [f"{a} {b}" for a, b in wide.columns]
    write_table(wide.reset_index(), ctx.out / "table_5_1.parquet")
    truth_rows = []
    if ctx.spec.get("truth"):
        truth = read_table(ctx.spec["truth"])
        for name, df in methods.items():
            truth_rows += truth_errors(name, df, truth)
        write_table(pd.DataFrame(truth_rows), ctx.out / "truth_errors.parquet",
                    {"slip_rms_error_deg": "deg", "slip_bias_deg": "deg", "speed_error_pct": "%"})
    title = f"{ctx.campaign} / {ctx.run}"
    figs = {"slip_speed": plots.plot_slip_speed(methods, correvit, title),
            "comparison": plots.plot_comparison(cmp.table, title)}
    if ins is not None:
        figs["rates"] = plots.plot_rates(methods, ins, title)
    for name, df in methods.items():
        try:
            figs[f"psd_{name}"] = plots.plot_psd(slip_vz_psd(df), f"{title}: {name}")
        except DicvdError:
            pass  # too few samples or no vertical velocity (planar): no PSD
    for k, (name, fig) in enumerate(figs.items()):
        _step(ctx, "", 1 + k, 1 + len(figs), "step")
        fig.savefig(ctx.out / f"{name}.png", dpi=90, bbox_inches="tight")
        import matplotlib.pyplot as plt
        plt.close(fig)
    _step(ctx, "", 1 + len(figs), 1 + len(figs), "step")
    _prefect_table(ctx, cmp.table)
    ground = json.loads((est / "ground.json").read_text()) if (est / "ground.json").exists() else {}
    (ctx.out / "ground.json").write_text(json.dumps(ground, indent=1))
    return {"segments": int(cmp.table["segment"].nunique()), "lags_s": cmp.lags.to_dict("records"),
            "lag_note": lag_note, "truth_errors": truth_rows,
            "recommended_method": ground.get("recommended")}


def _prefect_table(ctx, table) -> None:
    """The table-5.1 comparison as a Prefect table artifact (shows in the Prefect UI)."""
    import re
    from prefect.artifacts import create_table_artifact
    cols = ["segment", "source", "n", "slip_rms_deg", "slip_mean_deg", "slip_std_deg", "speed_error_pct", "lag_s",
            "lag_note"]
    rows = table[[c for c in cols if c in table]].round(4).to_dict("records")
    key = re.sub(r"[^a-z0-9-]", "-", f"dicvd-{ctx.campaign}-{ctx.run}-sideslip".lower())
    create_table_artifact(table=rows, key=key, description="side-slip comparison (thesis table 5.1)")
