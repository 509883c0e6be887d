"""DAQ logs: read channels from CSV / Parquet / MDF4 / TDMS, find trigger edges, give frames DAQ times.

The DAQ clock is the time base of a run: every frame gets the time of the trigger edge that
exposed it, and reference sensors are shifted onto the same clock (:mod:`dicvd.ingest.reference`).

A DAQ spec is the ``daq`` mapping of the campaign spec (docs/campaign-spec.example.yaml)::

    {file: run01/daq.csv,
     time: {channel: time_s, unit: s},
     trigger: {channel: trigger_V, threshold: 2.5, hysteresis: 0.5, debounce_s: 0.0},
     channels: {wheel_speed: {channel: wheel_rpm, unit: rpm}}}

Channels come out in canonical units with the unit in the column name
(``wheel_speed`` in rpm -> ``wheel_speed_deg_s``, see :mod:`dicvd.ingest.units`); ``t_s`` is the
DAQ time in seconds and ``trigger`` the raw trigger signal as logged.

File formats, and how ``time.channel`` is found:

* ``.csv`` / ``.parquet``: columns; all channels share the rows.
* ``.mf4`` / ``.mdf`` (asammdf): channel names; ``time.channel`` may name a data channel or a master
  channel (e.g. ``time``, present once per data group) - then the time base is the master of the
  trigger's data group (or of the first mapped channel without a trigger). Channels of other data
  groups (other rasters) are interpolated onto that base with asammdf's ``Signal.interp``
  (NaN outside their own time span).
* ``.tdms`` (npTDMS): ``channel`` or ``group/channel``; ``time.channel`` may be a data channel or
  ``@waveform`` for the waveform time track (``wf_start_offset``/``wf_increment``) of the trigger.

Examples
--------
>>> daq = read_daq({"file": "daq.csv", "time": {"channel": "time_s", "unit": "s"},
...                 "trigger": {"channel": "trig", "threshold": 2.5, "hysteresis": 0.5}})  # doctest: +SKIP
>>> sync = match_frames(daq.edges_s, n_frames=400, fps=200.0)                              # doctest: +SKIP
>>> sync.missing_pulse_frames, sync.extra_pulse_after_frame                                # doctest: +SKIP
((), ())
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.params import ParamError, coerce_fields, param
from dicvd.ingest.units import canonical_name, quantity, to_canonical

DAQ_SUFFIXES = (".csv", ".parquet", ".mf4", ".mdf", ".tdms")
WAVEFORM_TIME = "@waveform"


# ---------------------------------------------------------------------------------------------
# Reading channels from the four file formats


def available_channels(path) -> list[str]:
    """Names of the channels in a CSV / Parquet / MDF4 / TDMS file.

    Examples
    --------
    >>> available_channels("daq.csv")     # doctest: +SKIP
    ['time_s', 'trigger_V', 'wheel_rpm']
    """
    path = _check_file(path)
    kind = path.suffix.lower()
    try:
        if kind == ".csv":
            return [str(c) for c in pd.read_csv(path, nrows=0).columns]
        if kind == ".parquet":
            import pyarrow.parquet as pq
            return list(pq.read_schema(path).names)
        if kind in (".mf4", ".mdf"):
            from asammdf import MDF
            with MDF(path) as mdf:
                return sorted(mdf.channels_db)
        if kind == ".tdms":
            from nptdms import TdmsFile
            with TdmsFile.open(path) as f:
                return [f"{g.name}/{c.name}" for g in f.groups() for c in g.channels()]
    except DicvdError:
        raise
    except Exception as e:  # the readers raise many types for a corrupted file
        raise DicvdError(f"{path}: cannot read the file ({type(e).__name__}: {e}); "
                         "is it a complete, valid file?") from None
    raise DicvdError(f"{path}: unknown file type {path.suffix!r}; use one of {DAQ_SUFFIXES}")


def read_channels(path, time_channel: str, channels: Sequence[str], base_channel: str | None = None,
                  what: str = "daq", skipped_rows: list | None = None
                  ) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, str]]:
    """Read a time channel and data channels onto one time base, as logged (no unit conversion).

    Parameters
    ----------
    path : CSV, Parquet, MDF4 or TDMS file.
    time_channel : the time column, an MDF master channel name, or ``@waveform`` (TDMS).
    channels : raw channel names in the file.
    base_channel : for MDF/TDMS, the channel whose raster is the time base when ``time_channel``
        is a master / waveform time (default the first of ``channels``).
    what : spec key for messages, e.g. ``runs[0].daq``.
    skipped_rows : CSV rows with more or fewer fields than the header (ragged rows) are refused,
        naming the first; given a list, they are left out and appended to it as
        ``(line number, text)`` instead (the caller reports them).

    Returns
    -------
    time (float64, file unit), {channel: float64 values}, {channel: unit declared in the file}

    Raises
    ------
    DicvdError naming the file and the channel (with the available ones) on any problem.

    Examples
    --------
    >>> t, ch, units = read_channels("daq.csv", "time_s", ["trigger_V"])   # doctest: +SKIP
    """
    path = _check_file(path)
    kind = path.suffix.lower()
    channels = list(dict.fromkeys(channels))  # a channel may be mapped twice (trigger and data)
    try:
        if kind in (".csv", ".parquet"):
            ragged: list = []
            t, data, units = _read_columns(path, kind, time_channel, channels, what, ragged)
            if ragged and skipped_rows is None:
                line, text = ragged[0]
                raise DicvdError(f"{what}.file: {path.name}: {len(ragged)} ragged row(s) (more or fewer fields "
                                 f"than the header), first at line {line}: {text[:60]!r}; fix the file")
            if skipped_rows is not None:
                skipped_rows.extend(ragged)
        elif kind in (".mf4", ".mdf"):
            t, data, units = _read_mdf(path, time_channel, channels, base_channel, what)
        elif kind == ".tdms":
            t, data, units = _read_tdms(path, time_channel, channels, base_channel, what)
        else:
            raise DicvdError(f"{what}.file: {path}: unknown file type {path.suffix!r}; "
                             f"use one of {DAQ_SUFFIXES}")
    except DicvdError:
        raise
    except Exception as e:
        raise DicvdError(f"{what}.file: {path}: cannot read the file ({type(e).__name__}: {e}); "
                         "is it a complete, valid file?") from None
    if len(t) == 0:
        raise DicvdError(f"{what}.file: {path}: no samples")
    return t, data, units


def _check_file(path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise DicvdError(f"{path}: file not found")
    return path


def _missing(path, what, key, name, available):
    import difflib
    near = difflib.get_close_matches(name, available, n=1, cutoff=0.6)
    hint = f"; did you mean {near[0]!r}" if near else ""
    raise DicvdError(f"{what}.{key}: {path.name}: no channel {name!r}{hint}; "
                     f"channels are {sorted(available)}")


def _numeric(path, what, name, values) -> np.ndarray:
    values = np.asarray(values)
    if values.dtype.kind == "M":  # datetimes (Parquet timestamps): seconds since the epoch
        return values.astype("datetime64[ns]").astype(np.int64) / 1e9
    if values.dtype.kind in "iufb":
        return values.astype(np.float64)
    conv = pd.to_numeric(pd.Series(values), errors="coerce").to_numpy(np.float64)
    bad = np.flatnonzero(np.isnan(conv) & pd.notna(pd.Series(values)).to_numpy())
    if len(bad):
        raise DicvdError(f"{what}: {path.name}: channel {name!r} is not numeric "
                         f"(row {bad[0]}: {values[bad[0]]!r}); fix the file or map another channel")
    return conv


def _read_columns(path, kind, time_channel, channels, what, ragged: list):
    available = available_channels(path)
    wanted = [time_channel, *channels]
    for name, key in zip(wanted, ["time.channel"] + ["channels"] * len(channels)):
        if name not in available:
            _missing(path, what, key, name, available)
    cols = list(dict.fromkeys(wanted))
    if kind == ".csv":
        import pyarrow.csv as pacsv

        def invalid_row(row):  # a ragged row: reported by the caller, never read as NaN-padded
            ragged.append((row.number, row.text))
            return "skip"
        # one thread, so pyarrow knows each ragged row's line number
        df = pacsv.read_csv(path, read_options=pacsv.ReadOptions(use_threads=False),
                            parse_options=pacsv.ParseOptions(invalid_row_handler=invalid_row),
                            convert_options=pacsv.ConvertOptions(include_columns=cols)).to_pandas()
    else:
        df = pd.read_parquet(path, columns=cols)
    t = _numeric(path, what, time_channel, df[time_channel].to_numpy())
    return t, {c: _numeric(path, what, c, df[c].to_numpy()) for c in channels}, {}


def _read_mdf(path, time_channel, channels, base_channel, what):
    from asammdf import MDF

    with MDF(path) as mdf:
        db = mdf.channels_db
        available = sorted(db)
        for name in channels:
            if name not in db:
                _missing(path, what, "channels", name, available)
        masters = {(g, i) for g, i in mdf.masters_db.items()}
        is_master = time_channel in db and any(tuple(e) in masters for e in db[time_channel])
        if time_channel not in db:
            _missing(path, what, "time.channel", time_channel, available)

        def get(name, prefer_group=None):
            # a name may exist in several data groups: take the preferred group's, else the first
            entries = [tuple(e) for e in db[name]]
            g, i = next((e for e in entries if e[0] == prefer_group), entries[0])
            return mdf.get(group=g, index=i, raw=False)

        if is_master:
            base = base_channel or (channels[0] if channels else None)
            if base is None:
                raise DicvdError(f"{what}: {path.name}: time channel {time_channel!r} is a master "
                                 "channel; map at least one data channel")
            base_sig = get(base)
            t = np.asarray(base_sig.timestamps, np.float64)
            group = tuple(db[base][0])[0]
        else:
            tsig = get(time_channel)
            t = _numeric(path, what, time_channel, tsig.samples)
            group = tuple(db[time_channel][0])[0]
            ts_base = np.asarray(tsig.timestamps, np.float64)
        data, units = {}, {}
        for name in channels:
            sig = get(name, group)
            units[name] = sig.unit or ""
            ts = np.asarray(sig.timestamps, np.float64)
            ref = t if is_master else ts_base
            if len(ts) == len(ref) and np.array_equal(ts, ref):
                data[name] = _numeric(path, what, name, sig.samples)
            else:  # another raster: resample onto the time base, NaN outside its own span
                v = _numeric(path, what, name, sig.interp(ref).samples)
                if len(ts):
                    v[(ref < ts[0]) | (ref > ts[-1])] = np.nan
                data[name] = v
    return t, data, units


def _read_tdms(path, time_channel, channels, base_channel, what):
    from nptdms import TdmsFile

    f = TdmsFile.read(path)
    by_full = {f"{g.name}/{c.name}": c for g in f.groups() for c in g.channels()}
    by_name: dict[str, list] = {}
    for c in by_full.values():
        by_name.setdefault(c.name, []).append(c)
    available = sorted(by_full)

    def get(name, key):
        if name in by_full:
            return by_full[name]
        found = by_name.get(name, [])
        if len(found) == 1:
            return found[0]
        if len(found) > 1:
            raise DicvdError(f"{what}.{key}: {path.name}: channel {name!r} is in several groups; "
                             f"write it as group/channel, one of {[k for k in available if k.endswith('/' + name)]}")
        _missing(path, what, key, name, available)

    objs = {n: get(n, "channels") for n in channels}
    if time_channel == WAVEFORM_TIME:
        base = objs[base_channel or channels[0]] if channels else None
        if base is None:
            raise DicvdError(f"{what}: {path.name}: time {WAVEFORM_TIME} needs a data channel")
        try:
            t = np.asarray(base.time_track(), np.float64)
        except Exception as e:
            raise DicvdError(f"{what}.time.channel: {path.name}: channel {base.name!r} has no waveform "
                             f"timing ({e}); name a time channel instead") from None
    else:
        t = _numeric(path, what, time_channel, get(time_channel, "time.channel")[:])
    data, units = {}, {}
    for n, c in objs.items():
        v = _numeric(path, what, n, c[:])
        if len(v) != len(t):
            raise DicvdError(f"{what}.channels: {path.name}: channel {n!r} has {len(v)} samples but the "
                             f"time channel has {len(t)}; map channels of the same group")
        data[n] = v
        units[n] = str(c.properties.get("unit_string", ""))
    return t, data, units


def check_time(t, path, what: str = "daq", channel: str = "time") -> None:
    """Raise DicvdError unless ``t`` is finite and strictly increasing (naming the first bad row).

    Examples
    --------
    >>> check_time(np.array([0.0, 0.1, 0.05]), "daq.csv")
    Traceback (most recent call last):
    ...
    dicvd.errors.DicvdError: daq.time.channel: daq.csv: time channel 'time' is not strictly increasing at row 2 (0.05 after 0.1); sort the log or fix the clock
    """
    t = np.asarray(t)
    name = Path(path).name
    bad = np.flatnonzero(~np.isfinite(t))
    if len(bad):
        raise DicvdError(f"{what}.time.channel: {name}: time channel {channel!r} has a missing or "
                         f"non-finite value at row {bad[0]}; fix the log")
    bad = np.flatnonzero(np.abs(t) > MAX_ABS_SAMPLE)    # seconds: 30 million years
    if len(bad):
        raise DicvdError(f"{what}.time.channel: {name}: time channel {channel!r} has an absurd value at row "
                         f"{bad[0]} ({t[bad[0]]:g} s); fix the log or its time unit")
    back = np.flatnonzero(np.diff(t) <= 0)
    if len(back):
        k = back[0] + 1
        raise DicvdError(f"{what}.time.channel: {name}: time channel {channel!r} is not strictly "
                         f"increasing at row {k} ({t[k]:.6g} after {t[k - 1]:.6g}); "
                         "sort the log or fix the clock")


# ---------------------------------------------------------------------------------------------
# Trigger edges


@dataclass(frozen=True)
class TriggerParams:
    """How to find trigger pulses in the logged trigger signal.

    channel : raw channel name in the DAQ file.
    threshold : switching level in the channel's logged unit (e.g. 2.5 V for TTL).
    hysteresis : width of the dead band centred on ``threshold``: the signal must rise above
        ``threshold + hysteresis/2`` after being below ``threshold - hysteresis/2`` to count
        as a rising edge, so noise around the threshold cannot make extra edges.
    debounce_s, debounce_samples : edges closer than this to the previous accepted edge are
        ignored (ringing, contact bounce).
    edge : ``rising`` (default) or ``falling``.
    """

    channel: str = param("trigger")
    threshold: float = param(2.5, ge=-1e6, le=1e6)
    hysteresis: float = param(0.5, ge=0, le=1e6)
    debounce_s: float = param(0.0, ge=0, le=3600)
    debounce_samples: int = param(0, ge=0, le=10**9)
    edge: str = param("rising", choices=("rising", "falling"))

    def __post_init__(self):
        coerce_fields(self)

    @classmethod
    def from_spec(cls, d: Mapping, what: str = "daq") -> "TriggerParams":
        """From the spec's ``trigger`` mapping; a DicvdError names ``what.trigger.<key>``."""
        allowed = {"channel", "threshold", "hysteresis", "debounce_s", "debounce_samples", "edge"}
        unknown = set(d) - allowed
        if unknown:
            raise DicvdError(f"{what}.trigger: unknown keys {sorted(unknown)}; valid keys: {sorted(allowed)}")
        if "channel" not in d:
            raise DicvdError(f"{what}.trigger.channel: missing; name the trigger channel of the DAQ file")
        try:
            return cls(**{k: d[k] for k in d})
        except ParamError as e:
            raise e.under(prefix=f"{what}.trigger.") from None


def find_edges(t_s, signal, threshold: float = 2.5, hysteresis: float = 0.5, debounce_s: float = 0.0,
               debounce_samples: int = 0, edge: str = "rising") -> np.ndarray:
    """Times of the trigger edges, with sub-sample precision.

    A Schmitt trigger (see :class:`TriggerParams`) decides where edges are; the edge time is the
    linear interpolation of the ``threshold`` crossing between the two samples around it, so it is
    not quantised to the DAQ sample period.

    Parameters
    ----------
    t_s : sample times (s), strictly increasing.
    signal : logged trigger signal.

    Returns
    -------
    float64 array of edge times (s).

    Examples
    --------
    >>> t = np.arange(10) * 1e-3
    >>> v = np.array([0, 0, 5, 5, 0, 0, 0, 5, 5, 0.0])
    >>> find_edges(t, v)
    array([0.0015, 0.0065])
    """
    t = np.asarray(t_s, np.float64)
    v = np.asarray(signal, np.float64)
    if edge == "falling":  # a falling edge of v is a rising edge of -v
        v, threshold = -v, -threshold
    elif edge != "rising":
        raise DicvdError(f"trigger edge {edge!r}; use 'rising' or 'falling'")
    hi = v >= threshold + hysteresis / 2
    lo = v <= threshold - hysteresis / 2
    # Schmitt state = the last band the signal was in; NaN samples (dropouts) keep the state.
    idx = np.arange(len(v))
    last_event = np.maximum.accumulate(np.where(hi | lo, idx, -1))
    state = np.where(last_event >= 0, hi[np.maximum(last_event, 0)], False)
    known = last_event >= 0
    # a rising edge needs a known low state before it, so a signal starting high gives no edge
    rise = np.flatnonzero(state[1:] & ~state[:-1] & known[:-1]) + 1
    if len(rise) == 0:
        return np.empty(0)
    # crossing between the last sample below the threshold and the one after it
    below = np.maximum.accumulate(np.where(v < threshold, idx, -1))
    j = below[rise]
    j = np.where(j < 0, rise - 1, j)
    j1 = np.minimum(j + 1, len(v) - 1)
    dv = v[j1] - v[j]
    frac = np.where(dv > 0, (threshold - v[j]) / np.where(dv > 0, dv, 1.0), 0.0)
    times = t[j] + np.clip(frac, 0.0, 1.0) * (t[j1] - t[j])
    if debounce_s > 0 or debounce_samples > 0:
        keep = np.ones(len(times), bool)
        last_t, last_i = -np.inf, -(10 ** 18)
        for k in range(len(times)):  # few edges (one per frame): a plain loop is fine
            if times[k] - last_t < debounce_s or rise[k] - last_i < debounce_samples:
                keep[k] = False
            else:
                last_t, last_i = times[k], rise[k]
        times = times[keep]
    return times


# ---------------------------------------------------------------------------------------------
# The DAQ log of a run


@dataclass(frozen=True)
class DaqLog:
    """A DAQ log read and converted.

    table : DataFrame with ``t_s``, ``trigger`` (raw, if a trigger is mapped) and the mapped
        channels in canonical units (column names carry the unit); ready for Parquet.
    edges_s : trigger edge times (s), empty without a trigger.
    units : {column: canonical unit}.
    file : the source file.
    trigger : the trigger parameters used, or None.
    time_channel, time_unit : the file's time channel, so other channels can be read later
        (:func:`daq_signal`).
    """

    table: pd.DataFrame
    edges_s: np.ndarray
    units: dict
    file: Path
    trigger: TriggerParams | None = None
    time_channel: str = ""
    time_unit: str = "s"
    dropped: str = ""           # the bad samples dropped (``bad_samples: drop``), or ""
    n_dropped: int = 0          # rows dropped

    @property
    def sample_rate_hz(self) -> float:
        t = self.table["t_s"].to_numpy()
        return float(1.0 / np.median(np.diff(t))) if len(t) > 1 else float("nan")


def channel_map(channels: Mapping | None, what: str) -> dict[str, tuple[str, str | None]]:
    """``{name: {channel, unit}}`` -> ``{name: (channel, unit)}``, checked."""
    out = {}
    for name, c in (channels or {}).items():
        if isinstance(c, str):
            c = {"channel": c}
        if not isinstance(c, Mapping) or "channel" not in c:
            raise DicvdError(f"{what}.channels.{name}: expected {{channel: NAME, unit: UNIT}}, got {c!r}")
        unit = c.get("unit")
        if unit is not None:
            quantity(unit, f"{what}.channels.{name}")
        out[str(name)] = (str(c["channel"]), unit)
    return out


def _resolve(path, base_dir) -> Path:
    p = Path(path)
    if base_dir is not None and not p.is_absolute():
        p = Path(base_dir) / p
    return p


def convert_channels(path, data: dict, file_units: dict, cmap: dict, what: str) -> tuple[dict, dict]:
    """Convert raw channels to canonical units; the spec's unit wins, else the file's declared one."""
    cols, units = {}, {}
    for name, (raw, unit) in cmap.items():
        unit = unit or file_units.get(raw) or None
        if not unit:
            raise DicvdError(f"{what}.channels.{name}: {Path(path).name}: channel {raw!r} has no unit; "
                             f"add unit: to the spec")
        values, canon = to_canonical(data[raw], unit, f"{what}.channels.{name}")
        col = canonical_name(name, unit, f"{what}.channels.{name}")
        if col in cols or col == "t_s":
            raise DicvdError(f"{what}.channels.{name}: column {col!r} given twice; rename one")
        cols[col], units[col] = values, canon
    return cols, units


#: what a DAQ spec may do with bad samples: refuse the file (default) or drop those rows
BAD_SAMPLES = ("refuse", "drop")
#: a logged value this large is a corrupt cell or a float sentinel (3.4e38, 9.9e37, 1e300), not a
#: measurement: no channel these tests log (V, rpm, m/s, deg, N, mm) comes within 1e12 of it
MAX_ABS_SAMPLE = 1e15


def bad_samples(data: Mapping[str, np.ndarray], trigger: str | None, ragged=()) -> tuple[np.ndarray, str]:
    """Rows holding bad samples, and a report of them ("" if none).

    Bad: in the trigger channel any empty (NaN) or infinite value (an edge could be lost or made
    there); in every channel an infinite value or one beyond :data:`MAX_ABS_SAMPLE`. An empty cell
    of a data channel is a missing value and stays NaN. ``ragged`` rows (already left out by the
    reader) are counted in the report.

    Examples
    --------
    >>> bad, why = bad_samples({"trig": np.array([0.0, np.nan, 5.0, np.inf]), "v": np.array([1, 2, 1e300, 4])}, "trig")
    >>> bad.tolist(), why
    ([False, True, True, True], "3 bad samples: channel 'trig': 1 empty (row 1), 1 infinite (row 3); channel 'v': 1 beyond 1e+15 (row 2: 1e+300)")
    """
    n = len(next(iter(data.values()))) if data else 0
    bad = np.zeros(n, bool)
    parts = []
    for name, v in data.items():
        v = np.asarray(v, np.float64)
        kinds = [("empty", np.isnan(v) if name == trigger else np.zeros(n, bool)),
                 ("infinite", np.isinf(v)),
                 (f"beyond {MAX_ABS_SAMPLE:g}", np.isfinite(v) & (np.abs(v) > MAX_ABS_SAMPLE))]
        said = []
        for label, mask in kinds:
            rows = np.flatnonzero(mask)
            if len(rows):
                first = f"row {rows[0]}" + (f": {v[rows[0]]:g}" if label.startswith("beyond") else "")
                said.append(f"{len(rows)} {label} ({'first at ' if len(rows) > 1 else ''}{first})")
                bad |= mask
        if said:
            parts.append(f"channel {name!r}: " + ", ".join(said))
    if len(ragged):
        line, text = ragged[0]
        parts.append(f"{len(ragged)} ragged row(s) with more or fewer fields than the header "
                     f"(first at line {line}: {text[:40]!r})")
    count = int(bad.sum()) + len(ragged)
    return bad, (f"{count} bad sample{'s' if count != 1 else ''}: " + "; ".join(parts)) if parts else ""


def read_daq(daq: Mapping, base_dir=None, what: str = "daq") -> DaqLog:
    """Read a DAQ log described by the spec's ``daq`` mapping; validate everything first.

    Parameters
    ----------
    daq : ``{file, time: {channel, unit}, trigger: {channel, threshold, hysteresis, debounce_s},
        channels: {name: {channel, unit}}, bad_samples: refuse|drop}``; ``trigger``, ``channels``
        and ``bad_samples`` are optional. Bad samples (:func:`bad_samples`) refuse the file with
        their count and where they are, unless ``bad_samples: drop``: then their rows are left out
        and the report is in ``DaqLog.dropped``.
    base_dir : folder relative file paths are resolved against (the spec's folder).
    what : spec key for messages (``runs[0].daq``).

    Raises
    ------
    DicvdError : file missing/unreadable, unknown channel (listing the available ones), unit
        unknown, time not strictly increasing, bad samples, or no trigger edges.

    Examples
    --------
    >>> log = read_daq({"file": "daq.csv", "time": {"channel": "time_s", "unit": "s"},
    ...                 "channels": {"speed": {"channel": "v", "unit": "km/h"}}})   # doctest: +SKIP
    >>> list(log.table.columns)                                                   # doctest: +SKIP
    ['t_s', 'speed_m_s']
    """
    if not isinstance(daq, Mapping) or "file" not in daq or "time" not in daq:
        raise DicvdError(f"{what}: needs file: and time: {{channel, unit}}")
    path = _resolve(daq["file"], base_dir)
    if not path.is_file():
        raise DicvdError(f"{what}.file: {path}: file not found")
    tspec = daq["time"]
    if not isinstance(tspec, Mapping) or "channel" not in tspec:
        raise DicvdError(f"{what}.time: expected {{channel: NAME, unit: s|ms|us|ns}}, got {tspec!r}")
    tunit = tspec.get("unit", "s")
    if quantity(tunit, f"{what}.time.unit") != "time":
        raise DicvdError(f"{what}.time.unit: {tunit!r} is not a time unit; use s, ms, us or ns")
    trig = TriggerParams.from_spec(daq["trigger"], what) if daq.get("trigger") else None
    cmap = channel_map(daq.get("channels"), what)
    policy = daq.get("bad_samples", "refuse")
    if policy not in BAD_SAMPLES:
        raise DicvdError(f"{what}.bad_samples: {policy!r}; use one of {list(BAD_SAMPLES)}")
    raw = ([trig.channel] if trig else []) + [c for c, _ in cmap.values()]
    ragged: list = []
    t, data, file_units = read_channels(path, tspec["channel"], raw,
                                        base_channel=trig.channel if trig else None, what=what,
                                        skipped_rows=ragged)
    bad, report = bad_samples(data, trig.channel if trig else None, ragged)
    dropped = ""
    if report:
        if policy != "drop":
            raise DicvdError(f"{what}: {path.name}: {report}; fix the file, or accept them with "
                             f"{what}.bad_samples: drop (those rows are left out of the run)")
        dropped = report
        t, data = t[~bad], {k: v[~bad] for k, v in data.items()}
        if len(t) == 0:
            raise DicvdError(f"{what}: {path.name}: every row is bad ({report})")
    t_s, _ = to_canonical(t, tunit)
    check_time(t_s, path, what, tspec["channel"])
    cols, units = convert_channels(path, data, file_units, cmap, what)
    table = {"t_s": t_s}
    units_all = {"t_s": "s"}
    edges = np.empty(0)
    if trig:
        sig = data[trig.channel]
        table["trigger"] = sig
        units_all["trigger"] = file_units.get(trig.channel) or ""
        edges = find_edges(t_s, sig, trig.threshold, trig.hysteresis, trig.debounce_s,
                           trig.debounce_samples, trig.edge)
        if len(edges) == 0:
            lo, hi = np.nanmin(sig), np.nanmax(sig)
            raise DicvdError(f"{what}.trigger: {path.name}: channel {trig.channel!r} has no "
                             f"{trig.edge} edge through {trig.threshold} +- {trig.hysteresis / 2} "
                             f"(signal spans {lo:.4g} .. {hi:.4g}); set trigger.threshold/hysteresis "
                             "or map the right channel")
    table.update(cols)
    units_all.update(units)
    return DaqLog(table=pd.DataFrame(table), edges_s=edges, units=units_all, file=path, trigger=trig,
                  time_channel=str(tspec["channel"]), time_unit=tunit, dropped=dropped,
                  n_dropped=int(bad.sum()) + len(ragged))


def daq_signal(daq: DaqLog, name: str, what: str = "sync.daq_channel") -> tuple[np.ndarray, np.ndarray, str]:
    """One DAQ signal on the DAQ time base: a table column, a dicvd channel name, ``trigger``,
    or any raw channel of the DAQ file (read on demand, as logged).

    Returns
    -------
    (t_s, values, column-or-channel name)

    Examples
    --------
    >>> t, v, col = daq_signal(log, "speed")     # doctest: +SKIP
    >>> col                                      # doctest: +SKIP
    'speed_m_s'
    """
    cols = [c for c in daq.table.columns if c != "t_s"]
    t = daq.table["t_s"].to_numpy()
    if name in cols:
        return t, daq.table[name].to_numpy(), name
    for c in cols:  # a dicvd name without its unit suffix
        if c.startswith(name + "_") and canonical_name(name, daq.units[c]) == c:
            return t, daq.table[c].to_numpy(), c
    if daq.trigger is not None and name == daq.trigger.channel:
        return t, daq.table["trigger"].to_numpy(), "trigger"
    available = available_channels(daq.file)
    if name not in available:
        raise DicvdError(f"{what}: {name!r} is neither a DAQ column {cols} nor a channel of "
                         f"{daq.file.name} {available}")
    tt, data, _ = read_channels(daq.file, daq.time_channel, [name], what=what)
    tt_s, _ = to_canonical(tt, daq.time_unit)
    return tt_s, data[name], name


# ---------------------------------------------------------------------------------------------
# Frames <-> trigger edges


@dataclass(frozen=True)
class MatchParams:
    """How frames are matched to trigger edges.

    tolerance : an edge matches a frame when it is within ``tolerance`` frame periods of where
        the camera clock predicts it.
    max_lead_edges : edges before the first frame's edge that are searched when aligning (the
        DAQ may start logging pulses before the camera is armed).
    max_lead_frames : frames before the first matched one that are searched when aligning; also
        the most frames at either end of the run whose edge may be missing (their times are
        extrapolated on the camera clock) before the sync is not trusted.
    burst_gap_periods : a step of more than this many frame periods between consecutive frames
        (or edges) separates two bursts of a recording.
    max_bridge_frames : consecutive frames without an edge whose times are interpolated between
        matched neighbours on a nominal clock (frame ids / fps); more are not trusted. With
        camera timestamps any span is bridged.
    max_residual : RMS of the matched edges about the camera-clock fit, in frame periods, above
        which the camera clock and the DAQ disagree and the sync is not trusted.
    """

    tolerance: float = 0.3
    max_lead_edges: int = 8
    max_lead_frames: int = 4
    burst_gap_periods: float = 3.0
    max_bridge_frames: int = 4
    max_residual: float = 0.1


@dataclass(frozen=True)
class FrameSync:
    """Frames matched to trigger edges.

    t_daq_s : DAQ time of each frame (its edge; interpolated on the camera clock when its edge is
        missing from the log).
    edge_index : index into the edges of each frame's edge, -1 where it is missing.
    missing_pulse_frames : frame indices that have no trigger edge in the DAQ log.
    extra_pulse_edges : edge indices that belong to no frame (glitches, double pulses), within
        the recording.
    extra_pulse_after_frame : for each extra edge, the index of the frame just before it.
    dropped_frame_edges : edges that belong to frames the camera dropped (frame-id gaps).
    ambiguous_frames : frames whose edge could not be told apart from a neighbour's (two edges
        within the tolerance, or frames at the ends of the run whose edge is missing, where a
        shift by one pulse cannot be ruled out).
    n_edges_before, n_edges_after : edges logged before the first / after the last frame.
    method : what predicted the edges: ``camera timestamps``, ``frame ids + nominal period``, or
        ``pairing in order (edge count = frame count)`` when the camera clock could not place
        the frames but the DAQ holds exactly one edge per frame in regular bursts.
    period_s : median frame period on the DAQ clock.
    residual_rms_s : RMS of matched edge minus the fitted camera clock (one offset per burst
        when paired in order).
    bursts : ((first_frame, last_frame), ...): runs of consecutive frames, split where the DAQ
        time between two frames exceeds ``burst_gap_periods`` periods.
    trustworthy : False when some frame's DAQ time cannot be trusted (``untrusted_frames``,
        the reasons in ``warnings``): the run must not be measured on as it is.
    untrusted_frames : frames whose DAQ time is not backed by the log.
    duplicate_frames : frames that repeat the previous frame's id (and camera timestamp): a copy
        of one exposure, given its twin's time.
    camera_clock_offset_s : DAQ time minus camera time at the first frame (None without camera
        timestamps).
    camera_clock_drift_ppm : how much faster the camera clock runs than the DAQ's, in parts per
        million (None without camera timestamps).
    warnings : what a user must know, one sentence each.
    """

    t_daq_s: np.ndarray
    edge_index: np.ndarray
    missing_pulse_frames: tuple = ()
    extra_pulse_edges: tuple = ()
    extra_pulse_after_frame: tuple = ()
    dropped_frame_edges: tuple = ()
    ambiguous_frames: tuple = ()
    n_edges_before: int = 0
    n_edges_after: int = 0
    method: str = ""
    period_s: float = float("nan")
    residual_rms_s: float = float("nan")
    bursts: tuple = ()
    trustworthy: bool = True
    untrusted_frames: tuple = ()
    duplicate_frames: tuple = ()
    camera_clock_offset_s: float | None = None
    camera_clock_drift_ppm: float | None = None
    warnings: tuple = ()

    @property
    def ok(self) -> bool:
        """True when every frame has exactly one edge and no edge is unexplained."""
        return not (self.missing_pulse_frames or self.extra_pulse_edges or self.ambiguous_frames
                    or self.duplicate_frames or not self.trustworthy)

    def report(self) -> str:
        """One line a user can act on."""
        parts = [f"{len(self.t_daq_s)} frames matched to trigger edges by {self.method}"]
        if len(self.bursts) > 1:
            parts.append(f"{len(self.bursts)} bursts")
        if self.missing_pulse_frames:
            parts.append(f"missing pulses at frames {frame_ranges(self.missing_pulse_frames)}")
        if self.extra_pulse_edges:
            parts.append(f"extra pulses after frames {frame_ranges(self.extra_pulse_after_frame)}")
        if self.dropped_frame_edges:
            parts.append(f"{len(self.dropped_frame_edges)} edges of dropped frames")
        if self.duplicate_frames:
            parts.append(f"duplicated frames {frame_ranges(self.duplicate_frames)}")
        if self.ambiguous_frames:
            parts.append(f"ambiguous frames {frame_ranges(self.ambiguous_frames)}")
        if self.n_edges_before or self.n_edges_after:
            parts.append(f"{self.n_edges_before} edges before / {self.n_edges_after} after the frames")
        if self.camera_clock_drift_ppm is not None:
            parts.append(f"camera clock {self.camera_clock_offset_s:+.6f} s, "
                         f"{self.camera_clock_drift_ppm:+.1f} ppm against the DAQ")
        if not self.trustworthy:
            parts.append(f"NOT TRUSTWORTHY at frames {frame_ranges(self.untrusted_frames)}")
        return "; ".join(parts)

    def to_dict(self) -> dict:
        """The sync as JSON-ready values (``sync.json``)."""
        return {"ok": self.ok, "trustworthy": self.trustworthy, "report": self.report(),
                "method": self.method,
                "missing_pulse_frames": list(self.missing_pulse_frames),
                "extra_pulse_after_frame": list(self.extra_pulse_after_frame),
                "extra_pulse_edges": list(self.extra_pulse_edges),
                "dropped_frame_edges": list(self.dropped_frame_edges),
                "ambiguous_frames": list(self.ambiguous_frames),
                "duplicate_frames": list(self.duplicate_frames),
                "untrusted_frames": list(self.untrusted_frames),
                "n_edges_before": self.n_edges_before, "n_edges_after": self.n_edges_after,
                "bursts": [list(b) for b in self.bursts],
                "period_s": self.period_s, "residual_rms_s": self.residual_rms_s,
                "camera_clock_offset_s": self.camera_clock_offset_s,
                "camera_clock_drift_ppm": self.camera_clock_drift_ppm,
                "warnings": list(self.warnings)}


def frame_ranges(idx, n: int = 12) -> str:
    """A list of frame indices for a message: ranges, the first ``n`` of a long list.

    Examples
    --------
    >>> frame_ranges([1, 2, 3, 7, 9, 10])
    '[1-3, 7, 9-10]'
    """
    idx = sorted(int(i) for i in idx)
    runs = []
    for i in idx:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    text = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:n]]
    return "[" + ", ".join(text) + (f", ... ({len(idx)} in all)" if len(runs) > n else "") + "]"


def unwrap_frame_ids(frame_id) -> np.ndarray:
    """Unwrap 16-bit GigE Vision block ids (1..65535, 0 skipped) into a monotonic int64 counter.

    Ids above 65535 (GigE Vision 2 extended ids, USB3) are returned unchanged.

    Examples
    --------
    >>> unwrap_frame_ids([65534, 65535, 1, 2])
    array([65534, 65535, 65536, 65537])
    """
    ids = np.asarray(frame_id, np.int64)
    if len(ids) == 0 or ids.max() > 65535 or ids.min() < 0:
        return ids
    # the block-id sequence is 1..65535 then 1 again: steps modulo 65535, taken in (-half, half]
    step = np.diff(ids) % 65535
    step = np.where(step > 65535 // 2, step - 65535, step)
    return np.concatenate([[ids[0]], ids[0] + np.cumsum(step)])


def match_frames(edges_s, n_frames: int | None = None, frame_id=None, t_device_ns=None,
                 fps: float | None = None, params: MatchParams = MatchParams()) -> FrameSync:
    """Give each frame the DAQ time of its trigger edge; find missing and extra pulses.

    Each frame slot (frame ids, so dropped frames keep their place) gets a time on the camera
    clock: the device timestamps if given, else slot / ``fps`` (or the median edge interval).
    Walking through the frames, the next edge is predicted from the last matched edge plus the
    camera-clock interval (scaled by the running clock-rate ratio, so drift and a wrong nominal
    fps do not accumulate, and gaps between bursts that the camera clock shows are crossed);
    the edge nearest the prediction within ``tolerance`` periods is the frame's. Frames without
    such an edge are missing pulses; edges left between matched ones are extra pulses, unless
    they fall on dropped frame slots. The start is found by trying the first few edges against
    the first few frames and keeping the best-scoring alignment, preferring the first frame on
    the first edge (a periodic trigger cannot tell a missing first pulse from a one-pulse shift;
    such frames are listed as ambiguous).

    When that walk cannot place every frame (the camera clock does not show the gaps of a run
    recorded in bursts: image files without timestamps) and the log holds exactly as many edges
    as there are frames, evenly spaced within each burst of edges (and, with camera timestamps,
    spaced as the camera clock says), frames and edges are paired in order.

    Frames whose time is not backed by the log are ``untrusted_frames`` and the sync is not
    ``trustworthy``: an ambiguous edge inside the run, more than ``max_bridge_frames`` missing
    pulses in a row on a nominal clock, more than ``max_lead_frames`` unmatched frames at an end,
    a camera clock that disagrees with the DAQ, or a duplicated frame.

    Parameters
    ----------
    edges_s : trigger edge times on the DAQ clock.
    n_frames : number of frames (if no frame ids).
    frame_id : camera frame ids (gaps are dropped frames, or gaps between bursts), optional.
    t_device_ns : camera timestamps, optional; zeros (unknown) are interpolated from frame ids.
    fps : nominal frame rate, used without camera timestamps.

    Examples
    --------
    >>> edges = np.arange(10) * 0.005
    >>> s = match_frames(np.delete(edges, 4), n_frames=10, fps=200.0)
    >>> s.missing_pulse_frames, round(float(s.t_daq_s[4]), 6)
    ((4,), 0.02)
    >>> bursts = np.concatenate([np.arange(5) * 0.005, 1.0 + np.arange(5) * 0.005])
    >>> s = match_frames(bursts, n_frames=10, fps=200.0)
    >>> s.method, s.bursts, s.trustworthy
    ('pairing in order (edge count = frame count)', ((0, 4), (5, 9)), True)
    """
    e = np.asarray(edges_s, np.float64)
    if frame_id is not None:
        n = len(frame_id)
    elif n_frames is not None:
        n = int(n_frames)
    elif t_device_ns is not None:
        n = len(t_device_ns)
    else:
        raise ValueError("give n_frames, frame_id or t_device_ns")
    if n == 0:
        raise DicvdError("no frames to match to trigger edges")
    if len(e) == 0:
        raise DicvdError("no trigger edges to match frames to; check daq.trigger")
    t_dev = None if t_device_ns is None else np.asarray(t_device_ns, np.float64)
    if t_dev is not None and len(t_dev) != n:
        raise DicvdError(f"{len(t_dev)} camera timestamps for {n} frames")
    warnings: list[str] = []
    slots, dup, bad_order = _slots(frame_id, t_dev, n, warnings)
    keep = np.flatnonzero(~dup)           # distinct exposures; duplicates take their twin's edge
    c, method = _camera_clock(slots[keep], None if t_dev is None else t_dev[keep], fps, e)
    sub = _match_walk(e, c, slots[keep], method, params)
    if not sub["trusted"] and len(e) == len(keep):
        paired = _pair_in_order(e, c, method, params)
        if paired is not None:
            sub = paired
            warnings.append("the camera clock does not place the frames (no camera timestamps showing "
                            "the gaps between bursts), so frames and edges were paired in order: the "
                            "DAQ holds exactly one edge per frame, evenly spaced within each burst")
    if not sub["trusted"] and len(e) > 1:
        # say the cause first: bursts in the log that the camera clock does not show
        d = np.diff(e)
        n_log = 1 + int(np.sum(d > params.burst_gap_periods * np.median(d)))
        n_cam = len(_bursts(c, params.burst_gap_periods * sub["period"]))
        if n_log > n_cam:
            why = (f"holds {len(e)} edges for {len(keep)} frames" if len(e) != len(keep) else
                   "its edges are not evenly spaced within the bursts (a missing and an extra pulse?)")
            warnings.append(f"the DAQ log shows {n_log} bursts of trigger edges that the camera clock "
                            f"({method}) does not show, and {why}: neither the clock nor pairing in "
                            "order places the frames")
    warnings += sub["warnings"]

    # back to every frame: duplicates share their twin's edge and time
    twin = np.maximum.accumulate(np.where(~dup, np.arange(n), 0))   # last distinct frame at or before
    pos = np.searchsorted(keep, twin)
    edge_of = sub["edge_of"][pos]
    t_daq = sub["t_daq"][pos]
    untrusted = set(int(keep[i]) for i in sub["untrusted"])
    dups = np.flatnonzero(dup)
    if len(dups):
        untrusted.update(int(i) for i in dups)
        warnings.append(f"frames {frame_ranges(dups)} repeat the frame id{' and camera timestamp' if t_dev is not None else ''} "
                        "of the frame before them: copies of one exposure (or mislabelled frames); "
                        "they were given their twin's time")
    if bad_order:
        untrusted.update(range(n))
        warnings.append(f"frame ids go back at frames {frame_ranges(bad_order)} and no camera timestamps "
                        "order the frames")
    keep_of = lambda idx: tuple(int(keep[i]) for i in idx)  # noqa: E731
    missing = keep_of(sub["missing"])
    amb = keep_of(sub["ambiguous"])
    period = sub["period"]
    bursts = _bursts(t_daq, period * params.burst_gap_periods)
    offset = drift = None
    if method == "camera timestamps":
        offset, drift = _clock_fit(t_dev[keep], e, sub["edge_of"])
    if missing:
        warnings.append(f"{len(missing)} frames have no trigger pulse in the DAQ log (frames "
                        f"{frame_ranges(missing)})" + ("; their times are interpolated on the camera clock"
                                                 if not untrusted else ""))
    if sub["dropped"]:
        warnings.append(f"{len(sub['dropped'])} frames were dropped by the camera (frame-id gaps whose "
                        "trigger edges are in the log)")
    if sub["extra"]:
        warnings.append(f"{len(sub['extra'])} trigger pulses belong to no frame (after frames "
                        f"{frame_ranges(keep_of(sub['extra_after']))}): glitches or double pulses")
    return FrameSync(
        t_daq_s=t_daq, edge_index=edge_of,
        missing_pulse_frames=missing,
        extra_pulse_edges=tuple(int(j) for j in sub["extra"]),
        extra_pulse_after_frame=keep_of(sub["extra_after"]),
        dropped_frame_edges=tuple(int(j) for j in sub["dropped"]),
        ambiguous_frames=amb,
        n_edges_before=sub["n_before"], n_edges_after=sub["n_after"],
        method=sub["method"], period_s=period, residual_rms_s=sub["residual"],
        bursts=bursts, trustworthy=not untrusted, untrusted_frames=tuple(sorted(untrusted)),
        duplicate_frames=tuple(int(i) for i in dups),
        camera_clock_offset_s=offset, camera_clock_drift_ppm=drift, warnings=tuple(warnings))


def _slots(frame_id, t_dev, n, warnings):
    """Frame slots (unwrapped ids from 0), duplicated frames, and frames where the ids go back.

    A frame whose id repeats the previous one is a duplicate unless camera timestamps tell the
    two apart; then (and when ids go back) the slots come from the timestamps instead.
    """
    if frame_id is None:
        return np.arange(n, dtype=np.int64), np.zeros(n, bool), ()
    slots = unwrap_frame_ids(frame_id)
    slots = slots - slots[0]
    step = np.diff(slots)
    if np.all(step > 0):
        return slots, np.zeros(n, bool), ()
    stamped = t_dev is not None and np.all(t_dev > 0)
    if stamped and np.all(np.diff(t_dev) > 0):
        dt = np.diff(t_dev)
        good = step == 1
        period_ns = float(np.median(dt[good])) if good.any() else float(np.median(dt))
        if np.all(dt > 0.5 * period_ns):   # distinct exposures: the ids are wrong, not the frames
            bad = np.flatnonzero(step <= 0) + 1
            warnings.append(f"frame ids repeat or go back at frames {frame_ranges(bad)}; the camera "
                            "timestamps order those frames")
            return (np.round((t_dev - t_dev[0]) / period_ns).astype(np.int64),
                    np.zeros(n, bool), ())
    dup = np.concatenate([[False], step == 0])
    if stamped:   # same id but a later timestamp: not a copy (and then the ids are no use)
        dup &= np.concatenate([[False], np.diff(t_dev) <= 0])
    back = tuple(int(i) + 1 for i in np.flatnonzero(step < 0))
    if back:
        return np.arange(n, dtype=np.int64), np.zeros(n, bool), back
    return slots, dup, ()


def _camera_clock(slots, t_device_ns, fps, e):
    """Camera-clock time (s) of each frame slot, and how it was obtained."""
    if t_device_ns is not None:
        t = np.asarray(t_device_ns, np.float64)
        ok = t > 0
        if ok.sum() >= 2 and np.all(np.diff(t[ok]) > 0) and np.all(np.diff(slots) > 0):
            # placeholders for dropped frames carry no timestamp: interpolate along the ids
            c = np.interp(slots, slots[ok], t[ok] - t[ok][0]) * 1e-9
            return c - c[0], "camera timestamps"
    if fps:
        period = 1.0 / float(fps)
    elif len(e) > 1:
        period = float(np.median(np.diff(e)))
    else:
        period = 1.0
    return slots * period, "frame ids + nominal period"


def _match_walk(e, c, slots, method, params):
    """Match by walking along the camera clock (see :func:`match_frames`); a dict of results."""
    n = len(c)
    steps = np.diff(slots)
    period = float(np.median(np.diff(c)[steps > 0] / steps[steps > 0])) if n > 1 else (
        float(np.median(np.diff(e))) if len(e) > 1 else 1.0)
    tol = params.tolerance * period

    # alignment: score candidate (frame i0 <-> edge j0) pairs on the first frames
    best = None
    probe = min(n, 64)
    for i0 in range(min(params.max_lead_frames, n)):
        for j0 in range(min(params.max_lead_edges + 1, len(e))):
            edge_of, _, _ = _track(c[:probe], slots[:probe], e, i0, j0, tol)
            matched = edge_of >= 0
            score = int(matched.sum())
            if score == 0:
                continue
            res = _residual(c[:probe], e, edge_of)
            key = (score, -(i0 + j0), -res)
            if best is None or key > best[0]:
                best = (key, i0, j0)
    if best is None:
        raise DicvdError("trigger edges do not match the frames at any alignment; check the trigger "
                         "channel and the frame rate")
    _, i0, j0 = best
    edge_of, ambiguous, rate = _track(c, slots, e, i0, j0, tol)
    matched = np.flatnonzero(edge_of >= 0)
    missing = np.flatnonzero(edge_of < 0)

    # DAQ time of each frame: its edge, else interpolated along the camera clock
    t_daq = np.full(n, np.nan)
    t_daq[matched] = e[edge_of[matched]]
    if len(missing):
        prev = np.searchsorted(matched, missing) - 1
        use = np.where(prev >= 0, matched[np.maximum(prev, 0)], matched[0])
        t_daq[missing] = e[edge_of[use]] + (c[missing] - c[use]) * rate

    # edges between matched frames that belong to no frame: dropped slots, else extra pulses
    first_e, last_e = edge_of[matched[0]], edge_of[matched[-1]]
    used = np.zeros(len(e), bool)
    used[edge_of[matched]] = True
    dropped, extra, extra_after = [], [], []
    for k in range(len(matched) - 1):
        a, b = matched[k], matched[k + 1]
        ja, jb = edge_of[a], edge_of[b]
        loose = [j for j in range(ja + 1, jb) if not used[j]]
        if not loose:
            continue
        gap = int(slots[b] - slots[a])
        # predicted times of dropped slots between the two frames
        pred = [e[ja] + (e[jb] - e[ja]) * s / gap for s in range(1, gap)] if gap > 1 else []
        for j in loose:
            d = [abs(e[j] - p) for p in pred]
            if d and min(d) <= tol:
                dropped.append(j)
                pred.pop(int(np.argmin(d)))
            else:
                extra.append(j)
                # the frame just before this edge (frames without edges sit between a and b too)
                extra_after.append(int(a + np.searchsorted(t_daq[a:b + 1], e[j]) - 1))

    # what the log does not back
    warnings, untrusted = [], set(int(i) for i in ambiguous)
    if ambiguous:
        warnings.append(f"frames {frame_ranges(ambiguous)} have two trigger edges within "
                        f"{params.tolerance:g} periods of where the camera clock puts them")
    amb = set(int(i) for i in ambiguous)
    ends = [int(i) for i in missing if i < matched[0] or i > matched[-1]]
    amb.update(ends)   # no edge evidence on one side: a shift by one pulse cannot be ruled out
    if len(ends) > 2 * params.max_lead_frames or any(
            cnt > params.max_lead_frames for cnt in (matched[0], n - 1 - matched[-1])):
        untrusted.update(ends)
        warnings.append(f"frames {frame_ranges(ends)} at the ends of the run have no trigger edge: "
                        "their times are extrapolated beyond the log")
    elif ends:
        warnings.append(f"frames {frame_ranges(ends)} at the ends of the run have no trigger edge: the whole "
                        f"run may be shifted by one trigger period ({period * rate * 1e3:.3g} ms)")
    if method != "camera timestamps":
        inner = [i for i in missing if matched[0] < i < matched[-1]]
        for run in np.split(np.asarray(inner, int), np.flatnonzero(np.diff(inner) > 1) + 1) if inner else []:
            if len(run) > params.max_bridge_frames:
                untrusted.update(int(i) for i in run)
        if untrusted - amb - set(ends):
            warnings.append(f"frames {frame_ranges(sorted(untrusted - amb - set(ends)))}: more than "
                            f"{params.max_bridge_frames} frames in a row without a trigger edge; the "
                            "nominal frame rate cannot place them")
    res = _residual(c, e, edge_of, rate)
    if len(matched) < max(2, n // 2):
        untrusted.update(range(n))
        warnings.append(f"only {len(matched)} of {n} frames matched a trigger edge")
    elif res > params.max_residual * period * rate:
        untrusted.update(range(n))
        warnings.append(f"the camera clock and the DAQ disagree: matched edges scatter by {res * 1e3:.3g} ms "
                        f"RMS about the clock fit (more than {params.max_residual:g} periods)")
    return {"edge_of": edge_of, "t_daq": t_daq, "missing": missing, "ambiguous": sorted(amb),
            "extra": extra, "extra_after": extra_after, "dropped": dropped,
            "n_before": int(first_e), "n_after": int(len(e) - 1 - last_e), "method": method,
            "period": period * rate, "residual": res, "untrusted": sorted(untrusted),
            "trusted": not untrusted, "warnings": warnings}


def _pair_in_order(e, c, method, params):
    """Frame k <-> edge k, when the edges are evenly spaced within each burst (None otherwise)."""
    n = len(e)
    if n < 2:
        return None
    d = np.diff(e)
    p = float(np.median(d))
    gap = d > params.burst_gap_periods * p
    inside = d[~gap]
    if len(inside) == 0 or np.max(np.abs(inside - p)) > params.tolerance * p:
        return None   # a missing or extra pulse inside a burst: the counts agree by accident
    dc = np.diff(c)
    if method == "camera timestamps":
        rate = float(np.median(inside / dc[~gap])) if np.all(dc[~gap] > 0) else np.nan
        if not np.isfinite(rate) or np.max(np.abs(dc * rate - d)) > params.tolerance * p:
            return None   # the camera clock says otherwise
    groups = np.concatenate([[0], np.cumsum(gap)])
    res = _residual(c, e, np.arange(n), groups=groups)
    return {"edge_of": np.arange(n), "t_daq": e.copy(), "missing": np.empty(0, int), "ambiguous": [],
            "extra": [], "extra_after": [], "dropped": [], "n_before": 0, "n_after": 0,
            "method": "pairing in order (edge count = frame count)", "period": p, "residual": res,
            "untrusted": [], "trusted": True, "warnings": []}


def _bursts(t_daq, gap_s) -> tuple:
    """(first, last) frame of each run of frames with no step longer than ``gap_s``."""
    cut = np.flatnonzero(np.diff(t_daq) > gap_s) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut - 1, [len(t_daq) - 1]])
    return tuple((int(a), int(b)) for a, b in zip(starts, ends))


def _clock_fit(t_dev_ns, e, edge_of):
    """(offset_s, drift_ppm) of the camera clock against the DAQ from the matched frames."""
    m = np.flatnonzero((edge_of >= 0) & (t_dev_ns > 0))
    if len(m) < 2:
        return None, None
    x = (t_dev_ns[m] - t_dev_ns[m[0]]) * 1e-9      # camera seconds since the first matched frame
    y = e[edge_of[m]]
    slope, icpt = np.polyfit(x, y, 1)              # t_daq = icpt + slope * x
    t0_cam_s = t_dev_ns[0] * 1e-9
    # DAQ time of the first frame from the fit, minus its camera time
    offset = icpt + slope * (t_dev_ns[0] - t_dev_ns[m[0]]) * 1e-9 - t0_cam_s
    return float(offset), float((1.0 / slope - 1.0) * 1e6)


def _track(c, slots, e, i0, j0, tol):
    """Greedy walk from the pair (frame i0, edge j0) forwards and backwards."""
    n = len(c)
    edge_of = np.full(n, -1, np.int64)
    ambiguous = []
    edge_of[i0] = j0
    rate = 1.0

    def pick(pred, lo_j, hi_j):
        k = int(np.searchsorted(e, pred))
        cands = [j for j in (k - 2, k - 1, k, k + 1) if lo_j < j < hi_j]
        if not cands:
            return -1, False
        d = sorted((abs(e[j] - pred), j) for j in cands)
        if d[0][0] > tol:
            return -1, False
        amb = len(d) > 1 and d[1][0] <= tol
        return d[0][1], amb

    li, lj = i0, j0
    for i in range(i0 + 1, n):
        pred = e[lj] + (c[i] - c[li]) * rate
        j, amb = pick(pred, lj, len(e))
        if j >= 0:
            edge_of[i] = j
            if amb:
                ambiguous.append(i)
            if c[i] > c[i0]:
                rate = (e[j] - e[j0]) / (c[i] - c[i0])  # running DAQ/camera clock ratio
            li, lj = i, j
    fi, fj = i0, j0
    for i in range(i0 - 1, -1, -1):
        pred = e[fj] - (c[fi] - c[i]) * rate
        j, amb = pick(pred, -1, fj)
        if j >= 0:
            edge_of[i] = j
            if amb:
                ambiguous.append(i)
            fi, fj = i, j
    return edge_of, ambiguous, rate


def _residual(c, e, edge_of, rate=1.0, groups=None):
    m = np.flatnonzero(edge_of >= 0)
    if len(m) < 2:
        return 0.0
    x, y = c[m], e[edge_of[m]]
    # residual to the best straight clock mapping (one offset per group): jitter of the match,
    # not the drift
    g = np.zeros(len(m), int) if groups is None else np.asarray(groups)[m]
    A = np.column_stack([x, (g[:, None] == np.unique(g)[None, :]).astype(float)])
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    return float(np.sqrt(np.mean((y - A @ coef) ** 2)))


def check_stereo_pair(left: Mapping, right: Mapping, what: str = "frames") -> None:
    """Refuse a stereo pair whose cameras did not record the same triggers.

    Both cameras' frame ids must advance in the same steps (a frame one camera dropped and the
    other kept shifts every later pair by one), and, where both have camera timestamps, the
    cameras' frame intervals must agree to a quarter of the median interval.

    Raises
    ------
    DicvdError naming the first frame where the pair disagrees.

    Examples
    --------
    >>> check_stereo_pair({"frame_id": [1, 2, 3]}, {"frame_id": [7, 8, 10]})
    Traceback (most recent call last):
    ...
    dicvd.errors.DicvdError: frames: the left and right cameras' frame ids step differently at frame 2 (left +1, right +2): one camera dropped a frame the other kept, so every later pair is one trigger apart; remove the unpaired frame
    """
    steps = [np.diff(unwrap_frame_ids(m["frame_id"])) if m.get("frame_id") is not None else None
             for m in (left, right)]
    if steps[0] is not None and steps[1] is not None and len(steps[0]) == len(steps[1]):
        bad = np.flatnonzero(steps[0] != steps[1])
        if len(bad):
            k = int(bad[0])
            raise DicvdError(f"{what}: the left and right cameras' frame ids step differently at frame {k + 1} "
                             f"(left +{steps[0][k]}, right +{steps[1][k]}): one camera dropped a frame the "
                             "other kept, so every later pair is one trigger apart; remove the unpaired frame")
    t = [np.asarray(m.get("t_device_ns"), np.float64) if m.get("t_device_ns") is not None else None
         for m in (left, right)]
    if t[0] is None or t[1] is None or len(t[0]) != len(t[1]) or not (np.all(t[0] > 0) and np.all(t[1] > 0)):
        return
    dl, dr = np.diff(t[0]), np.diff(t[1])
    if len(dl) == 0:
        return
    tol = 0.25 * float(np.median(dl))
    bad = np.flatnonzero(np.abs(dl - dr) > tol)
    if len(bad):
        k = int(bad[0])
        raise DicvdError(f"{what}: the left and right cameras' timestamps disagree at frame {k + 1} (intervals "
                         f"{dl[k] * 1e-6:.3f} ms and {dr[k] * 1e-6:.3f} ms): the pair did not record the same "
                         "triggers from there on; remove the unpaired frame")


def sync_frames(daq: DaqLog, meta: Mapping | None = None, n_frames: int | None = None,
                fps: float | None = None, params: MatchParams = MatchParams()) -> FrameSync:
    """Match a run's frames to its DAQ trigger edges.

    Parameters
    ----------
    daq : from :func:`read_daq` (with a trigger).
    meta : frame metadata (``FrameStore.meta(camera)``, the arrays written with the frames, or an
        image folder's frame ids and timestamps from the spec): ``frame_id``, ``t_device_ns``
        (zeros when unknown), ``status``.
    n_frames : number of frames when there is no metadata.
    fps : nominal frame rate (``runs[].fps``) used without camera timestamps.

    Examples
    --------
    >>> sync = sync_frames(read_daq(spec), n_frames=400, fps=200.0)   # doctest: +SKIP
    """
    if daq.trigger is None:
        raise DicvdError(f"{daq.file.name}: no trigger mapped; add daq.trigger: {{channel, threshold}}")
    if meta is not None:
        t_dev = meta.get("t_device_ns")
        if t_dev is not None and not np.any(np.asarray(t_dev) > 0):
            t_dev = None
        return match_frames(daq.edges_s, frame_id=meta.get("frame_id"), t_device_ns=t_dev,
                            n_frames=n_frames, fps=fps, params=params)
    return match_frames(daq.edges_s, n_frames=n_frames, fps=fps, params=params)
