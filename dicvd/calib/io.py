"""Saving and loading calibrations.

Two formats:

- dicvd files (``.yaml``/``.yml``/``.json``, chosen by suffix): plain YAML/JSON with OpenCV's key
  names and layout -- ``camera_matrix``/``distortion_coefficients``/... as in OpenCV's
  ``calibration.cpp`` for a mono calibration, ``M1, D1, M2, D2, R, T, E, F, R1, R2, P1, P2, Q``
  as in ``stereo_calib.cpp`` for a stereo rig -- with matrices as nested lists (rows), plus
  ``kind: mono|stereo`` and the per-view data the quality report needs.
- OpenCV FileStorage files (``%YAML:1.0`` with ``!!opencv-matrix``): read with
  :func:`load_opencv_intrinsics` / :func:`load_opencv_extrinsics` (``intrinsics.yml`` with
  M1/D1/M2/D2 or ``camera_matrix``/``distortion_coefficients``; ``extrinsics.yml`` with
  R/T/R1/R2/P1/P2/Q), written with :func:`save_opencv_filestorage`, via ``cv2.FileStorage``.

Example
-------
>>> save_calibration(st, "rig_calibration.yaml")          # doctest: +SKIP
>>> st2 = load_calibration("rig_calibration.yaml")         # doctest: +SKIP
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import cv2
import numpy as np
import yaml

from dicvd.calib.mono import Calibration
from dicvd.calib.stereo import StereoCalibration
from dicvd.errors import DicvdError

__all__ = ["calibration_to_dict", "calibration_from_dict", "save_calibration", "load_calibration",
           "load_opencv_intrinsics", "load_opencv_extrinsics", "read_opencv_matrices", "load_opencv_stereo", "save_opencv_filestorage"]

FORMAT_VERSION = 1


def calibration_to_dict(cal: Calibration | StereoCalibration) -> dict:
    """``{"kind": "mono"|"stereo", "format_version": 1, ...}`` (see :meth:`Calibration.to_dict`)."""
    if isinstance(cal, StereoCalibration):
        return {"kind": "stereo", "format_version": FORMAT_VERSION, **cal.to_dict()}
    if isinstance(cal, Calibration):
        return {"kind": "mono", "format_version": FORMAT_VERSION, **cal.to_dict()}
    raise TypeError(f"not a calibration: {type(cal).__name__}")


def calibration_from_dict(d: dict, *, source: str = "calibration") -> Calibration | StereoCalibration:
    """Inverse of :func:`calibration_to_dict`; ``kind`` is inferred from the keys when missing."""
    if not isinstance(d, dict):
        raise DicvdError(f"{source}: expected a mapping at the top level, got {type(d).__name__}")
    kind = d.get("kind") or ("stereo" if "M1" in d or "left" in d else "mono")
    if kind == "stereo":
        return StereoCalibration.from_dict(d, source=source)
    if kind == "mono":
        return Calibration.from_dict(d, source=source)
    raise DicvdError(f"{source}: kind {kind!r} is unknown; use 'mono' or 'stereo'")


def _atomic_write_text(path: Path, text: str) -> None:
    # Write beside the target and rename, so a crash never leaves a half-written calibration.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_calibration(cal: Calibration | StereoCalibration, path: str | Path) -> Path:
    """Write ``cal`` as YAML (``.yaml``/``.yml``) or JSON (``.json``)."""
    path = Path(path)
    d = calibration_to_dict(cal)
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        text = yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=120)
    elif suffix == ".json":
        text = json.dumps(d, indent=1)
    else:
        raise DicvdError(f"{path}: unknown calibration file type {suffix!r}; use .yaml, .yml or .json")
    _atomic_write_text(path, text)
    return path


def _is_filestorage(path: Path) -> bool:
    with open(path, "rb") as f:
        head = f.read(64)
    return head.startswith(b"%YAML:1.0") or head.lstrip().startswith(b"<?xml")


def load_calibration(path: str | Path) -> Calibration | StereoCalibration:
    """Read a dicvd calibration file (.yaml/.yml/.json); an OpenCV FileStorage intrinsics file
    (``%YAML:1.0``/XML) is accepted too and read with :func:`load_opencv_intrinsics`."""
    path = Path(path)
    if not path.is_file():
        raise DicvdError(f"calibration file {path} does not exist; run the calibration first or fix the path")
    if _is_filestorage(path):
        return load_opencv_intrinsics(path)
    text = path.read_text()
    try:
        d = json.loads(text) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except (yaml.YAMLError, json.JSONDecodeError) as exc:
        raise DicvdError(f"calibration file {path} is not valid {path.suffix[1:].upper()}: {exc}") from None
    return calibration_from_dict(d, source=str(path))


def _read_fs(path: Path):
    path = Path(path)
    if not path.is_file():
        raise DicvdError(f"OpenCV calibration file {path} does not exist")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise DicvdError(f"{path} is not an OpenCV FileStorage file (YAML with %YAML:1.0 or XML)")
    return fs


def _mat(fs, key):
    node = fs.getNode(key)
    if node.empty():
        return None
    if node.isInt() or node.isReal():
        return node.real()
    m = node.mat()
    return None if m is None else np.asarray(m, float)


def load_opencv_intrinsics(path: str | Path) -> Calibration | StereoCalibration:
    """Read an OpenCV intrinsics FileStorage file.

    calibration.cpp's ``camera_matrix``/``distortion_coefficients`` -> :class:`Calibration`;
    stereo_calib.cpp's ``M1, D1, M2, D2`` -> :class:`StereoCalibration` when the matching
    ``extrinsics.yml`` sits beside it (else DicvdError; :func:`read_opencv_matrices` gives the raw
    matrices of any such file).
    """
    path = Path(path)
    fs = _read_fs(path)
    try:
        if not fs.getNode("camera_matrix").empty():
            d = {"camera_matrix": _mat(fs, "camera_matrix"),
                 "distortion_coefficients": _mat(fs, "distortion_coefficients"),
                 "image_width": int(_mat(fs, "image_width") or 0), "image_height": int(_mat(fs, "image_height") or 0)}
            for key in ("avg_reprojection_error", "square_size", "board_width", "board_height", "flags"):
                v = _mat(fs, key)
                if v is not None:
                    d[key] = float(v)
            pve = _mat(fs, "per_view_reprojection_errors")
            ext = _mat(fs, "extrinsic_parameters")
            if pve is not None:
                d["per_view_reprojection_errors"] = pve.ravel().tolist()
            if ext is not None:
                d["extrinsic_parameters"] = ext.reshape(-1, 6).tolist()
            if "board_width" in d:
                d["board_width"], d["board_height"] = int(d["board_width"]), int(d["board_height"])
            d["flags"] = int(d.get("flags", 0))
            d = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}
            if d["distortion_coefficients"] is None:
                raise DicvdError(f"{path}: has camera_matrix but no distortion_coefficients")
            return Calibration.from_dict(d, source=str(path))
        if not fs.getNode("M1").empty():
            extr = path.with_name("extrinsics.yml")
            if extr.is_file():
                return load_opencv_stereo(path, extr)
            raise DicvdError(f"{path} holds a stereo pair's intrinsics (M1, D1, M2, D2) but there is no "
                             f"{extr.name} beside it; use load_opencv_stereo(intrinsics, extrinsics)")
        raise DicvdError(f"{path}: no camera_matrix (calibration.cpp) or M1/D1/M2/D2 (stereo_calib.cpp) keys")
    finally:
        fs.release()


def read_opencv_matrices(path: str | Path) -> dict:
    """All top-level matrices and numbers of an OpenCV FileStorage file, as numpy arrays / floats.

    Example
    -------
    >>> m = read_opencv_matrices("opencv-stereo-chessboard/intrinsics.yml")   # doctest: +SKIP
    >>> m["M1"][0, 0]                                                       # doctest: +SKIP
    534.80326845051309
    """
    path = Path(path)
    fs = _read_fs(path)
    try:
        root = fs.root()
        out = {}
        for key in root.keys():
            node = root.getNode(key)
            if node.isInt() or node.isReal():
                out[key] = node.real()
            elif node.isString():
                out[key] = node.string()
            elif node.isMap():
                m = node.mat()
                if m is not None:
                    out[key] = np.asarray(m, float)
    finally:
        fs.release()
    return out


def load_opencv_extrinsics(path: str | Path) -> dict:
    """Read stereo_calib.cpp's ``extrinsics.yml``: dict with R, T and (if present) R1, R2, P1, P2, Q."""
    path = Path(path)
    fs = _read_fs(path)
    try:
        out = {k: _mat(fs, k) for k in ("R", "T", "R1", "R2", "P1", "P2", "Q", "E", "F")}
    finally:
        fs.release()
    missing = [k for k in ("R", "T") if out[k] is None]
    if missing:
        raise DicvdError(f"{path}: missing {missing} (an OpenCV extrinsics.yml has R, T, R1, R2, P1, P2, Q)")
    return {k: v for k, v in out.items() if v is not None}


def load_opencv_stereo(intrinsics_path: str | Path, extrinsics_path: str | Path,
                       image_size_px: tuple[int, int] | None = None) -> StereoCalibration:
    """StereoCalibration from OpenCV's intrinsics.yml (M1, D1, M2, D2) + extrinsics.yml (R, T, ...).

    stereo_calib.cpp stores no image size: pass ``image_size_px`` to recompute rectification
    when R1..Q are missing.
    """
    ipath = Path(intrinsics_path)
    fs = _read_fs(ipath)
    try:
        intr = {k: _mat(fs, k) for k in ("M1", "D1", "M2", "D2", "image_width", "image_height")}
    finally:
        fs.release()
    missing = [k for k in ("M1", "D1", "M2", "D2") if intr[k] is None]
    if missing:
        raise DicvdError(f"{ipath}: missing {missing} (an OpenCV stereo intrinsics.yml has M1, D1, M2, D2)")
    extr = load_opencv_extrinsics(extrinsics_path)
    w, h = image_size_px or (int(intr["image_width"] or 0), int(intr["image_height"] or 0))
    if not all(k in extr for k in ("R1", "R2", "P1", "P2", "Q")) and not (w and h):
        raise DicvdError(f"{extrinsics_path}: no R1/R2/P1/P2/Q; pass image_size_px to compute the rectification")
    d = {"image_width": w, "image_height": h,
         **{k: np.asarray(intr[k]).tolist() for k in ("M1", "D1", "M2", "D2")},
         **{k: np.asarray(v).tolist() for k, v in extr.items()}}
    return StereoCalibration.from_dict(d, source=f"{ipath} + {extrinsics_path}")


def save_opencv_filestorage(cal: Calibration | StereoCalibration, directory: str | Path) -> list[Path]:
    """Write OpenCV FileStorage files readable by OpenCV's samples and any cv::FileStorage reader.

    Mono: ``camera.yml`` (calibration.cpp keys). Stereo: ``intrinsics.yml`` (M1, D1, M2, D2) and
    ``extrinsics.yml`` (R, T, R1, R2, P1, P2, Q), as stereo_calib.cpp writes them.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)

    def write(name, items):
        path = directory / name
        tmp = directory / f".{name}.tmp.yml"  # FileStorage picks the format from the suffix
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        for k, v in items.items():
            fs.write(k, v)
        fs.release()
        os.replace(tmp, path)
        return path

    if isinstance(cal, StereoCalibration):
        size = {"image_width": int(cal.image_size_px[0]), "image_height": int(cal.image_size_px[1])}
        p1 = write("intrinsics.yml", {"M1": cal.left.K, "D1": np.ravel(cal.left.dist).reshape(1, -1),
                                      "M2": cal.right.K, "D2": np.ravel(cal.right.dist).reshape(1, -1), **size})
        p2 = write("extrinsics.yml", {"R": cal.R, "T": np.asarray(cal.T, float).reshape(3, 1), "R1": cal.R1,
                                      "R2": cal.R2, "P1": cal.P1, "P2": cal.P2, "Q": cal.Q})
        return [p1, p2]
    n = cal.n_views
    items = {"nframes": n, "image_width": int(cal.image_size_px[0]), "image_height": int(cal.image_size_px[1]),
             "board_width": int(cal.target.cols), "board_height": int(cal.target.rows),
             "square_size": float(cal.target.square_mm), "flags": int(cal.flags),
             "camera_matrix": np.asarray(cal.K, float),
             "distortion_coefficients": np.asarray(cal.dist, float).reshape(-1, 1),
             "avg_reprojection_error": float(cal.rms_px)}
    if n:
        items["per_view_reprojection_errors"] = np.asarray(cal.per_view_rms_px, float).reshape(-1, 1)
        items["extrinsic_parameters"] = np.hstack([cal.rvecs, cal.tvecs]).astype(float)
    return [write("camera.yml", items)]
