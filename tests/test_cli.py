"""The dicvd command end to end on a tiny recorded run: campaign run, run, ls, show, bad input."""
from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from tests.helpers import run_cli
from storage.frames import FrameStore
from storage.store import Store
from storage.tables import read_table
from tests.recorded import EDGE_S, FPS, N_FRAMES, make_run, spec_dict, write_spec
from tests.test_store import snapshot


@pytest.fixture
def tiny(tmp_path):
    make_run(tmp_path)
    return tmp_path, write_spec(tmp_path)


def test_campaign_run_ingests_and_reports(prefect, tiny, store_root):
    folder, spec = tiny
    r = run_cli("campaign", "run", spec, store=store_root)
    assert r.exit_code == 0, r.output
    store = Store(store_root)
    fs = FrameStore(store.run_dir("tiny", "run01") / "frames.zarr")   # the run-level link
    assert fs.n_frames("left") == N_FRAMES
    t = fs.meta("left")["t_daq_s"]
    np.testing.assert_allclose(t, EDGE_S + np.arange(N_FRAMES) / FPS, atol=1e-9)  # edge per frame
    daq = read_table(store.run_dir("tiny", "run01") / "daq.parquet")
    assert "wheel_speed_deg_s" in daq.columns and daq.attrs["units"]["wheel_speed_deg_s"] == "deg/s"
    np.testing.assert_allclose(daq["wheel_speed_deg_s"], 1800.0)          # 300 rpm
    ref = read_table(store.run_dir("tiny", "run01") / "reference" / "correvit.parquet")
    np.testing.assert_allclose(ref["speed_m_s"], 10.0)                     # 36 km/h
    np.testing.assert_allclose(ref["t_s"] - ref["t_sensor_s"], 0.01)       # stated clock offset
    assert (store.stage_dir("tiny", "run01", "report") / "report.html").stat().st_size > 1000
    # second time: all Cached
    r = run_cli("campaign", "run", spec, store=store_root)
    assert r.exit_code == 0 and r.output.count("Cached") == 3, r.output
    # ls shows stages with cache state, timings and sizes
    r = run_cli("ls", "tiny", store=store_root)
    assert r.exit_code == 0
    lines = [ln.split() for ln in r.output.splitlines()[1:]]
    assert [(ln[0], ln[1], ln[2], ln[3]) for ln in lines] == [
        ("_rig", "calibrate", "complete", "fresh"), ("run01", "ingest", "complete", "fresh"),
        ("run01", "report", "complete", "fresh")]
    r = run_cli("show", "tiny", "run01", "ingest", store=store_root)
    assert r.exit_code == 0 and "tiny/run01 ingest: complete" in r.output and "speed_m_s" in r.output


def test_run_with_set_and_force(prefect, tiny, store_root):
    folder, spec = tiny
    assert run_cli("campaign", "run", spec, store=store_root).exit_code == 0
    store = Store(store_root)
    ingest_fp = store.manifest("tiny", "run01", "ingest")["fingerprint"]
    r = run_cli("run", "tiny", "run01", "--set", "report.max_channels=2", store=store_root)
    assert r.exit_code == 0, r.output
    assert "ingest       Cached" in r.output and "report       Completed" in r.output
    assert store.manifest("tiny", "run01", "report")["params"] == {"max_channels": 2}
    r = run_cli("run", "tiny", "run01", "--stage", "report", "--force", store=store_root)
    assert r.exit_code == 0, r.output
    assert "ingest       Stored" in r.output and "report       Completed" in r.output
    r = run_cli("run", "tiny", "run01", "--stage", "ingest", "--force", store=store_root)
    assert "ingest       Completed" in r.output and "report       Completed" in r.output
    assert "calibrate    Stored" in r.output
    assert store.manifest("tiny", "run01", "ingest")["fingerprint"] == ingest_fp
    # a changed source file invalidates ingest
    (folder / "run01" / "correvit.csv").write_text((folder / "run01" / "correvit.csv").read_text())
    r = run_cli("run", "tiny", "run01", store=store_root)
    assert "ingest       Completed" in r.output


def bad(store_root, *args):
    store_root.mkdir(parents=True, exist_ok=True)
    before = snapshot(store_root)
    r = run_cli(*args, store=store_root)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
    assert len(lines) == 1, r.output
    assert snapshot(store_root) == before, "a refused command changed the store"
    return lines[0]


def test_bad_cli_input_is_one_line_naming_the_input(prefect, tiny, store_root, tmp_path):
    folder, spec = tiny
    assert run_cli("campaign", "run", spec, store=store_root).exit_code == 0
    assert "'x/y' is not allowed" in bad(store_root, "run", "x/y", "run01")
    assert "'..' is not allowed" in bad(store_root, "run", "tiny", "..")
    assert "no run 'run02'" in bad(store_root, "run", "tiny", "run02")
    assert "no campaign 'nope'" in bad(store_root, "run", "nope", "run01")
    msg = bad(store_root, "run", "tiny", "run01", "--set", "report.bogus=1")
    assert "'report' has no parameter 'bogus'" in msg and "max_channels" in msg
    assert "stage 'trak', which does not exist" in bad(store_root, "run", "tiny", "run01", "--set", "trak.x=1")
    assert "stage.param=value" in bad(store_root, "run", "tiny", "run01", "--set", "nodot")
    assert "--stage 'bogus'" in bad(store_root, "run", "tiny", "run01", "--stage", "bogus")
    # a corrupted manifest of an upstream stage, when starting downstream of it
    m = Store(store_root).stage_dir("tiny", "run01", "ingest") / "manifest.json"
    m.write_text("{")
    assert "manifest.json: corrupted manifest" in bad(store_root, "run", "tiny", "run01", "--stage", "report")
    # a store path that is a file
    f = tmp_path / "afile"
    f.write_text("x")
    r = run_cli("ls", store=f)
    assert r.exit_code == 2 and "is a file" in r.output


def test_missing_upstream_artifact(prefect, tiny, store_root):
    folder, spec = tiny
    assert run_cli("campaign", "run", spec, store=store_root).exit_code == 0
    import os
    os.unlink(Store(store_root).stage_dir("tiny", "run01", "ingest"))
    msg = bad(store_root, "run", "tiny", "run01", "--stage", "report")
    assert "stage 'ingest' has no artifact" in msg


@pytest.mark.parametrize("mutate, key", [
    (lambda s: s["runs"][0]["daq"]["trigger"].update(treshold=2.5), "runs[0].daq.trigger.treshold"),
    (lambda s: s["runs"][0].update(frame={}), "runs[0].frame"),
    (lambda s: s["runs"][0]["daq"].update(file="run01/nope.csv"), "runs[0].daq.file"),
    (lambda s: s["runs"][0]["frames"]["left"].update(images="run01/none"), "runs[0].frames.left.images"),
    (lambda s: s["runs"][0]["reference"]["correvit"]["channels"]["speed"].update(unit="kmh"),
     "runs[0].reference.correvit.channels.speed.unit"),
    (lambda s: s["runs"][0]["reference"]["correvit"]["channels"]["speed"].update(unit="deg"),
     "runs[0].reference.correvit.channels.speed.unit"),
    (lambda s: s.update(campaign="a/b"), "campaign"),
    (lambda s: s["runs"].append(copy.deepcopy(s["runs"][0])), "runs"),
])
def test_bad_spec_refused_before_any_work(tiny, store_root, mutate, key):
    folder, _ = tiny
    spec = spec_dict(folder)
    mutate(spec)
    path = write_spec(folder, spec)
    msg = bad(store_root, "campaign", "run", path)
    assert f": {key}:" in msg, msg
    assert not (store_root / "campaigns").exists()


@pytest.mark.parametrize("args", [["--set", "estimate.pose={bogus: 1}"], ["--force", "nostage"], ["--run", "nope"]])
def test_refused_options_leave_a_new_store_uncreated(tiny, tmp_path, args):
    """A refusal before any work on a store that did not exist leaves no store behind."""
    folder, spec = tiny
    store = tmp_path / "brand-new"
    r = run_cli("campaign", "run", spec, *args, store=store)
    assert r.exit_code == 2 and "dicvd: error:" in r.output, r.output
    assert not store.exists(), sorted(p.name for p in store.rglob("*"))


@pytest.mark.parametrize("key, value", [("cols", 8.5), ("rows", 2.5), ("cols", "9")])
def test_calibration_target_size_that_is_not_an_integer_is_refused(tiny, store_root, key, value):
    """cols/rows were truncated by int(): 2.5 became 2, a different target than the user has."""
    folder, _ = tiny
    (folder / "calib" / "left").mkdir(parents=True)
    spec = spec_dict(folder)
    target = {"type": "chessboard", "cols": 9, "rows": 6, "square_mm": 25.0}
    target[key] = value
    spec["rig"] = {"calibration": {"images": {"left": "calib/left"}, "target": target}}
    msg = bad(store_root, "campaign", "run", write_spec(folder, spec))
    assert f": rig.calibration.target.{key}: expected an integer, got {value!r}" in msg, msg
    assert not (store_root / "campaigns").exists()


def test_bad_recorded_data_refused_and_store_unchanged(prefect, tiny, store_root):
    folder, spec = tiny
    (folder / "run01" / "cam0" / "000005.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    store_root.mkdir()
    r = run_cli("campaign", "run", spec, store=store_root)
    assert r.exit_code == 2 and "000005.png" in r.output, r.output
    store = Store(store_root)
    assert store.manifest("tiny", "run01", "ingest", missing_ok=True) is None
    versions = store.run_dir("tiny", "run01") / "stages" / ".versions"
    assert not versions.exists() or not any(versions.iterdir())


def _corrupt_image(folder):
    (folder / "000005.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    return "000005.png"


def _bad_daq(folder):
    (folder.parent / "daq.csv").write_text("time_s,trigger_V,wheel_rpm\n0.0,0.0\nnot,a,number\n")
    return "daq.csv"


@pytest.mark.parametrize("spoil", [_corrupt_image, _bad_daq])
def test_refused_spec_leaves_the_stored_spec_as_it_was(prefect, tiny, store_root, spoil):
    """Issue 11: a spec refused at ingest replaced spec.json, so `ls` said stale and `dicvd run` read the bad inputs."""
    import shutil
    folder, path = tiny
    assert run_cli("campaign", "run", path, store=store_root).exit_code == 0
    stored = Store(store_root).campaign_dir("tiny") / "spec.json"
    before = stored.read_bytes()
    # the engineer points run01 at a new recording, which turns out to be broken
    shutil.copytree(folder / "run01", folder / "run01b")
    named = spoil(folder / "run01b" / "cam0")
    spec = spec_dict(folder)
    spec["runs"][0]["frames"]["left"]["images"] = "run01b/cam0"
    spec["runs"][0]["daq"]["file"] = "run01b/daq.csv"
    r = run_cli("campaign", "run", write_spec(folder, spec), store=store_root)
    assert r.exit_code == 2 and named in r.output, r.output
    assert stored.read_bytes() == before, "a refused spec replaced the stored one"
    assert "run01          ingest" in r.output, r.output   # the failed run and stage are named
    r = run_cli("ls", "tiny", store=store_root)
    table, failed = r.output.split("\n\n", 1)
    assert [ln.split()[3] for ln in table.splitlines()[1:]] == ["fresh"] * 3, r.output
    assert "run01          Failed" in failed and named in failed, r.output   # the last processing, listed
    r = run_cli("run", "tiny", "run01", store=store_root)     # reads the accepted inputs, all cached
    assert r.exit_code == 0 and "ingest       Cached" in r.output, r.output


def _with_calibration(folder, views=("left07", "left08", "left09", "left11"), **defaults):
    """The tiny campaign with a rig calibrated from some of OpenCV's left chessboard views."""
    import shutil
    from tests.helpers import SHARED_DATA
    src = SHARED_DATA / "opencv-stereo-chessboard"
    if not src.is_dir():
        pytest.skip(f"real data not found at {src}")
    (folder / "calib" / "left").mkdir(parents=True)
    for v in views:
        shutil.copy(src / f"{v}.jpg", folder / "calib" / "left")
    spec = spec_dict(folder)
    spec["rig"] = {"calibration": {"images": {"left": "calib/left"},
                                   "target": {"type": "chessboard", "cols": 9, "rows": 6, "square_mm": 25.0}},
                   "mount": {"height_mm": 300.0, "rpy_deg": [180.0, 0.0, -90.0]}}
    if defaults:
        spec["defaults"] = {"calibrate": defaults}
    return write_spec(folder, spec)


def test_poorly_determined_k3_is_flagged_and_shown(prefect, tiny, store_root):
    """Issue 11: k3 = 0.62 +/- 0.81 on four views was not flagged, and `show _rig calibrate` printed only
    the manifest. Now the campaign run says so on the console, and show prints K, distortion, RMS,
    coverage and the warnings readably."""
    import json
    folder, _ = tiny
    path = _with_calibration(folder, k3=True)
    r = run_cli("campaign", "run", path, store=store_root)
    assert r.exit_code == 0, r.output
    warned = [ln for ln in r.output.splitlines() if ln.startswith("calibrate WARNING: left: k3 = ")]
    assert len(warned) == 1 and "calibrate.k3: false" in warned[0], r.output
    r = run_cli("show", "tiny", "_rig", "calibrate", store=store_root)
    assert r.exit_code == 0, r.output
    out = r.output
    q = json.loads((Store(store_root).stage_dir("tiny", "_rig", "calibrate") / "quality.json").read_text())
    assert "camera left: 640 x 480 px" in out
    assert f"fx {q['K'][0][0]:.2f} +/- {q['std_intrinsics']['fx']:.2g}" in out
    assert f"k3 {q['dist'][4]:.4g} +/- {q['std_intrinsics']['k3']:.2g}" in out
    assert f"RMS reprojection error {q['rms_px']:.3f} px over 4 views" in out
    assert "coverage    target points span" in out and "corners NOT reached" in out
    assert f"{q['reliability']['image_std_px']:.2f} px at worst" in out
    assert "top of the image points forward (+x), image x right (-y)" in out
    assert "warnings:\n  - left: " in out and "k3 = " in out
    assert '"fingerprint"' not in out                     # the manifest only on request
    assert '"fingerprint"' in run_cli("show", "tiny", "_rig", "calibrate", "--manifest", store=store_root).output
    # the user's fix: k3 off -> the k3 warning is gone (the corners are still flagged: they are not covered)
    r = run_cli("run", "tiny", "run01", "--set", "calibrate.k3=false", store=store_root)
    assert r.exit_code == 0 and "calibrate    Completed" in r.output, r.output
    out = run_cli("show", "tiny", "_rig", "calibrate", store=store_root).output
    assert "k3 0 (fixed)" in out and "left: k3 = " not in out


def test_nominal_k_from_the_rig_file_is_flagged(prefect, tiny, store_root):
    """A rig file without K (the README's example): the measurements use the lens' nominal K and no
    distortion, which the user is told after the campaign run and by show."""
    import yaml
    folder, _ = tiny
    (folder / "rig.yaml").write_text(yaml.safe_dump(_readme_rig_example()))
    spec = spec_dict(folder)
    spec["rig"] = {"file": "rig.yaml"}
    r = run_cli("campaign", "run", write_spec(folder, spec), store=store_root)
    assert r.exit_code == 0, r.output
    assert "calibrate WARNING: left: not calibrated: K is the nominal one" in r.output, r.output
    out = run_cli("show", "tiny", "_rig", "calibrate", store=store_root).output
    assert "rig.yaml (nominal K from lens and pixel size; distortion unknown) (mono)" in out, out
    assert "fx 533.33   fy 533.33   cx 319.50   cy 239.50  (px)" in out and "left: not calibrated" in out


def test_show_ingest_prints_the_sync(prefect, tiny, store_root):
    """Issue 11: missing and extra trigger pulses were only in sync.json; show ingest prints the sync readably."""
    import json
    import pandas as pd
    from flows.show import frame_list
    folder, path = tiny
    daq = pd.read_csv(folder / "run01" / "daq.csv")
    t = daq["time_s"].to_numpy()
    k = 10                                    # the 11th trigger pulse is lost (a loose wire)
    lost = (t >= 0.01 + k / 100.0 - 1e-9) & (t < 0.01 + k / 100.0 + 4 / 2000.0 - 1e-9)
    daq.loc[lost, "trigger_V"] = 0.0
    daq.to_csv(folder / "run01" / "daq.csv", index=False)
    r = run_cli("campaign", "run", path, store=store_root)
    assert r.exit_code == 0, r.output
    sync = json.loads((Store(store_root).stage_dir("tiny", "run01", "ingest") / "sync.json").read_text())
    assert sync["missing_pulse_frames"] == [k], sync
    r = run_cli("show", "tiny", "run01", "ingest", store=store_root)
    assert r.exit_code == 0, r.output
    out = r.output
    assert "frames left: 24" in out
    assert f"sync: {sync['report']}" in out and f"  method: {sync['method']}" in out
    assert f"missing trigger pulses (frames without an edge): {frame_list([k])}" in out
    assert "extra trigger pulses (after frame): none" in out
    assert f"frames matched to a trigger edge: {24 - 1} of 24" in out
    assert "speed_m_s" in out                              # and the tables' heads, as before


def test_show_ingest_prints_what_sync_json_holds():
    """sync.json of the burst-aware matcher: camera clock, bursts, trustworthiness and warnings printed when present."""
    from flows.show import format_ingest
    summary = {"cameras": {"left": {"frames": 75, "source": "run01/cam0", "kind": "images", "shape_hw": [480, 640],
                                    "dtype": "uint8"}}, "daq_rate_hz": 10000.0, "daq_channels": ["t_s", "trigger_V"]}
    sync = {"ok": False, "report": "75 frames, 74 edges", "method": "camera timestamps",
            "missing_pulse_frames": [15], "extra_pulse_after_frame": [40, 41], "ambiguous_frames": [],
            "period_s": 0.005, "residual_rms_s": 2e-6, "camera_clock_offset_s": -0.01234,
            "camera_clock_drift_ppm": 35.0, "bursts": [[0, 14], [15, 29], [30, 74]], "trustworthy": True,
            "warnings": ["frame 15 has no trigger pulse: its time is interpolated"]}
    text = "\n".join(format_ingest(summary, sync))
    for want in ("trustworthy: yes (problems found)", "method: camera timestamps",
                 "frames matched to a trigger edge: 74 of 75", "missing trigger pulses (frames without an edge): [15]",
                 "extra trigger pulses (after frame): [40-41]", "bursts: 3: 0-14, 15-29, 30-74",
                 "camera clock against the DAQ: offset -0.01234 s, drift 35 ppm", "trigger period 5.0000 ms (200.00 Hz)",
                 "    - frame 15 has no trigger pulse"):
        assert want in text, (want, text)
    old = {k: sync[k] for k in ("ok", "report", "method", "missing_pulse_frames", "extra_pulse_after_frame",
                                "ambiguous_frames", "period_s", "residual_rms_s")}
    text = "\n".join(format_ingest(summary, old))
    assert "camera clock" not in text and "bursts" not in text and "missing trigger pulses" in text


def test_campaign_goes_on_past_a_broken_run(prefect, tmp_path):
    """Issue 17: one run that could not be processed aborted the campaign with a message naming neither the run
    nor the stage. Three simulated side-slip runs, the middle one broken (the vehicle never moves: no sample):
    the other two are processed, the failure is listed with run, stage and reason, and the exit is non-zero."""
    import shutil
    import yaml
    from dicvd.sim.scenarios import write_scenario
    sim = tmp_path / "sim"
    write_scenario("sideslip_flat", sim, seed=2, overrides={"n_frames": 24})
    spec = yaml.safe_load((sim / "campaign.yaml").read_text())
    run = spec["runs"][0]
    text = yaml.safe_dump(run)
    spec["runs"] = []
    for name in ("run01", "run02", "run03"):
        if name != "run01":
            shutil.copytree(sim / "run01", sim / name)
        spec["runs"].append(yaml.safe_load(text.replace("run01/", f"{name}/").replace("name: run01", f"name: {name}")))
    frames = sorted((sim / "run02" / "cam0").glob("*.png"))
    for f in frames[1:]:                       # run02: a standing vehicle
        shutil.copy(frames[0], f)
    (sim / "campaign.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    store = tmp_path / "store"
    r = run_cli("campaign", "run", sim / "campaign.yaml", store=store)
    assert r.exit_code == 2, r.output
    st = Store(store)
    camp = spec["campaign"]
    for name in ("run01", "run03"):
        assert [s.status for s in st.stages(camp, name)] == ["complete"] * 5, name
    assert st.manifest(camp, "run02", "track", missing_ok=True) is None
    errors = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
    assert len(errors) == 1 and f"campaign {camp}: 1 of 3 runs failed" in errors[0], r.output
    after = r.output.split(errors[0], 1)[1]     # the failure rows follow the error line (not the stages' warnings)
    listed = [ln.split(None, 2) for ln in after.splitlines() if ln.startswith("  run0")]
    assert [(x[0], x[1]) for x in listed] == [("run02", "track")], r.output
    assert "no usable sample" in listed[0][2]
    assert "run02:\n    ingest       Completed\n    track        Failed" in r.output, r.output
    # its inputs were accepted, so the spec keeps run02 and the user reruns it alone
    assert [x["name"] for x in st.load_spec(camp)["runs"]] == ["run01", "run02", "run03"]
    r = run_cli("run", camp, "run02", store=store)
    assert r.exit_code == 2 and "no usable sample" in r.output


def test_run_failure_names_the_run_and_stage_and_prints_the_calibration_warnings(prefect, tiny, store_root):
    """`dicvd run` said neither which run nor which stage failed, and printed no calibration warning."""
    folder, _ = tiny
    path = _with_calibration(folder)
    r = run_cli("campaign", "run", path, store=store_root)
    assert r.exit_code == 0, r.output
    warned = [ln for ln in r.output.splitlines() if ln.startswith("calibrate WARNING: ")]
    assert warned, r.output
    ref = folder / "run01" / "correvit.csv"       # the Correvit log gets an infinite speed cell
    lines = ref.read_text().splitlines()
    lines[5] = lines[5].split(",")[0] + ",inf," + lines[5].split(",")[2]
    ref.write_text("\n".join(lines) + "\n")
    r = run_cli("run", "tiny", "run01", store=store_root)
    assert r.exit_code == 2, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    assert errors[0].startswith("dicvd: error: tiny/run01: stage 'ingest' failed: "), errors[0]
    assert "reference.correvit: correvit.csv: 1 bad sample: channel 'v': 1 infinite (row 4)" in errors[0]
    assert "ingest       Failed" in r.output, r.output
    assert all(w in r.output for w in warned), r.output
    r = run_cli("run", "tiny", "run01", "--stage", "report", store=store_root)   # and on success
    assert r.exit_code == 0 and all(w in r.output for w in warned), r.output


def test_rig_command_prints_the_thesis_example(tmp_path):
    rig = tmp_path / "rig.yaml"
    # thesis section 5.6: 4.8 mm sensor over 640 px, 4 mm lens, 300 mm up, 500 fps, 0.006 ms, 50 % overlap
    rig.write_text("cameras:\n  left: {width_px: 640, height_px: 480, pixel_size_um: 7.5, fps: 500,\n"
                   "         exposure_ms: 0.006, focal_length_mm: 4.0, f_number: 2.8}\n"
                   "mount: {height_mm: 300.0, rpy_deg: [180, 0, 0]}\ndesign: {overlap: 0.5, blur_px: 1.0}\n")
    r = run_cli("rig", rig)
    assert r.exit_code == 0, r.output
    assert "max speed (overlap, eq 5.27)       90 m/s" in r.output
    assert "max speed (blur, eq 5.29)          93.75 m/s" in r.output
    rig.write_text("cameras: {left: {width_px: 640}}\n")
    r = run_cli("rig", rig)
    assert r.exit_code == 2 and "cameras.left: missing key 'height_px'" in r.output


THESIS_CAMERA = {"width_px": 640, "height_px": 480, "pixel_size_um": 7.5, "fps": 500, "exposure_ms": 0.006,
                 "focal_length_mm": 4.0, "f_number": 2.8}   # thesis section 5.6: 4.8 mm over 640 px


def _readme_rig_example() -> dict:
    import re
    import yaml
    from tests.helpers import REPO
    blocks = re.findall(r"```yaml\n(.*?)```", (REPO / "README.md").read_text(), re.S)
    rig = [yaml.safe_load(b) for b in blocks if b.lstrip().startswith("cameras:")]
    assert len(rig) == 1, "the README must hold one rig file example"
    return rig[0]


def _rig_figures(output: str) -> dict:
    """'label  value unit' lines of `dicvd rig` -> {label: 'value unit'}."""
    import re
    return dict(m.groups() for m in re.finditer(r"^(\S.*?)\s{2,}(\S.*)$", output, re.M))


def test_rig_command_thesis_example_in_a_subprocess(tmp_path):
    """The thesis' worked example (eqs 5.26-5.31: 90 m/s) with the README's rig file, as a user types it.

    The README's mount (180, 0, -90) has the top of the image forward: travel along the 480 px
    side, 67.5 m/s. The thesis' layout, 640 px along travel, is image x forward: (180, 0, 0)."""
    import os
    import subprocess
    import sys
    from pathlib import Path
    import yaml
    rig = _readme_rig_example()
    rig["cameras"]["left"] = dict(THESIS_CAMERA)
    rig["design"] = {"overlap": 0.5, "blur_px": 1.0}
    dicvd = str(Path(sys.executable).with_name("dicvd"))
    out = {}
    for rpy in ([180, 0, -90], [180, 0, 0]):
        rig["mount"] = {"height_mm": 300.0, "rpy_deg": rpy}
        (tmp_path / "rig.yaml").write_text(yaml.safe_dump(rig))
        r = subprocess.run([dicvd, "rig", "rig.yaml"], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                           env=os.environ)
        assert r.returncode == 0, r.stdout + r.stderr
        out[tuple(rpy)] = _rig_figures(r.stdout)
    thesis = out[(180, 0, 0)]
    assert thesis["max speed (overlap, eq 5.27)"] == "90 m/s"
    assert thesis["max speed (blur, eq 5.29)"] == "93.75 m/s"
    assert thesis["max speed (eq 5.26)"] == "90 m/s" and thesis["limited by"] == "overlap"
    assert thesis["image x (rightwards) points"] == "forward (+x)" and thesis["pixels along travel"] == "640"
    default = out[(180, 0, -90)]
    assert default["top of the image points"] == "forward (+x)"
    assert default["image x (rightwards) points"] == "right (-y)"
    assert default["pixels along travel"] == "480" and default["max speed (overlap, eq 5.27)"] == "67.5 m/s"


def test_readme_mount_comments_say_what_dicvd_rig_prints(tmp_path):
    """Every mount comment in the README names the image axes as `dicvd rig` finds them for that mount."""
    import re
    import yaml
    from tests.helpers import REPO
    readme = (REPO / "README.md").read_text()
    # mount lines with a comment after them (not commented-out examples, whose comment is the line)
    lines = [ln for ln in readme.splitlines() if "rpy_deg" in ln.split("#", 1)[0] and "#" in ln and "[" in ln]
    assert len(lines) >= 2, lines
    for ln in lines:
        rpy = [float(v) for v in re.search(r"rpy_deg: \[([^\]]+)\]", ln).group(1).split(",")]
        comment = ln.split("#", 1)[1]
        rig = _readme_rig_example()
        rig["mount"] = {"height_mm": 300.0, "rpy_deg": rpy}
        (tmp_path / "rig.yaml").write_text(yaml.safe_dump(rig))
        r = run_cli("rig", tmp_path / "rig.yaml")
        assert r.exit_code == 0, r.output
        fig = _rig_figures(r.output)
        top, x = fig["top of the image points"], fig["image x (rightwards) points"]
        assert top == "forward (+x)" and "top of the image forward" in comment, ln
        assert x == "right (-y)" and "image x to the" in comment and "right" in comment.split("image x to the")[1], ln
        assert "rear" not in comment, ln


def test_sim_command_writes_a_run_with_its_spec(tmp_path):
    r = run_cli("sim", "sideslip_flat", "--out", tmp_path / "s", "--seed", "2",
                "--set", "n_frames=4", "--set", "width_px=160", "--set", "height_px=120")
    assert r.exit_code == 0, r.output
    assert len(list((tmp_path / "s" / "run01" / "cam0").glob("*.png"))) == 4
    from dicvd.spec import load_spec
    assert load_spec(tmp_path / "s" / "campaign.yaml")["runs"][0]["fps"] == 200.0
    r = run_cli("sim", "sideslip_flat", "--out", tmp_path / "t", "--set", "n_frame=4")
    assert r.exit_code == 2 and "n_frame" in r.output
    r = run_cli("sim", "nope", "--out", tmp_path / "u")
    assert r.exit_code == 2 and "no scenario 'nope'" in r.output


@pytest.mark.parametrize("scenario, item, said", [
    ("sideslip_flat", "n_frames=1e12", "n_frames: must be <= 100000"),
    ("sideslip_flat", "n_frames=.inf", "n_frames: must be a finite number"),
    ("sideslip_flat", "width_px=100000", "width_px: must be <= 8192"),
    ("sideslip_flat", "supersample=1000", "supersample: must be <= 8"),
    ("sideslip_flat", "calib_views=100000", "calib_views: must be <= 500"),
    ("sideslip_flat", "transition_s=.nan", "transition_s: must be a finite number"),
    ("sideslip_flat", "radius_m=.inf", "radius_m: must be a finite number"),
    ("sideslip_flat", "camera_clock_drift_ppm=.nan", "camera_clock_drift_ppm: must be a finite number"),
    ("sideslip_flat", "dist=[.nan, 0, 0, 0, 0]", "dist: must be finite numbers"),
    ("sideslip_flat", "n_frames=50000", "pixels to render"),
    ("sideslip_flat", "daq_rate_hz=1e12", "daq_rate_hz: must be <= 1e+07"),
    ("terrain_profile", "amplitude_mm=.inf", "amplitude_mm: must be a finite number"),
])
def test_sim_set_values_out_of_range_are_refused_before_rendering(tmp_path, monkeypatch, scenario, item, said):
    import dicvd.sim.scenarios as sc
    from dicvd.sim.scenarios import SCENARIOS
    for name, s in list(SCENARIOS.items()):     # any rendering fails the test
        monkeypatch.setitem(SCENARIOS, name, dataclasses.replace(
            s, writer=lambda *a, **k: pytest.fail("rendered with a refused --set value")))
    extra = ["--set", "supersample=2"] if item.startswith("n_frames=50000") else []
    r = run_cli("sim", scenario, "--out", tmp_path / "s", "--set", item, *extra)
    assert r.exit_code == 2, r.output
    err = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
    assert len(err) == 1 and said in err[0] and "Traceback" not in r.output, r.output
    assert not (tmp_path / "s").exists()


def test_changed_channel_map_in_the_spec_reruns_ingest(prefect, tiny, store_root):
    folder, _ = tiny
    spec = spec_dict(folder)
    assert run_cli("campaign", "run", write_spec(folder, spec), store=store_root).exit_code == 0
    spec["runs"][0]["daq"]["channels"]["wheel_speed"]["unit"] = "rad/s"   # the logger's real unit
    r = run_cli("campaign", "run", write_spec(folder, spec), store=store_root)
    assert r.exit_code == 0 and "ingest       Completed" in r.output, r.output
    daq = read_table(Store(store_root).run_dir("tiny", "run01") / "daq.parquet")
    np.testing.assert_allclose(daq["wheel_speed_deg_s"], 300 * 180 / np.pi)


def test_show_formats_a_stereo_calibration():
    """show's calibrate text for a stereo rig (OpenCV's 13 real pairs): both cameras, the stereo figures."""
    import json
    from dicvd.calib import StereoParams, TargetSpec, calibrate_stereo_images, stereo_quality_report
    from flows.show import format_calibrate
    from tests.helpers import SHARED_DATA
    src = SHARED_DATA / "opencv-stereo-chessboard"
    if not src.is_dir():
        pytest.skip(f"real data not found at {src}")
    st = calibrate_stereo_images(sorted(src.glob("left*.jpg")), sorted(src.glob("right*.jpg")),
                                 TargetSpec("chessboard", 9, 6, 25.0), StereoParams())
    q = json.loads(json.dumps(stereo_quality_report(st), default=float))
    text = "\n".join(format_calibrate(json.loads(json.dumps(st.to_dict())), q, None,
                                      {"source": "target images", "kind": "stereo", "warnings": q["warnings"]}))
    assert "camera left: 640 x 480 px" in text and "camera right: 640 x 480 px" in text
    assert f"stereo: baseline {st.baseline_mm:.2f} mm" in text and "epipolar error mean" in text
    assert text.count("model error (1 sigma") == 2
    assert "left: image corners not covered" in text and "right: image corners not covered" in text
