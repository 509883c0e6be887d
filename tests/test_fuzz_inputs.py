"""Property-based tests (Hypothesis) of what users type and feed: the spec, ``--set`` values, DAQ files.

No input may end in anything but a value or a DicvdError: no other exception (a traceback for the
user), no hang (a deadline per example), and no success on garbage that looks like a normal
result (an accepted value is within its rule; an accepted DAQ log holds no bad sample).
Kept short: a modest number of examples each, ~1 min for the file.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import os
from datetime import timedelta

import numpy as np
import pandas as pd
import pytest
import yaml
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from dicvd.errors import DicvdError
from dicvd.ingest.daq import MAX_ABS_SAMPLE, read_daq
from dicvd.spec import load_spec, parse_set, validate_spec
from tests.recorded import make_run, spec_dict

# derandomize: the same examples every run (a stable suite); the deadline catches hangs, not slowness.
# DICVD_FUZZ_EXAMPLES=2000 hunts longer with fresh random examples.
_HUNT = int(os.environ.get("DICVD_FUZZ_EXAMPLES", "0"))
_COMMON = dict(deadline=timedelta(seconds=10), database=None, derandomize=not _HUNT,
               suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
FAST = settings(max_examples=_HUNT or 60, **_COMMON)
SLOW = settings(max_examples=_HUNT // 4 or 15, **_COMMON)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("fuzz"))


@pytest.fixture(scope="module")
def registry():
    from tasks import register_all
    from tasks.stage import product_stages
    register_all()
    return product_stages()   # not the toy stages other tests register in this process


def value_or_error(fn, *args, **kw):
    """``fn(...)``'s value, or None when it raised a DicvdError; any other exception fails the test."""
    try:
        return fn(*args, **kw)
    except DicvdError as e:
        assert str(e), "a DicvdError without a message"
        return None


# ---- the spec --------------------------------------------------------------------------------------------

scalars = (st.none() | st.booleans() | st.integers(min_value=-10**30, max_value=10**30)
           | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
           | st.sampled_from(["s", "km/h", "rpm", "deg", "left", "run01/cam0", "run01/daq.csv", "rising", "..", "/"]))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=3)
                      | st.dictionaries(st.text(max_size=8) | st.sampled_from(["file", "channel", "unit", "name"]),
                                        inner, max_size=3), max_leaves=8)


def _paths(obj, path=()):
    """Every (path, value) in a nested spec."""
    yield path, obj
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        yield from _paths(v, path + (k,))


def _set_at(obj, path, value):
    for k in path[:-1]:
        obj = obj[k]
    obj[path[-1]] = value


def _finite_numbers(obj) -> bool:
    return all(not isinstance(v, float) or math.isfinite(v) for _, v in _paths(obj))


@FAST
@given(data=st.data())
def test_spec_with_any_value_anywhere_is_checked_or_refused(folder, data):
    """One key of a valid spec replaced by anything (or deleted, or a new key added)."""
    spec = spec_dict(folder)
    paths = [p for p, _ in _paths(spec) if p]
    path = data.draw(st.sampled_from(paths), label="path")
    action = data.draw(st.sampled_from(["replace", "delete", "add"]), label="action")
    mutated = copy.deepcopy(spec)
    if action == "replace":
        _set_at(mutated, path, data.draw(values, label="value"))
    elif action == "delete":
        parent = mutated
        for k in path[:-1]:
            parent = parent[k]
        del parent[path[-1]]
    else:
        parent = mutated
        for k in path[:-1]:
            parent = parent[k]
        if not isinstance(parent, dict):
            return
        key = data.draw(st.text(min_size=1, max_size=8), label="key")
        assume(key not in parent)
        parent[key] = data.draw(values, label="value")
    out = value_or_error(validate_spec, mutated, folder)
    if out is not None:
        assert _finite_numbers(out), out
        if action == "add":
            pytest.fail(f"an unknown key {path[:-1]}.{key} was accepted")


@FAST
@given(text=st.text(max_size=300) | st.binary(max_size=300).map(lambda b: b.decode("latin-1")))
def test_spec_file_of_any_text_is_read_or_refused(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("spec") / "campaign.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogateescape")
    value_or_error(load_spec, path)


@FAST
@given(blob=st.binary(max_size=400))
def test_spec_file_of_any_bytes_is_read_or_refused(tmp_path_factory, blob):
    path = tmp_path_factory.mktemp("spec") / "campaign.yaml"
    path.write_bytes(blob)
    value_or_error(load_spec, path)


@FAST
@given(fps=st.floats(allow_nan=True, allow_infinity=True) | st.integers(min_value=-10**400, max_value=10**400)
       | values)
def test_spec_number_that_is_not_a_positive_finite_number_is_refused(folder, fps):
    spec = spec_dict(folder)
    spec["runs"][0]["fps"] = fps
    out = value_or_error(validate_spec, spec, folder)
    try:
        good = not isinstance(fps, bool) and isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0
    except OverflowError:    # an integer beyond any float
        good = False
    assert (out is not None) == good, (fps, out and out["runs"][0]["fps"])


# ---- --set values ----------------------------------------------------------------------------------------


def _merged(registry, sets):
    from tasks.stage import merged_params
    return merged_params({"runs": []}, None, sets)


@FAST
@given(items=st.lists(st.text(max_size=40), max_size=3))
def test_any_set_text_is_parsed_or_refused(registry, items):
    parsed = value_or_error(parse_set, items)
    if parsed is not None:
        value_or_error(_merged, registry, parsed)


def _leaf_fields(cls, rules_of, depth=0):
    """(path, default, rule) of the plain-valued fields of a stage's parameter class, through
    the nested mappings (``track.pose.sampling.min_motion_px``)."""
    from dicvd.params import default_of, nested_class, rule_of
    for f in dataclasses.fields(cls):
        default, r = default_of(f), rule_of(f, rules_of(cls))
        if r is not None and r.nested:
            inner = nested_class(r)
            keep = set(r.only) if r.only is not None else {g.name for g in dataclasses.fields(inner)} - set(r.exclude)
            for path, d, rr in _leaf_fields(inner, rules_of, depth + 1):
                if path[0] in keep:
                    yield (f.name,) + path, d, rr
        elif dataclasses.is_dataclass(default):
            for path, d, rr in _leaf_fields(type(default), rules_of, depth + 1):
                yield (f.name,) + path, d, rr
        else:
            yield (f.name,), default, r


def _rules_of(cls):
    from dicvd.sideslip.params import RULES
    return RULES.get(cls.__name__) if cls.__module__.startswith("dicvd.sideslip") else None


def _within(value, default, r) -> bool:
    """Independent check of an accepted value against its rule."""
    if isinstance(default, bool):
        return isinstance(value, bool)
    if isinstance(default, (int, float)):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return False
        if isinstance(default, int) and not isinstance(value, int):
            return False
        if math.isnan(value):
            return bool(r.nan)
        if not math.isfinite(value):
            return False
        if r.or_zero and value == 0:
            return True
        return ((r.ge is None or value >= r.ge) and (r.gt is None or value > r.gt)
                and (r.le is None or value <= r.le) and (r.lt is None or value < r.lt)
                and (not r.odd or value % 2 == 1))
    if isinstance(default, str):
        return isinstance(value, str) and (not r.choices or value in r.choices)
    return True


def _get(obj, path):
    for k in path:
        obj = obj[k] if isinstance(obj, dict) else getattr(obj, k)
    return obj


def _nest(path, value):
    for k in reversed(path):
        value = {k: value}
    return value


yaml_values = (st.integers(min_value=-10**6, max_value=10**6).map(str)
               | st.floats(allow_nan=True, allow_infinity=True).map(repr)
               | st.sampled_from(["true", "no", "abc", "1e300", "-1", "0", "[1, 2]", "{a: 1}", "~", "''", ".nan",
                                  "0x10", "2001-01-01", "!!binary aGk=", "[1", "'a", "*x", "{", "1.5", "255"])
               | st.text(max_size=10))


@FAST
@given(data=st.data())
def test_any_value_for_any_stage_parameter_is_in_range_or_refused(registry, data):
    """A value for any parameter at any depth: refused, or accepted within the field's rule."""
    from dicvd.params import nested_class, rule_of
    from tasks.stage import parse_params
    stage = data.draw(st.sampled_from(sorted(registry)), label="stage")
    sdef = registry[stage]
    leaves = list(_leaf_fields(sdef.params, _rules_of))
    path, default, r = data.draw(st.sampled_from(leaves), label="field")
    text = data.draw(yaml_values, label="value")
    if len(path) == 1:   # as typed on the command line
        value_or_error(_merged, registry, value_or_error(parse_set, [f"{stage}.{path[0]}={text}"]) or {})
    try:
        value = yaml.safe_load(text)
    except Exception:
        return
    p = value_or_error(parse_params, sdef, {path[0]: _nest(path[1:], value)})
    if p is None:
        return
    if len(path) == 1:
        got = getattr(p, path[0])
    else:    # a nested mapping is kept as given: the method's class built from it holds the value
        outer = next(f for f in dataclasses.fields(sdef.params) if f.name == path[0])
        got = _get(nested_class(rule_of(outer))(**getattr(p, path[0])), path[1:])
    assert _within(got, default, r), (stage, path, text, got)


@FAST
@given(data=st.data())
def test_any_nested_key_is_refused_with_the_valid_ones_or_accepted(registry, data):
    stage = data.draw(st.sampled_from(["track", "estimate"]), label="stage")
    method = data.draw(st.sampled_from(["planar", "pose", "stereo"]), label="method")
    depth = data.draw(st.lists(st.sampled_from(["track", "sampling", "x"]) | st.text(max_size=6), max_size=3))
    key = data.draw(st.text(max_size=12), label="key")
    value = data.draw(values, label="value")
    nested = _nest(tuple(depth) + (key,), value)
    out = value_or_error(_merged, registry, {stage: {method: nested}})
    if out is None:
        return
    from tasks.stage import parse_params
    parse_params(registry[stage], out[stage])     # accepted means it builds


# ---- DAQ readers -----------------------------------------------------------------------------------------

cells = (st.floats(allow_nan=True, allow_infinity=True) | st.integers(min_value=-10**20, max_value=10**20)
         | st.sampled_from(["", "nan", "inf", "-inf", "1e300", "x", "3.4e38", "NaN", " 1", "1,5"]))


def _daq_spec(path, drop=False):
    spec = {"file": str(path), "time": {"channel": "time_s", "unit": "s"},
            "trigger": {"channel": "trig", "threshold": 2.5, "hysteresis": 0.5},
            "channels": {"wheel_speed": {"channel": "rpm", "unit": "rpm"}}}
    if drop:
        spec["bad_samples"] = "drop"
    return spec


def _pulses(n):
    t = np.arange(n) / 1000.0
    trig = np.where((np.arange(n) // 4) % 2 == 1, 5.0, 0.0)
    return t, trig, 300.0 + 0 * t


def _check_log(log, edits, n):
    """A clean file is read as written; an accepted one holds no bad sample."""
    if not any(i < n for i, _, _ in edits):
        assert log is not None and len(log.table) == n and len(log.edges_s) > 0
    if log is not None:
        _assert_clean(log)


def _assert_clean(log):
    """An accepted DAQ log holds no bad sample: a finite trigger, no inf or absurd value anywhere."""
    tab = log.table
    assert np.isfinite(tab["trigger"]).all()
    for c in tab.columns:
        v = tab[c].to_numpy(np.float64)
        assert not np.isinf(v).any() and not (np.abs(v[np.isfinite(v)]) > MAX_ABS_SAMPLE * 10).any(), c
    assert np.all(np.diff(tab["t_s"]) > 0)


@FAST
@given(n=st.integers(8, 40), edits=st.lists(st.tuples(st.integers(0, 39), st.integers(0, 2), cells), max_size=5),
       ragged=st.lists(st.tuples(st.integers(0, 39), st.integers(0, 4)), max_size=2), drop=st.booleans())
def test_csv_daq_with_bad_cells_and_ragged_rows(tmp_path_factory, n, edits, ragged, drop):
    t, trig, rpm = _pulses(n)
    rows = [[repr(float(a)), repr(float(b)), repr(float(c))] for a, b, c in zip(t, trig, rpm)]
    for i, col, v in edits:
        if i < n:
            rows[i][col] = v if isinstance(v, str) else repr(v)
    for i, k in ragged:
        if i < n:
            rows[i] = rows[i][:k] if k < 3 else rows[i] + ["7"] * (k - 3)   # k fields (3: as it was)
    path = tmp_path_factory.mktemp("daq") / "daq.csv"
    path.write_text("time_s,trig,rpm\n" + "\n".join(",".join(r) for r in rows) + "\n")
    log = value_or_error(read_daq, _daq_spec(path, drop))
    changed = any(i < n for i, _, _ in edits) or any(i < n and k != 3 for i, k in ragged)
    if not changed:    # the clean log is read as written
        assert log is not None and len(log.table) == n and not log.dropped and len(log.edges_s) > 0
    if log is not None:
        _assert_clean(log)
        blank = sum(1 for r in rows if not r)   # empty lines: skipped, as by every reader
        if log.dropped:
            assert drop and len(log.table) == n - log.n_dropped - blank


def _columns(n, edits):
    t, trig, rpm = _pulses(n)
    cols = {"time_s": t, "trig": trig.copy(), "rpm": rpm.copy()}
    for i, col, v in edits:
        if i < n and isinstance(v, float):
            cols[["time_s", "trig", "rpm"][col]][i] = v
    return cols


float_edits = st.lists(st.tuples(st.integers(0, 39), st.integers(0, 2),
                                 st.floats(allow_nan=True, allow_infinity=True)), max_size=4)


@FAST
@given(n=st.integers(8, 40), edits=float_edits, drop=st.booleans())
def test_parquet_daq_with_bad_values(tmp_path_factory, n, edits, drop):
    path = tmp_path_factory.mktemp("daq") / "daq.parquet"
    pd.DataFrame(_columns(n, edits)).to_parquet(path)
    _check_log(value_or_error(read_daq, _daq_spec(path, drop)), edits, n)


@SLOW
@given(n=st.integers(8, 40), edits=float_edits, drop=st.booleans())
def test_tdms_daq_with_bad_values(tmp_path_factory, n, edits, drop):
    from nptdms import ChannelObject, TdmsWriter
    path = tmp_path_factory.mktemp("daq") / "daq.tdms"
    with TdmsWriter(path) as w:
        w.write_segment([ChannelObject("g", k, v) for k, v in _columns(n, edits).items()])
    _check_log(value_or_error(read_daq, _daq_spec(path, drop)), edits, n)


@SLOW
@given(n=st.integers(8, 40), edits=float_edits, drop=st.booleans())
def test_mdf4_daq_with_bad_values(tmp_path_factory, n, edits, drop):
    from asammdf import MDF, Signal
    cols = _columns(n, edits)
    path = tmp_path_factory.mktemp("daq") / "daq.mf4"
    ts = np.arange(n) / 1000.0
    mdf = MDF(version="4.10")
    mdf.append([Signal(cols[k], ts, name=k, unit="V" if k == "trig" else "") for k in cols])
    mdf.save(path, overwrite=True)
    mdf.close()
    _check_log(value_or_error(read_daq, _daq_spec(path, drop)), edits, n)


@FAST
@given(blob=st.binary(max_size=600), suffix=st.sampled_from([".csv", ".parquet", ".mf4", ".tdms"]))
def test_daq_file_of_any_bytes_is_refused(tmp_path_factory, blob, suffix):
    path = tmp_path_factory.mktemp("daq") / f"daq{suffix}"
    path.write_bytes(blob)
    assert value_or_error(read_daq, _daq_spec(path)) is None


# ---- reference-sensor readers: the DAQ's rule for bad samples ---------------------------------------------

def _ref_spec(path, drop=False):
    spec = {"file": str(path), "time": {"channel": "t", "unit": "s"}, "clock_offset_s": -0.5,
            "channels": {"speed": {"channel": "v", "unit": "km/h"}, "slip_angle": {"channel": "angle", "unit": "deg"}}}
    if drop:
        spec["bad_samples"] = "drop"
    return spec


def _assert_clean_reference(ref):
    """An accepted reference log holds no infinite or absurd value, and its time increases (the
    sensor's strictly; on the DAQ clock, offset added, times 1e-20 s apart may round together)."""
    tab = ref.table
    for c in tab.columns:
        v = tab[c].to_numpy(np.float64)
        assert not np.isinf(v).any() and not (np.abs(v[np.isfinite(v)]) > MAX_ABS_SAMPLE * 10).any(), c
    assert np.all(np.diff(tab["t_sensor_s"]) > 0) and np.all(np.diff(tab["t_s"]) >= 0)


@FAST
@given(n=st.integers(4, 40), edits=st.lists(st.tuples(st.integers(0, 39), st.integers(0, 2), cells), max_size=5),
       ragged=st.lists(st.tuples(st.integers(0, 39), st.integers(0, 4)), max_size=2), drop=st.booleans())
def test_csv_reference_with_bad_cells_and_ragged_rows(tmp_path_factory, n, edits, ragged, drop):
    from dicvd.ingest.reference import read_reference
    t = np.arange(n) / 100.0
    rows = [[repr(float(a)), repr(50.0 + i), repr(0.1 * i)] for i, a in enumerate(t)]
    for i, col, v in edits:
        if i < n:
            rows[i][col] = v if isinstance(v, str) else repr(v)
    for i, k in ragged:
        if i < n:
            rows[i] = rows[i][:k] if k < 3 else rows[i] + ["7"] * (k - 3)
    path = tmp_path_factory.mktemp("ref") / "correvit.csv"
    path.write_text("t,v,angle\n" + "\n".join(",".join(r) for r in rows) + "\n")
    ref = value_or_error(read_reference, "correvit", _ref_spec(path, drop))
    changed = any(i < n for i, _, _ in edits) or any(i < n and k != 3 for i, k in ragged)
    if not changed:    # the clean file is read as written
        assert ref is not None and len(ref.table) == n and not ref.dropped
        assert np.allclose(ref.table["t_s"], t - 0.5) and np.allclose(ref.table["speed_m_s"], (50.0 + np.arange(n)) / 3.6)
    if ref is not None:
        _assert_clean_reference(ref)
        blank = sum(1 for r in rows if not r)
        if ref.dropped:
            assert drop and len(ref.table) == n - ref.n_dropped - blank


@FAST
@given(n=st.integers(4, 40), edits=float_edits, drop=st.booleans())
def test_parquet_reference_with_bad_values(tmp_path_factory, n, edits, drop):
    from dicvd.ingest.reference import read_reference
    cols = {"t": np.arange(n) / 100.0, "v": 50.0 + np.arange(n), "angle": 0.1 * np.arange(n)}
    for i, col, v in edits:
        if i < n:
            cols[["t", "v", "angle"][col]][i] = v
    path = tmp_path_factory.mktemp("ref") / "correvit.parquet"
    pd.DataFrame(cols).to_parquet(path)
    ref = value_or_error(read_reference, "correvit", _ref_spec(path, drop))
    if not any(i < n for i, _, _ in edits):
        assert ref is not None and len(ref.table) == n and not ref.dropped
    if ref is not None:
        _assert_clean_reference(ref)
        if ref.dropped:
            assert drop and len(ref.table) == n - ref.n_dropped


def test_reference_inf_and_huge_values_are_counted_and_refused_or_dropped(tmp_path):
    """The DAQ's rule for a reference file: counted and refused naming the key, or left out with drop."""
    from dicvd.ingest.reference import read_reference
    path = tmp_path / "correvit.csv"
    path.write_text("t,v,angle\n0.0,50,0.1\n0.01,inf,0.2\n0.02,52,1e300\n0.03,53,0.4\n")
    with pytest.raises(DicvdError, match=r"reference\.correvit: correvit\.csv: 2 bad samples: channel 'v': 1 "
                                         r"infinite \(row 1\); channel 'angle': 1 beyond 1e\+15 .*"
                                         r"reference\.correvit\.bad_samples: drop"):
        read_reference("correvit", _ref_spec(path), what="reference.correvit")
    ref = read_reference("correvit", _ref_spec(path, drop=True), what="reference.correvit")
    assert ref.table["t_sensor_s"].tolist() == [0.0, 0.03] and ref.n_dropped == 2 and "2 bad samples" in ref.dropped


def test_reference_bad_samples_key_is_checked_in_the_spec(folder):
    spec = spec_dict(folder)
    refs = spec["runs"][0].get("reference") or {}
    assert refs, "the recorded test run has a reference sensor"
    sensor = next(iter(refs))
    refs[sensor]["bad_samples"] = "drop"
    assert validate_spec(copy.deepcopy(spec), folder)["runs"][0]["reference"][sensor]["bad_samples"] == "drop"
    refs[sensor]["bad_samples"] = "ignore"
    with pytest.raises(DicvdError, match=rf"runs\[0\]\.reference\.{sensor}\.bad_samples: 'ignore'"):
        validate_spec(spec, folder)


@FAST
@given(blob=st.binary(max_size=600), suffix=st.sampled_from([".csv", ".parquet", ".mf4", ".tdms"]))
def test_reference_file_of_any_bytes_is_refused(tmp_path_factory, blob, suffix):
    from dicvd.ingest.reference import read_reference
    path = tmp_path_factory.mktemp("ref") / f"correvit{suffix}"
    path.write_bytes(blob)
    assert value_or_error(read_reference, "correvit", _ref_spec(path)) is None
