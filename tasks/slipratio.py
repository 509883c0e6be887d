"""Slip-ratio stages: track_contact -> classify -> slip -> compare_slip (thesis chapter 6).

* track_contact: key points in a window around the tyre-road contact line matched into the next
  frame (``pairs.parquet``, ``matches.parquet``); the expensive image work happens only here.
* classify: road homography, seeded clustering into tyre / road / outliers, contact row
  (``classified.parquet``, ``labels.parquet``), so clustering settings rerun without re-tracking.
* slip: slip ratio (eq. 6.9), road and tyre speed in px/s and m/s, rolling radius
  (``samples.parquet``).
* compare_slip: the traditional slip (eq. 6.1) from the wheel-speed and road-speed channels, the
  lag between the two, brake pressure, the Fx-slip curve, errors against a simulated run's truth,
  and plots like thesis figures 6.8-6.12.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass

import numpy as np

from dicvd.errors import DicvdError
from dicvd.params import coerce_fields, param
from tasks.report import report_sections
from tasks.stage import console, stage

UNITS = {"_s": "s", "_m_s": "m/s", "_px_s": "px/s", "_px": "px", "_mm": "mm", "_rad_s": "rad/s", "_pct": "%",
         "_N": "N", "_Pa": "Pa"}


def _units(df) -> dict:
    from storage.tables import units_by_suffix
    return units_by_suffix(df.columns, UNITS)


def _measurement(ctx) -> dict:
    return ctx.spec.get("measurements", {}).get("slip_ratio", {})


def _calibration(ctx):
    from dicvd.calib.io import load_calibration
    cal_dir = ctx.input_dir("calibrate")
    if not (cal_dir / "calibration.json").exists():
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: slip ratio needs the contact camera's intrinsics; give "
                         "rig.calibration (target images or a file) or K in the rig file")
    cal = load_calibration(cal_dir / "calibration.json")
    if hasattr(cal, "R1"):
        cal = cal.left
    return np.asarray(cal.K, float), np.asarray(cal.dist, float)


def _mount(ctx):
    """The contact camera's mount: measurements.slip_ratio.mount, else the rig's."""
    from dicvd.mount import Mount
    m = _measurement(ctx).get("mount")
    if not m:
        m = json.loads((ctx.input_dir("calibrate") / "rig.json").read_text()).get("mount")
    if not m:
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: slip ratio needs the contact camera's mount relative to the "
                         "contact point; give measurements.slip_ratio.mount {height_mm, rpy_deg, xyz_mm} or rig.mount")
    return Mount.from_dict(m)


def _tyre_radius(ctx) -> float:
    r = _measurement(ctx).get("tyre_radius_mm")
    return float(r) if r is not None else float("nan")


def _window(ctx):
    from dicvd.slipratio.track import Window
    return Window(**_measurement(ctx).get("window", {}))


def _step(ctx, done, total, unit="step"):
    if ctx.progress:
        ctx.progress("", done, total, unit)


@dataclass(frozen=True)
class TrackContactParams:
    """Tracker settings (``--set track_contact.method=sift``); see dicvd.slipratio.track.TrackParams."""

    method: str = param("lk", choices=("lk", "sift"))
    max_points: int = param(150, ge=8, le=5000)
    max_off_px: float = param(40.0, gt=0, le=5000)
    homography_px: float = param(1.0, gt=0, le=50)
    follow: float = param(0.5, gt=0, le=1)

    def __post_init__(self):
        coerce_fields(self)


@stage("track_contact", version="1", params=TrackContactParams, upstream=("ingest", "calibrate"),
       spec_keys=("frames", "measurements"))
def track_contact(ctx) -> dict:
    from dicvd.slipratio.track import TrackParams, track_run
    from storage.frames import FrameStore, frame_times_s
    from storage.tables import write_table
    K, dist = _calibration(ctx)
    fs = FrameStore(ctx.input_dir("ingest") / "frames.zarr")
    t_s = frame_times_s(fs.meta("left"), ctx.spec.get("fps"), f"{ctx.run}/frames")
    tp = TrackParams(**dataclasses.asdict(ctx.params))
    n = len(t_s)
    pairs, matches = track_run((c for _, c in fs.iter_chunks("left")), t_s, K, dist, _window(ctx), tp,
                               progress=(lambda k: ctx.progress("", k, n, "frame")) if ctx.progress else None,
                               mount=_mount(ctx), tyre_radius_mm=_tyre_radius(ctx))
    pairs = pairs.assign(h_road=[json.dumps(h) for h in pairs["h_road"]])
    write_table(pairs, ctx.out / "pairs.parquet", _units(pairs))
    write_table(matches, ctx.out / "matches.parquet", _units(matches))
    ok = pairs["quality_ok"].astype(bool)
    return {"frames": n, "pairs": len(pairs), "matches": len(matches),
            "tracked_with": pairs["method"].value_counts().to_dict(),
            "flagged": pairs.loc[pairs["reason"] != "", "reason"].str.split("(").str[0].value_counts().to_dict(),
            "good_pairs": int(ok.sum())}


def _classify_params():
    from dicvd.slipratio.classify import ClassifyParams
    return ClassifyParams


@stage("classify", version="1", params=_classify_params(), upstream=("track_contact",))
def classify(ctx) -> dict:
    from dicvd.slipratio.classify import classify_run
    from storage.tables import read_table, write_table
    d = ctx.input_dir("track_contact")
    pairs = read_table(d / "pairs.parquet")
    matches = read_table(d / "matches.parquet")
    cl, labels = classify_run(pairs, matches, ctx.params)
    cl = cl.assign(h_road=[json.dumps(h) for h in cl["h_road"]])
    write_table(cl, ctx.out / "classified.parquet", _units(cl))
    write_table(labels, ctx.out / "labels.parquet", _units(labels))
    return {"pairs": len(cl), "good": int(cl["quality_ok"].sum()),
            "flagged": cl.loc[~cl["quality_ok"], "reason"].str.split("(").str[0].value_counts().to_dict(),
            "tyre_matches": int((labels["label"] == 1).sum()) if len(labels) else 0,
            "road_matches": int((labels["label"] == 0).sum()) if len(labels) else 0}


def _channel(ctx, ingest_dir, ref: str, what: str, dimension_col: str | None = None):
    """``SOURCE.CHANNEL`` (daq or a reference sensor) -> (t_s, values, column) on the DAQ clock."""
    from storage.tables import read_table
    source, name = ref.split(".", 1)
    path = ingest_dir / ("daq.parquet" if source == "daq" else f"reference/{source}.parquet")
    if not path.exists():
        raise DicvdError(f"runs[{ctx.run}].measurements.slip_ratio.{what}: {source!r} is not in this run "
                         f"(no {path.name}); give daq.CHANNEL or a reference sensor's SENSOR.CHANNEL")
    df = read_table(path)
    cols = [c for c in df.columns if c == name or c.startswith(name + "_")]
    if not cols:
        raise DicvdError(f"runs[{ctx.run}].measurements.slip_ratio.{what}: {source} has no channel {name!r} "
                         f"(channels: {[c for c in df.columns if c != 't_s']})")
    col = cols[0]
    tcol = "t_s" if "t_s" in df else df.columns[0]
    return df[tcol].to_numpy(float), df[col].to_numpy(float), col


def _omega_rad_s(col: str, v: np.ndarray) -> np.ndarray:
    if col.endswith("_deg_s"):
        return np.radians(v)
    if col.endswith("_rad_s"):
        return v
    raise DicvdError(f"slip_ratio.wheel_speed: channel {col!r} is not an angular rate (deg/s or rad/s)")


def _interval_mean(t, v, t0, t1):
    """Mean of the signal over each [t0, t1] (trapezoid of the linear interpolation)."""
    out = np.full(len(t0), np.nan)
    ok = np.isfinite(v)
    t, v = t[ok], v[ok]
    if len(t) < 2:
        return out
    for i, (a, b) in enumerate(zip(t0, t1)):
        if a < t[0] or b > t[-1]:
            continue
        grid = np.r_[a, t[(t > a) & (t < b)], b]
        out[i] = np.trapezoid(np.interp(grid, t, v), grid) / (b - a) if b > a else np.interp(a, t, v)
    return out


def _slip_params():
    from dicvd.slipratio.slip import SlipParams
    return SlipParams


@stage("slip", version="1", params=_slip_params(), upstream=("classify", "ingest", "calibrate"),
       spec_keys=("measurements",))
def slip(ctx) -> dict:
    from dicvd.slipratio.slip import slip_run
    from storage.tables import read_table, write_table
    K, dist = _calibration(ctx)
    mount = _mount(ctx)
    d = ctx.input_dir("classify")
    cl = read_table(d / "classified.parquet")
    labels = read_table(d / "labels.parquet")
    m = _measurement(ctx)
    omega = None
    ws = m.get("wheel_speed", _default_wheel_speed(ctx))
    if ws:
        t, v, col = _channel(ctx, ctx.input_dir("ingest"), ws, "wheel_speed")
        omega = _interval_mean(t, _omega_rad_s(col, v), cl["t0_s"].to_numpy(float), cl["t1_s"].to_numpy(float))
    else:
        console(f"  {ctx.run} slip: no wheel-speed channel (measurements.slip_ratio.wheel_speed): "
                "no rolling radius")
    p = ctx.params
    if not np.isfinite(p.tyre_radius_mm) and np.isfinite(_tyre_radius(ctx)):
        p = dataclasses.replace(p, tyre_radius_mm=_tyre_radius(ctx))
    samples = slip_run(cl, labels, K, dist, mount, omega, p)
    write_table(samples, ctx.out / "samples.parquet", _units(samples))
    good = samples[samples["quality_ok"]]
    return {"samples": len(samples), "good": len(good),
            "flagged": samples.loc[~samples["quality_ok"], "reason"].str.split("(").str[0].value_counts().to_dict(),
            "slip_pct_mean": float(good["slip_pct"].mean()) if len(good) else None,
            "v_road_m_s_mean": float(good["v_road_m_s"].mean()) if len(good) else None}


def _default_wheel_speed(ctx) -> str | None:
    """Without measurements.slip_ratio.wheel_speed: the DAQ's wheel_speed channel, else the wheel sensor's."""
    daq = ctx.spec.get("daq", {}).get("channels", {})
    if "wheel_speed" in daq:
        return "daq.wheel_speed"
    if "wheel_speed" in ctx.spec.get("reference", {}).get("wheel", {}).get("channels", {}):
        return "wheel.wheel_speed"
    return None


@dataclass(frozen=True)
class CompareSlipParams:
    max_lag_s: float = param(0.1, gt=0, le=10)         # lag camera vs traditional searched within +- this
    min_speed_m_s: float = param(0.5, gt=0, le=1000)   # traditional slip only above this road speed

    def __post_init__(self):
        coerce_fields(self)


@stage("compare_slip", version="1", params=CompareSlipParams, upstream=("slip", "ingest"),
       spec_keys=("measurements", "truth", "reference", "daq"))
def compare_slip(ctx) -> dict:
    import matplotlib.pyplot as plt
    from dicvd.slipratio import compare as cmpmod
    from dicvd.slipratio import plots
    from storage.tables import read_table, write_table
    samples = read_table(ctx.input_dir("slip") / "samples.parquet")
    ing = ctx.input_dir("ingest")
    m = _measurement(ctx)
    spec_ref = ctx.spec.get("reference", {})
    chans = {}
    for what, default in (("wheel_speed", _default_wheel_speed(ctx)),
                          ("road_speed", "gps.speed" if "gps" in spec_ref else
                           ("correvit.speed" if "correvit" in spec_ref else None)),
                          ("force", "daq.fx" if "fx" in ctx.spec.get("daq", {}).get("channels", {}) else
                           ("wft.fx" if "wft" in spec_ref else None)),
                          ("brake_pressure", "daq.brake_pressure"
                           if "brake_pressure" in ctx.spec.get("daq", {}).get("channels", {}) else None),
                          ("rolling_radius", "wheel.rolling_radius"
                           if "rolling_radius" in spec_ref.get("wheel", {}).get("channels", {}) else None)):
        ref = m.get(what, default)
        if ref:
            t, v, col = _channel(ctx, ing, ref, what)
            if what == "wheel_speed":
                v = _omega_rad_s(col, v)
            chans[what] = (t, v)
    _step(ctx, 0, 3)
    trad = cmpmod.traditional_slip(samples, chans, ctx.params.min_speed_m_s)
    lag = cmpmod.slip_lag(samples, trad, ctx.params.max_lag_s)
    if lag["reason"]:
        console(f"  {ctx.run} compare_slip: warning: lag camera vs traditional slip: {lag['reason']}")
    write_table(trad, ctx.out / "traditional.parquet", _units(trad))
    (ctx.out / "lag.json").write_text(json.dumps(lag, indent=1))
    truth_rows = None
    if ctx.spec.get("truth"):
        truth = read_table(ctx.spec["truth"])
        truth_rows = cmpmod.truth_errors(samples, truth)
        write_table(truth_rows, ctx.out / "truth_errors.parquet")
    _step(ctx, 1, 3)
    title = f"{ctx.campaign} / {ctx.run}"
    figs = plots.all_figures(samples, trad, chans, title)
    for name, fig in figs.items():
        fig.savefig(ctx.out / f"{name}.png", dpi=80, bbox_inches="tight")
        plt.close(fig)
    _step(ctx, 3, 3)
    return {"lag": lag, "figures": sorted(figs),
            "truth_errors": truth_rows.to_dict("records") if truth_rows is not None else None}


@report_sections("compare_slip")
def _report(ctx) -> list:
    from dicvd.report import Section
    from storage.tables import read_table
    d = ctx.input_dir("compare_slip")
    out = []
    if (d / "truth_errors.parquet").exists():
        out.append(Section("Slip ratio: error against ground truth", tables=[read_table(d / "truth_errors.parquet")],
                           text="simulated run: the camera's samples against the exact wheel and road motion"))
    lag = json.loads((d / "lag.json").read_text())
    figs = [(d / f"{n}.png").read_bytes() for n in plots_order() if (d / f"{n}.png").exists()]
    out.append(Section("Slip ratio (thesis figures 6.8-6.12)", items={"lag camera vs traditional": json.dumps(lag)},
                       figures=figs))
    return out


def plots_order():
    return ("fig_6_8_radius_speed", "fig_6_9_tyre_speed", "fig_6_11_slip", "fig_6_12_fx_slip", "quality")
