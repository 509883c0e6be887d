"""Simulated data-acquisition logs: the camera trigger channel plus analog channels.

The DAQ owns the time base (DESIGN.md: "Time in seconds on the DAQ time base"). It samples at
``rate_hz`` (>= 1 kHz) at times ``k / rate_hz`` and generates the camera trigger itself, so each
frame's trigger (rising edge of a 0/5 V TTL pulse) falls exactly on a DAQ sample: the first
sample at or above the threshold *is* the frame time. For tests of the synchronisation stage,
pulses can be dropped from the record (``missing_pulses``: the camera still took the frame,
the DAQ lost the pulse) or spurious ones added (``extra_pulses_s``: a glitch, no frame).
A run can be recorded in bursts (``frame_times_s(..., bursts=5, burst_gap_s=0.5)``): runs of
consecutive frames with gaps between them, as rigs whose camera buffer is emptied between bursts
or whose trigger is gated record them; the DAQ then logs one edge per recorded frame and nothing
in the gaps. :func:`camera_clock` gives the camera's own frame ids and timestamps for such runs
(ids and timestamps show the gaps; the camera clock may have an offset and a drift).

Writers: CSV (pandas, shortest round-trip floats), ASAM MDF4 (asammdf; the master channel is
``time``) and NI TDMS (nptdms; group ``daq``, a ``time_s`` channel beside the others). Every
channel is float64 and every file carries the same samples; MDF4 and TDMS headers carry a fixed
date so that writes are reproducible bit for bit.

Example
-------
>>> ft = frame_times_s(5, fps=100.0, rate_hz=1000.0, t0_s=0.01)
>>> log = make_daq_log(ft, rate_hz=1000.0, fps=100.0)
>>> rising = np.flatnonzero(np.diff((log.channels["trigger_V"] > 2.5).astype(int)) == 1) + 1
>>> bool(np.array_equal(log.time_s[rising], ft))
True
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping, Sequence

import numpy as np
import pandas as pd

from dicvd.errors import DicvdError

__all__ = [
    "DaqLog",
    "frame_times_s",
    "trigger_signal",
    "make_daq_log",
    "write_daq_csv",
    "write_daq_mf4",
    "write_daq_tdms",
    "read_daq_log",
    "rising_edges_s",
    "burst_slices",
    "camera_clock",
    "record_window_s",
    "FIXED_FILE_DATE",
    "TRIGGER_CHANNEL",
]

TRIGGER_CHANNEL = "trigger_V"
# MDF4/TDMS headers hold a recording date; a fixed one keeps files reproducible from the seed.
FIXED_FILE_DATE = _dt.datetime(2015, 1, 1, tzinfo=_dt.timezone.utc)


@dataclass(frozen=True, eq=False)
class DaqLog:
    """A DAQ record.

    Attributes
    ----------
    time_s : ndarray
        Sample times ``k / rate_hz`` (the DAQ time base).
    channels : dict
        Channel name -> float64 samples (the trigger included).
    units : dict
        Channel name -> unit (``time_s`` -> ``s`` too).
    rate_hz : float
    frame_times_s : ndarray
        True trigger time of every frame (including frames whose pulse is missing from the record).
    missing_pulses : tuple
        Frame indices whose pulse is absent from the trigger channel.
    extra_pulses_s : tuple
        Times of spurious pulses (no frame).
    trigger_channel : str
    """

    time_s: np.ndarray
    channels: dict
    units: dict
    rate_hz: float
    frame_times_s: np.ndarray
    missing_pulses: tuple = ()
    extra_pulses_s: tuple = ()
    trigger_channel: str = TRIGGER_CHANNEL

    def to_frame(self) -> pd.DataFrame:
        """``time_s`` then every channel, as a DataFrame."""
        return pd.DataFrame({"time_s": self.time_s, **{k: v for k, v in self.channels.items()}})


def frame_times_s(n_frames: int, fps: float, rate_hz: float, t0_s: float = 0.0, bursts: int = 1,
                  burst_gap_s: float = 0.0) -> np.ndarray:
    """Trigger times of ``n_frames`` frames at ``fps``, on the DAQ sample grid.

    The DAQ can only switch its output on a sample, so each nominal time ``t0 + k / fps`` is
    rounded to the nearest ``i / rate_hz`` (exactly periodic when ``rate_hz / fps`` is an integer).
    With ``bursts > 1`` the frames come in that many bursts of consecutive frames
    (:func:`burst_slices`), each burst ``burst_gap_s`` later than it would be in a continuous run.

    Examples
    --------
    >>> frame_times_s(3, 200.0, 10000.0).tolist()
    [0.0, 0.005, 0.01]
    >>> frame_times_s(4, 100.0, 1000.0, bursts=2, burst_gap_s=0.5).tolist()
    [0.0, 0.01, 0.52, 0.53]
    """
    if int(n_frames) != n_frames or n_frames < 2:
        raise DicvdError(f"frame_times_s: n_frames must be an integer >= 2, got {n_frames!r}")
    if not np.isfinite(fps) or fps <= 0:
        raise DicvdError(f"frame_times_s: fps must be > 0, got {fps!r}")
    _check_rate(rate_hz, fps)
    k = np.arange(int(n_frames))
    shift = np.zeros(k.size)
    for b, sl in enumerate(burst_slices(int(n_frames), bursts)):
        shift[sl] = b * float(burst_gap_s)
    if bursts > 1 and not (np.isfinite(burst_gap_s) and burst_gap_s > 0):
        raise DicvdError(f"frame_times_s: burst_gap_s must be > 0 with bursts, got {burst_gap_s!r}")
    idx = np.round((t0_s + k / fps + shift) * rate_hz).astype(np.int64)
    return idx / rate_hz


def burst_slices(n_frames: int, bursts: int) -> list[slice]:
    """The frames of each burst: ``bursts`` runs of consecutive frames, as equal as possible.

    Examples
    --------
    >>> burst_slices(7, 3)
    [slice(0, 3, None), slice(3, 5, None), slice(5, 7, None)]
    """
    if int(bursts) != bursts or not 1 <= bursts <= n_frames // 2:
        raise DicvdError(f"bursts must be an integer from 1 to n_frames / 2 ({n_frames // 2}; two "
                         f"frames a burst at least), got {bursts!r}")
    edges = np.cumsum([0] + [len(a) for a in np.array_split(np.arange(n_frames), int(bursts))])
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def camera_clock(frame_times: np.ndarray, fps: float, *, first_id: int = 1, offset_s: float = 0.0,
                 drift_ppm: float = 0.0, resolution_ns: int = 1000) -> tuple[np.ndarray, np.ndarray]:
    """The camera's own frame ids and timestamps (ns) of frames triggered at ``frame_times`` (DAQ s).

    The camera counts every frame period (so a gap between bursts shows in the ids) and its clock
    reads ``offset_s + t_daq * (1 + drift_ppm 1e-6)`` (positive drift: the camera clock runs
    fast), quantised to ``resolution_ns``.

    Examples
    --------
    >>> ids, t_ns = camera_clock(np.array([0.0, 0.01, 0.52]), 100.0, offset_s=2.0, drift_ppm=100.0)
    >>> ids.tolist(), t_ns.tolist()
    ([1, 2, 53], [2000000000, 2010001000, 2520052000])
    """
    ft = np.asarray(frame_times, dtype=float)
    ids = int(first_id) + np.round((ft - ft[0]) * fps).astype(np.int64)
    t = (float(offset_s) + ft * (1.0 + float(drift_ppm) * 1e-6)) * 1e9
    q = int(resolution_ns)
    return ids, (np.round(t / q).astype(np.int64) * q)


def _check_rate(rate_hz: float, fps: float) -> None:
    if not np.isfinite(rate_hz) or rate_hz < 1000.0:
        raise DicvdError(f"DAQ rate_hz must be >= 1000 Hz to resolve the trigger, got {rate_hz!r}")
    if rate_hz / fps < 2.0:
        raise DicvdError(f"DAQ rate_hz ({rate_hz}) must be at least twice the fps ({fps}) so pulses have "
                         "a high and a low sample")


def trigger_signal(time_s: np.ndarray, pulse_times_s: Sequence[float], width_s: float, rate_hz: float,
                   high_v: float = 5.0, low_v: float = 0.0) -> np.ndarray:
    """TTL pulses: ``high_v`` for ``width_s`` from each pulse time (snapped to the sample grid).

    Examples
    --------
    >>> t = np.arange(10) / 1000.0
    >>> trigger_signal(t, [0.002], 0.002, 1000.0).tolist()
    [0.0, 0.0, 5.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    """
    t = np.asarray(time_s, dtype=float)
    k0 = int(round(t[0] * rate_hz))
    n_high = max(1, int(round(width_s * rate_hz)))
    v = np.full(t.size, float(low_v))
    for tp in pulse_times_s:
        i = int(round(tp * rate_hz)) - k0
        v[max(i, 0):max(i + n_high, 0)] = high_v
    return v


def record_window_s(frame_times: np.ndarray, rate_hz: float, fps: float, *, duty: float = 0.1,
                    pre_s: float = 0.02, post_s: float = 0.02) -> tuple[float, float]:
    """First and last sample time of the record :func:`make_daq_log` writes (to log sensors over it).

    Examples
    --------
    >>> record_window_s(np.array([0.02, 0.03]), 1000.0, 100.0)
    (0.0, 0.051)
    """
    ft = np.asarray(frame_times, dtype=float)
    n_high = max(1, int(round(duty / fps * rate_hz)))
    k0 = int(np.floor((ft[0] - pre_s) * rate_hz + 1e-9))
    k1 = int(np.ceil((ft[-1] + post_s) * rate_hz - 1e-9)) + n_high
    return k0 / rate_hz, k1 / rate_hz


def rising_edges_s(time_s: np.ndarray, volts: np.ndarray, threshold_v: float = 2.5) -> np.ndarray:
    """Times of the first sample at or above ``threshold_v`` after one below it (no hysteresis)."""
    hi = np.asarray(volts) >= threshold_v
    return np.asarray(time_s)[np.flatnonzero(~hi[:-1] & hi[1:]) + 1]


def make_daq_log(frame_times: np.ndarray, rate_hz: float, fps: float, *, duty: float = 0.1,
                 pre_s: float = 0.02, post_s: float = 0.02, high_v: float = 5.0, noise_v: float = 0.0,
                 missing_pulses: Sequence[int] = (), extra_pulses_s: Sequence[float] = (),
                 analog: Mapping[str, tuple[Callable[[np.ndarray], np.ndarray], str]] | None = None,
                 seed: int = 0) -> DaqLog:
    """DAQ record around ``frame_times`` with the trigger channel and analog channels.

    Parameters
    ----------
    frame_times : ndarray
        Frame trigger times on the DAQ grid (:func:`frame_times_s`).
    rate_hz, fps : float
    duty : float
        Pulse width as a fraction of the frame period (0 < duty < 1).
    pre_s, post_s : float
        Record length before the first and after the last frame.
    noise_v : float
        White noise on the trigger channel (seeded).
    missing_pulses : sequence of int
        Frame indices whose pulse is left out of the record.
    extra_pulses_s : sequence of float
        Times of spurious pulses; they must not overlap a real pulse.
    analog : mapping
        ``name -> (fn(time_s) -> samples, unit)``.

    Examples
    --------
    >>> ft = frame_times_s(4, 100.0, 1000.0)
    >>> log = make_daq_log(ft, 1000.0, 100.0, missing_pulses=[2], extra_pulses_s=[0.015])
    >>> np.round(rising_edges_s(log.time_s, log.channels["trigger_V"]), 6).tolist()
    [0.0, 0.01, 0.015, 0.03]
    """
    ft = np.asarray(frame_times, dtype=float)
    if ft.ndim != 1 or ft.size < 2:
        raise DicvdError("make_daq_log: frame_times must hold at least 2 frames (n_frames >= 2)")
    if not np.isfinite(fps) or fps <= 0:
        raise DicvdError(f"make_daq_log: fps must be > 0, got {fps!r}")
    _check_rate(rate_hz, fps)
    if not 0.0 < duty < 1.0:
        raise DicvdError(f"make_daq_log: duty must be in (0, 1), got {duty!r}")
    if pre_s < 0 or post_s < 0:
        raise DicvdError("make_daq_log: pre_s and post_s must be >= 0")
    missing = sorted({int(i) for i in missing_pulses})
    bad = [i for i in missing if not 0 <= i < ft.size]
    if bad:
        raise DicvdError(f"make_daq_log: missing_pulses {bad} are not frame indices 0..{ft.size - 1}")
    width = duty / fps
    n_high = max(1, int(round(width * rate_hz)))
    grid = np.round(ft * rate_hz).astype(np.int64)
    # The pulse must drop before the next one rises, or the edges would merge.
    if np.any(np.diff(grid) <= n_high):
        raise DicvdError(f"make_daq_log: duty {duty} at {fps} fps leaves no low sample between pulses at {rate_hz} Hz")
    extras = []
    for te in extra_pulses_s:
        ie = int(round(float(te) * rate_hz))
        if np.any((ie > grid - n_high - 1) & (ie < grid + n_high + 1)):
            raise DicvdError(f"make_daq_log: extra pulse at {te} s overlaps a frame pulse; move it between frames")
        extras.append(ie / rate_hz)
    t0, t1 = record_window_s(ft, rate_hz, fps, duty=duty, pre_s=pre_s, post_s=post_s)
    t = np.arange(int(round(t0 * rate_hz)), int(round(t1 * rate_hz)) + 1) / rate_hz
    pulses = [ft[i] for i in range(ft.size) if i not in set(missing)] + extras
    trig = trigger_signal(t, pulses, width, rate_hz, high_v=high_v)
    if noise_v > 0:
        trig = trig + noise_v * np.random.default_rng([int(seed), 101]).standard_normal(t.size)
    channels = {TRIGGER_CHANNEL: trig}
    units = {"time_s": "s", TRIGGER_CHANNEL: "V"}
    for name, (fn, unit) in (analog or {}).items():
        if name in channels or name == "time_s":
            raise DicvdError(f"make_daq_log: analog channel name {name!r} is reserved")
        vals = np.asarray(fn(t), dtype=float)
        if vals.shape != t.shape:
            raise DicvdError(f"make_daq_log: analog channel {name!r} returned shape {vals.shape}, want {t.shape}")
        channels[name] = vals
        units[name] = unit
    return DaqLog(t, channels, units, float(rate_hz), ft, tuple(missing), tuple(sorted(extras)))


# ---------------------------------------------------------------------------------------------
# Writers and a reader
# ---------------------------------------------------------------------------------------------
def write_daq_csv(log: DaqLog, path: str | Path) -> Path:
    """CSV with a header row ``time_s,<channels>``; floats in shortest round-trip form."""
    path = Path(path)
    log.to_frame().to_csv(path, index=False, lineterminator="\n")
    return path


def write_daq_mf4(log: DaqLog, path: str | Path) -> Path:
    """ASAM MDF 4.10 file: one channel group, master ``time`` (s), a channel per DAQ channel with its unit."""
    from asammdf import MDF, Signal
    from asammdf.blocks.v4_blocks import FileHistory

    path = Path(path)
    mdf = MDF(version="4.10")
    try:
        sigs = [Signal(samples=np.asarray(v, dtype=np.float64), timestamps=log.time_s, name=k,
                       unit=log.units.get(k, "")) for k, v in log.channels.items()]
        mdf.append(sigs, comment="dicvd.sim DAQ log")
        mdf.header.start_time = FIXED_FILE_DATE
        fh = FileHistory()
        fh.time_stamp = FIXED_FILE_DATE
        fh.comment = ("<FHcomment><TX>created by dicvd.sim.daqlog</TX><tool_id>dicvd</tool_id>"
                      "<tool_vendor>dicvd</tool_vendor><tool_version>0.1.0</tool_version></FHcomment>")
        mdf.file_history.append(fh)
        mdf.save(path, overwrite=True, add_history_block=False)
    finally:
        mdf.close()
    return path


def write_daq_tdms(log: DaqLog, path: str | Path) -> Path:
    """NI TDMS file: group ``daq`` with ``time_s`` and every channel (``unit_string`` property)."""
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    path = Path(path)
    objs = [RootObject(properties={"name": "dicvd.sim DAQ log"}),
            GroupObject("daq", properties={"rate_hz": float(log.rate_hz)}),
            ChannelObject("daq", "time_s", np.asarray(log.time_s, dtype=np.float64), properties={"unit_string": "s"})]
    for k, v in log.channels.items():
        objs.append(ChannelObject("daq", k, np.asarray(v, dtype=np.float64),
                                  properties={"unit_string": log.units.get(k, ""),
                                              "wf_increment": 1.0 / log.rate_hz,
                                              "wf_start_offset": float(log.time_s[0])}))
    with TdmsWriter(str(path)) as w:
        w.write_segment(objs)
    return path


def read_daq_log(path: str | Path) -> pd.DataFrame:
    """Read back a log written here (.csv, .mf4, .tdms) as a DataFrame with ``time_s`` first.

    Examples
    --------
    >>> import tempfile, os
    >>> ft = frame_times_s(3, 100.0, 1000.0)
    >>> log = make_daq_log(ft, 1000.0, 100.0)
    >>> d = tempfile.mkdtemp()
    >>> a = read_daq_log(write_daq_csv(log, os.path.join(d, "daq.csv")))
    >>> b = read_daq_log(write_daq_mf4(log, os.path.join(d, "daq.mf4")))
    >>> bool((a.to_numpy() == b.to_numpy()).all())
    True
    """
    path = Path(path)
    if not path.is_file():
        raise DicvdError(f"read_daq_log: {path} does not exist")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        return pd.read_csv(path)
    if suffix == ".mf4":
        from asammdf import MDF

        with MDF(path) as mdf:
            df = mdf.to_dataframe(time_from_zero=False)
        df.index.name = "time_s"
        return df.reset_index()
    if suffix == ".tdms":
        from nptdms import TdmsFile

        f = TdmsFile.read(str(path))
        return pd.DataFrame({ch.name: ch[:] for ch in f["daq"].channels()})
    raise DicvdError(f"read_daq_log: {path.name}: unknown DAQ format {suffix!r}; use .csv, .mf4 or .tdms")
