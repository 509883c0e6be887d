"""dicvd acquire: a live run from Aravis' Fake camera into the store, then processed like a recorded one."""
from __future__ import annotations

import os

import numpy as np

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
