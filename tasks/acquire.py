"""acquire: frames from live GenICam cameras (Aravis) into the store, as the run's first stage.

A live acquisition is not a computation that can be cached or repeated, and it must start the
moment the engineer asks, so it runs in the ``dicvd acquire`` process itself rather than as a
Prefect task (which would first wait for Prefect's local server). It publishes the ``acquire``
stage through the same atomic stage write; in flows the stage is *external*: it is read from the
store, never recomputed, and its fingerprint (unique per acquisition) feeds ingest's, so a new
acquisition reruns everything downstream.
"""
from __future__ import annotations

import dataclasses
import json
import time
import uuid
from dataclasses import dataclass

from dicvd.params import coerce_fields, param
from storage.store import Store
from tasks.stage import ProgressBars, library_versions, stage


@dataclass(frozen=True)
class AcquireParams:
    """Recorded in the manifest; set on the `dicvd acquire` command line."""

    chunk_frames: int = param(16, ge=1, le=4096, per="frame")
    compressor: str = param("none", choices=("none", "lz4", "zstd"))  # ≥300 MB/s sustained needs none

    def __post_init__(self):
        coerce_fields(self)


@stage("acquire", version="1", params=AcquireParams, external=True)
def acquire_stage(ctx):  # pragma: no cover -- external stages are never run by a flow
    raise RuntimeError("the acquire stage is recorded by `dicvd acquire`, not computed")


def record(store: Store, campaign: str, run: str, cameras: dict[str, str], config, n_frames=None,
           seconds=None, params: AcquireParams = AcquireParams(), progress: bool = True, on_frame=None):
    """Acquire from ``cameras`` ({name: device id}) into the run's ``acquire`` stage.

    Returns the AcquisitionSummary. An acquisition that stopped on an error (a full disk) after
    frames were written is published as a *partial* recording (``recording.status`` in the
    manifest, ``status`` and ``error`` in acquisition.json) and its summary returned with
    ``error`` set: the caller reports it. Ctrl-C at any moment stops cleanly and keeps (publishes) what
    was acquired: it is a stop request for the whole of the acquisition *and* the publish, which
    a KeyboardInterrupt would abort, deleting the frames. An acquisition that received no frame
    (Ctrl-C before the first one) publishes nothing and raises DicvdError: the store is as it was.
    """
    from dicvd.errors import DicvdError
    from dicvd.ingest.aravis import AcquisitionError, acquire, ctrl_c_stops
    from storage.fingerprint import hash_json
    from storage.frames import FrameStoreConfig

    settings = {"cameras": cameras, "config": dataclasses.asdict(config), "n_frames": n_frames,
                "seconds": seconds}
    fingerprint = hash_json({"acquisition": uuid.uuid4().hex, "started": time.time(), **settings})
    manifest = {"stage": "acquire", "version": "1", "fingerprint": fingerprint,
                "params": dataclasses.asdict(params), "inputs": {}, "settings": settings,
                "libraries": library_versions()}
    bars = ProgressBars(f"{run}/acquire") if progress else None
    try:
        with ctrl_c_stops(), store.write_stage(campaign, run, "acquire", manifest,
                                                        keep_unpublished=_holds_frames) as out:
            try:
                summary = acquire(cameras, out / "frames.zarr", n_frames=n_frames, seconds=seconds,
                                  config=config, progress=bars, on_frame=on_frame,
                                  store_config=FrameStoreConfig(params.chunk_frames, params.compressor))
            except AcquisitionError as e:
                # stopped on an error (a full disk): the frames on disk are a partial recording,
                # published as such; when none are readable the directory is kept unpublished
                summary = e.summary
                if not summary.frames_kept:
                    raise
            status = "partial" if summary.error else "complete"
            # write_stage writes the manifest from this dict at the end of the block
            manifest["recording"] = {"status": status, "error": summary.error,
                                     "frames": {n: c.frames_in_store for n, c in summary.cameras.items()}}
            if summary.frames_received == 0:
                raise DicvdError(f"acquire {campaign}/{run}: no frame received (stopped by "
                                 f"{summary.stopped_by}); nothing recorded, the store is as it was")
            doc = {"status": status, "error": summary.error,
                   "report": summary.report(), "ok": summary.ok, "stopped_by": summary.stopped_by,
                   "duration_s": summary.duration_s, "mb_per_s": summary.mb_per_s,
                   "cameras": {name: dataclasses.asdict(c) for name, c in summary.cameras.items()}}
            (out / "acquisition.json").write_text(json.dumps(doc, indent=1, default=str))
            (out / "summary.json").write_text(json.dumps(
                {"status": status, "error": summary.error,
                 "frames": {n: c.frames_stored for n, c in summary.cameras.items()},
                 "in_store": {n: c.frames_in_store for n, c in summary.cameras.items()},
                 "dropped": {n: len(c.dropped_frame_ids) for n, c in summary.cameras.items()},
                 "incomplete": {n: len(c.incomplete_frame_ids) for n, c in summary.cameras.items()},
                 "stopped_by": summary.stopped_by, "ok": summary.ok}, indent=1))
    finally:
        if bars:
            bars.close()
    return summary


def _holds_frames(stage_dir) -> bool:
    """Whether an unpublished acquisition wrote any frame chunk (then it is kept, never deleted)."""
    return any(p.is_file() for p in (stage_dir / "frames.zarr").glob("*/c/**/*"))
