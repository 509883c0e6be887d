"""Ingest: frames (live GenICam cameras, image folders, videos), DAQ logs and reference sensors.

Modules
-------
aravis     live acquisition from GenICam cameras through Aravis into ``frames.zarr``
images     recorded runs: image folders and videos into ``frames.zarr``
daq        DAQ logs (CSV, Parquet, MDF4, TDMS), trigger edges, frame <-> edge matching
reference  reference sensors on the DAQ clock (stated offset, sync pulses, cross-correlation)
units      the unit table: canonical unit per quantity, unit suffixes in column names

Everything validates its inputs before writing and raises :class:`dicvd.errors.DicvdError`
naming the file or channel and the fix. :mod:`aravis` imports PyGObject lazily, so the rest works
without it.

Examples
--------
>>> from dicvd.ingest import ingest_frames, read_daq, sync_frames        # doctest: +SKIP
>>> log = read_daq(run["daq"])                                           # doctest: +SKIP
>>> sync = sync_frames(log, n_frames=400, fps=run["fps"])                # doctest: +SKIP
>>> ingest_frames(run["frames"], "frames.zarr", t_daq_s={"left": sync.t_daq_s})  # doctest: +SKIP
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from dicvd.errors import DicvdError
# aravis imports PyGObject only when a camera is used, so importing it here costs nothing
from dicvd.ingest.aravis import (AcquisitionSummary, CameraConfig, CameraInfo, CameraSummary, acquire,
                                 list_cameras)
from dicvd.ingest.daq import (DaqLog, FrameSync, MatchParams, TriggerParams, available_channels,
                              find_edges, match_frames, read_channels, read_daq, sync_frames,
                              unwrap_frame_ids)
from dicvd.ingest.images import (IngestSummary, SourceInfo, ingest_frames, ingest_images,
                                 ingest_video, list_images, probe_images, probe_source, probe_video)
from dicvd.ingest.reference import ReferenceLog, SyncParams, SyncResult, read_reference, read_references
from dicvd.ingest.units import canonical_name, convert, to_canonical


def source_files(path) -> list[tuple[str, Path]]:
    """Every file of a source (a file, or a folder walked recursively), as (relative name, path).

    The relative name starts with the source's own name (``cam0/img_0001.png``), so two sources
    swapped between cameras do not fingerprint alike, while moving the campaign folder elsewhere
    keeps the fingerprint.
    """
    p = Path(path)
    if p.is_file():
        return [(p.name, p)]
    if not p.is_dir():
        raise DicvdError(f"{p}: source not found; fix the path in the campaign spec")
    out = []
    for dirpath, dirs, files in os.walk(p):
        dirs.sort()
        for f in files:
            full = Path(dirpath, f)
            out.append(((Path(p.name) / full.relative_to(p)).as_posix(), full))
    return sorted(out)


def source_fingerprint(paths) -> str:
    """Fingerprint of a run's sources from (relative path, size, mtime_ns) of every file.

    Cheap (no file is read: recorded runs are many GB) and changes when any file is added,
    removed, rewritten or touched, so the ingest stage is a cache hit for the same source and
    reruns when a file changes.

    Parameters
    ----------
    paths : a path or a sequence of files and folders (image folders, videos, DAQ and reference
        files), in a fixed order.

    Examples
    --------
    >>> fp = source_fingerprint(["run01/cam0", "run01/daq.csv"])   # doctest: +SKIP
    >>> len(fp)                                                    # doctest: +SKIP
    32
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    items = []
    for p in paths:
        for rel, full in source_files(p):
            st = full.stat()
            items.append([rel, st.st_size, st.st_mtime_ns])
    blob = json.dumps(items, separators=(",", ":")).encode()
    return hashlib.blake2b(blob, digest_size=16).hexdigest()


__all__ = [
    "AcquisitionSummary", "CameraConfig", "CameraInfo", "CameraSummary", "acquire", "list_cameras",
    "DaqLog", "FrameSync", "IngestSummary", "MatchParams", "ReferenceLog", "SourceInfo",
    "SyncParams", "SyncResult", "TriggerParams", "available_channels", "canonical_name", "convert",
    "find_edges", "ingest_frames", "ingest_images", "ingest_video", "list_images", "match_frames",
    "probe_images", "probe_source", "probe_video", "read_channels", "read_daq", "read_reference",
    "read_references", "source_files", "source_fingerprint", "sync_frames", "to_canonical",
    "unwrap_frame_ids",
]
