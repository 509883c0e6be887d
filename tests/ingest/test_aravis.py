"""Live acquisition through Aravis: the built-in Fake camera and the fake GigE camera on 127.0.0.1.

Every test checks the accounting invariant: each id in the received span is either stored (ok or
flagged incomplete) or listed as dropped - no frame disappears silently.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dicvd.errors import DicvdError
from storage.frames import FRAME_STATUS, FrameStore
from storage.store import Store

VGA = dict(width_px=640, height_px=480)
REPO = Path(__file__).resolve().parents[2]
# generous bounds for a process on a loaded 2-core machine: a bound, not a speed requirement
BOUND_S = 240


def _env(**extra):
    return {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1", **extra}


def _dicvd(*args, store, timeout_s=BOUND_S):
    """Run the dicvd command as a user does (its own process); fail clearly if it does not end."""
    cmd = [sys.executable, "-m", "flows.cli", "--store", str(store), *map(str, args)]
    try:
        return subprocess.run(cmd, env=_env(), stdin=subprocess.DEVNULL, capture_output=True, text=True,
                              timeout=timeout_s)
    except subprocess.TimeoutExpired as e:
        pytest.fail(f"`dicvd {' '.join(map(str, args))}` did not end within {timeout_s} s (a hang); "
                    f"output so far: {e.stdout!r} {e.stderr!r}")


def _check_accounting(summary, frames_path, camera="left"):
    c = summary.cameras[camera]
    meta = FrameStore(frames_path).meta(camera)
    ids, status = meta["frame_id"], meta["status"]
    assert np.all(np.diff(ids) == 1), "the store holds every slot, in frame-id order"
    real = ids[status != 4]
    placeholders = ids[status == 4]
    assert len(real) == c.frames_stored and len(placeholders) == c.n_placeholders
    assert set(placeholders) <= set(c.dropped_frame_ids)
    span = set(range(c.first_frame_id, c.last_frame_id + 1))
    assert set(real) | set(c.dropped_frame_ids) == span, "a frame id vanished without a report"
    assert set(ids[(status != 0) & (status != 4)]) == set(c.incomplete_frame_ids)
    return ids, status, meta


def test_fake_interface_500_frames(tmp_path, aravis):
    from dicvd.ingest.aravis import CameraConfig, acquire, list_cameras
    assert "Fake_1" in [c.device_id for c in list_cameras(fake=True)]
    seen = []
    s = acquire("Fake_1", tmp_path / "frames.zarr", n_frames=500,
                config=CameraConfig(**VGA, frame_rate_hz=500.0),
                progress=lambda cam, n, total: seen.append(n))
    print(s.report(), s.cameras["left"].stream_stats)
    c = s.cameras["left"]
    assert s.stopped_by == "n_frames" and c.frames_received == 500 and c.frames_stored == 500
    assert c.dropped_frame_ids == () and c.incomplete_frame_ids == ()
    assert "n_underruns" in c.stream_stats and s.n_underruns == c.stream_stats["n_underruns"]
    assert c.settings["region"] == [0, 0, 640, 480] and c.settings["pixel_format"] == "Mono8"
    ids, status, meta = _check_accounting(s, tmp_path / "frames.zarr")
    assert len(ids) == 500 and np.all(status == 0)
    assert np.all(np.diff(meta["t_device_ns"]) > 0) and np.all(meta["t_system_ns"] > 0)
    assert seen[-1] == 500 and s.mb_per_s > 0
    # the fake camera draws (x + y + frame id) % 255: the stored image belongs to its id
    fs = FrameStore(tmp_path / "frames.zarr")
    y, x = np.mgrid[0:480, 0:640]
    for k in (0, 123, 499):
        raw_id = (int(ids[k]) - 1) % 65535 + 1
        assert np.array_equal(fs.frames("left", k, k + 1)[0], ((x + y + raw_id) % 255).astype(np.uint8))


def test_fake_mono16_region(tmp_path, aravis):
    from dicvd.ingest.aravis import CameraConfig, acquire
    s = acquire({"cam": "Fake_1"}, tmp_path / "f.zarr", n_frames=40,
                config=CameraConfig(width_px=320, height_px=240, offset_x_px=16, offset_y_px=8,
                                    pixel_format="Mono16", frame_rate_hz=200.0, exposure_us=500.0,
                                    gain_db=1.0))
    fs = FrameStore(tmp_path / "f.zarr")
    assert fs.array("cam").dtype == np.uint16 and fs.array("cam").shape == (40, 240, 320)
    st = s.cameras["cam"].settings
    assert st["region"] == [16, 8, 320, 240] and st["exposure_us"] == 500.0 and st["gain_db"] == 1.0
    _check_accounting(s, tmp_path / "f.zarr", "cam")


def test_stop_event_and_ctrl_c_keep_everything(tmp_path, aravis, busy_cpus):
    """Under load (every core busy): stop_event, and Ctrl-C (a real SIGINT) at every moment of an
    acquisition -- importing Aravis, opening the camera, creating the store, before the first
    frame, mid-stream, twice, during the final flush -- ends within a bound, cleanly, keeping every
    frame received. The Ctrl-C runs are in their own process, as `dicvd acquire` is, so that a lost
    Ctrl-C shows as a process that does not end (killed and reported), not a hung test session."""
    from dicvd.ingest.aravis import CameraConfig, acquire
    stop = threading.Event()
    out: dict = {}
    worker = threading.Thread(target=lambda: out.update(s=acquire(
        "Fake_1", tmp_path / "a.zarr", config=CameraConfig(**VGA, frame_rate_hz=200.0), stop_event=stop)),
        daemon=True)
    worker.start()
    time.sleep(0.8)
    stop.set()
    worker.join(BOUND_S)
    assert not worker.is_alive(), f"acquire did not stop within {BOUND_S} s of stop_event being set"
    s = out["s"]
    assert s.stopped_by == "stop_event" and s.frames_received > 0
    ids, _, _ = _check_accounting(s, tmp_path / "a.zarr")
    assert len(ids) == s.frames_received  # a partial last chunk is flushed too

    # one process for all moments (start-up costs seconds on a loaded machine); the first is the
    # first `import gi` of the process, where a KeyboardInterrupt used to be swallowed
    try:
        r = subprocess.run([sys.executable, "-c", CTRL_C_CHILD, str(tmp_path), *CTRL_C_MOMENTS], env=_env(),
                           capture_output=True, text=True, timeout=BOUND_S)
    except subprocess.TimeoutExpired as e:
        text = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        done = [json.loads(ln)["moment"] for ln in text.splitlines() if ln.startswith("{")]
        lost = CTRL_C_MOMENTS[len(done)]
        pytest.fail(f"Ctrl-C at {lost!r}: the acquisition did not end within {BOUND_S} s (the Ctrl-C was "
                    f"lost); moments that ended: {done}; stderr: {e.stderr!r}")
    assert r.returncode == 0 and "Traceback" not in r.stderr, (r.stdout, r.stderr)
    results = [json.loads(ln) for ln in r.stdout.splitlines() if ln.startswith("{")]
    assert [g["moment"] for g in results] == list(CTRL_C_MOMENTS), r.stdout
    for got in results:
        moment = got["moment"]
        fs = FrameStore(tmp_path / f"{moment}.zarr")
        meta = fs.meta("left")
        real = meta["frame_id"][meta["status"] != 4]
        assert fs.n_frames("left") == got["stored"] + got["placeholders"], got
        assert len(real) == got["stored"] == got["received"], got  # all received, all kept
        assert np.all(np.diff(meta["frame_id"]) == 1), got
        if moment == "final-flush":  # the stop had come (40 frames); the Ctrl-C changes nothing
            assert got["stopped_by"] == "n_frames" and got["received"] == 40, got
        else:
            assert got["stopped_by"] == "interrupt", got
        if moment in ("importing-aravis", "opening-camera", "creating-store"):
            assert got["received"] == 0, got  # stopped before the camera was armed
        if moment in ("mid-stream", "twice"):
            assert got["received"] >= 40, got


CTRL_C_MOMENTS = ("importing-aravis", "opening-camera", "creating-store", "before-first-frame",
                  "mid-stream", "twice", "final-flush")
# Child process of the Ctrl-C test: sends itself SIGINT (what the terminal does on Ctrl-C) at the
# named moment and prints the summary. Hooks wrap the real functions; nothing is faked.
CTRL_C_CHILD = r"""
import json, os, signal, sys
import dicvd.ingest.aravis as arv
from storage.frames import FrameWriter

out_dir, moments = sys.argv[1], sys.argv[2:]
real = {"_aravis": arv._aravis, "open_camera": arv.open_camera, "FrameWriter": arv.FrameWriter,
        "grab": arv._Camera.grab}


def ctrl_c():
    os.kill(os.getpid(), signal.SIGINT)


def before(fn):
    def hooked(*a, **k):
        ctrl_c()
        return fn(*a, **k)
    return hooked


class CloseWriter(FrameWriter):
    close = before(FrameWriter.close)


for moment in moments:
    n_frames, on_frame, seen = None, None, []
    arv._aravis, arv.open_camera, arv.FrameWriter = real["_aravis"], real["open_camera"], real["FrameWriter"]
    arv._Camera.grab = real["grab"]
    if moment == "importing-aravis":          # the first `import gi` of the process is in here
        arv._aravis = before(arv._aravis)
    elif moment == "opening-camera":
        arv.open_camera = before(arv.open_camera)
    elif moment == "creating-store":
        class Writer(FrameWriter):
            __init__ = before(FrameWriter.__init__)
        arv.FrameWriter = Writer
    elif moment == "before-first-frame":      # sent from the grabber thread, before it pops a buffer
        arv._Camera.grab = before(arv._Camera.grab)
    elif moment in ("mid-stream", "twice"):   # sent from the grabber thread at the 40th frame
        def on_frame(camera, image, frame_id, t_ns):
            seen.append(frame_id)
            if len(seen) == 40:
                ctrl_c()
        if moment == "twice":                 # and once more during the final flush
            arv.FrameWriter = CloseWriter
    elif moment == "final-flush":             # the writer thread closing the store
        n_frames = 40
        arv.FrameWriter = CloseWriter
    s = arv.acquire("Fake_1", os.path.join(out_dir, moment + ".zarr"), n_frames=n_frames, on_frame=on_frame,
                    config=arv.CameraConfig(width_px=320, height_px=240, frame_rate_hz=200.0))
    c = s.cameras["left"]
    print(json.dumps({"moment": moment, "stopped_by": s.stopped_by, "received": c.frames_received,
                      "stored": c.frames_stored, "placeholders": c.n_placeholders}), flush=True)
"""


def test_ctrl_c_through_the_cli_during_start_up(tmp_path, aravis, busy_cpus):
    """`dicvd acquire` with Ctrl-C as soon as it says it is acquiring (the cameras are still being
    opened): it ends within a bound without a traceback, and the store holds a complete acquire
    stage or, if no frame had come yet, nothing."""
    store = tmp_path / "store"
    cmd = [sys.executable, "-m", "flows.cli", "--store", str(store), "acquire", "lab", "run01", "--camera",
           "Fake_1", "--seconds", "600", "--width", "160", "--height", "120", "--fps", "100"]
    p = subprocess.Popen(cmd, env=_env(), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        first = p.stdout.readline()
        assert first.startswith("acquiring"), first
        os.kill(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=BOUND_S)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate()
        pytest.fail(f"dicvd acquire did not end within {BOUND_S} s of Ctrl-C (lost); {out!r} {err!r}")
    assert "Traceback" not in err, err
    manifest = Store(store).manifest("lab", "run01", "acquire", missing_ok=True)
    if p.returncode == 0:   # frames had come: they are kept and published
        assert "stopped by interrupt" in out and manifest["status"] == "complete", (out, err)
    else:                   # none yet: said so, nothing published
        assert p.returncode == 2 and "no frame received (stopped by interrupt)" in err, (out, err)
        assert manifest is None


def test_software_trigger_stereo_pair(tmp_path, aravis):
    """Two cameras armed first, then fired together by the software trigger."""
    from dicvd.ingest.aravis import CameraConfig, acquire
    s = acquire(["Fake_1", "Fake_1"], tmp_path / "stereo.zarr", n_frames=20,
                config=CameraConfig(width_px=320, height_px=240, trigger="software",
                                    frame_rate_hz=50.0))
    assert set(s.cameras) == {"left", "right"}
    for cam in ("left", "right"):
        c = s.cameras[cam]
        assert c.frames_received == 20 and c.settings["TriggerMode"] == "On"
        assert c.settings["TriggerSource"] == "Software"
        _check_accounting(s, tmp_path / "stereo.zarr", cam)
    fs = FrameStore(tmp_path / "stereo.zarr")
    assert fs.n_frames("left") == fs.n_frames("right") == 20


def test_gige_200_frames(tmp_path, fake_gv):
    from dicvd.ingest.aravis import CameraConfig, acquire, list_cameras
    address = fake_gv("DICVD-OK")
    found = {c.serial: c for c in list_cameras()}
    assert found["DICVD-OK"].address == "127.0.0.1" and found["DICVD-OK"].protocol == "GigEVision"
    # 200 fps: the fake camera and the Aravis receive thread share two busy cores with the tests
    s = acquire(address, tmp_path / "gv.zarr", n_frames=200,
                config=CameraConfig(**VGA, frame_rate_hz=200.0))
    print(s.report(), s.cameras["left"].stream_stats)
    c = s.cameras["left"]
    assert c.frames_received == 200 and c.settings["serial"] == "DICVD-OK"
    assert c.settings["TriggerMode"] == "Off" and c.stream_stats["n_received_packets"] > 0
    ids, status, meta = _check_accounting(s, tmp_path / "gv.zarr")
    assert len(ids) >= 200
    ok = status == 0
    assert np.all(np.diff(meta["t_device_ns"][ok]) > 0)
    # packets lost on a busy machine show up as incomplete frames, never silently
    assert c.stream_stats["n_missing_packets"] == 0 or len(c.incomplete_frame_ids) > 0


def test_gige_packet_loss_is_reported(tmp_path, fake_gv):
    """With 0.2 % of GVSP packets dropped by the camera and resends off, about a third of the
    640x480 frames (220 packets each) lose a packet: each must be flagged or listed as dropped."""
    from dicvd.ingest.aravis import CameraConfig, acquire
    address = fake_gv("DICVD-LOSSY", lost_per_thousand=2)
    s = acquire(address, tmp_path / "lossy.zarr", n_frames=200,
                config=CameraConfig(**VGA, frame_rate_hz=200.0, packet_resend=False))
    print(s.report(), s.cameras["left"].stream_stats)
    c = s.cameras["left"]
    assert c.stream_stats["n_missing_packets"] > 0
    assert len(c.incomplete_frame_ids) + len(c.dropped_frame_ids) > 0
    assert not s.ok
    ids, status, _ = _check_accounting(s, tmp_path / "lossy.zarr")
    flagged = set(ids[status != 0])
    assert set(c.incomplete_frame_ids) <= flagged
    assert {FRAME_STATUS[int(v)] for v in status[status != 0]} <= {"incomplete", "timeout", "missing",
                                                                 "size-mismatch"}


def test_gige_opened_by_the_id_acquire_list_prints(tmp_path, fake_gv):
    """As a user does: `dicvd acquire --list`, then `--camera` with the id it printed. The fake
    camera on 127.0.0.1 answers discovery on loopback *and* on eth0; Aravis' open-by-id kept the
    eth0 answer, the stream went to eth0's address, and the acquisition hung with no frame."""
    fake_gv("DICVD-ID")
    store = tmp_path / "store"
    r = _dicvd("acquire", "--list", store=store)
    assert r.returncode == 0, r.stderr
    line = next(ln for ln in r.stdout.splitlines() if "serial DICVD-ID" in ln)
    device_id = line.split()[0]
    assert device_id == "Aravis-Fake-DICVD-ID" and "127.0.0.1 (GigEVision)" in line
    r = _dicvd("acquire", "gv", "run01", "--camera", device_id, "--frames", "30", "--width", "160",
               "--height", "120", "--fps", "100", store=store)
    assert r.returncode == 0, (r.stdout, r.stderr)
    assert "30 received, 30 stored, 0 dropped, 0 incomplete" in r.stdout, r.stdout
    acq = Store(store).stage_dir("gv", "run01", "acquire")
    fs = FrameStore(acq / "frames.zarr")
    assert fs.array("left").shape == (30, 120, 160)
    assert np.all(np.diff(fs.meta("left")["frame_id"]) == 1)
    doc = json.loads((acq / "acquisition.json").read_text())
    assert doc["cameras"]["left"]["settings"]["serial"] == "DICVD-ID"


def test_gige_silent_camera_and_unknown_id_end_with_a_message(tmp_path, fake_gv):
    """A camera that sends no frame (the fake GigE camera waits for a hardware trigger that never
    comes) ends at the start-up timeout with a message naming it, its address, the host
    interface and what the stream received; an id nobody answers to ends with what was tried.
    Neither publishes anything."""
    fake_gv("DICVD-MUTE")
    store = tmp_path / "store"
    r = _dicvd("acquire", "gv", "run01", "--camera", "Aravis-Fake-DICVD-MUTE", "--frames", "5", "--width", "160",
               "--height", "120", "--trigger", "hardware", "--startup-timeout", "3", store=store)
    assert r.returncode == 2, (r.stdout, r.stderr)
    for part in ("camera 'Aravis-Fake-DICVD-MUTE' (left) sent no frame within 3 s",
                 "not one stream packet arrived", "at 127.0.0.1 through host interface 127.0.0.1",
                 "hardware trigger on Line0", "--startup-timeout"):
        assert part in r.stderr, (part, r.stderr)
    r = _dicvd("acquire", "gv", "run02", "--camera", "Aravis-Fake-NOSUCH", "--frames", "5", store=store)
    assert r.returncode == 2, (r.stdout, r.stderr)
    for part in ("camera 'Aravis-Fake-NOSUCH': cannot open it", "tried: discovery on all interfaces found",
                 "'Aravis-Fake-DICVD-MUTE'", "cameras found"):
        assert part in r.stderr, (part, r.stderr)
    for run in ("run01", "run02"):
        assert Store(store).manifest("gv", run, "acquire", missing_ok=True) is None
        versions = Store(store).run_dir("gv", run) / "stages" / ".versions"
        assert not list(versions.glob("acquire-*")), "an acquisition without frames left a directory"


def test_startup_timeout_in_the_library(tmp_path, fake_gv):
    """acquire() by id with a camera that sends nothing: DicvdError after a clean stop."""
    from dicvd.ingest.aravis import CameraConfig, acquire
    fake_gv("DICVD-LIB")
    with pytest.raises(DicvdError, match=r"'Aravis-Fake-DICVD-LIB' \(left\) sent no frame within 2 s"):
        acquire("Aravis-Fake-DICVD-LIB", tmp_path / "f.zarr", n_frames=5,
                config=CameraConfig(width_px=160, height_px=120, trigger="hardware", startup_timeout_s=2.0))
    with pytest.raises(DicvdError, match=r"startup_timeout_s=0"):
        acquire("Fake_1", tmp_path / "g.zarr", n_frames=5, config=CameraConfig(startup_timeout_s=0))


def test_bad_camera_and_settings_write_nothing(tmp_path, aravis):
    from dicvd.ingest.aravis import CameraConfig, acquire
    out = tmp_path / "frames.zarr"
    with pytest.raises(DicvdError, match=r"camera 'Nope_42': cannot open it.*cameras found"):
        acquire("Nope_42", out, n_frames=5)
    with pytest.raises(DicvdError, match=r"pixel_format 'RGB8'; dicvd stores"):
        acquire("Fake_1", out, n_frames=5, config=CameraConfig(pixel_format="RGB8"))
    with pytest.raises(DicvdError, match=r"width_px=5000 not possible"):
        acquire("Fake_1", out, n_frames=5, config=CameraConfig(width_px=5000, height_px=480))
    with pytest.raises(DicvdError, match=r"TriggerSource='Line7' not offered.*'Line0', 'Software'"):
        acquire("Fake_1", out, n_frames=5, config=CameraConfig(trigger="hardware", trigger_source="Line7"))
    with pytest.raises(DicvdError, match=r"exposure_us=1.0 outside"):
        acquire("Fake_1", out, n_frames=5, config=CameraConfig(exposure_us=1.0))
    assert not out.exists()


def test_writer_overrun_is_reported_not_silent(tmp_path, aravis, monkeypatch):
    """A disk slower than the camera: frames beyond max_queue_mb are dropped *and reported*,
    with placeholders in the store; the grabber never waits on the writer."""
    import time as _time

    import dicvd.ingest.aravis as arv
    from storage.frames import FrameWriter

    class SlowDisk(FrameWriter):
        def append(self, frames, **meta):
            _time.sleep(0.02)  # 50 frames/s at most
            super().append(frames, **meta)

    monkeypatch.setattr(arv, "FrameWriter", SlowDisk)
    s = arv.acquire("Fake_1", tmp_path / "slow.zarr", n_frames=120,
                    config=arv.CameraConfig(width_px=320, height_px=240, frame_rate_hz=400.0,
                                            max_queue_mb=1.0))
    c = s.cameras["left"]
    assert c.frames_received == 120 and c.n_queue_overruns > 0 and not s.ok
    assert len(c.dropped_frame_ids) == c.n_queue_overruns and c.n_underruns == 0
    ids, status, _ = _check_accounting(s, tmp_path / "slow.zarr")
    assert np.count_nonzero(status == 4) == c.n_queue_overruns and len(ids) == 120


def test_hardware_trigger_features_are_set(tmp_path, aravis):
    """Hardware trigger: FrameStart on Line0, rising edge (the fake camera has no real line, so
    only the GenICam features are checked; frames, if any, are accounted as usual)."""
    from dicvd.ingest.aravis import CameraConfig, acquire
    s = acquire("Fake_1", tmp_path / "hw.zarr", seconds=0.3,
                config=CameraConfig(width_px=320, height_px=240, trigger="hardware",
                                    trigger_source="Line0", trigger_activation="RisingEdge"))
    st = s.cameras["left"].settings
    assert (st["TriggerMode"], st["TriggerSource"], st["TriggerActivation"]) == ("On", "Line0", "RisingEdge")
    assert s.stopped_by == "seconds"
    if s.frames_received:
        _check_accounting(s, tmp_path / "hw.zarr")
