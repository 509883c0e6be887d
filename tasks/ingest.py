"""ingest: a recorded run's frames, DAQ log and reference sensors into the store.

Outputs: ``frames.zarr`` (one array per camera, with the DAQ time of each frame when a trigger is
logged), ``daq.parquet`` and ``reference/<sensor>.parquet`` on the DAQ time base, and
``sync.json`` (trigger edges against frames: missing and extra pulses by frame index, bursts,
the camera clock's offset and drift against the DAQ, warnings).
Everything is read and validated before the first frame is written; the stage directory is only
published when all of it is complete. A sync that cannot be trusted (frames the DAQ log does not
place: see dicvd.ingest.daq.match_frames) refuses the run before anything is written, with the
reason and what to do; what the user must know about a trusted sync (missing and extra pulses,
bursts paired in order, ...) is printed on the console and kept in sync.json.
"""
from __future__ import annotations

import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from dicvd.params import coerce_fields, param
from tasks.stage import stage


@dataclass(frozen=True)
class IngestParams:
    chunk_frames: int = param(16, ge=1, le=4096, per="frame")   # frames per zarr chunk (and per write)
    compressor: str = param("lz4", choices=("lz4", "zstd", "none"))
    workers: int = param(2, ge=1, le=64, per="frame", per_each=4)   # image decoding threads, 4 frames ahead each

    def __post_init__(self):
        coerce_fields(self)


def _sources(run: dict) -> list[Path]:
    out = []
    for src in run["frames"].values():
        out += [Path(src[k]) for k in ("images", "video") if k in src]
        if "file" in src.get("timestamps", {}):
            out.append(Path(src["timestamps"]["file"]))
    if "daq" in run:
        out.append(Path(run["daq"]["file"]))
    out += [Path(s["file"]) for s in run.get("reference", {}).values()]
    return out


def _frame_sizes(run: dict) -> dict | None:
    """``{"frame": (bytes, what)}`` of the run's largest frame, from one header per camera, for the
    memory estimate of ``chunk_frames`` before any work; None when a source cannot be read here
    (the stage itself then names the bad file)."""
    import fnmatch
    import os
    from dicvd.errors import DicvdError
    from dicvd.ingest.images import IMAGE_SUFFIXES, read_header
    best = None
    for cam, src in run.get("frames", {}).items():
        try:
            if "images" in src:
                with os.scandir(src["images"]) as it:   # any image: a camera's frames share one size
                    first = next((e.path for e in it if e.is_file() and not e.name.startswith(".")
                                  and Path(e.name).suffix.lower() in IMAGE_SUFFIXES
                                  and fnmatch.fnmatchcase(e.name, src.get("pattern", "*"))), None)
                if first is None:
                    continue
                h = read_header(first)
                hw, itemsize, dtype = (h.height_px, h.width_px), h.dtype.itemsize, str(h.dtype)
            elif "video" in src:
                import cv2
                cap = cv2.VideoCapture(str(src["video"]))
                hw = (int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)))
                cap.release()
                itemsize, dtype = 1, "uint8"
            else:
                continue
        except (DicvdError, OSError):
            continue
        n = hw[0] * hw[1] * itemsize
        if best is None or n > best[0]:
            best = (n, f"{hw[1]}x{hw[0]} {dtype} (frames.{cam})")
    return {"frame": best} if best else None


@dataclass(frozen=True)
class _Linked:
    """Summary of frames taken over from the acquire stage (same fields as IngestSummary)."""

    camera: str
    kind: str
    source: str
    n_frames: int
    shape_hw: tuple
    dtype: str
    mb_per_s: float = float("nan")


def _refuse(run: str, daq_file, sync, infos) -> str:
    """The message of a run whose frames cannot be matched to the DAQ trigger: what and what to do."""
    todo = []
    if sync.duplicate_frames:
        names = []
        info = next(iter(infos.values()), None) if infos else None
        if info is not None and info.files:
            names = [info.files[i].name for i in sync.duplicate_frames[:3]]
        todo.append("remove the duplicated frames" + (f" ({', '.join(names)})" if names else "")
                    + " or correct their frame ids")
    if sync.method != "camera timestamps":
        todo.append("give the frames' camera timestamps and frame ids (runs[].frames.<camera>.timestamps: "
                    "a frames CSV or numbers in the file names)")
    todo.append("check daq.trigger (channel, threshold, hysteresis) and runs[].fps against the log")
    return (f"{run}: the frames cannot be matched to the trigger edges of {daq_file}: "
            + " ".join(w.rstrip(".") + "." for w in sync.warnings)
            + f" ({sync.report()}). Nothing was stored; to fix it, " + "; or ".join(todo) + ".")


# v2: bursts matched (camera clock or pairing in order), an untrustworthy sync refuses the run,
# frame ids / camera timestamps of image folders stored, sync.json with bursts, clock and warnings
@stage("ingest", version="2", params=IngestParams, sources=_sources, sizes=_frame_sizes,
       spec_keys=("frames", "fps", "daq", "reference"), optional=("acquire",))
def ingest(ctx) -> dict:
    from dicvd.ingest.daq import read_daq, sync_frames
    from dicvd.ingest.images import ingest_frames, probe_source
    from dicvd.ingest.reference import read_references
    from storage.frames import FrameStore, FrameStoreConfig, link_frames, set_frame_meta
    from storage.tables import write_table

    run, p = ctx.spec, ctx.params
    live = "acquire" in ctx.inputs
    # 1. read and validate every input before writing anything
    daq = read_daq(run["daq"], what="daq") if "daq" in run else None
    if daq is not None and daq.dropped:   # accepted by daq.bad_samples: drop; said on the console too
        print(f"  {ctx.run}: daq: {daq.n_dropped} rows dropped ({daq.dropped})", file=sys.stderr, flush=True)
    refs = read_references(run.get("reference", {}), daq)
    for sensor, ref in refs.items():   # accepted by reference.<sensor>.bad_samples: drop
        if ref.dropped:
            print(f"  {ctx.run}: reference {sensor}: {ref.n_dropped} rows dropped ({ref.dropped})",
                  file=sys.stderr, flush=True)
    if live:   # frames recorded by `dicvd acquire`: sync on their frame ids and camera clock
        acquired = FrameStore(ctx.input_dir("acquire") / "frames.zarr")
        metas = {cam: acquired.meta(cam) for cam in acquired.cameras}
        n_by_cam = {cam: acquired.n_frames(cam) for cam in acquired.cameras}
        recording = json.loads((ctx.input_dir("acquire") / "manifest.json").read_text()).get("recording") or {}
        if recording.get("status") == "partial":   # stopped on an error: what was kept, said every run
            print(f"  {ctx.run:<14} ingest      WARNING: a partial recording (acquire stopped on an error: "
                  f"{recording.get('error')}); {n_by_cam} frames kept", file=sys.stderr, flush=True)
    else:
        infos = {cam: probe_source(src, what=f"{ctx.run}.frames.{cam}") for cam, src in run["frames"].items()}
        metas = {cam: i.meta() for cam, i in infos.items() if i.meta() is not None}
        n_by_cam = {cam: i.n_frames for cam, i in infos.items()}
    if not live and "left" in metas and "right" in metas:   # (acquire checks its own pairs)
        from dicvd.ingest.daq import check_stereo_pair
        check_stereo_pair(metas["left"], metas["right"], what=f"{ctx.run}.frames")
    sync, t_daq = None, None
    if daq is not None and daq.trigger is not None:
        cam0 = next(iter(n_by_cam))
        sync = sync_frames(daq, meta=metas.get(cam0), n_frames=n_by_cam[cam0], fps=run.get("fps"))
        if not sync.trustworthy:
            from dicvd.errors import DicvdError
            raise DicvdError(_refuse(ctx.run, daq.file, sync, None if live else infos))
        t_daq = {cam: sync.t_daq_s for cam in n_by_cam}
    # 2. write
    if live:
        link_frames(ctx.input_dir("acquire") / "frames.zarr", ctx.out / "frames.zarr")
        for cam, t in (t_daq or {}).items():
            set_frame_meta(ctx.out / "frames.zarr", cam, "t_daq_s", t)
        summaries = {cam: _Linked(cam, "camera", run["frames"][cam]["camera"], n, acquired.array(cam).shape[1:],
                                  str(acquired.array(cam).dtype)) for cam, n in n_by_cam.items()}
    else:
        summaries = ingest_frames(run["frames"], ctx.out / "frames.zarr",
                                  config=FrameStoreConfig(p.chunk_frames, p.compressor),
                                  progress=ctx.progress, t_daq_s=t_daq, workers=p.workers, infos=infos)
    if daq is not None:
        write_table(daq.table, ctx.out / "daq.parquet", daq.units, meta={"file": str(daq.file)})
    for sensor, ref in refs.items():
        write_table(ref.table, ctx.out / "reference" / f"{sensor}.parquet", ref.units,
                    meta={"file": str(ref.file), "sync": asdict(ref.sync)})
    sync_info = None
    if sync is not None:
        sync_info = sync.to_dict()
        (ctx.out / "sync.json").write_text(json.dumps(sync_info, indent=2, default=float))
    return {"cameras": {cam: {"frames": s.n_frames, "source": s.source, "kind": s.kind,
                              "shape_hw": list(s.shape_hw), "dtype": s.dtype,
                              "mb_per_s": round(s.mb_per_s, 1)} for cam, s in summaries.items()},
            "daq_channels": list(daq.table.columns) if daq is not None else [],
            "daq_rate_hz": daq.sample_rate_hz if daq is not None else None,
            **({"daq_dropped": f"{daq.n_dropped} rows: {daq.dropped}"} if daq is not None and daq.dropped else {}),
            "reference": {s: {"rows": len(r.table), "offset_s": r.sync.offset_s,
                              **({"dropped": f"{r.n_dropped} rows: {r.dropped}"} if r.dropped else {})}
                          for s, r in refs.items()},
            "sync": sync_info and sync_info["report"], "sync_ok": sync_info and sync_info["ok"],
            "sync_trustworthy": sync_info and sync_info["trustworthy"],
            "bursts": sync_info and len(sync_info["bursts"]),
            "camera_clock_offset_s": sync_info and sync_info["camera_clock_offset_s"],
            "camera_clock_drift_ppm": sync_info and sync_info["camera_clock_drift_ppm"],
            "sync_warnings": sync_info["warnings"] if sync_info else [],
            # said on the console by the runner on every run, Cached or not, not only in sync.json
            "console_warnings": sync_info["warnings"] if sync_info else [],
            **({"recording": recording} if live and recording.get("status") == "partial" else {})}
