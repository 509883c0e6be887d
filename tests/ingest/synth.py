"""Synthetic recorded runs for the ingest tests: frames, image folders, lossless video, DAQ logs.

Self-contained (numpy, cv2, asammdf, npTDMS), so the ingest tests do not depend on dicvd.sim.
The DAQ trigger is a 0/5 V TTL with linear 2-sample ramps centred on each edge time, so the
2.5 V crossing lies exactly at the edge time and linear interpolation recovers it exactly.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

DAQ_RATE_HZ = 50_000.0
TRIGGER_HZ = 2_000.0


def make_frames(n: int, h: int = 48, w: int = 64, dtype=np.uint8, seed: int = 0) -> np.ndarray:
    """A texture sliding one pixel per frame, plus the frame index in the first pixels."""
    rng = np.random.default_rng(seed)
    hi = 255 if np.dtype(dtype) == np.uint8 else 65535
    tex = rng.integers(0, hi + 1, size=(h, w + n), dtype=np.int64)
    frames = np.stack([tex[:, i:i + w] for i in range(n)]).astype(dtype)
    frames[:, 0, 0] = np.arange(n) % (hi + 1)
    return frames


def write_images(frames, folder: Path, ext: str = ".png", pattern: str = "frame_{i}{ext}") -> list[Path]:
    """One file per frame, numbered without zero padding (so natural sorting matters)."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, f in enumerate(frames):
        p = folder / pattern.format(i=i, ext=ext)
        assert cv2.imwrite(str(p), f), p
        paths.append(p)
    return paths


def write_video(frames, path: Path, fps: float = 200.0) -> Path:
    """Lossless FFV1 video (checked: decodes back to the same grey frames in this OpenCV).

    The container rate is metadata only (AVI cannot time-stamp 2 kHz frames).
    """
    h, w = frames.shape[1:]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), fps, (w, h), isColor=False)
    assert vw.isOpened(), "FFV1 writer unavailable"
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def edge_times(n: int, t0_s: float = 0.01, hz: float = TRIGGER_HZ, jitter_s: float = 0.0, seed: int = 1):
    rng = np.random.default_rng(seed)
    t = t0_s + np.arange(n) / hz
    # keep edges off the sample grid, to exercise the sub-sample interpolation
    return t + 0.37 / DAQ_RATE_HZ + (rng.normal(0, jitter_s, n) if jitter_s else 0.0)


def ttl(t_s, edges_s, high_s: float = 1e-4, rise_s: float = 2 / DAQ_RATE_HZ, v: float = 5.0):
    """TTL pulses starting at ``edges_s``: ramps of ``rise_s`` centred on each edge."""
    sig = np.zeros_like(t_s)
    for e in edges_s:
        a = np.clip((t_s - e) / rise_s + 0.5, 0, 1)
        b = np.clip((t_s - (e + high_s)) / rise_s + 0.5, 0, 1)
        sig = np.maximum(sig, a - b)
    return v * sig


def daq_frame(edges_s, duration_s: float, rate_hz: float = DAQ_RATE_HZ, seed: int = 2) -> pd.DataFrame:
    """DAQ columns: time_s, trigger_V (TTL), wheel_rpm (a slow sine), speed_kmh, sync_V."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * rate_hz)) / rate_hz
    trig = ttl(t, edges_s) + rng.normal(0, 0.05, len(t))  # noise well inside the hysteresis
    return pd.DataFrame({"time_s": t, "trigger_V": trig,
                         "wheel_rpm": 600 + 50 * np.sin(2 * np.pi * 3 * t),
                         "speed_kmh": 36 + 2 * np.sin(2 * np.pi * 1.3 * t)})


def write_csv(df: pd.DataFrame, path: Path) -> Path:
    df.to_csv(path, index=False)  # shortest round-trip floats: exact
    return path


def write_parquet(df: pd.DataFrame, path: Path) -> Path:
    df.to_parquet(path, index=False)
    return path


def write_mf4(df: pd.DataFrame, path: Path, time_col: str = "time_s", units: dict | None = None) -> Path:
    """One MDF4 data group whose master is ``time`` (the DAQ clock); data channels as columns."""
    from asammdf import MDF, Signal
    t = df[time_col].to_numpy()
    units = units or {}
    mdf = MDF(version="4.10")
    mdf.append([Signal(df[c].to_numpy(), t, name=c, unit=units.get(c, "")) for c in df.columns
                if c != time_col])
    mdf.save(path, overwrite=True)
    mdf.close()
    return path


def write_tdms(df: pd.DataFrame, path: Path, group: str = "daq") -> Path:
    from nptdms import ChannelObject, TdmsWriter
    with TdmsWriter(str(path)) as w:
        w.write_segment([ChannelObject(group, c, df[c].to_numpy()) for c in df.columns])
    return path


DAQ_SPEC = {"time": {"channel": "time_s", "unit": "s"},
            "trigger": {"channel": "trigger_V", "threshold": 2.5, "hysteresis": 0.5},
            "channels": {"wheel_speed": {"channel": "wheel_rpm", "unit": "rpm"},
                         "speed": {"channel": "speed_kmh", "unit": "km/h"}}}


def daq_spec(path, **over) -> dict:
    d = {"file": str(path), **{k: dict(v) for k, v in DAQ_SPEC.items()}}
    d.update(over)
    return d
