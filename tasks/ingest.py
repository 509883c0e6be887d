"""ingest: a recorded run's frames, DAQ log and reference sensors into the store.

Outputs: ``frames.zarr`` (one array per camera, DAQ time per frame when a trigger is logged),
``daq.parquet`` and ``reference/<sensor>.parquet`` on the DAQ time base, ``sync.json`` (trigger
edges against frames: missing/extra pulses by frame index).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from tasks.stage import stage


@dataclass(frozen=True)
class IngestParams:
    chunk_frames: int = 16          # frames per zarr chunk (and per write)
    compressor: str = "lz4"         # lz4 | zstd | none


def _sources(run: dict) -> list[Path]:
    out = [Path(next(iter(src.values()))) for src in run["frames"].values() if "camera" not in src]
    if "daq" in run:
        out.append(Path(run["daq"]["file"]))
    out += [Path(s["file"]) for s in run.get("reference", {}).values()]
    return out


@stage("ingest", version="1", params=IngestParams, sources=_sources)
def ingest(ctx) -> dict:
    from dicvd.ingest.run import ingest_run
    from storage.frames import FrameStoreConfig
    return ingest_run(ctx.spec, ctx.out, FrameStoreConfig(ctx.params.chunk_frames, ctx.params.compressor),
                      progress=ctx.progress)
