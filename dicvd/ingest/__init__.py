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


__all__ = [
    "AcquisitionSummary", "CameraConfig", "CameraInfo", "CameraSummary", "acquire", "list_cameras",
    "DaqLog", "FrameSync", "IngestSummary", "MatchParams", "ReferenceLog", "SourceInfo",
    "SyncParams", "SyncResult", "TriggerParams", "available_channels", "canonical_name", "convert",
    "find_edges", "ingest_frames", "ingest_images", "ingest_video", "list_images", "match_frames",
    "probe_images", "probe_source", "probe_video", "read_channels", "read_daq", "read_reference",
    "read_references", "sync_frames", "to_canonical",
    "unwrap_frame_ids",
]
