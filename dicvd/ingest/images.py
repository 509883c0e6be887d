"""Recorded runs: image folders (PNG, TIFF, BMP; 8/16 bit) and videos into ``frames.zarr``.

Everything is validated before the first frame is written:

* image folders: the files are sorted naturally (``img2`` before ``img10``) and the *header* of
  every file is read with a few bytes of struct parsing (PNG IHDR, BMP info header, the first TIFF
  IFD): size, bit depth, channels, and a truncation check (PNG must end with its IEND chunk; BMP
  and TIFF pixel data must fit in the file). Decoding every image twice (once to validate, once to
  store) would halve the ingest rate, and a header pass over 10 000 files takes well under a
  second. The first image is also fully decoded so OpenCV's view of it (shape, dtype) is known.
* videos: opened with ``cv2.VideoCapture``; the first frame is decoded; frames are counted
  from the AVI index, or by a decode pass for containers whose count is only an estimate
  (:func:`probe_video`).

A file that passes the header check but fails to decode while writing (corrupted compressed
data) raises :class:`DicvdError` and removes what this call wrote: the whole ``frames.zarr`` if
this call created it, else only the cameras it added. (The ingest stage also writes into a
temporary directory that is discarded on error, so raising would be enough there; the cleanup
makes the library safe on its own.)

Colour images and videos are converted to grey (``cv2.cvtColor``; exact for grey content stored
as BGR, as lossless video codecs do). Videos are 8-bit. Frame ids come from file / frame order,
unless the source gives the camera's own ids and timestamps (``timestamps:`` a frames CSV beside
the images or numbers in the file names, :func:`frame_clock`); those are stored as ``frame_id``
and ``t_device_ns`` and let the ingest stage match the frames to the DAQ trigger by the camera
clock (dicvd.ingest.daq.match_frames).

A folder may hold the frames of several cameras (``left01.jpg``, ``right01.jpg``): a file
pattern per camera (``{images: FOLDER, pattern: 'left*.jpg'}``) picks one camera's files; a
folder whose files follow more than one naming pattern, or have more than one image size, is
refused without one (:func:`list_camera_images`).

Examples
--------
>>> info = probe_source({"images": "run01/cam0"})                       # doctest: +SKIP
>>> info.n_frames, info.shape_hw, info.dtype                            # doctest: +SKIP
(400, (480, 640), dtype('uint8'))
>>> ingest_frames({"left": {"images": "run01/cam0"}}, "frames.zarr")    # doctest: +SKIP
{'left': IngestSummary(camera='left', n_frames=400, ...)}
"""
from __future__ import annotations

import fnmatch
import re
import shutil
import struct
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Mapping

import cv2
import numpy as np
import zarr

from dicvd.errors import DicvdError
from storage.frames import FrameStoreConfig, FrameWriter

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".bmp")
VIDEO_SUFFIXES = (".avi", ".mkv", ".mp4", ".mov", ".mj2")
Progress = Callable[[str, int, "int | None"], None]


# ---------------------------------------------------------------------------------------------
# Listing and headers


def natural_key(name: str):
    """Sort key that orders embedded numbers by value: ``img2`` < ``img10``.

    Examples
    --------
    >>> sorted(["f10.png", "f9.png", "f100.png"], key=natural_key)
    ['f9.png', 'f10.png', 'f100.png']
    """
    return [int(p) if p.isdigit() else p.lower() for p in re.split(r"(\d+)", name)]


def list_images(folder, suffixes=IMAGE_SUFFIXES, key: str = "frames.images",
                pattern: str | None = None) -> list[Path]:
    """Image files of a folder (PNG, TIFF, BMP by default), sorted naturally; hidden files skipped.

    ``suffixes`` widens the set (calibration targets may be JPEG, frames never are: lossy);
    ``key`` is the spec key named in the error; ``pattern`` (a glob such as ``left*.jpg``,
    matched against the file names) keeps only one camera's files.

    Raises
    ------
    DicvdError : folder missing, or no image file in it (matching the pattern).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DicvdError(f"{folder}: image folder not found")
    files = [p for p in folder.iterdir()
             if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in suffixes]
    if pattern is not None:
        files = [p for p in files if fnmatch.fnmatchcase(p.name, pattern)]
    if not files:
        others = sorted(p.name for p in folder.iterdir())[:5]
        what = f"images ({', '.join(suffixes)})" + (f" matching {pattern!r}" if pattern else "")
        raise DicvdError(f"{folder}: no {what} in the folder"
                         + (f"; it holds {others}" if others else " (it is empty)")
                         + f"; point {key} at the folder with the images"
                         + (" or correct the pattern" if pattern else ""))
    return sorted(files, key=lambda p: natural_key(p.name))


def name_pattern(name: str) -> str:
    """A file name with each run of digits replaced by ``#``: the naming pattern of a series.

    Examples
    --------
    >>> name_pattern("left01.jpg"), name_pattern("frame_10_t1500.png")
    ('left#.jpg', 'frame_#_t#.png')
    """
    return re.sub(r"\d+", "#", name.lower())


def _pattern_hint(folder, key, files) -> str:
    """``key: {images: FOLDER, pattern: 'left*.jpg'}`` for the naming pattern of ``files[0]``."""
    return f"{key}: {{images: {folder}, pattern: '{re.sub(r'[0-9]+', '*', files[0].name)}'}}"


def name_groups(files) -> dict[str, list[Path]]:
    """Files by naming pattern: one group per camera of a folder holding several.

    Names are grouped by their pattern (:func:`name_pattern`: ``left#.jpg``, ``right#.jpg``);
    within a pattern, a number taking 2 to 4 values while the other numbers repeat across them
    (``cam0_1.png``, ``cam1_1.png``: the same frame numbers twice) is a camera number and splits
    the group (``cam0_#.png``, ``cam1_#.png``). Keys are the patterns, values the files in order.

    Examples
    --------
    >>> sorted(name_groups([Path(f"cam{c}_{i}.png") for c in (0, 1) for i in range(3)]))
    ['cam0_#.png', 'cam1_#.png']
    >>> sorted(name_groups([Path(f"f{i}_t{100 * i}.png") for i in range(5)]))
    ['f#_t#.png']
    """
    by_sig: dict[str, list[Path]] = {}
    for f in files:
        by_sig.setdefault(name_pattern(Path(f).name), []).append(Path(f))
    out: dict[str, list[Path]] = {}
    for sig, fs in by_sig.items():
        nums = [re.findall(r"[0-9]+", f.name) for f in fs]
        split = None
        # a camera number needs another number (the frame counter) beside it, >= 2 frames a camera
        for pos in range(len(nums[0]) if len(fs) >= 4 and len(nums[0]) >= 2 else 0):
            values = [v[pos] for v in nums]
            rest = [tuple(v[:pos] + v[pos + 1:]) for v in nums]
            if (2 <= len(set(values)) <= 4 and min(values.count(x) for x in set(values)) >= 2
                    and len(set(rest)) < len(rest)):
                split = pos
                break
        if split is None:
            out[sig] = fs
            continue
        for f, v in zip(fs, nums):
            parts = re.split(r"([0-9]+)", f.name.lower())
            digits = [i for i, t in enumerate(parts) if t.isdigit()]
            label = "".join(t if (i == digits[split] or not t.isdigit()) else "#" for i, t in enumerate(parts))
            out.setdefault(label, []).append(f)
    return out


def _check_one_camera(folder, files, key) -> None:
    """Refuse a folder whose files follow more than one naming pattern (several cameras)."""
    groups = name_groups(files)
    if len(groups) > 1:
        ranked = sorted(groups.items(), key=lambda x: -len(x[1]))
        listed = ", ".join(f"{g!r}: {len(v)} files" for g, v in ranked[:4])
        glob = ranked[0][0].replace("#", "*")
        raise DicvdError(f"{folder}: holds images named in {len(groups)} patterns ({listed}): the frames "
                         f"of more than one camera, or stray files? Give each camera's file pattern, e.g. "
                         f"{key}: {{images: {folder}, pattern: '{glob}'}}, or remove the odd files "
                         "(a pattern such as '*.png' takes them all)")


def list_camera_images(folder, suffixes=IMAGE_SUFFIXES, key: str = "frames.images",
                       pattern: str | None = None) -> list[Path]:
    """One camera's images: :func:`list_images`, refusing a folder that mixes cameras.

    Without ``pattern``, the files must follow one naming pattern (:func:`name_groups`:
    ``left01.jpg`` and ``right01.jpg`` are two) and, always, have one image size (read from the
    headers with Pillow, which decodes no pixels); a folder holding several cameras' frames is
    refused with a message naming it and the ``pattern:`` to give.

    Raises
    ------
    DicvdError naming the folder (and the odd file).

    Examples
    --------
    >>> list_camera_images("calib", (".jpg",), "rig.calibration.images.left")  # doctest: +SKIP
    Traceback (most recent call last):
    DicvdError: calib: holds images named in 2 patterns ('left#.jpg': 13 files, 'right#.jpg': 13 files) ...
    """
    files = list_images(folder, suffixes, key, pattern)
    if pattern is None:
        _check_one_camera(folder, files, key)
    sizes: dict[tuple, Path] = {}
    from PIL import Image
    for f in files:
        try:
            with Image.open(f) as im:
                size = im.size
        except Exception as e:  # noqa: BLE001 - the decoder names the problem; we name the file
            raise DicvdError(f"{f}: unreadable image ({e}); replace or remove the file") from None
        sizes.setdefault(size, f)
        if len(sizes) > 1:
            (w0, h0), f0 = next(iter(sizes.items()))
            raise DicvdError(f"{folder}: holds images of more than one size ({f0.name} is {w0}x{h0}, "
                             f"{f.name} is {size[0]}x{size[1]}): the frames of more than one camera? "
                             f"Give each camera's file pattern, e.g. {_pattern_hint(folder, key, [f0])}, "
                             "or remove the odd files")
    return files


@dataclass(frozen=True)
class ImageHeader:
    """What a file's header says: size, bits per sample and channels."""

    height_px: int
    width_px: int
    bits: int
    channels: int

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(np.uint16 if self.bits > 8 else np.uint8)


def read_header(path) -> ImageHeader:
    """Parse a PNG / BMP / TIFF header (no decoding) and check the file is not truncated.

    Raises
    ------
    DicvdError naming the file when the header is unreadable or the file is truncated.

    Examples
    --------
    >>> read_header("frame_0001.png")     # doctest: +SKIP
    ImageHeader(height_px=480, width_px=640, bits=8, channels=1)
    """
    path = Path(path)
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(64)
            if head[:8] == b"\x89PNG\r\n\x1a\n":
                return _png(path, f, head, size)
            if head[:2] == b"BM":
                return _bmp(path, head, size)
            if head[:4] in (b"II*\x00", b"MM\x00*"):
                return _tiff(path, f, head, size)
            if head[:4] in (b"II+\x00", b"MM\x00+"):  # BigTIFF: let OpenCV decide
                return _decoded_header(path)
    except DicvdError:
        raise
    except (OSError, struct.error, ValueError, IndexError) as e:
        raise DicvdError(f"{path}: unreadable image header ({e}); replace or remove the file") from None
    raise DicvdError(f"{path}: not a PNG, TIFF or BMP file (bad signature); replace or remove it")


def _png(path, f, head, size):
    if head[12:16] != b"IHDR":
        raise DicvdError(f"{path}: corrupted PNG (no IHDR chunk); replace or remove the file")
    w, h, bits, ctype = struct.unpack(">IIBB", head[16:26])
    f.seek(max(size - 12, 0))
    if f.read(12)[4:8] != b"IEND":
        raise DicvdError(f"{path}: truncated PNG (no IEND chunk at the end); replace or remove the file")
    channels = {0: 1, 2: 3, 3: 3, 4: 2, 6: 4}.get(ctype)
    if channels is None:
        raise DicvdError(f"{path}: corrupted PNG (colour type {ctype}); replace or remove the file")
    return ImageHeader(h, w, 16 if bits == 16 else 8, channels)


def _bmp(path, head, size):
    off, hsize, w, h, _planes, bpp, comp = struct.unpack("<I I i i H H I", head[10:34])
    h = abs(h)  # negative height = top-down rows
    if w <= 0 or h == 0:
        raise DicvdError(f"{path}: corrupted BMP header (size {w}x{h}); replace or remove the file")
    if comp == 0:  # uncompressed: rows padded to 4 bytes must fit in the file
        need = off + ((w * bpp + 31) // 32) * 4 * h
        if size < need:
            raise DicvdError(f"{path}: truncated BMP ({size} bytes, needs {need}); replace or remove it")
    return ImageHeader(h, w, 8, 1 if bpp <= 8 else bpp // 8)


def _tiff(path, f, head, size):
    e = "<" if head[:2] == b"II" else ">"
    (ifd,) = struct.unpack(e + "I", head[4:8])
    if ifd + 2 > size:  # writers often put the directory at the end: a cut file loses it
        raise DicvdError(f"{path}: truncated TIFF (image directory beyond the end); replace or remove it")
    f.seek(ifd)
    (n,) = struct.unpack(e + "H", f.read(2))
    entries = f.read(12 * n)
    if len(entries) < 12 * n:
        raise DicvdError(f"{path}: truncated TIFF (image directory cut short); replace or remove it")
    tags = {}
    type_fmt = {1: "B", 3: "H", 4: "I", 16: "Q"}
    type_size = {1: 1, 3: 2, 4: 4, 16: 8}
    for k in range(n):
        tag, typ, count = struct.unpack(e + "HHI", entries[12 * k:12 * k + 8])
        raw = entries[12 * k + 8:12 * k + 12]
        if typ not in type_fmt:
            continue
        nbytes = type_size[typ] * count
        if nbytes <= 4:
            data = raw[:nbytes]
        else:  # values stored elsewhere in the file
            (ptr,) = struct.unpack(e + "I", raw)
            if ptr + nbytes > size:
                raise DicvdError(f"{path}: truncated TIFF (tag {tag} beyond the end); replace or remove it")
            here = f.tell()
            f.seek(ptr)
            data = f.read(nbytes)
            f.seek(here)
        tags[tag] = struct.unpack(e + type_fmt[typ] * count, data)
    if 256 not in tags or 257 not in tags:
        raise DicvdError(f"{path}: corrupted TIFF (no image size); replace or remove the file")
    for offs, counts in ((273, 279), (324, 325)):  # strips or tiles must fit in the file
        if offs in tags and counts in tags:
            end = max(o + c for o, c in zip(tags[offs], tags[counts]))
            if end > size:
                raise DicvdError(f"{path}: truncated TIFF ({size} bytes, data up to {end}); "
                                 "replace or remove the file")
    bits = tags.get(258, (1,))[0]
    return ImageHeader(tags[257][0], tags[256][0], 16 if bits > 8 else 8, tags.get(277, (1,))[0])


def _decoded_header(path):
    img = _imread(path)
    return ImageHeader(img.shape[0], img.shape[1], 16 if img.dtype == np.uint16 else 8, 1)


def _imread(path) -> np.ndarray:
    """Decode one image to a 2-D uint8/uint16 array (colour -> grey)."""
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DicvdError(f"{path}: OpenCV cannot decode this image (corrupted?); replace or remove it")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype not in (np.uint8, np.uint16):
        raise DicvdError(f"{path}: pixel type {img.dtype} not supported; store 8 or 16-bit grey images")
    return img


# ---------------------------------------------------------------------------------------------
# Sources


@dataclass(frozen=True)
class SourceInfo:
    """A validated frame source.

    kind : ``images`` or ``video``; path : folder or video file; files : the images in order.
    fps : from the video container, None for image folders.
    frame_id, t_device_ns : the camera's own frame ids and timestamps (ns) per frame, when the
        source gives them (``timestamps:``, :func:`frame_clock`); None otherwise.
    """

    kind: str
    path: Path
    n_frames: int
    shape_hw: tuple
    dtype: np.dtype
    files: tuple = ()
    fps: float | None = None
    frame_id: np.ndarray | None = field(default=None, compare=False)
    t_device_ns: np.ndarray | None = field(default=None, compare=False)

    def meta(self) -> dict | None:
        """``{frame_id, t_device_ns}`` for :func:`dicvd.ingest.daq.sync_frames`, None without them."""
        if self.frame_id is None and self.t_device_ns is None:
            return None
        n = self.n_frames
        return {"frame_id": np.arange(n) if self.frame_id is None else self.frame_id,
                "t_device_ns": np.zeros(n, np.int64) if self.t_device_ns is None else self.t_device_ns}

    @property
    def nbytes(self) -> int:
        return self.n_frames * self.shape_hw[0] * self.shape_hw[1] * np.dtype(self.dtype).itemsize


def probe_images(folder, pattern: str | None = None, key: str = "frames.images") -> SourceInfo:
    """Validate an image folder (all headers, first image decoded) without writing anything.

    ``pattern`` keeps one camera's files (see :func:`list_images`); without it a folder whose
    files follow more than one naming pattern is refused (:func:`list_camera_images`).

    Raises
    ------
    DicvdError naming the file: empty folder, unreadable/truncated file, mixed sizes or bit depths,
    mixed name patterns.

    Examples
    --------
    >>> probe_images("run01/cam0").n_frames      # doctest: +SKIP
    400
    """
    files = list_images(folder, key=key, pattern=pattern)
    if pattern is None:
        _check_one_camera(folder, files, key)
    first = _imread(files[0])
    h0 = read_header(files[0])
    ref = (h0.height_px, h0.width_px, h0.dtype)
    if first.shape != ref[:2] or first.dtype != ref[2]:
        raise DicvdError(f"{files[0]}: header says {ref[1]}x{ref[0]} {ref[2]} but decodes to "
                         f"{first.shape[1]}x{first.shape[0]} {first.dtype}; re-save the image")
    for p in files[1:]:
        h = read_header(p)
        if (h.height_px, h.width_px) != ref[:2]:
            raise DicvdError(f"{p}: image is {h.width_px}x{h.height_px} but {files[0].name} is "
                             f"{ref[1]}x{ref[0]}; all frames of a camera must have one size: if "
                             f"{Path(folder)} holds more than one camera's frames give each camera's "
                             f"file pattern ({_pattern_hint(folder, key, [files[0]])}), else remove or "
                             "re-save the odd file")
        if h.dtype != ref[2]:
            raise DicvdError(f"{p}: image is {h.bits}-bit but {files[0].name} is "
                             f"{8 * ref[2].itemsize}-bit; all frames of a camera must have one bit depth")
    return SourceInfo("images", Path(folder), len(files), ref[:2], ref[2], tuple(files))


def frame_clock(files, spec: Mapping, base_dir=None, what: str = "frames.timestamps") -> dict:
    """The camera's frame ids and timestamps of an image folder's files, from the spec's ``timestamps``.

    ``spec`` is either a frames CSV, ``{file: CSV, time: {channel, unit}, frame_id: COLUMN,
    image: COLUMN}`` (rows in file-name order, or matched to the files by the ``image`` column;
    ``time`` and ``frame_id`` optional, one of them needed), or numbers in the file names,
    ``{names: REGEX, unit: UNIT}`` with named groups ``time`` and/or ``frame_id``
    (a regex with one plain group is the time, as :func:`timestamps_from_names`).

    Returns
    -------
    {"frame_id": int64 array or None, "t_device_ns": int64 array or None}

    Raises
    ------
    DicvdError naming the file, column or the file name that does not match.

    Examples
    --------
    >>> frame_clock([Path("000000_id000007_t0001500.png")],
    ...             {"names": r"_id(?P<frame_id>\\d+)_t(?P<time>\\d+)", "unit": "us"})
    {'frame_id': array([7]), 't_device_ns': array([1500000])}
    """
    from dicvd.ingest.units import to_canonical

    files = [Path(f) for f in files]
    if "names" in spec:
        rx = re.compile(spec["names"])
        groups = set(rx.groupindex)
        if not groups & {"time", "frame_id"}:
            if rx.groups != 1:
                raise DicvdError(f"{what}.names: {spec['names']!r} needs named groups (?P<time>...) "
                                 "and/or (?P<frame_id>...), or a single group for the time")
            return {"frame_id": None,
                    "t_device_ns": timestamps_from_names(files, spec["names"], spec.get("unit", "ns"))}
        ids, times = [], []
        for f in files:
            m = rx.search(f.name)
            if not m:
                raise DicvdError(f"{f}: file name does not match {what}.names {spec['names']!r}")
            if "frame_id" in groups:
                ids.append(int(m.group("frame_id")))
            if "time" in groups:
                times.append(float(m.group("time")))
        t_ns = None
        if times:
            t_s, _ = to_canonical(np.asarray(times), spec.get("unit", "ns"), f"{what}.unit")
            t_ns = np.round(np.asarray(t_s) * 1e9).astype(np.int64)
        return {"frame_id": np.asarray(ids, np.int64) if ids else None, "t_device_ns": t_ns}
    import pandas as pd
    path = Path(spec["file"])
    if base_dir is not None and not path.is_absolute():
        path = Path(base_dir) / path
    try:
        df = pd.read_csv(path)
    except FileNotFoundError:
        raise DicvdError(f"{what}.file: {path}: file not found") from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise DicvdError(f"{what}.file: {path}: not a readable CSV ({e})") from None
    cols = [spec.get("image"), spec.get("frame_id"), (spec.get("time") or {}).get("channel")]
    for col, key in zip(cols, ("image", "frame_id", "time.channel")):
        if col is not None and col not in df.columns:
            raise DicvdError(f"{what}.{key}: {path.name} has no column {col!r}; its columns are "
                             f"{[str(c) for c in df.columns]}")
    if spec.get("image"):
        rows = {Path(str(v)).name: k for k, v in enumerate(df[spec["image"]])}
        lost = [f.name for f in files if f.name not in rows]
        if lost:
            raise DicvdError(f"{what}: {path.name} has no row for {len(lost)} of the {len(files)} images "
                             f"({lost[:3]}); add them or remove the images")
        df = df.iloc[[rows[f.name] for f in files]]
    elif len(df) != len(files):
        raise DicvdError(f"{what}: {path.name} has {len(df)} rows for {len(files)} images; give one row "
                         "per image in file-name order, or an `image` column naming each row's file")
    out = {"frame_id": None, "t_device_ns": None}
    if spec.get("frame_id"):
        ids = pd.to_numeric(df[spec["frame_id"]], errors="coerce").to_numpy(np.float64)
        if not np.isfinite(ids).all() or (ids != np.round(ids)).any():
            k = int(np.flatnonzero(~np.isfinite(ids) | (ids != np.round(ids)))[0])
            raise DicvdError(f"{what}.frame_id: {path.name} row {k + 2}: {df[spec['frame_id']].iloc[k]!r} "
                             "is not an integer frame id")
        out["frame_id"] = ids.astype(np.int64)
    if spec.get("time"):
        raw = pd.to_numeric(df[spec["time"]["channel"]], errors="coerce").to_numpy(np.float64)
        if not np.isfinite(raw).all():
            k = int(np.flatnonzero(~np.isfinite(raw))[0])
            raise DicvdError(f"{what}.time: {path.name} row {k + 2}: "
                             f"{df[spec['time']['channel']].iloc[k]!r} is not a time")
        t_s, _ = to_canonical(raw, spec["time"]["unit"], f"{what}.time.unit")
        out["t_device_ns"] = np.round(np.asarray(t_s) * 1e9).astype(np.int64)
    return out


def probe_video(path, count: str = "auto") -> SourceInfo:
    """Validate a video file (opens, first frame decodes) and count its frames.

    Parameters
    ----------
    count : ``auto``: AVI files are counted from their index (exact), other containers
        (mkv, mp4, ...) by demuxing and decoding every frame with ``grab()``, because their frame
        count is an estimate from the duration (a 120-frame FFV1 .mkv reports 122); ``container``
        trusts the container's count. Either way the count is checked again while writing.

    Raises
    ------
    DicvdError naming the file.
    """
    path = Path(path)
    if not path.is_file():
        raise DicvdError(f"{path}: video file not found")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise DicvdError(f"{path}: OpenCV cannot open this video (unknown codec or corrupted); "
                             "convert it, e.g. to FFV1 in .mkv")
        n = int(round(cap.get(cv2.CAP_PROP_FRAME_COUNT)))
        fps = float(cap.get(cv2.CAP_PROP_FPS)) or None
        ok, frame = cap.read()
        if not ok or frame is None:
            raise DicvdError(f"{path}: video has no decodable frame (empty or corrupted)")
        if frame.ndim == 3:
            frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if count == "auto" and path.suffix.lower() != ".avi" or n <= 0:
            n = 1
            while cap.grab():
                n += 1
    finally:
        cap.release()
    return SourceInfo("video", path, n, frame.shape[:2], frame.dtype, (), fps)


def probe_source(source: Mapping, base_dir=None, what: str = "frames") -> SourceInfo:
    """Validate one camera's source: ``{images: FOLDER[, pattern: GLOB][, timestamps: ...]}`` or
    ``{video: FILE}`` (``timestamps``: see :func:`frame_clock`)."""
    kinds = [k for k in ("images", "video", "camera") if isinstance(source, Mapping) and k in source]
    if not isinstance(source, Mapping) or len(kinds) != 1:
        raise DicvdError(f"{what}: give exactly one of images: FOLDER or video: FILE, got {source!r}")
    extra = set(source) - {kinds[0]} - ({"pattern", "timestamps"} if kinds[0] == "images" else set())
    if extra:
        raise DicvdError(f"{what}: {sorted(extra)} not allowed with {kinds[0]}: (pattern and timestamps "
                         "go with images: FOLDER)")
    kind, value = kinds[0], source[kinds[0]]
    p = Path(value)
    if base_dir is not None and not p.is_absolute():
        p = Path(base_dir) / p
    if kind == "images":
        info = probe_images(p, source.get("pattern"), key=f"{what}.images")
        if source.get("timestamps"):
            clock = frame_clock(info.files, source["timestamps"], base_dir, f"{what}.timestamps")
            info = replace(info, frame_id=clock["frame_id"], t_device_ns=clock["t_device_ns"])
        return info
    if kind == "video":
        return probe_video(p)
    raise DicvdError(f"{what}: camera {value!r} is a live source; acquire it with "
                     "dicvd.ingest.aravis.acquire (dicvd acquire), not from a recording")


def timestamps_from_names(files, pattern: str, unit: str = "ns") -> np.ndarray:
    """Timestamps (ns) parsed from file names with a regex whose first group is the number.

    Examples
    --------
    >>> timestamps_from_names([Path("f_000001_t1500.png")], r"_t(\\d+)", "us")
    array([1500000])
    """
    scale = {"s": 10 ** 9, "ms": 10 ** 6, "us": 10 ** 3, "ns": 1}[unit]
    rx = re.compile(pattern)
    out = np.zeros(len(files), np.int64)
    for k, f in enumerate(files):
        m = rx.search(Path(f).name)
        if not m:
            raise DicvdError(f"{f}: file name does not match the timestamp pattern {pattern!r}")
        out[k] = int(round(float(m.group(1)) * scale))
    return out


# ---------------------------------------------------------------------------------------------
# Writing


@dataclass(frozen=True)
class IngestSummary:
    """What one camera's ingest wrote.

    seconds, mb_per_s : decoding and writing (the sustained rate); probe_s : the validation pass
    before it (headers; for non-AVI videos a decode pass to count frames).
    """

    camera: str
    kind: str
    source: str
    n_frames: int
    shape_hw: tuple
    dtype: str
    seconds: float
    mb_per_s: float
    probe_s: float = 0.0


def _iter_images(files, workers: int):
    """Decode images in order with a small thread pool (cv2 releases the GIL while decoding)."""
    if workers <= 1:
        for p in files:
            yield _imread(p)
        return
    window = 4 * workers
    with ThreadPoolExecutor(max_workers=workers) as pool:
        pending = deque()
        it = iter(files)
        for p in it:
            pending.append(pool.submit(_imread, p))
            if len(pending) >= window:
                break
        while pending:
            img = pending.popleft().result()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.submit(_imread, nxt))
            yield img


def _iter_video(info: SourceInfo):
    cap = cv2.VideoCapture(str(info.path))
    try:
        k = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            if frame.ndim == 3:
                frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            yield frame
            k += 1
        if k < info.n_frames:
            raise DicvdError(f"{info.path}: {info.n_frames} frames counted but only {k} decode "
                             "(truncated or corrupted); re-encode it")
    finally:
        cap.release()


def ingest_frames(frames: Mapping[str, Mapping], frames_path, base_dir=None,
                  config: FrameStoreConfig = FrameStoreConfig(), progress: Progress | None = None,
                  t_daq_s: Mapping[str, np.ndarray] | None = None,
                  timestamp_pattern: str | None = None, timestamp_unit: str = "ns",
                  workers: int = 2, infos: Mapping[str, SourceInfo] | None = None) -> dict[str, IngestSummary]:
    """Ingest one camera or a stereo pair of recordings into ``frames_path``.

    Parameters
    ----------
    frames : the spec's ``frames`` mapping, ``{camera: {images: FOLDER} | {video: FILE}}``.
    frames_path : the ``frames.zarr`` to write (created if missing).
    base_dir : folder relative paths are resolved against.
    config : zarr chunking / compression.
    progress : ``progress(camera, frames_done, frames_total)``, called once per chunk.
    t_daq_s : optional DAQ time per frame per camera (from :func:`dicvd.ingest.daq.sync_frames`).
    timestamp_pattern, timestamp_unit : optional regex for host timestamps in image file names,
        stored as ``t_system_ns``.
    workers : decoding threads for image folders.
    infos : the sources already probed with :func:`probe_source` (saves a second header pass).

    Returns
    -------
    {camera: IngestSummary}

    Raises
    ------
    DicvdError before writing anything for bad sources (see :func:`probe_images`), when a stereo
    pair has different frame counts, or when ``t_daq_s`` has the wrong length; during writing for
    a file that fails to decode, after removing what this call wrote.

    Examples
    --------
    >>> ingest_frames({"left": {"images": "cam0"}, "right": {"video": "cam1.mkv"}},
    ...               "frames.zarr")                                         # doctest: +SKIP
    """
    if not isinstance(frames, Mapping) or not frames:
        raise DicvdError("frames: give {camera: {images: FOLDER} | {video: FILE}}")
    t_probe = time.perf_counter()
    if infos is None:
        infos = {cam: probe_source(src, base_dir, f"frames.{cam}") for cam, src in frames.items()}
    probe_s = (time.perf_counter() - t_probe) / len(infos)
    counts = {cam: i.n_frames for cam, i in infos.items()}
    if len(set(counts.values())) > 1:
        raise DicvdError(f"frames: the cameras have different frame counts {counts}; a stereo pair "
                         "needs one frame per trigger in each camera (remove the extra frames)")
    system_ns = {}
    for cam, info in infos.items():
        if t_daq_s is not None and cam in t_daq_s and len(t_daq_s[cam]) != info.n_frames:
            raise DicvdError(f"frames.{cam}: {len(t_daq_s[cam])} DAQ times for {info.n_frames} frames")
        if timestamp_pattern and info.kind == "images":
            system_ns[cam] = timestamps_from_names(info.files, timestamp_pattern, timestamp_unit)
    frames_path = Path(frames_path)
    existing = set()
    if frames_path.exists():
        g = zarr.open_group(str(frames_path), mode="r")
        existing = set(g.array_keys())
        clash = sorted(set(infos) & existing)
        if clash:
            raise DicvdError(f"{frames_path}: cameras {clash} already have frames; write a new store")
    created = not frames_path.exists()
    written: list[str] = []
    out = {}
    try:
        for cam, info in infos.items():
            written.append(cam)
            out[cam] = replace(_write(cam, info, frames_path, config, progress,
                                      None if t_daq_s is None else t_daq_s.get(cam), system_ns.get(cam),
                                      workers), probe_s=probe_s)
    except BaseException:
        _remove(frames_path, written, created)
        raise
    return out


def ingest_images(folder, frames_path, camera: str = "left", **kw) -> IngestSummary:
    """Ingest one image folder as ``camera``; see :func:`ingest_frames`."""
    return ingest_frames({camera: {"images": str(folder)}}, frames_path, **kw)[camera]


def ingest_video(path, frames_path, camera: str = "left", **kw) -> IngestSummary:
    """Ingest one video file as ``camera``; see :func:`ingest_frames`."""
    return ingest_frames({camera: {"video": str(path)}}, frames_path, **kw)[camera]


def _write(cam, info, frames_path, config, progress, t_daq, t_sys, workers) -> IngestSummary:
    t0 = time.perf_counter()
    attrs = {"source": str(info.path), "source_kind": info.kind}
    if info.fps:
        attrs["fps"] = info.fps
    writer = FrameWriter(frames_path, cam, info.shape_hw, info.dtype, config, attrs)
    it = _iter_images(info.files, workers) if info.kind == "images" else _iter_video(info)
    n = info.n_frames
    chunk = config.chunk_frames
    k = 0
    for k, img in enumerate(it):
        if k >= n:
            raise DicvdError(f"{info.path}: more than the {n} frames counted before writing; "
                             "the file changed during the ingest?")
        if img.shape != info.shape_hw or img.dtype != info.dtype:
            name = info.files[k] if info.kind == "images" else f"{info.path} frame {k}"
            raise DicvdError(f"{name}: decodes to {img.shape[1]}x{img.shape[0]} {img.dtype}, the "
                             f"camera's frames are {info.shape_hw[1]}x{info.shape_hw[0]} {info.dtype}")
        meta = {"frame_id": np.array([k]) if info.frame_id is None else info.frame_id[k:k + 1]}
        if info.t_device_ns is not None:
            meta["t_device_ns"] = info.t_device_ns[k:k + 1]
        if t_daq is not None:
            meta["t_daq_s"] = np.asarray(t_daq[k:k + 1], np.float64)
        if t_sys is not None:
            meta["t_system_ns"] = t_sys[k:k + 1]
        writer.append(img, **meta)
        if progress and (k + 1) % chunk == 0:
            progress(cam, k + 1, n)
    stored = writer.close()
    if progress:
        progress(cam, stored, n)
    if stored != n:
        raise DicvdError(f"{info.path}: {stored} frames decoded of {n} expected; the source is truncated")
    dt = time.perf_counter() - t0
    return IngestSummary(cam, info.kind, str(info.path), stored, tuple(info.shape_hw), str(info.dtype),
                         dt, info.nbytes / 1e6 / dt if dt > 0 else float("inf"))


def _remove(frames_path: Path, cameras, created: bool) -> None:
    """Undo a failed ingest: the store if this call created it, else only its cameras."""
    if created:
        shutil.rmtree(frames_path, ignore_errors=True)
        return
    try:
        g = zarr.open_group(str(frames_path), mode="a")
        for cam in cameras:
            for key in (cam, f"{cam}_meta"):
                if key in g:
                    del g[key]
    except Exception:  # never mask the original error
        pass
