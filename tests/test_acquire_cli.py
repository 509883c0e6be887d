"""dicvd acquire: a live run from Aravis' Fake camera into the store, then processed like a recorded one."""
from __future__ import annotations

import os

import numpy as np
import pytest

from storage.frames import FrameStore
from storage.store import Store
from tests.helpers import run_cli


def test_acquire_then_run(prefect, store_root):
    r = run_cli("acquire", "live", "run01", "--camera", "Fake_1", "--frames", "60", "--width", "160",
                "--height", "120", "--fps", "200", store=store_root)
    assert r.exit_code == 0, r.output
    assert "60 received, 60 stored, 0 dropped, 0 incomplete" in r.output
    st = Store(store_root)
    acq = st.stage_dir("live", "run01", "acquire")
    fs = FrameStore(acq / "frames.zarr")
    assert fs.n_frames("left") == 60 and fs.array("left").shape[1:] == (120, 160)
    ids = fs.meta("left")["frame_id"]
    assert np.all(np.diff(ids) == 1), "frame ids must be contiguous (no unreported drop)"
    assert np.all(np.diff(fs.meta("left")["t_device_ns"]) > 0)

    r = run_cli("run", "live", "run01", store=store_root)
    assert r.exit_code == 0, r.output
    assert "acquire      Stored" in r.output and "ingest       Completed" in r.output
    ing = FrameStore(st.run_dir("live", "run01") / "frames.zarr")
    assert np.array_equal(ing.frames("left"), fs.frames("left"))
    chunk = next((acq / "frames.zarr" / "left" / "c").rglob("*"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    twin = st.stage_dir("live", "run01", "ingest") / chunk.relative_to(acq)
    assert os.stat(chunk).st_ino == os.stat(twin).st_ino, "frames are linked, not copied"
    assert "Cached" in run_cli("run", "live", "run01", store=store_root).output

    # a new acquisition of the run invalidates everything downstream of it
    r = run_cli("acquire", "live", "run01", "--frames", "20", "--width", "160", "--height", "120",
                store=store_root)
    assert r.exit_code == 0, r.output
    r = run_cli("run", "live", "run01", store=store_root)
    assert "ingest       Completed" in r.output and "report       Completed" in r.output
    assert FrameStore(st.run_dir("live", "run01") / "frames.zarr").n_frames("left") == 20


def test_live_run_without_acquisition_is_named(prefect, store_root):
    assert run_cli("acquire", "live", "run01", "--camera", "Fake_1", "--frames", "5", "--width", "64",
                   "--height", "48", store=store_root).exit_code == 0
    os.unlink(Store(store_root).stage_dir("live", "run01", "acquire"))
    r = run_cli("run", "live", "run01", store=store_root)
    assert r.exit_code == 2
    assert "no acquire in the store; record the run first: dicvd acquire live run01" in r.output


def test_acquire_unknown_camera_writes_nothing(store_root):
    r = run_cli("acquire", "live", "run01", "--camera", "NoSuchCam-42", "--frames", "5", store=store_root)
    assert r.exit_code == 2 and "NoSuchCam-42" in r.output, r.output
    assert Store(store_root).manifest("live", "run01", "acquire", missing_ok=True) is None


def _fail_after(monkeypatch, n_chunks: int):
    """Every chunk write after the first ``n_chunks`` fails as on a full disk."""
    import errno
    from storage.frames import FrameWriter
    real = FrameWriter._flush
    calls = []

    def flush(self):
        if self._fill and len(calls) >= n_chunks:
            raise OSError(errno.ENOSPC, "No space left on device", "frames.zarr")
        calls.append(1)
        real(self)
    monkeypatch.setattr(FrameWriter, "_flush", flush)


def test_error_mid_recording_keeps_and_publishes_the_frames(prefect, store_root, monkeypatch):
    import json
    _fail_after(monkeypatch, 2)     # 32 frames (two 16-frame chunks) on disk, then the disk is full
    r = run_cli("acquire", "live", "run01", "--camera", "Fake_1", "--frames", "200", "--width", "64",
                "--height", "48", "--fps", "200", store=store_root)
    assert r.exit_code == 2, r.output
    err = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
    assert len(err) == 1 and "Traceback" not in r.output, r.output
    assert "No space left on device" in err[0] and "32 frames written before it are kept and published" in err[0]
    st = Store(store_root)
    acq = st.stage_dir("live", "run01", "acquire")
    assert str(acq) in err[0]
    m = st.manifest("live", "run01", "acquire")
    assert m["recording"]["status"] == "partial" and "No space left" in m["recording"]["error"]
    doc = json.loads((acq / "acquisition.json").read_text())
    assert doc["status"] == "partial" and doc["ok"] is False and "No space left" in doc["error"]
    fs = FrameStore(acq / "frames.zarr")
    assert fs.n_frames("left") == 32 and len(fs.meta("left")["frame_id"]) == 32
    assert np.all(np.diff(fs.meta("left")["frame_id"]) == 1)
    assert fs.frames("left").shape == (32, 48, 64)
    assert st.check_stage("live", "run01", "acquire", full=True).ok
    assert any(ln.split()[:3] == ["run01", "acquire", "partial"]
               for ln in run_cli("ls", "live", "run01", store=store_root).output.splitlines())
    monkeypatch.undo()
    r = run_cli("run", "live", "run01", store=store_root)    # later stages see it is partial
    assert r.exit_code == 0, r.output
    assert "WARNING: a partial recording (acquire stopped on an error" in r.output, r.output
    assert FrameStore(st.run_dir("live", "run01") / "frames.zarr").n_frames("left") == 32
    html = (st.stage_dir("live", "run01", "report") / "report.html").read_text()
    assert "partial" in html and "No space left on device" in html     # the report says so too


def test_unpublishable_recording_is_kept_and_named(store_root, monkeypatch):
    """Chunks on disk but their store cannot be closed (no frame index): nothing published, the
    directory kept and named."""
    _fail_after(monkeypatch, 2)
    import storage.frames as frames
    monkeypatch.setattr(frames.FrameWriter, "close_partial",
                        lambda self: (_ for _ in ()).throw(OSError(28, "No space left on device")))
    r = run_cli("acquire", "live", "run01", "--camera", "Fake_1", "--frames", "100", "--width", "64",
                "--height", "48", store=store_root)
    assert r.exit_code == 2, r.output
    err = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
    assert len(err) == 1 and "kept, unpublished, in" in err[0], r.output
    st = Store(store_root)
    assert st.manifest("live", "run01", "acquire", missing_ok=True) is None
    kept = list((st.run_dir("live", "run01") / "stages" / ".versions").glob("acquire-*"))
    assert len(kept) == 1 and str(kept[0]) in err[0] and (kept[0] / "frames.zarr").is_dir()
    # a later acquisition of the run does not delete it
    monkeypatch.undo()
    assert run_cli("acquire", "live", "run01", "--camera", "Fake_1", "--frames", "5", "--width", "64",
                   "--height", "48", store=store_root).exit_code == 0
    assert kept[0].is_dir()


@pytest.mark.parametrize("cmd", ["acquire", "live"])
@pytest.mark.parametrize("option, value, said", [
    ("--frames", "0", "--frames 0: must be >= 1"), ("--frames", "-5", "--frames -5: must be >= 1"),
    ("--fps", "0", "--fps 0.0: must be > 0"), ("--fps", "1e300", "--fps 1e+300: must be > 0 and <= 1e+06 Hz"),
    ("--fps", "nan", "--fps nan"), ("--width", "0", "--width 0: must be >= 1"),
    ("--height", "-48", "--height -48: must be >= 1"), ("--width", "1000000", "--width 1000000: must be >= 1 and <= 65535 px"),
    ("--exposure-us", "-1", "--exposure-us -1.0: must be > 0"), ("--exposure-us", "inf", "--exposure-us inf"),
    ("--seconds", "0", "--seconds 0.0: must be > 0"), ("--startup-timeout", "0", "--startup-timeout 0.0: must be > 0"),
])
def test_camera_options_out_of_range_are_refused_before_any_camera_work(store_root, monkeypatch, cmd, option,
                                                                        value, said):
    import dicvd.ingest.aravis as aravis

    def no_camera(*a, **k):
        raise AssertionError("a camera was opened for a refused option")
    monkeypatch.setattr(aravis, "_aravis", no_camera)
    args = [cmd, "live", "run01", "--camera", "Fake_1"] + ([] if option == "--frames" else ["--frames", "5"])
    r = run_cli(*args, option, value, store=store_root)
    assert r.exit_code == 2, r.output
    err = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
    assert len(err) == 1 and said in err[0] and "Traceback" not in r.output, r.output
    assert not store_root.exists() or not (store_root / "campaigns").exists()


def test_full_filesystem_mid_recording_keeps_the_frames(prefect, tmp_path, monkeypatch):
    """A real full disk: a 20 MB tmpfs, 200 VGA frames (61 MB) asked for."""
    import json
    import shutil
    import subprocess
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=20m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("no tmpfs mount here (needs root); the patched-writer test covers the logic")
    try:
        root = mnt / "store"
        r = run_cli("acquire", "live", "run01", "--camera", "Fake_1", "--frames", "200", "--width", "640",
                    "--height", "480", "--fps", "100", store=root)
        assert r.exit_code == 2, r.output
        err = [ln for ln in r.output.splitlines() if ln.startswith("dicvd: error:")]
        assert len(err) == 1 and "Traceback" not in r.output, r.output
        assert "No space left on device" in err[0] and "kept and published as a partial recording" in err[0], err[0]
        st = Store(root)
        acq = st.stage_dir("live", "run01", "acquire")
        fs = FrameStore(acq / "frames.zarr")
        n = fs.n_frames("left")
        assert 16 <= n < 200 and n % 16 == 0 and f"the {n} frames written before it" in err[0], (n, err[0])
        assert np.all(np.diff(fs.meta("left")["frame_id"]) == 1) and fs.frames("left").shape[0] == n
        assert st.manifest("live", "run01", "acquire")["recording"]["status"] == "partial"
        assert json.loads((acq / "acquisition.json").read_text())["status"] == "partial"
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
        if os.path.ismount(mnt):
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
