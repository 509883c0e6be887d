"""The campaign spec: one YAML file naming the campaign, its rig and its runs.

It is the user's contract with dicvd, so it is validated completely before any work, and every
message names the key (as a path like ``runs[2].daq.trigger.channel``) and the fix. The README
has a commented example; docs/campaign-spec.example.yaml is the same example, tested.

Examples
--------
>>> spec = load_spec("campaign.yaml")          # doctest: +SKIP
>>> [r["name"] for r in spec["runs"]]          # doctest: +SKIP
['run01', 'run02']
"""
from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import yaml

from dicvd.errors import DicvdError
from dicvd.ingest.units import QUANTITY as UNIT_DIMENSION
from dicvd.ingest.units import UNITS
from dicvd.ingest.daq import BAD_SAMPLES, TriggerParams
from dicvd.ingest.reference import SyncParams

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")

# One unit table for the spec and the readers (dicvd.ingest.units).
# Channels dicvd itself reads have a fixed dimension; other names may carry any known unit.
KNOWN_CHANNELS = {
    "speed": "speed", "vx": "speed", "vy": "speed", "vz": "speed", "wheel_speed": "angular_rate",
    "slip_angle": "angle", "roll": "angle", "pitch": "angle", "yaw": "angle", "heading": "angle",
    "roll_rate": "angular_rate", "pitch_rate": "angular_rate", "yaw_rate": "angular_rate",
    "x": "length", "y": "length", "z": "length", "height": "length", "fx": "force", "fz": "force",
    "latitude": "angle", "longitude": "angle", "sync": "voltage", "trigger": "voltage",
}
SENSORS = ("correvit", "ins", "gps", "wheel", "wft", "profiler")
MEASUREMENTS = ("sideslip", "slip_ratio", "terrain")
SIDESLIP_METHODS = ("planar", "pose", "stereo")   # dicvd.sideslip.METHODS (not imported here: OpenCV)
TARGET_TYPES = ("chessboard", "circles", "acircles")


class _Checker:
    """Walks the spec, collecting paths for messages and resolving files against the spec's folder."""

    def __init__(self, base: Path, source: str):
        self.base, self.source = base, source

    def fail(self, key: str, msg: str):
        raise DicvdError(f"{self.source}: {key}: {msg}")

    def mapping(self, key, value, allowed, required=()):
        if not isinstance(value, dict):
            self.fail(key, f"expected a mapping with keys {sorted(allowed)}, got {type(value).__name__}")
        for k in value:
            if k not in allowed:
                hint = _closest(k, allowed)
                self.fail(f"{key}.{k}" if key else k,
                          f"unknown key{f'; did you mean {hint!r}' if hint else ''}; "
                          f"valid keys here: {sorted(allowed)}")
        for k in required:
            if k not in value:
                self.fail(f"{key}.{k}" if key else k, "missing; it is required")
        return value

    def name(self, key, value, what):
        if not isinstance(value, str) or not NAME_RE.match(value) or ".." in value:
            self.fail(key, f"{what} name {value!r} not allowed: letters, digits, '.', '-', '_' only "
                           f"(no '/' or '..')")
        return value

    def number(self, key, value, positive=False, allow_zero=True, integer=False):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"expected {'an integer' if integer else 'a number'}, got {value!r}")
        try:
            finite = math.isfinite(value)
        except OverflowError:       # a YAML integer beyond any float
            finite = False
        if not finite:
            self.fail(key, f"must be a finite number, got {value!r}")
        if integer and value != int(value):
            self.fail(key, f"expected an integer, got {value!r}")
        if positive and (value < 0 or (value == 0 and not allow_zero)):
            self.fail(key, f"must be {'> 0' if not allow_zero else '>= 0'}, got {value!r}")
        return float(value)

    def text(self, key, value) -> str:
        if value is None:
            return ""
        if isinstance(value, (dict, list)):
            self.fail(key, f"expected a text, got a {type(value).__name__}")
        return str(value)

    def path(self, key, value, kind="file"):
        if not isinstance(value, str) or not value:
            self.fail(key, f"expected a {kind} path, got {value!r}")
        p = (self.base / value).resolve()
        if kind == "file" and not p.is_file():
            self.fail(key, f"file {value!r} not found (looked at {p})")
        if kind == "folder" and not p.is_dir():
            self.fail(key, f"folder {value!r} not found (looked at {p})")
        return str(p)

    def unit(self, key, unit, channel_name=None):
        if not isinstance(unit, str) or unit not in UNIT_DIMENSION:
            dim = KNOWN_CHANNELS.get(channel_name or "")
            options = sorted(UNITS[dim]) if dim else sorted(UNIT_DIMENSION)
            self.fail(key, f"unit {unit!r} is not one dicvd knows; use one of {options}")
        want = KNOWN_CHANNELS.get(channel_name or "")
        if want and UNIT_DIMENSION[unit] != want:
            self.fail(key, f"unit {unit!r} is a {UNIT_DIMENSION[unit]} but {channel_name!r} is a {want}; "
                           f"use one of {sorted(UNITS[want])}")
        return unit

    def channel(self, key, value, name=None, dimension=None):
        c = self.mapping(key, value, {"channel", "unit"}, required=("channel", "unit"))
        if not isinstance(c["channel"], str):
            self.fail(f"{key}.channel", f"expected a channel name, got {c['channel']!r}")
        self.unit(f"{key}.unit", c["unit"], name)
        if dimension and UNIT_DIMENSION[c["unit"]] != dimension:
            self.fail(f"{key}.unit", f"unit {c['unit']!r} is not a {dimension}; "
                                     f"use one of {sorted(UNITS[dimension])}")
        return {"channel": c["channel"], "unit": c["unit"]}

    def channels(self, key, value):
        self.mapping(key, value, set(value) if isinstance(value, dict) else set())
        return {n: self.channel(f"{key}.{n}", c, name=n) for n, c in value.items()}


def _closest(word, options):
    import difflib
    m = difflib.get_close_matches(str(word), list(options), n=1, cutoff=0.6)
    return m[0] if m else None


def load_spec(path) -> dict:
    """Read and validate a campaign spec; returns it with absolute paths.

    Raises
    ------
    DicvdError naming the key and the fix, before any work is done.
    """
    path = Path(path)
    return validate_spec(read_yaml(path, "campaign spec"), base=path.parent.resolve(), source=str(path))


def read_yaml(path, what: str):
    """A YAML file's content, or a DicvdError naming the file (``what``: campaign spec, rig file)."""
    path = Path(path)
    if not path.is_file():
        raise DicvdError(f"{what} {path} not found")
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as e:
        raise DicvdError(f"{what} {path} is not a text file (byte {e.start} is not UTF-8); "
                         f"give the YAML file") from None
    except OSError as e:
        raise DicvdError(f"{what} {path} cannot be read ({e.strerror})") from None
    if "\x00" in text:
        raise DicvdError(f"{what} {path} is not a text file (it holds NUL bytes); give the YAML file")
    return _yaml(text, f"{what} {path}")


def _yaml(text: str, what: str):
    """``text`` parsed as YAML (safe_load), or a DicvdError naming ``what``."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise DicvdError(f"{what} is not valid YAML ({' '.join(str(e).split())})") from None
    except (RecursionError, ValueError, OverflowError) as e:  # deep nesting, odd scalars (e.g. dates)
        raise DicvdError(f"{what} is not valid YAML ({type(e).__name__}: {e})") from None


def validate_spec(raw, base: Path, source: str = "campaign spec") -> dict:
    c = _Checker(Path(base), source)
    top = c.mapping("", raw, {"campaign", "rig", "runs", "defaults", "store", "description", "execution"},
                    required=("campaign", "runs"))
    spec = {"campaign": c.name("campaign", top["campaign"], "campaign"),
            "description": c.text("description", top.get("description")), "base": str(base),
            "store": top.get("store")}
    if spec["store"] is not None and (not isinstance(spec["store"], str) or not spec["store"]):
        c.fail("store", f"expected the store's path (or fsspec URL), got {spec['store']!r}")
    if "execution" in top:
        spec["execution"] = execution(top["execution"], "execution", c.fail)
    spec["rig"] = _rig(c, top.get("rig", {}))
    spec["defaults"] = _stage_params(c, "defaults", top.get("defaults", {}))
    runs = top["runs"]
    if not isinstance(runs, list) or not runs:
        c.fail("runs", "expected a non-empty list of runs")
    spec["runs"] = [_run(c, f"runs[{i}]", r, spec["rig"]) for i, r in enumerate(runs)]
    names = [r["name"] for r in spec["runs"]]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        c.fail("runs", f"run names must be unique; repeated: {sorted(dup)}")
    return spec


#: keys of the spec's ``execution:`` section (and of ``dicvd campaign run --workers/--dask``)
EXECUTION_KEYS = ("workers", "threads_per_worker", "dask")
MAX_WORKERS = 256
_DASK_ADDRESS = re.compile(r"^(tcp|tls)://[A-Za-z0-9._\-]+:\d{1,5}$|^(tcp|tls)://\[[0-9A-Fa-f:]+\]:\d{1,5}$")


def execution(value, key: str = "execution", fail=None) -> dict:
    """The ``execution:`` section: where a campaign's runs are processed.

    ``workers: N`` -- a local Dask cluster of N worker processes (0: in this process, one run
    after the other, the default); ``threads_per_worker`` (default 1: one run at a time per
    worker); ``dask: tcp://HOST:PORT`` -- an existing Dask scheduler (then ``workers`` is not
    given: the cluster has its own). Returns {workers, threads_per_worker, dask} with defaults.
    """
    def bad(k, msg):
        if fail is not None:
            fail(k, msg)
        raise DicvdError(f"{k}: {msg}")

    if not isinstance(value, dict):
        bad(key, f"expected a mapping with keys {list(EXECUTION_KEYS)}, got {value!r}")
    for k in value:
        if k not in EXECUTION_KEYS:
            hint = _closest(k, EXECUTION_KEYS)
            bad(f"{key}.{k}", f"unknown key{f'; did you mean {hint!r}' if hint else ''}; "
                              f"valid keys here: {list(EXECUTION_KEYS)}")
    out = {"workers": 0, "threads_per_worker": 1, "dask": None}
    for k, lo in (("workers", 0), ("threads_per_worker", 1)):
        if k in value:
            v = value[k]
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= MAX_WORKERS:
                bad(f"{key}.{k}", f"expected an integer from {lo} to {MAX_WORKERS}, got {v!r}")
            out[k] = v
    if value.get("dask") is not None:
        addr = value["dask"]
        if not isinstance(addr, str) or not _DASK_ADDRESS.match(addr) or not 0 < int(addr.rsplit(":", 1)[1]) < 65536:
            bad(f"{key}.dask", f"expected a Dask scheduler address tcp://HOST:PORT (e.g. tcp://127.0.0.1:8786), "
                               f"got {addr!r}")
        if value.get("workers"):
            bad(f"{key}.workers", "give either workers (a local cluster) or dask (an existing scheduler, "
                                  "whose workers are its own), not both")
        out["dask"] = addr
    return out


def resolve_execution(spec: dict, overrides: dict | None = None) -> dict:
    """Where the runs go: the spec's ``execution:`` section, overridden by ``overrides``
    ({workers} or {dask}: the command line's --workers / --dask); validated like the spec."""
    base = dict((spec.get("execution") or {}))
    given = {k: v for k, v in (overrides or {}).items() if v is not None}
    if "dask" in given:
        base.pop("workers", None)
    if given.get("workers") is not None:
        base.pop("dask", None)
    return execution({**base, **given}, "execution")


def _rig(c: _Checker, rig) -> dict:
    c.mapping("rig", rig, {"file", "calibration", "mount", "stereo_baseline_mm"})
    out = {}
    if "file" in rig:
        out["file"] = c.path("rig.file", rig["file"])
    if "calibration" in rig:
        cal = c.mapping("rig.calibration", rig["calibration"], {"file", "images", "target"})
        if ("file" in cal) == ("images" in cal):
            c.fail("rig.calibration", "give either `file:` (a calibration file) or `images:` "
                                      "(target image folders per camera), not both or neither")
        if "file" in cal:
            out["calibration"] = {"file": c.path("rig.calibration.file", cal["file"])}
        else:
            imgs = c.mapping("rig.calibration.images", cal["images"], {"left", "right"},
                             required=("left",))
            folders, patterns = {}, {}
            for cam, v in imgs.items():
                k = f"rig.calibration.images.{cam}"
                if isinstance(v, dict):   # {images: FOLDER, pattern: GLOB}: one camera of a shared folder
                    c.mapping(k, v, {"images", "pattern"}, required=("images",))
                    folders[cam] = c.path(f"{k}.images", v["images"], "folder")
                    if "pattern" in v:
                        patterns[cam] = _glob(c, f"{k}.pattern", v["pattern"])
                else:
                    folders[cam] = c.path(k, v, "folder")
            tgt = c.mapping("rig.calibration.target", cal.get("target"),
                            {"type", "cols", "rows", "square_mm", "spacing_mm"},
                            required=("type", "cols", "rows"))
            if tgt["type"] not in TARGET_TYPES:
                c.fail("rig.calibration.target.type", f"{tgt['type']!r} unknown; use one of {TARGET_TYPES}")
            size_key = "square_mm" if "square_mm" in tgt else "spacing_mm"
            if size_key not in tgt:
                c.fail("rig.calibration.target", "give the target's square_mm (or spacing_mm for circles)")
            out["calibration"] = {
                "images": folders, **({"patterns": patterns} if patterns else {}),
                "target": {"type": tgt["type"],
                           "cols": int(c.number("rig.calibration.target.cols", tgt["cols"], True, False, integer=True)),
                           "rows": int(c.number("rig.calibration.target.rows", tgt["rows"], True, False, integer=True)),
                           "square_mm": c.number(f"rig.calibration.target.{size_key}", tgt[size_key],
                                                 True, False)}}
    if "mount" in rig:
        m = c.mapping("rig.mount", rig["mount"], {"height_mm", "rpy_deg", "xyz_mm"})
        mount = {}
        if "height_mm" in m:
            mount["height_mm"] = c.number("rig.mount.height_mm", m["height_mm"], True, False)
        for k in ("rpy_deg", "xyz_mm"):
            if k in m:
                if not isinstance(m[k], list) or len(m[k]) != 3:
                    c.fail(f"rig.mount.{k}", f"expected 3 numbers, got {m[k]!r}")
                mount[k] = [c.number(f"rig.mount.{k}[{i}]", v) for i, v in enumerate(m[k])]
        out["mount"] = mount
    if "stereo_baseline_mm" in rig:
        out["stereo_baseline_mm"] = c.number("rig.stereo_baseline_mm", rig["stereo_baseline_mm"], True, False)
    return out


def _frames(c: _Checker, key, frames) -> dict:
    c.mapping(key, frames, {"left", "right"}, required=("left",))
    out = {}
    for cam, src in frames.items():
        k = f"{key}.{cam}"
        c.mapping(k, src, {"images", "video", "camera", "pattern", "timestamps"})
        kinds = [x for x in ("images", "video", "camera") if x in src]
        if len(kinds) != 1:
            c.fail(k, "give exactly one of images: FOLDER, video: FILE or camera: ID")
        kind = kinds[0]
        value = src[kind]
        if kind != "images" and ({"pattern", "timestamps"} & set(src)):
            c.fail(k, f"{sorted({'pattern', 'timestamps'} & set(src))} go with images: FOLDER, not {kind}:")
        if kind == "images":
            out[cam] = {"images": c.path(f"{k}.images", value, "folder")}
            if "pattern" in src:
                out[cam]["pattern"] = _glob(c, f"{k}.pattern", src["pattern"])
            if "timestamps" in src:
                out[cam]["timestamps"] = _timestamps(c, f"{k}.timestamps", src["timestamps"])
        elif kind == "video":
            out[cam] = {"video": c.path(f"{k}.video", value)}
        else:
            if not isinstance(value, str) or not value:
                c.fail(f"{k}.camera", f"expected a GenICam device id, got {value!r}")
            out[cam] = {"camera": value}
    return out


def _glob(c: _Checker, key, value) -> str:
    if not isinstance(value, str) or not value or "/" in value:
        c.fail(key, f"expected a file-name pattern such as 'left*.png' (no folder), got {value!r}")
    return value


def _timestamps(c: _Checker, key, ts) -> dict:
    """An image folder's camera frame ids and timestamps: a frames CSV or the file names."""
    c.mapping(key, ts, {"file", "time", "frame_id", "image", "names", "unit"})
    if ("file" in ts) == ("names" in ts):
        c.fail(key, "give either file: (a frames CSV with the camera's frame ids / timestamps) or "
                    "names: (a regex over the file names with groups (?P<time>...), (?P<frame_id>...))")
    if "file" in ts:
        if "unit" in ts:
            c.fail(f"{key}.unit", "with a frames CSV the unit goes in time: {channel: COLUMN, unit: us}")
        out = {"file": c.path(f"{key}.file", ts["file"])}
        if "time" in ts:
            out["time"] = c.channel(f"{key}.time", ts["time"], dimension="time")
        for col in ("frame_id", "image"):
            if col in ts:
                if not isinstance(ts[col], str) or not ts[col]:
                    c.fail(f"{key}.{col}", f"expected a column name, got {ts[col]!r}")
                out[col] = ts[col]
        if "time" not in out and "frame_id" not in out:
            c.fail(key, "give time: {channel, unit} and/or frame_id: COLUMN of the frames CSV")
        return out
    extra = {"time", "frame_id", "image"} & set(ts)
    if extra:
        c.fail(f"{key}.{sorted(extra)[0]}", "with names: the regex groups (?P<time>...) and "
                                             "(?P<frame_id>...) say where the numbers are")
    try:
        rx = re.compile(ts["names"]) if isinstance(ts["names"], str) else None
    except re.error as e:
        c.fail(f"{key}.names", f"{ts['names']!r} is not a valid regex ({e})")
    if rx is None:
        c.fail(f"{key}.names", f"expected a regex, got {ts['names']!r}")
    groups = set(rx.groupindex)
    if not groups & {"time", "frame_id"} and rx.groups != 1:
        c.fail(f"{key}.names", f"{ts['names']!r} needs named groups (?P<time>...) and/or (?P<frame_id>...) "
                               "(or one plain group: the time)")
    out = {"names": ts["names"]}
    if "time" in groups or not groups:
        if "unit" not in ts:
            c.fail(f"{key}.unit", "missing; give the unit of the time in the file names (s, ms, us, ns)")
        c.unit(f"{key}.unit", ts["unit"])
        if UNIT_DIMENSION[ts["unit"]] != "time":
            c.fail(f"{key}.unit", f"{ts['unit']!r} is not a time unit; use one of {sorted(UNITS['time'])}")
        out["unit"] = ts["unit"]
    return out


def _daq(c: _Checker, key, daq) -> dict:
    d = c.mapping(key, daq, {"file", "time", "trigger", "channels", "bad_samples"}, required=("file", "time"))
    out = {"file": c.path(f"{key}.file", d["file"]),
           "time": c.channel(f"{key}.time", d["time"], dimension="time"),
           "channels": c.channels(f"{key}.channels", d.get("channels", {}))}
    if "bad_samples" in d:
        if d["bad_samples"] not in BAD_SAMPLES:
            c.fail(f"{key}.bad_samples", f"{d['bad_samples']!r}; use one of {list(BAD_SAMPLES)} (refuse a file with "
                                         "empty, infinite or absurd samples, or leave those rows out)")
        out["bad_samples"] = d["bad_samples"]
    if Path(out["file"]).suffix.lower() not in (".csv", ".parquet", ".mf4", ".mdf", ".tdms"):
        c.fail(f"{key}.file", f"{Path(out['file']).name}: DAQ files must be .csv, .parquet, .mf4 or .tdms")
    if "trigger" in d:
        allowed = {f.name for f in dataclasses.fields(TriggerParams)}
        t = c.mapping(f"{key}.trigger", d["trigger"], allowed, required=("channel",))
        for k, v in t.items():
            if k not in ("channel", "edge"):
                c.number(f"{key}.trigger.{k}", v, positive=k != "threshold")
        if not isinstance(t["channel"], str):
            c.fail(f"{key}.trigger.channel", f"expected a channel name, got {t['channel']!r}")
        TriggerParams.from_spec(t, f"{c.source}: {key}")    # each value against its range
        out["trigger"] = dict(t)
    return out


def _reference(c: _Checker, key, ref) -> dict:
    c.mapping(key, ref, set(SENSORS))
    out = {}
    for sensor, s in ref.items():
        k = f"{key}.{sensor}"
        s = c.mapping(k, s, {"file", "time", "clock_offset_s", "sync", "channels", "bad_samples"},
                      required=("file", "time", "channels"))
        out[sensor] = {"file": c.path(f"{k}.file", s["file"]),
                       "time": c.channel(f"{k}.time", s["time"], dimension="time"),
                       "clock_offset_s": c.number(f"{k}.clock_offset_s", s.get("clock_offset_s", 0.0)),
                       "channels": c.channels(f"{k}.channels", s["channels"])}
        if "bad_samples" in s:
            if s["bad_samples"] not in BAD_SAMPLES:
                c.fail(f"{k}.bad_samples", f"{s['bad_samples']!r}; use one of {list(BAD_SAMPLES)} (refuse a file "
                                           "with infinite or absurd samples, or leave those rows out)")
            out[sensor]["bad_samples"] = s["bad_samples"]
        if "sync" in s:
            allowed = {f.name for f in dataclasses.fields(SyncParams)}
            sy = c.mapping(f"{k}.sync", s["sync"], allowed, required=("channel", "daq_channel"))
            if sy.get("method", "auto") not in ("auto", "pulses", "xcorr"):
                c.fail(f"{k}.sync.method", f"{sy['method']!r}; use auto, pulses or xcorr")
            out[sensor]["sync"] = dict(sy)
    return out


def _stage_params(c: _Checker, key, value) -> dict:
    c.mapping(key, value, set(value) if isinstance(value, dict) else set())
    for stage, params in value.items():
        c.mapping(f"{key}.{stage}", params, set(params) if isinstance(params, dict) else set())
    return {s: dict(p) for s, p in value.items()}


def _measurement(c: _Checker, key, name, value) -> dict:
    value = {} if value is None else value
    if name == "slip_ratio":
        return _slip_ratio(c, key, value)
    if name == "terrain":
        # no keys yet: the terrain branch's settings are its stages' parameters
        if isinstance(value, dict) and value:
            c.fail(f"{key}.{next(iter(value))}", "unknown key; measurements.terrain takes no keys: its settings are "
                   "the parameters of the stages stereo, register, subsample, detrend and profile (params: or "
                   "--set, e.g. --set subsample.step_mm=2)")
        return dict(c.mapping(key, value, set()))
    if name != "sideslip":
        return dict(c.mapping(key, value, set(value) if isinstance(value, dict) else set()))
    m = c.mapping(key, value, {"methods", "segments"})
    out = {}
    if "methods" in m:
        methods = m["methods"]
        if not isinstance(methods, list) or not methods:
            c.fail(f"{key}.methods", f"expected a list of methods from {list(SIDESLIP_METHODS)}, got {methods!r}")
        for i, x in enumerate(methods):
            if x not in SIDESLIP_METHODS:
                c.fail(f"{key}.methods[{i}]", f"{x!r} unknown; use {list(SIDESLIP_METHODS)}")
        if len(set(methods)) != len(methods):
            c.fail(f"{key}.methods", f"each method once, got {methods}")
        out["methods"] = list(methods)
    if "segments" in m:
        segs = m["segments"]
        if not isinstance(segs, list):
            c.fail(f"{key}.segments", f"expected a list of {{setpoint_deg, t_start_s, t_end_s}}, got {segs!r}")
        out["segments"] = []
        for i, sg in enumerate(segs):
            k = f"{key}.segments[{i}]"
            sg = c.mapping(k, sg, {"name", "setpoint_deg", "t_start_s", "t_end_s"},
                           required=("setpoint_deg", "t_start_s", "t_end_s"))
            seg = {f: c.number(f"{k}.{f}", sg[f]) for f in ("setpoint_deg", "t_start_s", "t_end_s")}
            if not seg["t_end_s"] > seg["t_start_s"]:
                c.fail(f"{k}.t_end_s", f"must be after t_start_s ({seg['t_start_s']:g}), got {seg['t_end_s']:g}")
            if "name" in sg:
                if not isinstance(sg["name"], str):
                    c.fail(f"{k}.name", f"expected a text, got {sg['name']!r}")
                seg["name"] = sg["name"]
            out["segments"].append(seg)
    return out


SLIP_CHANNELS = {"wheel_speed": "angular_rate", "road_speed": "speed", "force": "force", "brake_pressure": None,
                 "rolling_radius": "length"}
SLIP_WINDOW = {"column_px": False, "contact_row_px": False, "half_width_px": True, "above_px": True,
               "below_px": True, "road_gap_px": True, "road_rows_px": True, "road_half_width_px": True,
               "tyre_x0_px": False, "tyre_x1_px": False}


def _slip_ratio(c: _Checker, key, value) -> dict:
    """measurements.slip_ratio: the contact camera's mount, its window, and the channels eq. 6.1 reads."""
    m = c.mapping(key, value, {"mount", "window", "tyre_radius_mm", *SLIP_CHANNELS})
    out = {}
    if "tyre_radius_mm" in m:
        out["tyre_radius_mm"] = c.number(f"{key}.tyre_radius_mm", m["tyre_radius_mm"], True, False)
    if "mount" in m:
        mt = c.mapping(f"{key}.mount", m["mount"], {"height_mm", "rpy_deg", "xyz_mm"}, required=("height_mm",))
        mount = {"height_mm": c.number(f"{key}.mount.height_mm", mt["height_mm"], True, False)}
        for k in ("rpy_deg", "xyz_mm"):
            if k in mt:
                if not isinstance(mt[k], list) or len(mt[k]) != 3:
                    c.fail(f"{key}.mount.{k}", f"expected 3 numbers, got {mt[k]!r}")
                mount[k] = [c.number(f"{key}.mount.{k}[{i}]", v) for i, v in enumerate(mt[k])]
        out["mount"] = mount
    if "window" in m:
        w = c.mapping(f"{key}.window", m["window"], set(SLIP_WINDOW))
        win = {}
        for k, v in w.items():
            x = c.number(f"{key}.window.{k}", v, positive=True, integer=SLIP_WINDOW[k])
            if SLIP_WINDOW[k] and k != "road_gap_px" and x < 4:
                c.fail(f"{key}.window.{k}", f"must be >= 4 px, got {v!r}")
            if x > 65535:
                c.fail(f"{key}.window.{k}", f"must be <= 65535 px (an image position), got {v!r}")
            win[k] = int(x) if SLIP_WINDOW[k] else x
        out["window"] = win
    for k in SLIP_CHANNELS:
        if k in m:
            v = m[k]
            if not isinstance(v, str) or v.count(".") != 1 or not all(v.split(".")):
                c.fail(f"{key}.{k}", f"expected SOURCE.CHANNEL (daq.wheel_speed, wheel.wheel_speed, gps.speed ...), "
                                     f"got {v!r}")
            if v.split(".")[0] not in ("daq",) + SENSORS:
                c.fail(f"{key}.{k}", f"source {v.split('.')[0]!r} unknown; use daq or one of {list(SENSORS)}")
            out[k] = v
    return out


def _slip_channels(c: _Checker, key, run: dict) -> None:
    """Each SOURCE.CHANNEL of measurements.slip_ratio names a channel of the run, of the right kind."""
    m = run["measurements"].get("slip_ratio")
    if m is None:
        return
    for k, want in SLIP_CHANNELS.items():
        if k not in m:
            continue
        source, name = m[k].split(".")
        chans = (run.get("daq") or {}).get("channels") if source == "daq" else \
            (run["reference"].get(source) or {}).get("channels")
        if chans is None:
            c.fail(f"{key}.measurements.slip_ratio.{k}", f"{m[k]!r}: the run has no {source!r} "
                                                          f"({'daq' if source == 'daq' else 'reference.' + source})")
        if name not in chans:
            c.fail(f"{key}.measurements.slip_ratio.{k}", f"{m[k]!r}: {source} has no channel {name!r}; "
                                                          f"its channels: {sorted(chans)}")
        if want and UNIT_DIMENSION[chans[name]["unit"]] != want:
            c.fail(f"{key}.measurements.slip_ratio.{k}", f"{m[k]!r} is a {UNIT_DIMENSION[chans[name]['unit']]} "
                                                          f"({chans[name]['unit']}); {k} needs a channel of dimension {want}")


def _run(c: _Checker, key, run, rig) -> dict:
    r = c.mapping(key, run, {"name", "frames", "fps", "daq", "reference", "measurements", "params",
                             "notes", "truth"},
                  required=("name", "frames"))
    out = {"name": c.name(f"{key}.name", r["name"], "run"),
           "frames": _frames(c, f"{key}.frames", r["frames"]),
           "fps": c.number(f"{key}.fps", r["fps"], True, False) if "fps" in r else None,
           "notes": c.text(f"{key}.notes", r.get("notes"))}
    if "daq" in r:
        out["daq"] = _daq(c, f"{key}.daq", r["daq"])
    out["reference"] = _reference(c, f"{key}.reference", r.get("reference", {}))
    if "truth" in r:
        out["truth"] = c.path(f"{key}.truth", r["truth"])
    meas = r.get("measurements", {})
    c.mapping(f"{key}.measurements", meas, set(MEASUREMENTS))
    out["measurements"] = {m: _measurement(c, f"{key}.measurements.{m}", m, v) for m, v in meas.items()}
    out["params"] = _stage_params(c, f"{key}.params", r.get("params", {}))
    _slip_channels(c, key, out)
    if "right" in out["frames"] and "stereo_baseline_mm" not in rig and "calibration" not in rig:
        c.fail(f"{key}.frames.right", "a stereo run needs rig.stereo_baseline_mm or a rig calibration")
    return out


_SET_EXAMPLE = "e.g. report.max_channels=3 or 'estimate.pose={threshold_px: 0.8}'"
_SET_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*\.[A-Za-z_][A-Za-z0-9_]*$")


def parse_set(items) -> dict:
    """``['report.max_channels=3', ...]`` -> {'report': {'max_channels': 3}} (values parsed as YAML).

    Only the syntax is checked here; the stage, the parameter and the value are checked against
    the stage's parameters (tasks.stage.merged_params).

    Examples
    --------
    >>> parse_set(["report.max_channels=3", "estimate.pose={threshold_px: 0.8}"])
    {'report': {'max_channels': 3}, 'estimate': {'pose': {'threshold_px': 0.8}}}
    """
    out: dict = {}
    for item in items or ():
        key = item.split("=", 1)[0].strip()
        if "=" in item and key.count(".") > 1 and _SET_KEY.match(".".join(key.split(".")[:2])):
            stage, param, *rest = key.split(".")
            value = item.split("=", 1)[1]
            nested = "{" + ": {".join(rest) + f": {value}" + "}" * len(rest)
            raise DicvdError(f"--set {item!r}: nested settings are a mapping: --set '{stage}.{param}={nested}'")
        if "=" not in item or not _SET_KEY.match(key):
            raise DicvdError(f"--set {item!r}: write it as stage.param=value, {_SET_EXAMPLE}")
        value = item.split("=", 1)[1]
        stage, param = key.split(".", 1)
        if not value.strip():
            raise DicvdError(f"--set {item!r}: no value after '='; {_SET_EXAMPLE}")
        parsed = _yaml(value, f"--set {key}: value {value!r}")
        if param in out.get(stage, {}):
            raise DicvdError(f"--set {key}: given twice ({out[stage][param]!r} and {parsed!r}); give it once")
        out.setdefault(stage, {})[param] = parsed
    return out
