"""Live acquisition through Aravis: the built-in Fake camera and the fake GigE camera on 127.0.0.1.

Every test checks the accounting invariant: each id in the received span is either stored (ok or
flagged incomplete) or listed as dropped - no frame disappears silently.
"""
from __future__ import annotations

import _thread
import threading

import numpy as np
import pytest

from dicvd.errors import DicvdError
from storage.frames import FRAME_STATUS, FrameStore

VGA = dict(width_px=640, height_px=480)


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


def test_stop_event_and_ctrl_c_keep_everything(tmp_path, aravis):
    from dicvd.ingest.aravis import CameraConfig, acquire
    stop = threading.Event()
    threading.Timer(0.8, stop.set).start()
    s = acquire("Fake_1", tmp_path / "a.zarr", config=CameraConfig(**VGA, frame_rate_hz=200.0),
                stop_event=stop)
    assert s.stopped_by == "stop_event" and s.frames_received > 10
    ids, _, _ = _check_accounting(s, tmp_path / "a.zarr")
    assert len(ids) == s.frames_received  # a partial last chunk is flushed too

    threading.Timer(0.8, _thread.interrupt_main).start()  # what Ctrl-C does
    s = acquire("Fake_1", tmp_path / "b.zarr", config=CameraConfig(**VGA, frame_rate_hz=200.0))
    assert s.stopped_by == "interrupt" and s.frames_received > 10
    ids, _, _ = _check_accounting(s, tmp_path / "b.zarr")
    assert len(ids) == s.frames_received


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
