"""The dicvd command end to end on a tiny recorded run: campaign run, run, ls, show, bad input."""
from __future__ import annotations

import copy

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
    assert r.exit_code == 0 and '"stage": "ingest"' in r.output and "speed_m_s" in r.output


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
    assert [ln.split()[3] for ln in r.output.splitlines()[1:]] == ["fresh"] * 3, r.output
    r = run_cli("run", "tiny", "run01", store=store_root)     # reads the accepted inputs, all cached
    assert r.exit_code == 0 and "ingest       Cached" in r.output, r.output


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
    lines = [ln for ln in readme.splitlines() if "rpy_deg" in ln and "#" in ln and "[" in ln]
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


def test_changed_channel_map_in_the_spec_reruns_ingest(prefect, tiny, store_root):
    folder, _ = tiny
    spec = spec_dict(folder)
    assert run_cli("campaign", "run", write_spec(folder, spec), store=store_root).exit_code == 0
    spec["runs"][0]["daq"]["channels"]["wheel_speed"]["unit"] = "rad/s"   # the logger's real unit
    r = run_cli("campaign", "run", write_spec(folder, spec), store=store_root)
    assert r.exit_code == 0 and "ingest       Completed" in r.output, r.output
    daq = read_table(Store(store_root).run_dir("tiny", "run01") / "daq.parquet")
    np.testing.assert_allclose(daq["wheel_speed_deg_s"], 300 * 180 / np.pi)
