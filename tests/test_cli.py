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
