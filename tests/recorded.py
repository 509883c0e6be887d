"""A tiny recorded run made on the spot (PNG folder, DAQ CSV with TTL trigger, Correvit CSV).

Small enough for CLI and spec tests; the simulator's scenarios are used where accuracy matters.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml

FPS = 100.0
DAQ_RATE_HZ = 2000.0
# A 0 -> 5 V step between two samples crosses 2.5 V halfway: the edge the DAQ log defines.
EDGE_S = 0.01 - 0.5 / DAQ_RATE_HZ
N_FRAMES = 24


def make_run(folder: Path, n_frames: int = N_FRAMES, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    cam = folder / "run01" / "cam0"
    cam.mkdir(parents=True)
    base = cv2.GaussianBlur(rng.normal(128, 50, (64 + n_frames, 80)).astype(np.float32), (0, 0), 1.5)
    for i in range(n_frames):
        cv2.imwrite(str(cam / f"{i:06d}.png"), np.clip(base[i:i + 48], 0, 255).astype(np.uint8))
    rate = DAQ_RATE_HZ
    t = np.arange(int((n_frames / FPS + 0.05) * rate)) / rate
    trig = np.zeros_like(t)
    for k in range(n_frames):  # pulses on whole samples: the edge is then known exactly
        i0 = int(round((0.01 + k / FPS) * rate))
        trig[i0:i0 + 4] = 5.0
    pd.DataFrame({"time_s": t, "trigger_V": trig, "wheel_rpm": 300 + 0 * t}).to_csv(
        folder / "run01" / "daq.csv", index=False)
    tc = np.arange(0, n_frames / FPS, 1 / 250.0)
    pd.DataFrame({"t": tc, "v": 36.0 + 0 * tc, "angle": 2.0 + 0 * tc}).to_csv(
        folder / "run01" / "correvit.csv", index=False)
    return folder


def spec_dict(folder: Path) -> dict:
    return {
        "campaign": "tiny",
        "runs": [{
            "name": "run01",
            "frames": {"left": {"images": "run01/cam0"}},
            "fps": FPS,
            "daq": {"file": "run01/daq.csv", "time": {"channel": "time_s", "unit": "s"},
                    "trigger": {"channel": "trigger_V", "threshold": 2.5, "hysteresis": 0.5},
                    "channels": {"wheel_speed": {"channel": "wheel_rpm", "unit": "rpm"}}},
            "reference": {"correvit": {
                "file": "run01/correvit.csv", "time": {"channel": "t", "unit": "s"},
                "clock_offset_s": 0.01,
                "channels": {"speed": {"channel": "v", "unit": "km/h"},
                             "slip_angle": {"channel": "angle", "unit": "deg"}}}},
        }],
    }


def write_spec(folder: Path, spec: dict | None = None) -> Path:
    path = folder / "campaign.yaml"
    path.write_text(yaml.safe_dump(spec or spec_dict(folder), sort_keys=False))
    return path
