"""Stage parameters and run inputs are checked before any work, through the CLI as a user runs it.

Every refusal is one ``dicvd: error:`` line naming the key and the value, and the store is left
as it was (issue 12, "Parameters and inputs validated before any work"; issue 17's nested keys).
"""
from __future__ import annotations

import dataclasses
import re
import shlex

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml

from dicvd.errors import DicvdError
from tests.helpers import REPO, run_cli
from tests.recorded import make_run, spec_dict, write_spec
from tests.test_store import snapshot


@pytest.fixture
def tiny(tmp_path):
    make_run(tmp_path)
    return tmp_path, write_spec(tmp_path)


def refused(store_root, *args) -> str:
    """Run the CLI; assert exit 2, one error line, no traceback and an unchanged store."""
    store_root.mkdir(parents=True, exist_ok=True)
    before = snapshot(store_root)
    r = run_cli(*args, store=store_root)
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
    assert len(lines) == 1, r.output
    assert snapshot(store_root) == before, "a refused command changed the store"
    return lines[0]


# --set on `dicvd campaign run`: (the --set item, what the message must say)
SET_CASES = [
    ("ingest.chunk_frames=0", "--set ingest.chunk_frames: must be an integer >= 1, got 0"),
    ("ingest.chunk_frames=100000", "ingest.chunk_frames: must be an integer <= 4096, got 100000"),
    ("ingest.workers=-1", "ingest.workers: must be an integer >= 1, got -1"),
    ("ingest.compressor=gzip", "ingest.compressor: must be one of ['lz4', 'zstd', 'none'], got 'gzip'"),
    ("report.max_channels=-1", "report.max_channels: must be an integer >= 1, got -1"),
    ("compare.max_lag_s=-1", "compare.max_lag_s: must be a number > 0, got -1"),
    ("compare.max_lag_s=1e300", "compare.max_lag_s: must be a number <= 10, got '1e300'"),
    ("compare.max_lag_s=.inf", "compare.max_lag_s: must be a finite number, got inf"),
    ("compare.estimate_lag=maybe", "compare.estimate_lag: expected true or false, got 'maybe'"),
    ("track.planar=5", "track.planar: expected a mapping of PlanarParams fields"),
    ("estimate.offset_t0_s=abc", "estimate.offset_t0_s: expected a number, got 'abc'"),
    ("estimate.offset_t0_s=1", "estimate.offset_t1_s: missing: offset_t0_s is given"),
    ("calibrate.alpha=2", "calibrate.alpha: must be a number <= 1, got 2"),
    ("calibrate.min_views=1.5", "calibrate.min_views: expected an integer, got 1.5"),
    # nested method settings, at every depth (issue 17)
    ("estimate.pose={bogus: 1}", "estimate.pose: unknown field 'bogus'"),
    ("estimate.pose={threshold_px: -1}", "estimate.pose.threshold_px: must be a number > 0, got -1"),
    ("estimate.pose={track: {max_features: 90}}",
     "estimate.pose: 'track' is not set here: tracking settings belong to the track stage "
     "(--set 'track.pose={sampling: {...}}')"),
    ("track.pose={threshold_px: 1}", "track.pose: unknown field 'threshold_px'"),
    ("track.pose={sampling: {min_motion: 3}}",
     "track.pose.sampling: unknown field 'min_motion'; did you mean 'min_motion_px'"),
    ("track.stereo={track: {max_features: 0}}", "track.stereo.track.max_features: must be an integer >= 1, got 0"),
    ("track.planar={track: {win_size_px: 16}}", "track.planar.track.win_size_px: must be an odd integer"),
    ("track.planar={sampling: {min_motion_px: .nan}}", "track.planar.sampling.min_motion_px: must be a finite"),
    ("track.planar={sampling: 3}", "track.planar.sampling: expected a mapping of SamplingParams fields, got 3"),
    # the syntax
    ("report.max_channels=[1", "--set report.max_channels: value '[1' is not valid YAML"),
    ("report.max_channels=", "no value after '='"),
    ("report=3", "write it as stage.param=value"),
    ("track.pose.sampling.min_motion_px=40",
     "nested settings are a mapping: --set 'track.pose={sampling: {min_motion_px: 40}}'"),
]


@pytest.mark.parametrize("item, says", SET_CASES, ids=[c[0] for c in SET_CASES])
def test_bad_set_refused_before_any_work(tiny, store_root, item, says):
    folder, spec = tiny
    msg = refused(store_root, "campaign", "run", spec, "--set", item)
    assert says in msg, msg
    assert not (store_root / "campaigns").exists()


def test_nested_unknown_key_lists_the_valid_ones(tiny, store_root):
    folder, spec = tiny
    msg = refused(store_root, "campaign", "run", spec, "--set", "estimate.pose={bogus: 1}")
    assert "threshold_px" in msg and "min_inliers" in msg
    msg = refused(store_root, "campaign", "run", spec, "--set", "track.pose={sampling: {bogus: 1}}")
    assert "min_motion_px" in msg and "max_hold_s" in msg


def test_bad_set_on_a_stored_campaign_refused(tiny, store_root):
    """`dicvd run` on a campaign in the store: same checks, same messages, store unchanged."""
    from dicvd.spec import load_spec
    from storage.store import Store
    folder, spec = tiny
    Store(store_root).save_spec(load_spec(spec))
    assert "ingest.chunk_frames: must be an integer >= 1, got 0" in refused(
        store_root, "run", "tiny", "run01", "--set", "ingest.chunk_frames=0")
    assert "track.planar: expected a mapping" in refused(store_root, "run", "tiny", "run01", "--set", "track.planar=5")
    assert "estimate.pose: unknown field 'bogus'" in refused(
        store_root, "run", "tiny", "run01", "--set", "estimate.pose={bogus: 1}")


@pytest.mark.parametrize("where, says", [
    ("defaults", "defaults.ingest.chunk_frames: must be an integer >= 1, got 0"),
    ("run", "runs[0].params.ingest.chunk_frames: must be an integer >= 1, got 0"),
])
def test_bad_params_in_the_spec_name_where_they_were_given(tiny, store_root, where, says):
    folder, _ = tiny
    s = spec_dict(folder)
    if where == "defaults":
        s["defaults"] = {"ingest": {"chunk_frames": 0}}
    else:
        s["runs"][0]["params"] = {"ingest": {"chunk_frames": 0}}
    msg = refused(store_root, "campaign", "run", write_spec(folder, s))
    assert says in msg, msg


def test_chunk_buffer_is_estimated_against_the_limit(tmp_path, store_root):
    """4096 x 4096 16-bit frames: 32 frames per chunk need 1 GiB, refused before any work."""
    make_run(tmp_path)
    cam = tmp_path / "run01" / "cam0"
    for p in cam.iterdir():
        p.unlink()
    for i in range(2):
        cv2.imwrite(str(cam / f"{i:06d}.png"), np.zeros((4096, 4096), np.uint16))
    spec = write_spec(tmp_path)
    msg = refused(store_root, "campaign", "run", spec, "--set", "ingest.chunk_frames=33")
    assert "ingest.chunk_frames: 33 frames of 4096x4096 uint16 (frames.left) need 1.0 GiB" in msg, msg
    assert "use at most 32" in msg
    msg = refused(store_root, "campaign", "run", spec, "--set", "ingest.workers=9")
    assert "ingest.workers: 9 x 4 frames of 4096x4096 uint16 (frames.left) need 1.1 GiB" in msg, msg
    from dicvd.spec import load_spec
    from tasks.stage import merged_params
    merged_params(load_spec(spec), load_spec(spec)["runs"][0], {"ingest": {"chunk_frames": 32}}, sizes=True)


def test_frame_writer_refuses_an_empty_chunk_instead_of_looping(tmp_path):
    from storage.frames import FrameStoreConfig
    for bad in (0, -3, 2.5, True):
        with pytest.raises(DicvdError, match="chunk_frames"):
            FrameStoreConfig(chunk_frames=bad)


def test_binary_file_as_spec_is_refused(tmp_path, store_root):
    spec = tmp_path / "campaign.yaml"
    spec.write_bytes(bytes(range(256)) * 4)
    assert "is not a text file" in refused(store_root, "campaign", "run", spec)
    spec.write_bytes(b"campaign: x\x00\nruns: []\n")
    assert "is not a text file" in refused(store_root, "campaign", "run", spec)
    spec.write_text("campaign: [unclosed\n")
    assert "is not valid YAML" in refused(store_root, "campaign", "run", spec)


@pytest.mark.parametrize("mutate, says", [
    (lambda s: s["runs"][0].update(fps=float("inf")), "runs[0].fps: must be a finite number, got inf"),
    (lambda s: s["runs"][0].update(fps=float("nan")), "runs[0].fps: must be a finite number, got nan"),
    (lambda s: s["runs"][0]["daq"]["trigger"].update(threshold=float("nan")), "runs[0].daq.trigger.threshold"),
    (lambda s: s["runs"][0]["daq"].update(bad_samples="ignore"), "runs[0].daq.bad_samples: 'ignore'"),
    (lambda s: s["runs"][0]["daq"]["trigger"].update(debounce_samples=2.5),
     "runs[0].daq.trigger.debounce_samples: expected an integer, got 2.5"),
    (lambda s: s["runs"][0]["daq"]["trigger"].update(edge="up"),
     "runs[0].daq.trigger.edge: must be one of ['rising', 'falling'], got 'up'"),
    (lambda s: s["runs"][0]["daq"]["trigger"].update(channel=3), "runs[0].daq.trigger.channel: expected a channel"),
    (lambda s: s["runs"][0]["daq"]["channels"]["wheel_speed"].update(unit=["rpm"]),
     "runs[0].daq.channels.wheel_speed.unit: unit ['rpm'] is not one dicvd knows"),
    (lambda s: s["runs"][0].update(measurements={"sideslip": {"methods": "pose"}}),
     "runs[0].measurements.sideslip.methods: expected a list"),
    (lambda s: s["runs"][0].update(measurements={"sideslip": {"methods": ["pose", "planer"]}}),
     "runs[0].measurements.sideslip.methods[1]: 'planer' unknown"),
    (lambda s: s["runs"][0].update(measurements={"sideslip": {"segments": [{"setpoint_deg": 2, "t_start_s": 1,
                                                                           "t_end_s": 0.5}]}}),
     "runs[0].measurements.sideslip.segments[0].t_end_s: must be after t_start_s"),
    (lambda s: s["runs"][0].update(measurements={"sideslip": [1]}), "runs[0].measurements.sideslip: expected a mapping"),
    (lambda s: s.update(store=3), "store: expected the store's path"),
    (lambda s: s.update(description={"a": 1}), "description: expected a text"),
])
def test_bad_spec_values_refused(tiny, store_root, mutate, says):
    folder, _ = tiny
    s = spec_dict(folder)
    mutate(s)
    msg = refused(store_root, "campaign", "run", write_spec(folder, s))
    assert says in msg, msg


def test_unknown_run_for_the_run_deployment_is_named(tiny, store_root):
    from dicvd.spec import load_spec
    from flows.run import run_flow, run_stored
    from storage.store import Store
    folder, spec = tiny
    Store(store_root).save_spec(load_spec(spec))
    before = snapshot(store_root)
    with pytest.raises(DicvdError, match=r"campaign 'tiny' has no run 'nope'; runs: \['run01'\]"):
        run_stored.fn("tiny", "nope", store_root=str(store_root))
    with pytest.raises(DicvdError, match="has no run 'nope'"):
        run_flow.fn(str(store_root), load_spec(spec), "nope")
    with pytest.raises(DicvdError, match="--set ingest.workers: must be an integer >= 1, got 0"):
        run_stored.fn("tiny", "run01", store_root=str(store_root), sets={"ingest": {"workers": 0}})
    assert snapshot(store_root) == before


# ---- every parameter has a rule, the defaults keep to it ------------------------------------------------


def _classes():
    """Every registered stage's parameter class and the nested classes its fields hold."""
    from dicvd.params import nested_class, rule_of
    from tasks import register_all
    from tasks.stage import product_stages
    register_all()
    seen, todo = {}, [(f"{name}", sdef.params) for name, sdef in product_stages().items()]
    while todo:
        where, cls = todo.pop()
        if cls in seen.values():
            continue
        seen[where] = cls
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            r = rule_of(f, _rules_of(cls))
            if dataclasses.is_dataclass(default):
                todo.append((f"{where}.{f.name}", type(default)))
            elif r is not None and r.nested:
                todo.append((f"{where}.{f.name}", nested_class(r)))
    return seen


def _rules_of(cls):
    from dicvd.sideslip.params import RULES
    return RULES.get(cls.__name__) if cls.__module__.startswith("dicvd.sideslip") else None


def test_every_stage_parameter_has_a_rule_and_its_default_keeps_it():
    from dicvd.params import rule_of
    classes = _classes()
    names = {cls.__name__ for cls in classes.values()}
    assert {"IngestParams", "TrackStageParams", "TrackParams", "SamplingParams", "StereoParams"} <= names, names
    missing = [f"{where}.{f.name}" for where, cls in classes.items() for f in dataclasses.fields(cls)
               if rule_of(f, _rules_of(cls)) is None]
    assert not missing, f"parameters without a rule: {missing}"
    for cls in classes.values():
        cls()                   # the defaults are within their own rules


def test_side_slip_rules_name_only_existing_fields():
    import dicvd.sideslip as ss
    from dicvd.sideslip.params import RULES
    from dicvd.spec import SIDESLIP_METHODS
    classes = {c.__name__: c for c in (ss.TrackParams, ss.SamplingParams, ss.PlanarParams, ss.PoseParams,
                                       ss.StereoParams, ss.CompareParams)}
    assert set(RULES) == set(classes)
    for name, rules in RULES.items():
        assert set(rules) == {f.name for f in dataclasses.fields(classes[name])}, name
    assert SIDESLIP_METHODS == ss.METHODS


def test_library_messages_name_the_class_and_field():
    import dicvd.sideslip as ss
    with pytest.raises(DicvdError, match=r"PoseParams.track.max_features: must be an integer >= 1, got 0"):
        ss.PoseParams(track={"max_features": 0})
    with pytest.raises(DicvdError, match=r"PoseParams.sampling: unknown field 'bogus'"):
        ss.PoseParams(sampling={"bogus": 1})
    with pytest.raises(DicvdError, match=r"CompareParams.max_lag_s: must be a number <= 10, got 1e\+300"):
        ss.CompareParams(max_lag_s=1e300)


# ---- the examples the user is given ----------------------------------------------------------------------


def _check_sets(items):
    from dicvd.spec import parse_set
    from tasks import register_all
    from tasks.stage import merged_params
    register_all()
    merged_params({"runs": []}, None, parse_set(items))


def test_set_examples_in_help_and_readme_are_accepted():
    helps = [run_cli("run", "--help").output, run_cli("campaign", "run", "--help").output]
    examples = []
    for h in helps:
        text = " ".join(h.split())
        examples += re.findall(r"e\.g\. (\S+=\S+?)(?: or|\.\s|\)|$)", text)
        examples += re.findall(r"'([a-z]+\.[a-z_]+=\{[^']*\})'", text)
    assert len(examples) >= 4, helps
    readme = (REPO / "README.md").read_text()
    commands = [[item] for item in examples]
    for line in re.findall(r"^`?(?:\d\. .*`)?(dicvd (?:run|campaign run) [A-Za-z][^`\n]*)", readme, re.M):
        words = shlex.split(line.split("#")[0])
        commands.append([words[i + 1] for i, w in enumerate(words[:-1]) if w == "--set"])
    flat = [item for c in commands for item in c]
    assert "estimate.pose={threshold_px: 0.8}" in flat and "report.max_channels=3" in flat, flat
    assert "estimate.offset_t1_s=2.0" in flat
    for items in commands:   # the items of one command together
        _check_sets(items)
    # the spec's own parameter example
    spec = yaml.safe_load((REPO / "docs" / "campaign-spec.example.yaml").read_text())
    from tasks.stage import merged_params
    merged_params(spec, spec["runs"][0], None)


def test_readme_parameter_table_is_the_registry():
    """The README's table of stage parameters is generated from the rules (tasks.stage.parameter_table)."""
    from tasks.stage import parameter_table
    assert parameter_table() in (REPO / "README.md").read_text()
    assert parameter_table(nested=True) in (REPO / "docs" / "parameters.md").read_text()


# ---- DAQ files with bad samples --------------------------------------------------------------------------


def _daq_with(folder, edit):
    path = folder / "run01" / "daq.csv"
    text = path.read_text().splitlines()
    edit(text)
    path.write_text("\n".join(text) + "\n")


@pytest.mark.parametrize("edit, says", [
    (lambda t: t.__setitem__(30, "0.0145,inf,300"), "channel 'trigger_V': 1 infinite (row 29)"),
    (lambda t: t.__setitem__(30, "0.0145,,300"), "channel 'trigger_V': 1 empty (row 29)"),
    (lambda t: t.__setitem__(30, "0.0145,1e300,300"), "channel 'trigger_V': 1 beyond 1e+15 (row 29: 1e+300)"),
    (lambda t: t.__setitem__(30, "0.0145,0.0,-inf"), "channel 'wheel_rpm': 1 infinite (row 29)"),
    (lambda t: t.__setitem__(30, "0.0145,0.0"), "1 ragged row(s) with more or fewer fields than the header "
                                                "(first at line 31"),
    (lambda t: t.__setitem__(30, "0.0145,0.0,300,7"), "1 ragged row(s)"),
])
def test_daq_bad_samples_refused_with_their_count(prefect, tiny, store_root, edit, says):
    from storage.store import Store
    folder, spec = tiny
    _daq_with(folder, edit)
    store_root.mkdir()
    r = run_cli("campaign", "run", spec, store=store_root)
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    # the campaign's list of failed runs names the run, the stage and the bad samples
    line = next(ln for ln in r.output.splitlines() if "daq: daq.csv: 1 bad sample: " in ln)
    assert line.split()[:2] == ["run01", "ingest"] and says in line, r.output
    assert "daq.bad_samples: drop" in line
    store = Store(store_root)
    assert store.manifest("tiny", "run01", "ingest", missing_ok=True) is None


def test_daq_bad_samples_accepted_by_key_are_dropped_and_counted(prefect, tiny, store_root):
    from storage.store import Store
    from storage.tables import read_table
    folder, _ = tiny
    n_rows = len(pd.read_csv(folder / "run01" / "daq.csv"))
    _daq_with(folder, lambda t: (t.__setitem__(30, "0.0145,,300"), t.__setitem__(36, "0.0175,0.0")))
    s = spec_dict(folder)
    s["runs"][0]["daq"]["bad_samples"] = "drop"
    r = run_cli("campaign", "run", write_spec(folder, s), store=store_root, env={"DICVD_PROGRESS": "1"})
    assert r.exit_code == 0, r.output
    assert "run01: daq: 2 rows dropped (2 bad samples: channel 'trigger_V': 1 empty (row 29)" in r.output
    store = Store(store_root)
    daq = read_table(store.run_dir("tiny", "run01") / "daq.parquet")
    assert len(daq) == n_rows - 2 and np.isfinite(daq["trigger"]).all()
    summary = store.manifest("tiny", "run01", "ingest")
    import json
    s = json.loads((store.stage_dir("tiny", "run01", "ingest") / "summary.json").read_text())
    assert s["daq_dropped"].startswith("2 rows: 2 bad samples"), summary
