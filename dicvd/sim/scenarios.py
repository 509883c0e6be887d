"""Scenario writer: lays simulated runs out on disk the way real rigs record them.

``write_scenario(name, out_dir, seed, overrides)`` renders the frames with the renderers
(:mod:`dicvd.sim.ground`, :mod:`dicvd.sim.contact_patch`, :mod:`dicvd.sim.targets`), drives the
rig along a :mod:`dicvd.sim.motion` trajectory, samples the reference sensors
(:mod:`dicvd.sim.sensors`) on their own clocks, writes the DAQ log (:mod:`dicvd.sim.daqlog`)
and the truth, and finally a ``campaign.yaml`` that follows docs/campaign-spec.example.yaml.

Layout (paths relative to ``out_dir``)::

    campaign.yaml            the campaign spec (relative paths)
    rig.yaml                 cameras (size, pixel, lens, fps, exposure, K, dist), stereo, mount
    calib/left/sim000.png    chessboard views (scenario ``calibration`` or ``calib_views > 0``)
    calib/right/...          stereo rigs only
    run01/cam0/000000.png    frames of the left (or only) camera, 8-bit PNG (16-bit: bit_depth=16)
    run01/cam0/frames.csv    camera_meta=csv: each image's camera frame id and timestamp (us)
                             (camera_meta=names: in the file names, 000000_id000001_t0000020000.png)
    run01/cam1/...           right camera of a stereo rig
    run01/cam0.avi           instead of the folder when video=true (FFV1, lossless, 8-bit)
    run01/daq.csv            DAQ log: time_s, trigger_V (0/5 V TTL per frame), analog channels
    run01/daq.mf4, daq.tdms  the same samples as ASAM MDF4 (master ``time``) and NI TDMS
    run01/correvit.csv ...   one file per reference sensor, each on its own clock (column ``t``)
    run01/truth.parquet      per-frame truth on the DAQ time base
    run01/truth_height.npz   terrain scenarios: gridded true height map + height-field parameters

Videos: opencv-python-headless 4.x writes FFV1 (lossless, verified bit-exact on read-back) into
AVI; MJPG is lossy (max error 14 DN at quality 100 in a quick check) so it is not offered.

Scenarios and their defaults are small frozen dataclasses in :data:`SCENARIOS`; overrides are
validated against the dataclass fields (an unknown key raises :class:`~dicvd.errors.DicvdError`
naming it and listing the valid keys) and then against physics (negative speed, camera below
the ground, n_frames < 2, fps <= 0, ...).

Example
-------
>>> spec = write_scenario("sideslip_flat", Path("/tmp/sim"), seed=1,
...                       overrides={"n_frames": 8, "width_px": 160, "height_px": 120})  # doctest: +SKIP
>>> spec.name                                                                            # doctest: +SKIP
'campaign.yaml'
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pandas as pd
import yaml

from dicvd.errors import DicvdError
from dicvd.sim import daqlog, motion as mo, sensors as se
from dicvd.sim.camera import Camera, Pose, StereoRig
from dicvd.sim._threads import single_blas_thread

__all__ = [
    "RunParams",
    "SideslipParams",
    "SlipRatioParams",
    "TerrainParams",
    "CalibrationParams",
    "Scenario",
    "SCENARIOS",
    "scenario_params",
    "write_scenario",
    "write_demo_campaign",
    "VIDEO_FOURCC",
]

VIDEO_FOURCC = "FFV1"
Progress = Callable[[str, int, int], None]
_NAME_OK = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789._-")
TEXTURES = ("asphalt", "concrete", "speckle", "belgian", "auto")
SURFACES = ("flat", "belgian", "sinusoid", "iso8608_A", "iso8608_B", "iso8608_C", "iso8608_D")


def _bad(name: str, msg: str) -> DicvdError:
    return DicvdError(f"scenario parameter {name}: {msg}")


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------
#: simulation size limits: a few hours of rendering on one core at most
MAX_SIM_FRAMES = 100_000
MAX_SIM_PIXELS = 2e10


@dataclass(frozen=True)
class RunParams:
    """Parameters every scenario has: camera, imaging, DAQ and layout.

    Camera defaults follow the thesis rigs (Point Grey Flea3 at 640x480, 4 mm Kowa lens,
    300 mm above the ground, 200 fps here); ``dist`` is a mild barrel distortion of such a lens.
    ``exposure_ms`` must be shorter than the frame period; frames are exposed centred on the
    trigger edge. ``calib_views > 0`` also writes chessboard images (``target_*``) to calib/.
    ``missing_pulses`` are frame indices whose trigger pulse is left out of the DAQ record (the
    frame is still written); ``extra_pulses_s`` are DAQ times of spurious pulses (no frame).
    ``daq_format`` picks the file campaign.yaml points at (csv, mf4 and tdms are all written).
    ``bursts > 1`` records the run in that many bursts of consecutive frames, ``burst_gap_s`` apart
    (the DAQ logs one edge per recorded frame, none in the gaps). ``camera_meta`` writes the
    camera's frame ids and timestamps with the images (``csv``: cam0/frames.csv; ``names``: in the
    file names) and puts them in the spec's ``frames.<cam>.timestamps``; the camera clock reads
    ``camera_clock_offset_s + t_daq (1 + camera_clock_drift_ppm 1e-6)``
    (:func:`dicvd.sim.daqlog.camera_clock`).
    """

    n_frames: int = 200
    fps: float = 200.0
    width_px: int = 640
    height_px: int = 480
    pixel_size_um: float = 7.5
    focal_length_mm: float = 4.0
    f_number: float = 2.8
    exposure_ms: float = 0.05
    dist: tuple = (-0.12, 0.03, 0.0, 0.0, 0.0)
    height_mm: float = 300.0
    mount_rpy_deg: tuple = (180.0, 0.0, -90.0)
    supersample: int = 1
    motion_blur: bool = True
    ideal_imaging: bool = False
    bit_depth: int = 8
    video: bool = False
    texture: str = "auto"
    daq_rate_hz: float = 10000.0
    trigger_duty: float = 0.1
    missing_pulses: tuple = ()
    extra_pulses_s: tuple = ()
    daq_format: str = "csv"
    bursts: int = 1
    burst_gap_s: float = 0.5
    camera_meta: str = "none"
    camera_clock_offset_s: float = 0.0
    camera_clock_drift_ppm: float = 0.0
    calib_views: int = 0
    target_cols: int = 9
    target_rows: int = 6
    target_square_mm: float = 25.0
    run_name: str = "run01"
    campaign: str = ""

    def __post_init__(self) -> None:
        def pos(name, allow_zero=False):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
                raise _bad(name, f"must be {'>= 0' if allow_zero else '> 0'}, got {v!r}")

        if self.n_frames < 2:
            raise _bad("n_frames", f"must be >= 2 (motion needs two frames), got {self.n_frames!r}")
        # absurd sizes are refused before any rendering (a typo must not render for days)
        for name, hi in (("n_frames", MAX_SIM_FRAMES), ("width_px", 8192), ("height_px", 8192),
                         ("supersample", 8), ("calib_views", 500), ("target_cols", 100),
                         ("target_rows", 100), ("fps", 100_000.0), ("daq_rate_hz", 10e6)):
            if getattr(self, name) > hi:
                raise _bad(name, f"must be <= {hi:g}, got {getattr(self, name)!r}")
        for name in ("fps", "pixel_size_um", "focal_length_mm", "f_number", "exposure_ms", "daq_rate_hz",
                     "target_square_mm"):
            pos(name)
        if self.height_mm <= 0 or not np.isfinite(self.height_mm):
            raise _bad("height_mm", f"must be > 0: the camera would be at or below the ground, got {self.height_mm!r}")
        if self.width_px < 16 or self.height_px < 16:
            raise _bad("width_px/height_px", f"must be >= 16 px, got {self.width_px}x{self.height_px}")
        pixels = float(self.n_frames) * self.width_px * self.height_px * self.supersample ** 2
        if pixels > MAX_SIM_PIXELS:
            raise _bad("n_frames/width_px/height_px/supersample",
                       f"{pixels:.3g} pixels to render (n_frames x width x height x supersample^2) is "
                       f"beyond {MAX_SIM_PIXELS:g} (hours of rendering); simulate a shorter or smaller run")
        if self.exposure_ms >= 1000.0 / self.fps:
            raise _bad("exposure_ms", f"{self.exposure_ms} ms does not fit in a frame period at {self.fps} fps")
        if self.supersample < 1:
            raise _bad("supersample", f"must be >= 1, got {self.supersample!r}")
        if self.bit_depth not in (8, 16):
            raise _bad("bit_depth", f"must be 8 or 16, got {self.bit_depth!r}")
        if self.video and self.bit_depth != 8:
            raise _bad("video", "videos are 8-bit only; use bit_depth=8 or image folders (video=false)")
        if len(self.dist) != 5:
            raise _bad("dist", f"must be 5 coefficients (k1, k2, p1, p2, k3), got {self.dist!r}")
        if len(self.mount_rpy_deg) != 3:
            raise _bad("mount_rpy_deg", f"must be 3 angles, got {self.mount_rpy_deg!r}")
        if self.texture not in TEXTURES:
            raise _bad("texture", f"must be one of {list(TEXTURES)}, got {self.texture!r}")
        if self.daq_rate_hz < 1000.0:
            raise _bad("daq_rate_hz", f"must be >= 1000 Hz to resolve the trigger, got {self.daq_rate_hz!r}")
        if self.daq_rate_hz < 2 * self.fps:
            raise _bad("daq_rate_hz", f"must be at least twice fps ({self.fps}), got {self.daq_rate_hz!r}")
        if not 0.0 < self.trigger_duty < 1.0:
            raise _bad("trigger_duty", f"must be in (0, 1), got {self.trigger_duty!r}")
        if self.daq_format not in ("csv", "mf4", "tdms"):
            raise _bad("daq_format", f"must be csv, mf4 or tdms, got {self.daq_format!r}")
        bad = [i for i in self.missing_pulses if not 0 <= int(i) < self.n_frames]
        if bad:
            raise _bad("missing_pulses", f"{bad} are not frame indices 0..{self.n_frames - 1}")
        if int(self.bursts) != self.bursts or not 1 <= self.bursts <= self.n_frames // 2:
            raise _bad("bursts", f"must be an integer from 1 to n_frames / 2 ({self.n_frames // 2}), "
                                 f"got {self.bursts!r}")
        if self.bursts > 1 and not (np.isfinite(self.burst_gap_s) and self.burst_gap_s > 0):
            raise _bad("burst_gap_s", f"must be > 0, got {self.burst_gap_s!r}")
        if self.camera_meta not in ("none", "csv", "names"):
            raise _bad("camera_meta", f"must be none, csv or names, got {self.camera_meta!r}")
        if self.camera_meta != "none" and self.video:
            raise _bad("camera_meta", "frame ids and timestamps are written beside image folders; use video=false")
        if not np.isfinite(self.camera_clock_offset_s) or abs(self.camera_clock_drift_ppm) >= 1e5:
            raise _bad("camera_clock_offset_s/camera_clock_drift_ppm", "must be finite, the drift below 1e5 ppm")
        if self.calib_views < 0 or (0 < self.calib_views < 4):
            raise _bad("calib_views", f"must be 0 (none) or >= 4 views, got {self.calib_views!r}")
        if self.target_cols < 2 or self.target_rows < 2:
            raise _bad("target_cols/target_rows", "a chessboard needs >= 2 inner corners each way")
        for name in ("run_name", "campaign"):
            v = getattr(self, name)
            if (v or name == "run_name") and (not v or not set(v) <= _NAME_OK or ".." in v):
                raise _bad(name, f"{v!r}: letters, digits, '.', '-', '_' only")

    @property
    def duration_s(self) -> float:
        return (self.n_frames - 1) / self.fps + (self.bursts - 1) * self.burst_gap_s


@dataclass(frozen=True)
class SideslipParams(RunParams):
    """Side-slip runs (thesis chapter 5).

    ``manoeuvre``: ``setpoints`` (straight path, slip angles ``slip_setpoints_deg`` held for equal
    parts of the run, joined by ``transition_s`` smooth moves, shortened for very short runs --
    the thesis' gimbal test),
    ``circle`` (radius ``radius_m``, slip ``slip_setpoints_deg[0]``), ``sine_steer`` or ``slide``
    (to ``slide_deg``, e.g. 60 or -120). Speed ramps linearly from ``speed_start_km_h`` to
    ``speed_end_km_h``. ``surface`` other than flat adds the body's ride response.
    """

    speed_start_km_h: float = 5.0
    speed_end_km_h: float = 30.0
    manoeuvre: str = "setpoints"
    slip_setpoints_deg: tuple = (0.0, 2.0, 5.0, 10.0)
    transition_s: float = 0.05
    radius_m: float = 30.0
    sine_yaw_rate_deg_s: float = 10.0
    sine_hz: float = 1.0
    sine_slip_deg: float = 3.0
    slide_deg: float = 60.0
    surface: str = "flat"
    stereo: bool = False
    baseline_mm: float = 120.0
    toe_in_deg: float = 0.0
    correvit_clock_offset_s: float = -2.5
    correvit_lag_s: float = 0.004
    ins_clock_offset_s: float = -120.25

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("speed_start_km_h", "speed_end_km_h"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise _bad(name, f"must be a speed >= 0 km/h, got {v!r}")
        if max(self.speed_start_km_h, self.speed_end_km_h) <= 0:
            raise _bad("speed_start_km_h/speed_end_km_h", "the vehicle must move")
        if self.manoeuvre not in ("setpoints", "circle", "sine_steer", "slide"):
            raise _bad("manoeuvre", f"must be setpoints, circle, sine_steer or slide, got {self.manoeuvre!r}")
        if not self.slip_setpoints_deg:
            raise _bad("slip_setpoints_deg", "needs at least one set point")
        if self.transition_s <= 0:
            raise _bad("transition_s", f"must be > 0, got {self.transition_s!r}")
        if self.radius_m <= 0:
            raise _bad("radius_m", f"must be > 0, got {self.radius_m!r}")
        if not -180.0 < self.slide_deg <= 180.0:
            raise _bad("slide_deg", f"must be in (-180, 180], got {self.slide_deg!r}")
        if self.surface not in SURFACES:
            raise _bad("surface", f"must be one of {list(SURFACES)}, got {self.surface!r}")
        if self.baseline_mm <= 0:
            raise _bad("baseline_mm", f"must be > 0, got {self.baseline_mm!r}")
        if self.correvit_lag_s < 0:
            raise _bad("correvit_lag_s", f"must be >= 0, got {self.correvit_lag_s!r}")


@dataclass(frozen=True)
class SlipRatioParams(RunParams):
    """Tyre slip-ratio run (thesis chapter 6): a tyre test rig pulled at ``speed_km_h`` while the
    brake builds up gradually to ``slip_max`` (negative: braking), with the brake-misalignment
    oscillation ``brake_osc`` at ``brake_osc_hz``; a 100 Hz camera looks at the contact patch."""

    n_frames: int = 150
    fps: float = 100.0
    exposure_ms: float = 0.1
    pixel_size_um: float = 5.6
    speed_km_h: float = 20.0
    slip_max: float = -0.15
    brake_start_s: float = 0.2
    brake_ramp_s: float = 1.0
    brake_osc: float = 0.01
    brake_osc_hz: float = 8.0
    rolling_radius_mm: float = 320.0
    load_radius_mm: float = 2.0
    bounce_mm: float = 0.8
    bounce_hz: float = 2.5
    gps_dropout_start_s: float = 0.8
    gps_dropout_s: float = 0.3
    wheel_clock_offset_s: float = 0.0
    gps_clock_offset_s: float = -35.0
    wft_clock_offset_s: float = 0.0
    camera_side: str = "front"          # front: ahead of the tyre looking back; behind: behind it looking forward
    tread: str = "textured"             # textured, or plain: a tread with no texture (nothing to track)
    hidden_frames: tuple = ()           # frames whose contact line is hidden (spray, a flap: a dark band over it)
    shadow_frames: tuple = ()           # frames with a shadow over part of the view (a passing shadow)
    camera_azimuth_deg: float = 20.0    # line of sight from the direction of travel towards the outboard side

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.tread not in ("textured", "plain"):
            raise _bad("tread", f"must be 'textured' or 'plain', got {self.tread!r}")
        for name in ("hidden_frames", "shadow_frames"):
            v = getattr(self, name)
            if not isinstance(v, (tuple, list)) or not all(
                    isinstance(i, (int, float)) and float(i).is_integer() and 0 <= i < self.n_frames for i in v):
                raise _bad(name, f"must be a list of frame indices in [0, n_frames), got {v!r}")
            object.__setattr__(self, name, tuple(int(i) for i in v))
        if self.camera_side not in ("front", "behind"):
            raise _bad("camera_side", f"must be 'front' or 'behind', got {self.camera_side!r}")
        if not 0.0 <= self.camera_azimuth_deg <= 80.0:
            raise _bad("camera_azimuth_deg", f"must be in [0, 80] deg, got {self.camera_azimuth_deg!r}")
        if not np.isfinite(self.speed_km_h) or self.speed_km_h <= 0:
            raise _bad("speed_km_h", f"must be > 0 km/h (the slip ratio divides by the road speed), got {self.speed_km_h!r}")
        if not -1.0 < self.slip_max <= 1.0:
            raise _bad("slip_max", f"must be in (-1, 1], got {self.slip_max!r}")
        if self.brake_ramp_s <= 0:
            raise _bad("brake_ramp_s", f"must be > 0, got {self.brake_ramp_s!r}")
        if self.rolling_radius_mm <= 0:
            raise _bad("rolling_radius_mm", f"must be > 0, got {self.rolling_radius_mm!r}")
        if self.gps_dropout_s <= 0:
            raise _bad("gps_dropout_s", f"must be > 0, got {self.gps_dropout_s!r}")


@dataclass(frozen=True)
class TerrainParams(RunParams):
    """Terrain profiling (thesis chapter 7): a stereo rig (6 mm lenses) carried at
    ``speed_km_h`` over ``variant`` terrain: flat, sinusoid (``amplitude_mm``, ``wavelength_mm``),
    belgian (paving on a low-frequency profile) or iso8608_B / iso8608_C random roads.

    ``surface: crg FILE`` replaces the variant by a measured road from an OpenCRG file (e.g. the
    ASAM Belgian block), laid straight along x from 0.5 m after the road's start
    (:func:`dicvd.sim.heightfield.crg_surface`); the run must stay on it."""

    n_frames: int = 40
    fps: float = 20.0
    exposure_ms: float = 0.5
    focal_length_mm: float = 6.0
    height_mm: float = 600.0
    speed_km_h: float = 3.6
    variant: str = "sinusoid"
    amplitude_mm: float = 60.0
    wavelength_mm: float = 1800.0
    baseline_mm: float = 120.0
    toe_in_deg: float = 0.0
    body_response: bool = True
    truth_step_mm: float = 2.0
    ins_clock_offset_s: float = -120.25
    surface: str = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not np.isfinite(self.speed_km_h) or self.speed_km_h <= 0:
            raise _bad("speed_km_h", f"must be > 0 km/h, got {self.speed_km_h!r}")
        if self.surface:
            kind, _, path = self.surface.strip().partition(" ")
            if kind != "crg" or not path.strip():
                raise _bad("surface", f"must be 'crg FILE' (an OpenCRG road), got {self.surface!r}")
            if not Path(path.strip()).expanduser().is_file():
                raise _bad("surface", f"CRG file {path.strip()!r} not found")
        if self.variant not in ("flat", "sinusoid", "belgian", "iso8608_B", "iso8608_C"):
            raise _bad("variant", f"must be flat, sinusoid, belgian, iso8608_B or iso8608_C, got {self.variant!r}")
        if self.amplitude_mm < 0 or self.wavelength_mm <= 0:
            raise _bad("amplitude_mm/wavelength_mm", "amplitude must be >= 0 and wavelength > 0")
        if self.baseline_mm <= 0:
            raise _bad("baseline_mm", f"must be > 0, got {self.baseline_mm!r}")
        if self.truth_step_mm <= 0:
            raise _bad("truth_step_mm", f"must be > 0, got {self.truth_step_mm!r}")


@dataclass(frozen=True)
class CalibrationParams(SideslipParams):
    """Chessboard views for the rig calibration (``stereo`` for both cameras), plus a short
    straight run so the campaign is complete and processable."""

    n_frames: int = 20
    calib_views: int = 12
    slip_setpoints_deg: tuple = (0.0,)
    speed_start_km_h: float = 10.0
    speed_end_km_h: float = 10.0


@dataclass(frozen=True)
class Scenario:
    """A registered scenario: its defaults and writer."""

    name: str
    defaults: RunParams
    writer: Callable
    description: str


# ---------------------------------------------------------------------------------------------
# Overrides
# ---------------------------------------------------------------------------------------------
def _coerce(key: str, value, default):
    """Value of an override in the type of the field's default (YAML scalars from the CLI)."""
    if isinstance(value, str) and not isinstance(default, str):
        try:
            value = yaml.safe_load(value)
        except yaml.YAMLError:
            raise _bad(key, f"cannot parse {value!r}") from None
        if isinstance(value, str) and isinstance(default, (int, float)) and not isinstance(default, bool):
            try:   # YAML 1.1 reads 1e12 (no dot, no sign) as text
                value = float(value)
            except ValueError:
                pass
    if isinstance(value, float) and not isinstance(default, bool) and not np.isfinite(value):
        raise _bad(key, f"must be a finite number, got {value!r}")
    if isinstance(value, (list, tuple)) and any(isinstance(v, float) and not np.isfinite(v) for v in value):
        raise _bad(key, f"must be finite numbers, got {list(value)!r}")
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        raise _bad(key, f"expected true or false, got {value!r}")
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or int(value) != value:
            raise _bad(key, f"expected an integer, got {value!r}")
        return int(value)
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _bad(key, f"expected a number, got {value!r}")
        return float(value)
    if isinstance(default, tuple):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            value = [value]
        if not isinstance(value, (list, tuple)):
            raise _bad(key, f"expected a list, got {value!r}")
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            raise _bad(key, f"expected a list of numbers, got {value!r}")
        ints = key in ("missing_pulses",)
        return tuple(int(v) for v in value) if ints else tuple(float(v) for v in value)
    if isinstance(default, str):
        if not isinstance(value, str):
            value = str(value)
        return value
    return value


def scenario_params(name: str, overrides: dict | None = None) -> RunParams:
    """The defaults of scenario ``name`` with ``overrides`` applied and validated.

    Examples
    --------
    >>> scenario_params("sideslip_flat", {"n_frames": 10}).n_frames
    10
    >>> scenario_params("sideslip_flat", {"nframes": 10})
    Traceback (most recent call last):
    ...
    dicvd.errors.DicvdError: scenario sideslip_flat: unknown parameter 'nframes' (did you mean 'n_frames'?); valid keys: ...
    """
    if name not in SCENARIOS:
        raise DicvdError(f"no scenario {name!r}; scenarios are {sorted(SCENARIOS)}")
    base = SCENARIOS[name].defaults
    fields = {f.name: getattr(base, f.name) for f in dataclasses.fields(base)}
    changes = {}
    for key, value in (overrides or {}).items():
        if key not in fields:
            import difflib

            hint = difflib.get_close_matches(str(key), list(fields), n=1)
            raise DicvdError(f"scenario {name}: unknown parameter {key!r}"
                             f"{f' (did you mean {hint[0]!r}?)' if hint else ''}; valid keys: {sorted(fields)}")
        changes[key] = _coerce(key, value, fields[key])
    return dataclasses.replace(base, **changes)


# ---------------------------------------------------------------------------------------------
# Shared pieces
# ---------------------------------------------------------------------------------------------
def _camera(p: RunParams) -> Camera:
    k1, k2, p1, p2, k3 = (float(v) for v in p.dist)
    return Camera.from_lens(p.focal_length_mm, p.pixel_size_um, p.width_px, p.height_px,
                            k1=k1, k2=k2, p1=p1, p2=p2, k3=k3)


def _camera_yaml(p: RunParams, cam: Camera) -> dict:
    return {"width_px": int(cam.width_px), "height_px": int(cam.height_px), "pixel_size_um": float(p.pixel_size_um),
            "fps": float(p.fps), "exposure_ms": float(p.exposure_ms), "focal_length_mm": float(p.focal_length_mm),
            "f_number": float(p.f_number), "K": [[float(v) for v in row] for row in cam.K],
            "dist": [float(v) for v in cam.dist]}


def _surface(kind: str, seed: int, amplitude_mm: float = 60.0, wavelength_mm: float = 1800.0):
    """(height field, parameters for the truth) of a surface name."""
    from dicvd.sim import heightfield as hf

    if kind == "flat":
        return hf.flat(), {"type": "flat", "z_mm": 0.0}
    if kind == "sinusoid":
        return hf.sinusoid(amplitude_mm, wavelength_mm), {"type": "sinusoid", "amplitude_mm": amplitude_mm,
                                                           "wavelength_mm": wavelength_mm, "direction_deg": 0.0}
    if kind == "belgian":
        return hf.belgian_paving(seed), {"type": "belgian_paving", "seed": seed, "base_class": "B"}
    if kind.startswith("iso8608_"):
        c = kind.split("_", 1)[1]
        return hf.iso8608_road(c, seed), {"type": "iso8608", "class": c, "seed": seed}
    raise DicvdError(f"unknown surface {kind!r}")


def _texture(name: str, surface_kind: str, seed: int):
    from dicvd.sim import textures as tx

    if name == "auto":
        name = {"belgian": "belgian", "sinusoid": "speckle"}.get(surface_kind, "asphalt")
    return {"asphalt": tx.asphalt, "concrete": tx.concrete, "speckle": tx.speckle,
            "belgian": tx.belgian_paving}[name](seed)


def _imaging(p: RunParams):
    from dicvd.sim import ground

    if p.ideal_imaging:
        return dataclasses.replace(ground.IDEAL, supersample=p.supersample, bit_depth=p.bit_depth)
    return ground.Imaging(supersample=p.supersample, bit_depth=p.bit_depth)


def _n_blur(p: RunParams, speed_m_s: float, cam: Camera, height_mm: float) -> int:
    """Sub-poses over the exposure: about one per 0.75 px of motion, 1 to 5."""
    if not p.motion_blur:
        return 1
    blur_px = speed_m_s * 1000.0 * p.exposure_ms / 1000.0 * cam.fx_px / height_mm
    return int(np.clip(np.ceil(blur_px / 0.75), 1, 5))


class _Writer:
    """Images of one camera: a PNG folder or an FFV1 AVI."""

    def __init__(self, run_dir: Path, cam_name: str, p: RunParams, size_wh: tuple[int, int],
                 clock: tuple[np.ndarray, np.ndarray] | None = None):
        self.video = p.video
        self.meta = p.camera_meta if clock is not None else "none"
        self.clock = clock  # (frame ids, timestamps in ns) of every frame
        self.files: list[str] = []
        if p.video:
            self.rel = f"{cam_name}.avi"
            self.w = cv2.VideoWriter(str(run_dir / self.rel), cv2.VideoWriter_fourcc(*VIDEO_FOURCC), float(p.fps),
                                     size_wh, isColor=False)
            if not self.w.isOpened():
                raise DicvdError(f"video=true: this OpenCV cannot write {VIDEO_FOURCC} AVI; use video=false")
        else:
            self.rel = cam_name
            self.dir = run_dir / cam_name
            self.dir.mkdir(parents=True, exist_ok=True)
        self.k = 0

    def _name(self) -> str:
        if self.meta == "names":
            fid, t_ns = self.clock[0][self.k], self.clock[1][self.k]
            return f"{self.k:06d}_id{fid:06d}_t{t_ns // 1000:010d}.png"
        return f"{self.k:06d}.png"

    def write(self, img: np.ndarray) -> None:
        if self.video:
            self.w.write(img)
        else:
            name = self._name()
            if not cv2.imwrite(str(self.dir / name), img):
                raise DicvdError(f"could not write {self.dir / name}")
            self.files.append(name)
        self.k += 1

    def close(self) -> None:
        if self.video:
            self.w.release()
        elif self.meta == "csv":
            _write_csv(pd.DataFrame({"file": self.files, "frame_id": self.clock[0][:self.k],
                                     "timestamp_us": self.clock[1][:self.k] // 1000}), self.dir / "frames.csv")

    def spec(self, run: str) -> dict:
        if self.video:
            return {"video": f"{run}/{self.rel}"}
        out = {"images": f"{run}/{self.rel}"}
        if self.meta == "csv":
            out["timestamps"] = {"file": f"{run}/{self.rel}/frames.csv", "frame_id": "frame_id",
                                 "time": {"channel": "timestamp_us", "unit": "us"}}
        elif self.meta == "names":
            out["timestamps"] = {"names": r"_id(?P<frame_id>\d+)_t(?P<time>\d+)", "unit": "us"}
        return out


def _write_csv(df: pd.DataFrame, path: Path) -> None:
    df.to_csv(path, index=False, lineterminator="\n")


def _write_npz(path: Path, arrays: dict) -> None:
    """np.savez_compressed with fixed zip timestamps, so files are reproducible bit for bit."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            zf.writestr(info, buf.getvalue())


def _reference_entry(rec: se.SensorRecord, run: str, channels: dict[str, str]) -> dict:
    """campaign.yaml reference entry: ``channels`` maps dicvd names to the record's columns."""
    return {"file": f"{run}/{rec.name}.csv", "time": {"channel": rec.time_column, "unit": "s"},
            "clock_offset_s": float(rec.clock_offset_s),
            "channels": {k: {"channel": c, "unit": rec.units[c]} for k, c in channels.items()}}


def _daq_entry(p: RunParams, run: str, log: daqlog.DaqLog, channels: dict[str, str]) -> dict:
    time_ch = "time" if p.daq_format == "mf4" else "time_s"
    d = {"file": f"{run}/daq.{p.daq_format}", "time": {"channel": time_ch, "unit": "s"},
         "trigger": {"channel": log.trigger_channel, "threshold": 2.5, "hysteresis": 0.5}}
    if channels:
        d["channels"] = {k: {"channel": c, "unit": log.units[c]} for k, c in channels.items()}
    return d


def _write_daq(log: daqlog.DaqLog, run_dir: Path) -> None:
    daqlog.write_daq_csv(log, run_dir / "daq.csv")
    daqlog.write_daq_mf4(log, run_dir / "daq.mf4")
    daqlog.write_daq_tdms(log, run_dir / "daq.tdms")


def _write_calibration(p: RunParams, root: Path, cam: Camera, rig: StereoRig | None, seed: int,
                       progress: Progress | None) -> dict:
    """Chessboard views into calib/left (and calib/right); returns the spec's rig.calibration."""
    from dicvd.calib.targets import TargetSpec
    from dicvd.sim import targets

    target = TargetSpec("chessboard", p.target_cols, p.target_rows, p.target_square_mm)
    seed_cal = int(seed) * 7919 + 17
    if rig is None:
        views = {"left": targets.simulate_mono_views(target, cam, p.calib_views, seed_cal)}
    else:
        sv = targets.simulate_stereo_views(target, rig, p.calib_views, seed_cal)
        views = {"left": sv.left, "right": sv.right}
    for side, v in views.items():
        d = root / "calib" / side
        d.mkdir(parents=True, exist_ok=True)
        for k, (img, name) in enumerate(zip(v.images, v.names)):
            cv2.imwrite(str(d / f"{name}.png"), img)
        if progress:
            progress(f"calib/{side}", len(v.images), len(v.images))
    return {"images": {side: f"calib/{side}" for side in views},
            "target": {"type": "chessboard", "cols": int(p.target_cols), "rows": int(p.target_rows),
                       "square_mm": float(p.target_square_mm)}}


def _rig_yaml(p: RunParams, cam: Camera, mount: mo.Mount, stereo: tuple[float, float] | None) -> dict:
    d = {"cameras": {"left": _camera_yaml(p, cam)}}
    if stereo is not None:
        d["cameras"]["right"] = _camera_yaml(p, cam)
        d["stereo"] = {"baseline_mm": float(stereo[0]), "toe_in_deg": float(stereo[1])}
    d["mount"] = mount.to_dict()
    return d


def _campaign_yaml(name: str, p: RunParams, mount: mo.Mount, run: dict, calibration: dict | None,
                   baseline_mm: float | None, description: str) -> dict:
    rig = {"file": "rig.yaml"}
    if calibration:
        rig["calibration"] = calibration
    rig["mount"] = mount.to_dict()
    if baseline_mm is not None:
        rig["stereo_baseline_mm"] = float(baseline_mm)
    return {"campaign": p.campaign or f"sim-{name.replace('_', '-')}", "description": description,
            "rig": rig, "runs": [run]}


def _truth_pose_columns(tr: mo.Trajectory) -> dict:
    return {"x_mm": tr.x_mm, "y_mm": tr.y_mm, "z_mm": tr.z_mm,
            "vx_m_s": tr.vx_m_s, "vy_m_s": tr.vy_m_s, "vz_m_s": tr.vz_m_s, "speed_m_s": tr.speed_m_s,
            "slip_angle_deg": tr.slip_angle_deg, "roll_deg": tr.roll_deg, "pitch_deg": tr.pitch_deg,
            "yaw_deg": tr.yaw_deg, "roll_rate_deg_s": tr.roll_rate_deg_s, "pitch_rate_deg_s": tr.pitch_rate_deg_s,
            "yaw_rate_deg_s": tr.yaw_rate_deg_s}


def _frame_times(p: RunParams) -> np.ndarray:
    # The DAQ starts at t = 0 and the first trigger comes 20 ms later (pre-trigger record).
    return daqlog.frame_times_s(p.n_frames, p.fps, p.daq_rate_hz, t0_s=0.02, bursts=p.bursts,
                                burst_gap_s=p.burst_gap_s)


def _camera_clock(p: RunParams, ft: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    if p.camera_meta == "none":
        return None
    return daqlog.camera_clock(ft, p.fps, offset_s=p.camera_clock_offset_s, drift_ppm=p.camera_clock_drift_ppm)


def _daq_log(p: RunParams, ft: np.ndarray, seed: int, analog=None) -> daqlog.DaqLog:
    return daqlog.make_daq_log(ft, p.daq_rate_hz, p.fps, duty=p.trigger_duty, pre_s=0.02, post_s=0.02,
                               noise_v=0.01, missing_pulses=p.missing_pulses, extra_pulses_s=p.extra_pulses_s,
                               analog=analog, seed=seed)


def _render_ground_frames(p: RunParams, run_dir: Path, motion: mo.Motion, ft: np.ndarray, cam: Camera,
                          rig: StereoRig | None, mount: mo.Mount, surface, texture, seed: int,
                          progress: Progress | None) -> dict:
    """Render and write every frame; returns the campaign spec's ``frames`` mapping."""
    from dicvd.sim import ground

    imaging = _imaging(p)
    v_max = float(np.max(motion.sample(ft).speed_m_s))
    n_sub = _n_blur(p, v_max, cam, p.height_mm)
    exp_s = p.exposure_ms / 1000.0
    # Box shutter centred on the trigger time: sub-instants at the slice midpoints.
    offs = exp_s * ((np.arange(n_sub) + 0.5) / n_sub - 0.5) if n_sub > 1 else np.zeros(1)
    t_all = (ft[:, None] + offs[None, :]).ravel()
    poses = mo.camera_poses(motion.sample(t_all), mount)
    clock = _camera_clock(p, ft)
    writers = [_Writer(run_dir, "cam0", p, (cam.width_px, cam.height_px), clock)]
    if rig is not None:
        writers.append(_Writer(run_dir, "cam1", p, (cam.width_px, cam.height_px), clock))
    try:
        for k in range(ft.size):
            sub = poses[k * n_sub:(k + 1) * n_sub]
            s = int(seed) * 1_000_003 + k
            if rig is None:
                frames = [ground.render_ground(cam, sub, surface, texture, imaging=imaging, seed=s)]
            else:
                frames = list(ground.render_stereo(rig, sub, surface, texture, imaging=imaging, seed=s))
            for w, f in zip(writers, frames):
                w.write(f.image)
            if progress:
                progress("frames", k + 1, ft.size)
    finally:
        for w in writers:
            w.close()
    out = {"left": writers[0].spec(p.run_name)}
    if rig is not None:
        out["right"] = writers[1].spec(p.run_name)
    return out


def _check_clearance(tr: mo.Trajectory, mount: mo.Mount, height_fn, min_mm: float = 20.0) -> np.ndarray:
    h = mo.camera_height_above_ground(tr, mount, height_fn)
    if float(np.min(h)) < min_mm:
        raise _bad("height_mm", f"the camera comes within {float(np.min(h)):.1f} mm of the ground "
                                f"(at frame {int(np.argmin(h))}); raise height_mm above {mount.height_mm}")
    return h


# ---------------------------------------------------------------------------------------------
# Side-slip
# ---------------------------------------------------------------------------------------------
def _sideslip_motion(p: SideslipParams, t_first: float, t_last: float) -> tuple[mo.Motion, np.ndarray | None]:
    """The run's motion and, for set points, the set-point holds [(level, t0, t1)]."""
    if p.speed_start_km_h == p.speed_end_km_h:
        speed: mo.Profile = mo.constant_speed(p.speed_start_km_h)
    else:
        speed = mo.speed_ramp(p.speed_start_km_h, p.speed_end_km_h, t_first, t_last)
    windows = None
    if p.manoeuvre == "setpoints":
        n = len(p.slip_setpoints_deg)
        # Short runs (tests) shrink the transitions so every set point still gets a hold.
        trans = min(p.transition_s, 0.25 * (t_last - t_first) / n)
        hold = (t_last - t_first - (n - 1) * trans) / n
        slip = mo.setpoints(p.slip_setpoints_deg, hold, trans, t0_s=t_first)
        windows = mo.setpoint_windows(p.slip_setpoints_deg, hold, trans, t0_s=t_first)
        m = mo.straight_run(speed, slip)
    elif p.manoeuvre == "circle":
        m = mo.steady_circle(speed, p.radius_m, p.slip_setpoints_deg[0])
    elif p.manoeuvre == "sine_steer":
        m = mo.sine_steer(speed, p.sine_yaw_rate_deg_s, p.sine_hz, p.sine_slip_deg, start_s=t_first,
                          fade_s=min(0.5, 0.25 * (t_last - t_first)))
    else:
        ramp = 0.5 * (t_last - t_first)
        m = mo.slide(speed, p.slide_deg, t_first + 0.25 * (t_last - t_first), ramp)
    return m, windows


def _write_sideslip(name: str, p: SideslipParams, root: Path, seed: int, progress: Progress | None) -> dict:
    run = p.run_name
    run_dir = root / run
    run_dir.mkdir(parents=True)
    ft = _frame_times(p)
    t0_daq, t1_daq = daqlog.record_window_s(ft, p.daq_rate_hz, p.fps, duty=p.trigger_duty, pre_s=0.02, post_s=0.02)
    motion, windows = _sideslip_motion(p, float(ft[0]), float(ft[-1]))
    surface, surface_params = _surface(p.surface, seed)
    if p.surface != "flat":
        motion = mo.body_response(motion, surface.height_mm, t1_daq + 0.1, t_start_s=0.0)
    mount = mo.Mount(p.height_mm, tuple(p.mount_rpy_deg))
    cam = _camera(p)
    rig = StereoRig.canonical(cam, p.baseline_mm, p.toe_in_deg) if p.stereo else None
    tr = motion.sample(ft)
    ride = _check_clearance(tr, mount, surface.height_mm)
    texture = _texture(p.texture, p.surface, seed)

    calibration = _write_calibration(p, root, cam, rig, seed, progress) if p.calib_views else None
    frames = _render_ground_frames(p, run_dir, motion, ft, cam, rig, mount, surface, texture, seed, progress)

    # Reference sensors, each on its own clock; the Correvit looks at the ground beside the camera.
    cv = se.correvit(motion, t0_daq, t1_daq,
                     se.CorrevitParams(clock_offset_s=p.correvit_clock_offset_s, lag_s=p.correvit_lag_s,
                                       position_mm=(0.0, 0.0, p.height_mm)),
                     seed=seed, height_fn=surface.height_mm)
    ins = se.ins(motion, t0_daq, t1_daq, se.InsParams(clock_offset_s=p.ins_clock_offset_s), seed=seed)
    for rec in (cv, ins):
        _write_csv(rec.data, run_dir / f"{rec.name}.csv")

    # The DAQ also logs the Correvit's analog speed output (as real rigs do, for a sync check).
    v_true = lambda t: motion.sample(t).speed_m_s * mo.KMH_PER_M_S  # noqa: E731
    log = _daq_log(p, ft, seed, analog={"correvit_speed": (v_true, "km/h")})
    _write_daq(log, run_dir)

    setpoint = np.full(ft.size, np.nan)
    if windows is not None:
        for lv, a, b in windows:
            setpoint[(ft >= a - 1e-12) & (ft <= b + 1e-12)] = lv
    truth = pd.DataFrame({"frame": np.arange(ft.size), "t_s": ft, **_truth_pose_columns(tr),
                          "ride_height_mm": ride, "setpoint_deg": setpoint,
                          "trigger_recorded": ~np.isin(np.arange(ft.size), list(p.missing_pulses))})
    truth.to_parquet(run_dir / "truth.parquet", index=False)
    if p.surface != "flat":
        _write_height_truth(run_dir, surface, surface_params, tr, mount, cam, step_mm=2.0)

    methods = ["planar", "pose", "stereo"] if p.stereo else ["planar", "pose"]
    run_spec = {"name": run, "frames": frames, "fps": float(p.fps),
                "daq": _daq_entry(p, run, log, {"speed": "correvit_speed"}),
                "reference": {
                    "correvit": _reference_entry(cv, run, {"speed": "v", "slip_angle": "angle"}),
                    "ins": _reference_entry(ins, run, {k: k for k in ("roll", "pitch", "yaw", "roll_rate",
                                                                      "pitch_rate", "yaw_rate", "x", "y", "z")})},
                "measurements": {"sideslip": {"methods": methods}},
                "truth": f"{run}/truth.parquet"}
    return {"run": run_spec, "cam": cam, "mount": mount, "calibration": calibration,
            "stereo": (p.baseline_mm, p.toe_in_deg) if p.stereo else None}


def _write_height_truth(run_dir: Path, surface, params: dict, tr: mo.Trajectory, mount: mo.Mount, cam: Camera,
                        step_mm: float, extra_y_mm: float = 0.0) -> None:
    """truth_height.npz: the surface on a regular grid covering everything the camera saw."""
    cx = tr.x_mm + np.cos(np.radians(tr.yaw_deg)) * mount.x_mm
    half = 0.5 * max(cam.width_px, cam.height_px) / cam.fx_px * (mount.height_mm + 100.0) + 50.0
    x0 = np.floor((cx.min() - half) / step_mm) * step_mm
    x1 = np.ceil((cx.max() + half) / step_mm) * step_mm
    y0 = np.floor((tr.y_mm.min() - half - extra_y_mm) / step_mm) * step_mm
    y1 = np.ceil((tr.y_mm.max() + half) / step_mm) * step_mm
    nx, ny = int(round((x1 - x0) / step_mm)) + 1, int(round((y1 - y0) / step_mm)) + 1
    h = surface.raster(float(x0), float(y0), float(step_mm), nx, ny)
    _write_npz(run_dir / "truth_height.npz", {
        "x_mm": x0 + step_mm * np.arange(nx), "y_mm": y0 + step_mm * np.arange(ny),
        "height_mm": np.asarray(h, dtype=np.float32), "step_mm": np.float64(step_mm),
        "params_json": np.array(json.dumps(params, sort_keys=True))})


# ---------------------------------------------------------------------------------------------
# Terrain
# ---------------------------------------------------------------------------------------------
def _write_terrain(name: str, p: TerrainParams, root: Path, seed: int, progress: Progress | None) -> dict:
    run = p.run_name
    run_dir = root / run
    run_dir.mkdir(parents=True)
    ft = _frame_times(p)
    t0_daq, t1_daq = daqlog.record_window_s(ft, p.daq_rate_hz, p.fps, duty=p.trigger_duty, pre_s=0.02, post_s=0.02)
    if p.surface:
        surface, params = _crg_surface(p, ft)
    else:
        surface, params = _surface(p.variant, seed, p.amplitude_mm, p.wavelength_mm)
    motion = mo.straight_run(mo.constant_speed(p.speed_km_h), 0.0)
    if p.body_response and (p.variant != "flat" or p.surface):
        motion = mo.body_response(motion, surface.height_mm, t1_daq + 0.1, t_start_s=0.0)
    mount = mo.Mount(p.height_mm, tuple(p.mount_rpy_deg))
    cam = _camera(p)
    rig = StereoRig.canonical(cam, p.baseline_mm, p.toe_in_deg)
    tr = motion.sample(ft)
    ride = _check_clearance(tr, mount, surface.height_mm)
    texture = _texture(p.texture, "crg" if p.surface else p.variant, seed)
    calibration = _write_calibration(p, root, cam, rig, seed, progress) if p.calib_views else None
    frames = _render_ground_frames(p, run_dir, motion, ft, cam, rig, mount, surface, texture, seed, progress)
    ins = se.ins(motion, t0_daq, t1_daq, se.InsParams(clock_offset_s=p.ins_clock_offset_s), seed=seed)
    _write_csv(ins.data, run_dir / "ins.csv")
    log = _daq_log(p, ft, seed)
    _write_daq(log, run_dir)
    truth = pd.DataFrame({"frame": np.arange(ft.size), "t_s": ft, **_truth_pose_columns(tr), "ride_height_mm": ride,
                          "trigger_recorded": ~np.isin(np.arange(ft.size), list(p.missing_pulses))})
    truth.to_parquet(run_dir / "truth.parquet", index=False)
    # The right camera sits baseline_mm to the vehicle's right (-y): widen the grid that way.
    _write_height_truth(run_dir, surface, params, tr, mount, cam, p.truth_step_mm, extra_y_mm=p.baseline_mm)
    run_spec = {"name": run, "frames": frames, "fps": float(p.fps), "daq": _daq_entry(p, run, log, {}),
                "reference": {"ins": _reference_entry(ins, run, {k: k for k in (
                    "roll", "pitch", "yaw", "roll_rate", "pitch_rate", "yaw_rate", "x", "y", "z")})},
                "measurements": {"terrain": {}}, "truth": f"{run}/truth.parquet"}
    return {"run": run_spec, "cam": cam, "mount": mount, "calibration": calibration,
            "stereo": (p.baseline_mm, p.toe_in_deg)}


def _crg_surface(p: TerrainParams, ft: np.ndarray):
    """(height field, truth parameters) of ``surface: crg FILE``; refuses a run longer than the road."""
    from dicvd.sim import heightfield as hf

    path = Path(p.surface.strip().partition(" ")[2].strip()).expanduser().resolve()
    surface = hf.crg_surface(path)
    x_lo, x_hi, _, _ = surface.extent_mm
    travel_mm = p.speed_km_h / 3.6 * float(ft[-1]) * 1000.0
    # what the cameras see ahead of and behind the rig: the margin the truth grid takes (_write_height_truth)
    view_mm = 0.5 * max(p.width_px, p.height_px) * p.pixel_size_um / 1000.0 / p.focal_length_mm * (p.height_mm + 100.0) + 50.0
    if travel_mm + view_mm > x_hi or -view_mm < x_lo:
        raise _bad("surface", f"the run ({travel_mm / 1000:.2f} m plus {view_mm / 1000:.2f} m of view) does not fit "
                              f"on the road of {path} ({x_hi / 1000:.2f} m after the start); lower n_frames or "
                              "speed_km_h")
    return surface, {"type": "crg", "file": str(path), "x0_mm": surface.x0_mm, "y0_mm": surface.y0_mm,
                     "step_mm": surface.step_mm}


# ---------------------------------------------------------------------------------------------
# Slip ratio
# ---------------------------------------------------------------------------------------------
class _PlainTexture:
    """A texture with no detail (a worn, wet or dusty tread the tracker finds nothing on)."""

    def __init__(self, level: float):
        self.level = float(level)

    def sample(self, x_mm, y_mm, footprint_mm: float = 0.0) -> np.ndarray:
        return np.full(np.shape(x_mm), self.level, np.float32)


def _occlude(image: np.ndarray, k: int, row_px: float, p) -> np.ndarray:
    """The slip-ratio run's image effects: a dark band over the contact line (``hidden_frames``),
    a shadow over the left 60 % of the view (``shadow_frames``; its edge drifts with the frame)."""
    img = image
    h, w = img.shape[:2]
    top = int(np.iinfo(img.dtype).max) if img.dtype.kind == "u" else 1.0
    if k in p.hidden_frames and np.isfinite(row_px):
        img = img.copy()
        r = int(round(row_px))
        band = slice(max(0, r - int(0.06 * h)), min(h, r + int(0.06 * h)))
        rng = np.random.default_rng([k, 77])
        img[band] = np.clip(0.08 * top + rng.normal(0, 0.01 * top, img[band].shape), 0, top).astype(img.dtype)
    if k in p.shadow_frames:
        img = img.copy()
        x_edge = w * (0.5 + 0.02 * (k % 5))
        ramp = np.clip((np.arange(w) - x_edge) / (0.03 * w) + 0.5, 0.0, 1.0)    # a soft shadow edge
        gain = 0.45 + 0.55 * ramp
        img = np.clip(img.astype(np.float32) * gain[None, :], 0, top).astype(image.dtype)
    return img


def _tread_columns(cam: Camera, pose, tyre, side: str) -> dict:
    """The image columns where the tread near the contact line is seen (the spec's window), as a
    user would read them off the image: whole pixels."""
    phi = np.linspace(0.05, 0.6, 12) * (1.0 if side == "front" else -1.0)
    y = np.linspace(-tyre.width_mm / 2, tyre.width_mm / 2, 9)
    P, Y = np.meshgrid(phi, y)
    R = tyre.radius_mm
    pts = np.column_stack([R * np.sin(P.ravel()), Y.ravel(), R * (1 - np.cos(P.ravel()))])
    uv = cam.project(pose.to_cam(pts))
    ok = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width_px - 1) & (uv[:, 1] >= 0) & (
        uv[:, 1] <= cam.height_px - 1)
    if not ok.any():
        return {}
    return {"tyre_x0_px": float(np.floor(uv[ok, 0].min())), "tyre_x1_px": float(np.ceil(uv[ok, 0].max()))}


def _write_slip_ratio(name: str, p: SlipRatioParams, root: Path, seed: int, progress: Progress | None) -> dict:
    from dicvd.sim import contact_patch as cp
    from dicvd.sim.camera import euler_deg_from_rotation

    run = p.run_name
    run_dir = root / run
    run_dir.mkdir(parents=True)
    ft = _frame_times(p)
    t0_daq, t1_daq = daqlog.record_window_s(ft, p.daq_rate_hz, p.fps, duty=p.trigger_duty, pre_s=0.02, post_s=0.02)
    # The truck keeps the rig's speed constant; the brake builds up gradually (thesis fig. 6.8).
    v_road = mo.constant_speed(p.speed_km_h)
    motion = mo.straight_run(v_road, 0.0)
    wparams = mo.WheelParams(p.rolling_radius_mm, p.load_radius_mm, p.bounce_mm, p.bounce_hz)
    wheel = mo.braked_wheel(v_road, wparams, p.slip_max, p.brake_start_s, p.brake_ramp_s, p.brake_osc, p.brake_osc_hz)
    # Unloaded tyre radius a little above the rolling radius (the loaded tyre is flattened).
    tyre = cp.Tyre(radius_mm=max(p.rolling_radius_mm + p.load_radius_mm + p.bounce_mm, p.rolling_radius_mm * 1.03))
    az = p.camera_azimuth_deg if p.camera_side == "front" else 180.0 - p.camera_azimuth_deg
    _, pose = cp.default_contact_camera(tyre, focal_mm=p.focal_length_mm, azimuth_deg=az)
    cam = _camera(p)
    if p.height_mm != RunParams.height_mm:
        pose = pose.translated([0.0, 0.0, p.height_mm - float(pose.t_world_mm[2])])
    roll, pitch, yaw = euler_deg_from_rotation(pose.R_world_cam)
    c = pose.t_world_mm
    mount = mo.Mount(float(c[2]), (roll, pitch, yaw), float(c[0]), float(c[1]))
    calibration = _write_calibration(p, root, cam, None, seed, progress) if p.calib_views else None

    imaging = _imaging(p)
    n_sub = _n_blur(p, float(v_road.value(0.0)), cam, float(np.linalg.norm(c)))
    exp_s = p.exposure_ms / 1000.0
    offs = exp_s * ((np.arange(n_sub) + 0.5) / n_sub - 0.5) if n_sub > 1 else np.zeros(1)
    t_all = (ft[:, None] + offs[None, :]).ravel()
    st_all = wheel.states(t_all)
    road_all = mo.cumulative_integral(v_road.value, t_all) * 1000.0
    road_tex = _texture(p.texture if p.texture != "auto" else "asphalt", "flat", seed)
    tread_tex = _PlainTexture(0.45) if p.tread == "plain" else None  # None: the renderer's, seeded below
    w = _Writer(run_dir, "cam0", p, (cam.width_px, cam.height_px), _camera_clock(p, ft))
    rows = np.empty(ft.size)
    try:
        for k in range(ft.size):
            sl = slice(k * n_sub, (k + 1) * n_sub)
            states = [cp.ContactState(float(r), float(np.degrees(a)), float(R))
                      for r, a, R in zip(road_all[sl], st_all.angle_rad[sl], st_all.rolling_radius_mm[sl])]
            fr = cp.render_contact_patch(cam, pose, states, tyre, road_tex, tread_tex, imaging=imaging,
                                         seed=int(seed) * 1_000_003 + k, texture_seed=int(seed))
            rows[k] = fr.contact_row_px
            w.write(_occlude(fr.image, k, rows[k], p))
            if progress:
                progress("frames", k + 1, ft.size)
    finally:
        w.close()

    ws = se.wheel_speed(wheel, t0_daq, t1_daq, se.WheelSpeedParams(clock_offset_s=p.wheel_clock_offset_s,
                                                                     arm_hz=p.brake_osc_hz), seed=seed)
    gps = se.gps_speed(motion, t0_daq, t1_daq, se.GpsParams(clock_offset_s=p.gps_clock_offset_s,
                                                             dropout_start_s=p.gps_dropout_start_s,
                                                             dropout_s=p.gps_dropout_s), seed=seed)
    wft_p = se.WftParams(clock_offset_s=p.wft_clock_offset_s, bounce_hz=p.bounce_hz)
    wft = se.wft(wheel, t0_daq, t1_daq, wft_p, seed=seed)
    for rec in (ws, gps, wft):
        _write_csv(rec.data, run_dir / f"{rec.name}.csv")

    # The DAQ logs the analog outputs of the wheel-speed and force channels plus the brake pressure.
    def on_daq(rec: se.SensorRecord, col: str):
        return lambda t: np.interp(t, rec.daq_time_s, rec.data[col].to_numpy())

    brake_bar = lambda t: 40.0 * wheel.brake_level.value(t) * (1.0 + 0.05 * np.sin(2 * np.pi * p.brake_osc_hz * t))  # noqa: E731
    log = _daq_log(p, ft, seed, analog={"wheel_rpm": (on_daq(ws, "wheel_rpm"), "rpm"),
                                        "fx_N": (on_daq(wft, "fx"), "N"), "brake_bar": (brake_bar, "bar")})
    _write_daq(log, run_dir)

    st = wheel.states(ft)
    fx_true, fz_true = se.wft_forces(wheel, ft, wft_p) if ft.size > 1 else (np.zeros(1), np.zeros(1))
    tr = motion.sample(ft)
    truth = pd.DataFrame({"frame": np.arange(ft.size), "t_s": ft, "v_road_m_s": st.v_road_m_s,
                          "v_tyre_m_s": st.v_tyre_m_s, "slip_ratio": st.slip_ratio, "omega_rad_s": st.omega_rad_s,
                          "wheel_angle_deg": np.degrees(st.angle_rad), "rolling_radius_mm": st.rolling_radius_mm,
                          "road_offset_mm": mo.cumulative_integral(v_road.value, ft) * 1000.0,
                          "contact_row_px": rows, "brake_level": wheel.brake_level.value(ft),
                          "fx_N": fx_true, "speed_m_s": tr.speed_m_s,
                          "contact_hidden": np.isin(np.arange(ft.size), list(p.hidden_frames)),
                          "shadow": np.isin(np.arange(ft.size), list(p.shadow_frames)),
                          "trigger_recorded": ~np.isin(np.arange(ft.size), list(p.missing_pulses))})
    truth.to_parquet(run_dir / "truth.parquet", index=False)
    run_spec = {"name": run, "frames": {"left": w.spec(run)}, "fps": float(p.fps),
                "daq": _daq_entry(p, run, log, {"wheel_speed": "wheel_rpm", "fx": "fx_N", "brake_pressure": "brake_bar"}),
                "reference": {
                    "wheel": _reference_entry(ws, run, {"wheel_speed": "wheel_rpm", "rolling_radius": "radius"}),
                    "gps": _reference_entry(gps, run, {"speed": "speed"}),
                    "wft": _reference_entry(wft, run, {"fx": "fx", "fz": "fz", "torque": "my"})},
                "measurements": {"slip_ratio": {
                    # the first frame's contact row as a user reads it off the image (whole pixels)
                    "window": {"contact_row_px": float(np.round(rows[0])) if np.isfinite(rows[0]) else 240.0,
                               **_tread_columns(cam, pose, tyre, p.camera_side)},
                    "tyre_radius_mm": float(tyre.radius_mm),
                    "wheel_speed": "daq.wheel_speed", "road_speed": "gps.speed", "force": "daq.fx",
                    "brake_pressure": "daq.brake_pressure", "rolling_radius": "wheel.rolling_radius"}},
                "truth": f"{run}/truth.parquet"}
    return {"run": run_spec, "cam": cam, "mount": mount, "calibration": calibration, "stereo": None}


# ---------------------------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------------------------
SCENARIOS: dict[str, Scenario] = {
    "sideslip_flat": Scenario("sideslip_flat", SideslipParams(), _write_sideslip,
                              "Ground camera over flat asphalt, speed ramp 5-30 km/h, slip set points 0/2/5/10 deg"),
    # Height-field frames cost ~0.4 s each at 640x480 on one core: 60 frames at 100 fps keep the
    # demo campaign (which includes this run) well under a minute.
    "sideslip_rough": Scenario("sideslip_rough", SideslipParams(n_frames=60, fps=100.0, surface="belgian",
                                                                speed_start_km_h=5.0, speed_end_km_h=15.0,
                                                                slip_setpoints_deg=(0.0, 10.0)),
                               _write_sideslip, "Ground camera over Belgian paving with the body's ride response"),
    "stereo_sideslip": Scenario("stereo_sideslip", SideslipParams(n_frames=100, stereo=True,
                                                                  slip_setpoints_deg=(0.0, 5.0)),
                                _write_sideslip, "Stereo rig (120 mm baseline) over flat asphalt, set points 0/5 deg"),
    "slip_ratio_brake": Scenario("slip_ratio_brake", SlipRatioParams(), _write_slip_ratio,
                                 "Contact-patch camera on a braked tyre test rig (wheel, GPS, WFT references)"),
    "terrain_profile": Scenario("terrain_profile", TerrainParams(), _write_terrain,
                                "Stereo rig over a 60 mm x 1800 mm sinusoid (variant: flat, sinusoid, belgian, "
                                "iso8608_B, iso8608_C; or surface: crg FILE, a measured OpenCRG road)"),
    "calibration": Scenario("calibration", CalibrationParams(), _write_sideslip,
                            "Chessboard views for the rig calibration (stereo=true for a stereo rig) + a short run"),
}


def _prepare_out(out_dir: Path) -> Path:
    """A fresh partial folder next to ``out_dir`` (renamed into place when complete)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise DicvdError(f"--out {out_dir}: exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / "campaign.yaml").is_file():
        raise DicvdError(f"--out {out_dir}: folder exists and holds other files; give an empty or new folder")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.parent / f".{out_dir.name}.partial-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    return tmp


@single_blas_thread
def write_scenario(name: str, out_dir: Path, seed: int = 0, overrides: dict | None = None,
                   progress: Progress | None = None) -> Path:
    """Write scenario ``name`` into ``out_dir``; returns the path of its campaign.yaml.

    Parameters
    ----------
    name : str
        A key of :data:`SCENARIOS`.
    out_dir : Path
        Created (or replaced, if it holds an earlier simulation); written in a sibling temporary
        folder and renamed into place only when complete.
    seed : int
        Seeds everything (textures, surfaces, noise, sensors): the same seed writes the same bytes.
    overrides : dict, optional
        Field name -> value (strings are parsed as YAML), validated against the scenario's
        dataclass.
    progress : callable, optional
        ``progress(what, done, total)`` after each frame / step.

    Examples
    --------
    >>> p = write_scenario("sideslip_flat", Path("/tmp/x"), overrides={"n_frames": 3, "width_px": 64,
    ...                    "height_px": 48})  # doctest: +SKIP
    """
    p = scenario_params(name, overrides)
    if int(seed) != seed or seed < 0:
        raise DicvdError(f"seed must be a non-negative integer, got {seed!r}")
    sc = SCENARIOS[name]
    out_dir = Path(out_dir)
    tmp = _prepare_out(out_dir)
    try:
        res = sc.writer(name, p, tmp, int(seed), progress)
        with open(tmp / "rig.yaml", "w") as f:
            yaml.safe_dump(_rig_yaml(p, res["cam"], res["mount"], res["stereo"]), f, sort_keys=False,
                           default_flow_style=None, width=120)
        spec = _campaign_yaml(name, p, res["mount"], res["run"], res["calibration"],
                              res["stereo"][0] if res["stereo"] else None,
                              f"simulated by dicvd.sim: {sc.description} (seed {int(seed)})")
        with open(tmp / "campaign.yaml", "w") as f:
            f.write(f"# dicvd.sim scenario {name}, seed {int(seed)}; paths are relative to this file\n")
            yaml.safe_dump(spec, f, sort_keys=False, default_flow_style=None, width=120)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir / "campaign.yaml"


def write_demo_campaign(out_dir: Path, seed: int = 0, progress: Progress | None = None) -> Path:
    """The demo campaign: ``sideslip_flat`` (200 frames) with 12 chessboard views for calibration."""
    return write_scenario("sideslip_flat", out_dir, seed=seed, overrides={"calib_views": 12, "campaign": "demo-sideslip"},
                          progress=progress)
