"""Recorded runs into frames.zarr: image folders, lossless video, stereo, DAQ times, bad input."""
from __future__ import annotations

import os

import cv2
import numpy as np
import pytest
import zarr

from dicvd.errors import DicvdError
from storage.fingerprint import stat_fingerprint as source_fingerprint
from dicvd.ingest.daq import read_daq, sync_frames
from dicvd.ingest.images import (ingest_frames, ingest_images, ingest_video,
                                 probe_images, read_header)
from storage.frames import FrameStore, FrameStoreConfig
from tests.ingest import synth

N = 40


def _nothing_written(path):
    return not path.exists()


@pytest.mark.parametrize("ext,dtype", [(".png", np.uint8), (".png", np.uint16), (".tif", np.uint8),
                                       (".tif", np.uint16), (".bmp", np.uint8)])
def test_image_folder_roundtrip(tmp_path, ext, dtype):
    frames = synth.make_frames(N, dtype=dtype)
    synth.write_images(frames, tmp_path / "cam0", ext)
    h = read_header(tmp_path / "cam0" / f"frame_0{ext}")
    assert (h.height_px, h.width_px, h.dtype) == (48, 64, np.dtype(dtype))
    calls = []
    s = ingest_images(tmp_path / "cam0", tmp_path / "frames.zarr",
                      progress=lambda cam, done, total: calls.append((cam, done, total)))
    assert s.n_frames == N and s.dtype == np.dtype(dtype).name
    fs = FrameStore(tmp_path / "frames.zarr")
    assert np.array_equal(fs.frames("left"), frames)  # natural order: frame_2 before frame_10
    assert np.array_equal(fs.meta("left")["frame_id"], np.arange(N))
    assert calls[-1] == ("left", N, N) and calls[0] == ("left", 16, N)


def test_natural_sort():
    from dicvd.ingest.images import natural_key
    names = ["img10.png", "img9.png", "img100.png", "IMG1.png"]
    assert sorted(names, key=natural_key) == ["IMG1.png", "img9.png", "img10.png", "img100.png"]


def test_simulated_run_images_csv_equals_video_mf4(tmp_path):
    """The same run recorded two ways gives identical frames and DAQ times."""
    n = 120
    frames = synth.make_frames(n, h=96, w=128, seed=3)
    edges = synth.edge_times(n)
    df = synth.daq_frame(edges, duration_s=edges[-1] + 0.004)
    synth.write_images(frames, tmp_path / "cam0", ".png")
    synth.write_video(frames, tmp_path / "cam0.mkv")
    synth.write_csv(df, tmp_path / "daq.csv")
    synth.write_mf4(df, tmp_path / "daq.mf4", units={"wheel_rpm": "rpm"})
    results = {}
    for name, src, daq in (("a", {"images": "cam0"}, "daq.csv"), ("b", {"video": "cam0.mkv"}, "daq.mf4")):
        spec = synth.daq_spec(daq)
        if daq.endswith(".mf4"):
            spec["time"] = {"channel": "time", "unit": "s"}
        log = read_daq(spec, base_dir=tmp_path)
        sync = sync_frames(log, n_frames=n, fps=synth.TRIGGER_HZ)
        assert sync.ok, sync.report()
        out = tmp_path / f"{name}.zarr"
        ingest_frames({"left": src}, out, base_dir=tmp_path, t_daq_s={"left": sync.t_daq_s})
        fs = FrameStore(out)
        results[name] = (fs.frames("left"), fs.meta("left")["t_daq_s"], log.table)
    fa, ta, tab_a = results["a"]
    fb, tb, tab_b = results["b"]
    assert np.array_equal(fa, frames) and np.array_equal(fb, frames)
    assert np.array_equal(ta, tb)
    assert np.max(np.abs(ta - edges)) < 0.2 / synth.DAQ_RATE_HZ  # each frame on its edge
    assert np.allclose(tab_a.to_numpy(), tab_b.to_numpy(), rtol=1e-8, atol=1e-9)


def test_stereo_pair_and_mixed_sources(tmp_path):
    left = synth.make_frames(N, seed=1)
    right = synth.make_frames(N, seed=2)
    synth.write_images(left, tmp_path / "left", ".tif")
    synth.write_video(right, tmp_path / "right.avi")
    out = ingest_frames({"left": {"images": str(tmp_path / "left")},
                         "right": {"video": str(tmp_path / "right.avi")}}, tmp_path / "frames.zarr",
                        config=FrameStoreConfig(chunk_frames=8, compressor="zstd"))
    assert {k: v.n_frames for k, v in out.items()} == {"left": N, "right": N}
    fs = FrameStore(tmp_path / "frames.zarr")
    assert fs.cameras == ["left", "right"]
    assert np.array_equal(fs.frames("left"), left) and np.array_equal(fs.frames("right"), right)


def test_timestamps_from_file_names(tmp_path):
    frames = synth.make_frames(5)
    synth.write_images(frames, tmp_path / "c", ".png", pattern="f{i}_t" + "{i}000.png")
    ingest_images(tmp_path / "c", tmp_path / "f.zarr", timestamp_pattern=r"_t(\d+)", timestamp_unit="us")
    assert np.array_equal(FrameStore(tmp_path / "f.zarr").meta("left")["t_system_ns"],
                          np.arange(5) * 1_000_000)


# -- bad input: DicvdError naming the file, nothing written -------------------------------

def _folder(tmp_path, n=N, ext=".png", dtype=np.uint8):
    frames = synth.make_frames(n, dtype=dtype)
    return synth.write_images(frames, tmp_path / "cam0", ext)


def test_empty_folder(tmp_path):
    (tmp_path / "cam0").mkdir()
    (tmp_path / "cam0" / "notes.txt").write_text("x")
    with pytest.raises(DicvdError, match=r"cam0: no images .*notes\.txt"):
        ingest_images(tmp_path / "cam0", tmp_path / "frames.zarr")
    assert _nothing_written(tmp_path / "frames.zarr")
    with pytest.raises(DicvdError, match="image folder not found"):
        ingest_images(tmp_path / "nope", tmp_path / "frames.zarr")


@pytest.mark.parametrize("ext", [".png", ".tif", ".bmp"])
def test_truncated_file_found_before_writing(tmp_path, ext):
    paths = _folder(tmp_path, ext=ext)
    bad = paths[25]
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])
    with pytest.raises(DicvdError, match=rf"{bad.name}: truncated"):
        ingest_images(tmp_path / "cam0", tmp_path / "frames.zarr")
    assert _nothing_written(tmp_path / "frames.zarr")


def test_garbage_file_and_bad_signature(tmp_path):
    paths = _folder(tmp_path)
    paths[3].write_bytes(b"this is not a png at all" * 20)
    with pytest.raises(DicvdError, match=rf"{paths[3].name}: not a PNG, TIFF or BMP"):
        ingest_images(tmp_path / "cam0", tmp_path / "frames.zarr")
    assert _nothing_written(tmp_path / "frames.zarr")


def test_corrupted_data_mid_write_leaves_nothing(tmp_path):
    """A file with a valid header and IEND but corrupted pixel data fails only when decoded."""
    paths = _folder(tmp_path)
    data = bytearray(paths[30].read_bytes())
    start = data.index(b"IDAT") + 4
    data[start:start + 40] = b"\x00" * 40  # zlib stream destroyed, size and chunks intact
    paths[30].write_bytes(bytes(data))
    probe_images(tmp_path / "cam0")  # the header pass cannot see it ...
    with pytest.raises(DicvdError, match=rf"{paths[30].name}: OpenCV cannot decode"):
        ingest_images(tmp_path / "cam0", tmp_path / "frames.zarr", config=FrameStoreConfig(chunk_frames=8))
    assert _nothing_written(tmp_path / "frames.zarr")  # ... and the partial store is removed


def test_failure_in_existing_store_removes_only_own_camera(tmp_path):
    good = synth.make_frames(N, seed=9)
    synth.write_images(good, tmp_path / "right", ".png")
    ingest_images(tmp_path / "right", tmp_path / "frames.zarr", camera="right")
    paths = _folder(tmp_path)
    data = bytearray(paths[20].read_bytes())
    start = data.index(b"IDAT") + 4
    data[start:start + 40] = b"\x00" * 40
    paths[20].write_bytes(bytes(data))
    with pytest.raises(DicvdError, match=paths[20].name):
        ingest_images(tmp_path / "cam0", tmp_path / "frames.zarr", camera="left")
    fs = FrameStore(tmp_path / "frames.zarr")
    assert fs.cameras == ["right"] and "left_meta" not in zarr.open_group(str(fs.path), mode="r")
    assert np.array_equal(fs.frames("right"), good)


def test_mixed_sizes_and_bit_depths(tmp_path):
    paths = _folder(tmp_path)
    cv2.imwrite(str(paths[12]), np.zeros((50, 64), np.uint8))
    with pytest.raises(DicvdError, match=rf"{paths[12].name}: image is 64x50 but frame_0.png is 64x48"):
        ingest_images(tmp_path / "cam0", tmp_path / "frames.zarr")
    cv2.imwrite(str(paths[12]), np.zeros((48, 64), np.uint16))
    with pytest.raises(DicvdError, match=rf"{paths[12].name}: image is 16-bit but frame_0.png is 8-bit"):
        ingest_images(tmp_path / "cam0", tmp_path / "frames.zarr")
    assert _nothing_written(tmp_path / "frames.zarr")


def test_bad_videos(tmp_path):
    (tmp_path / "junk.mkv").write_bytes(os.urandom(5000))
    with pytest.raises(DicvdError, match=r"junk\.mkv: OpenCV cannot open"):
        ingest_video(tmp_path / "junk.mkv", tmp_path / "frames.zarr")
    with pytest.raises(DicvdError, match=r"gone\.avi: video file not found"):
        ingest_video(tmp_path / "gone.avi", tmp_path / "frames.zarr")
    assert _nothing_written(tmp_path / "frames.zarr")


def test_stereo_count_mismatch_and_live_source(tmp_path):
    synth.write_images(synth.make_frames(N), tmp_path / "l", ".png")
    synth.write_images(synth.make_frames(N - 1), tmp_path / "r", ".png")
    with pytest.raises(DicvdError, match=r"different frame counts \{'left': 40, 'right': 39\}"):
        ingest_frames({"left": {"images": str(tmp_path / "l")}, "right": {"images": str(tmp_path / "r")}},
                      tmp_path / "frames.zarr")
    with pytest.raises(DicvdError, match="live source"):
        ingest_frames({"left": {"camera": "Fake_1"}}, tmp_path / "frames.zarr")
    with pytest.raises(DicvdError, match="DAQ times for 40 frames"):
        ingest_frames({"left": {"images": str(tmp_path / "l")}}, tmp_path / "frames.zarr",
                      t_daq_s={"left": np.zeros(3)})
    assert _nothing_written(tmp_path / "frames.zarr")


# -- fingerprints ----------------------------------------------------------------------------

def test_source_fingerprint(tmp_path):
    paths = _folder(tmp_path, n=5)
    (tmp_path / "daq.csv").write_text("time_s,v\n0,1\n")
    srcs = [tmp_path / "cam0", tmp_path / "daq.csv"]
    a = source_fingerprint(srcs)
    assert a == source_fingerprint(srcs) and len(a) == 32
    st = paths[2].stat()
    os.utime(paths[2], ns=(st.st_atime_ns, st.st_mtime_ns + 1000))
    b = source_fingerprint(srcs)
    assert b != a
    (tmp_path / "cam0" / "frame_5.png").write_bytes(paths[0].read_bytes())
    c = source_fingerprint(srcs)
    assert c != b
    # moving the campaign keeps it (relative paths, rename keeps mtimes)
    moved = tmp_path / "moved"
    moved.mkdir()
    (tmp_path / "cam0").rename(moved / "cam0")
    (tmp_path / "daq.csv").rename(moved / "daq.csv")
    assert source_fingerprint([moved / "cam0", moved / "daq.csv"]) == c
    with pytest.raises(DicvdError, match="source not found"):
        source_fingerprint([tmp_path / "cam0"])
