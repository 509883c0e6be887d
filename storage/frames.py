"""Frame stores: one zarr v3 group per run, one image array per camera.

Layout of ``frames.zarr``::

    <camera>                    uint8 or uint16 [N, H, W], chunked (chunk_frames, H, W)
    <camera>_meta/frame_id      int64 [N]  camera frame counter (gaps = dropped frames)
    <camera>_meta/t_device_ns   int64 [N]  camera timestamp
    <camera>_meta/t_system_ns   int64 [N]  host timestamp at buffer arrival
    <camera>_meta/status        uint8 [N]  0 ok, see FRAME_STATUS
    <camera>_meta/t_daq_s       float64 [N] DAQ time of the frame's trigger, NaN until synced

Writes go in whole chunks: DESIGN.md measured one frame per write into 16-frame chunks as 20x
slower, so :class:`FrameWriter` buffers a chunk in memory and writes it in one call.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from dicvd.errors import DicvdError

FRAME_STATUS = {0: "ok", 1: "incomplete", 2: "timeout", 3: "size-mismatch", 4: "missing"}
META_FIELDS = {
    "frame_id": np.int64,
    "t_device_ns": np.int64,
    "t_system_ns": np.int64,
    "status": np.uint8,
    "t_daq_s": np.float64,
}
COMPRESSORS = ("lz4", "zstd", "none")
GROW_CHUNKS = 64  # array grows by this many chunks at a time


def _compressors(name: str):
    if name == "none":
        return None
    if name in ("lz4", "zstd"):
        # bitshuffle helps 8-bit imagery little; byte shuffle is cheaper and as good here.
        return [BloscCodec(cname=name, clevel=3 if name == "zstd" else 5, shuffle="shuffle")]
    raise DicvdError(f"compressor {name!r} unknown; use one of {COMPRESSORS}")


@dataclass(frozen=True)
class FrameStoreConfig:
    """How frames are laid out on disk.

    chunk_frames : frames per zarr chunk (and per write).
    compressor : ``lz4`` (default, fast), ``zstd`` (smaller) or ``none``.
    """

    chunk_frames: int = 16
    compressor: str = "lz4"

    def __post_init__(self):  # 0 would make FrameWriter.append loop forever
        n = self.chunk_frames
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise DicvdError(f"chunk_frames must be an integer >= 1, got {n!r}")


class FrameWriter:
    """Append frames of one camera to a frame store, in whole chunks.

    Parameters
    ----------
    path : Path of ``frames.zarr`` (created if missing).
    camera : camera name, e.g. ``left``.
    shape_hw : (height_px, width_px).
    dtype : ``uint8`` or ``uint16``.

    Examples
    --------
    >>> w = FrameWriter(tmp / "frames.zarr", "left", (480, 640))     # doctest: +SKIP
    >>> w.append(frames, frame_id=np.arange(len(frames)))            # doctest: +SKIP
    >>> w.close()                                                    # doctest: +SKIP
    """

    def __init__(self, path, camera: str, shape_hw, dtype="uint8",
                 config: FrameStoreConfig = FrameStoreConfig(), attrs: dict | None = None):
        dtype = np.dtype(dtype)
        if dtype not in (np.uint8, np.uint16):
            raise DicvdError(f"camera {camera!r}: pixel type {dtype} not supported; use uint8 or uint16")
        self.camera = camera
        self.shape_hw = tuple(int(s) for s in shape_hw)
        self.dtype = dtype
        self.chunk = int(config.chunk_frames)
        group = zarr.open_group(str(path), mode="a")
        if camera in group:
            raise DicvdError(f"{path}: camera {camera!r} already has frames; write a new store")
        h, w = self.shape_hw
        self._images = group.create_array(
            camera, shape=(0, h, w), chunks=(self.chunk, h, w), dtype=dtype,
            compressors=_compressors(config.compressor), fill_value=0,
            dimension_names=("frame", "y", "x"),
            attributes={"camera": camera, "compressor": config.compressor, **(attrs or {})})
        meta = group.require_group(f"{camera}_meta")
        self._meta_group = meta
        self._buf = np.empty((self.chunk, h, w), dtype)
        self._meta_parts: dict[str, list[np.ndarray]] = {k: [] for k in META_FIELDS}
        self._fill = 0
        self._capacity = 0
        self.n_written = 0

    def append(self, frames, **meta) -> None:
        """Append frames [n, H, W] (or one frame [H, W]) with per-frame metadata arrays."""
        frames = np.asarray(frames)
        if frames.ndim == 2:
            frames = frames[None]
            meta = {k: np.atleast_1d(v) for k, v in meta.items()}
        if frames.shape[1:] != self.shape_hw:
            raise DicvdError(f"camera {self.camera!r}: frame of size {frames.shape[2]}x{frames.shape[1]} "
                             f"in a store of {self.shape_hw[1]}x{self.shape_hw[0]}")
        unknown = set(meta) - set(META_FIELDS)
        if unknown:
            raise ValueError(f"unknown frame metadata {sorted(unknown)}")
        n, i = len(frames), 0
        while i < n:
            take = min(self.chunk - self._fill, n - i)
            self._buf[self._fill:self._fill + take] = frames[i:i + take]
            for k, parts in self._meta_parts.items():
                first = self.n_written + self._fill
                parts.append(np.asarray(meta[k][i:i + take], META_FIELDS[k]) if k in meta
                             else _default_meta(k, first, take).astype(META_FIELDS[k]))
            self._fill += take
            i += take
            if self._fill == self.chunk:
                self._flush()

    def _flush(self) -> None:
        if self._fill == 0:
            return
        start, stop = self.n_written, self.n_written + self._fill
        if stop > self._capacity:
            # Grow in big steps: every resize rewrites the array metadata, which costs as much as
            # a chunk; the array is trimmed to the frames written in close().
            self._capacity = max(stop, self._capacity + GROW_CHUNKS * self.chunk)
            self._images.resize((self._capacity, *self.shape_hw))
        self._images[start:stop] = self._buf[:self._fill]
        self.n_written = stop
        self._fill = 0

    def close(self) -> int:
        """Write the last (possibly partial) chunk and the frame metadata; return the frame count.

        Metadata is kept in memory until here (16 bytes x 5 per frame) because rewriting its
        small arrays at every chunk would cost more than the frames themselves.
        """
        self._flush()
        return self._finish()

    def close_partial(self) -> int:
        """After a failed write (a full disk): keep the frames written so far and close.

        The frames still buffered (less than a chunk, or the chunk whose write failed) are
        discarded, the array is trimmed to the frames on disk (which deletes the partial chunk
        first, freeing its space) and their metadata written. Returns the frame count kept.
        """
        self._fill = 0
        return self._finish()

    def _finish(self) -> int:
        if self._images.shape[0] != self.n_written:
            self._images.resize((self.n_written, *self.shape_hw))
        for k, t in META_FIELDS.items():
            data = np.concatenate(self._meta_parts[k])[:self.n_written] if self._meta_parts[k] else np.empty(0, t)
            self._meta_group.create_array(k, data=data, chunks=(max(1, min(len(data), 65536)),),
                                          overwrite=True)
        self._capacity = self.n_written
        return self.n_written

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _default_meta(key, first, n):
    if key == "frame_id":
        return np.arange(first, first + n)
    if key == "t_daq_s":
        return np.full(n, np.nan)
    return np.zeros(n)


class FrameStore:
    """Read access to a ``frames.zarr`` store.

    Examples
    --------
    >>> fs = FrameStore(run_dir / "frames.zarr")     # doctest: +SKIP
    >>> fs.cameras, fs.n_frames("left")              # doctest: +SKIP
    (['left'], 400)
    >>> chunk = fs.frames("left", 0, 16)             # doctest: +SKIP
    """

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.exists():
            raise DicvdError(f"{self.path}: no frame store; run the ingest stage first")
        self._group = zarr.open_group(str(self.path), mode="r")

    @property
    def cameras(self) -> list[str]:
        return sorted(k for k in self._group.array_keys())

    def array(self, camera: str):
        if camera not in self.cameras:
            raise DicvdError(f"{self.path}: no camera {camera!r}; cameras are {self.cameras}")
        return self._group[camera]

    def n_frames(self, camera: str) -> int:
        return int(self.array(camera).shape[0])

    def frames(self, camera: str, start: int = 0, stop: int | None = None) -> np.ndarray:
        return self.array(camera)[start:stop]

    def meta(self, camera: str) -> dict[str, np.ndarray]:
        g = self._group[f"{camera}_meta"]
        return {k: g[k][:] for k in META_FIELDS if k in g}

    def iter_chunks(self, camera: str, start: int = 0, stop: int | None = None):
        """Yield (first_index, frames) in the store's chunks: the cheap way to stream a run."""
        arr = self.array(camera)
        stop = arr.shape[0] if stop is None else min(stop, arr.shape[0])
        step = arr.chunks[0]
        i = start
        while i < stop:
            j = min((i // step + 1) * step, stop)
            yield i, arr[i:j]
            i = j


def link_frames(src, dst) -> int:
    """Make ``dst`` a frame store with the frames of ``src`` without copying them.

    Image chunks are hard-linked (a stage may publish the frames of an earlier stage at no cost;
    chunks are never rewritten in place, so sharing them is safe); everything else -- metadata
    arrays, which a later stage may update -- is copied. Falls back to copying across devices.
    Returns the number of bytes linked.
    """
    import os
    import shutil
    src, dst = Path(src), Path(dst)
    images = set(zarr.open_group(str(src), mode="r").array_keys())
    linked = 0
    for dirpath, _, files in os.walk(src):
        rel = Path(dirpath).relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        chunk_dir = len(rel.parts) >= 2 and rel.parts[0] in images and rel.parts[1] == "c"
        for f in files:
            s, d = Path(dirpath, f), dst / rel / f
            if chunk_dir:
                try:
                    os.link(s, d)
                    linked += s.stat().st_size
                    continue
                except OSError:
                    pass
            shutil.copy2(s, d)
    return linked


def set_frame_meta(path, camera: str, key: str, values) -> None:
    """Replace one per-frame metadata array (e.g. ``t_daq_s`` after trigger sync)."""
    if key not in META_FIELDS:
        raise ValueError(f"unknown frame metadata {key!r}")
    g = zarr.open_group(str(path), mode="a")
    meta = g[f"{camera}_meta"]
    values = np.asarray(values, META_FIELDS[key])
    if len(values) != g[camera].shape[0]:
        raise DicvdError(f"{path}: {len(values)} values of {key} for {g[camera].shape[0]} frames of {camera!r}")
    meta.create_array(key, data=values, chunks=(max(1, min(len(values), 65536)),), overwrite=True)


def frame_times_s(meta: dict, fps: float | None, what: str) -> np.ndarray:
    """DAQ time of each frame if synced, else the camera clock, else frame index / fps."""
    t = meta["t_daq_s"]
    if np.isfinite(t).all():
        return t
    dev = meta["t_device_ns"]
    if len(dev) > 1 and np.all(np.diff(dev) > 0):
        return (dev - dev[0]) * 1e-9
    if fps:
        return np.arange(len(t)) / float(fps)
    raise DicvdError(f"{what}: frames have no DAQ trigger times, no camera timestamps and the run no fps; "
                     "give runs[].fps or a daq.trigger")
