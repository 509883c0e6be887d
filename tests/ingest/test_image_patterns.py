"""Image folders holding several cameras' frames (file patterns per camera), and an image folder's
own frame ids and camera timestamps (a frames CSV, or numbers in the file names) in the spec."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml

from dicvd.errors import DicvdError
from dicvd.ingest.images import ingest_frames, probe_source
from dicvd.spec import load_spec
from storage.frames import FrameStore
from tests.helpers import SHARED_DATA
from tests.ingest import synth

OPENCV_STEREO = SHARED_DATA / "opencv-stereo-chessboard"


def _spec(tmp_path, frames=None, calibration=None):
    raw = {"campaign": "patterns", "runs": [{"name": "run01", "fps": 200.0,
                                             "frames": frames or {"left": {"images": "cams"}}}]}
    raw["rig"] = {"calibration": calibration} if calibration else {"stereo_baseline_mm": 120.0}
    (tmp_path / "campaign.yaml").write_text(yaml.safe_dump(raw))
    return tmp_path / "campaign.yaml"


@pytest.fixture
def shared_folder(tmp_path):
    """One folder with a stereo pair's frames, cam0_*.png and cam1_*.png (different content)."""
    left, right = synth.make_frames(12, seed=1), synth.make_frames(12, seed=2)
    synth.write_images(left, tmp_path / "cams", pattern="cam0_{i}{ext}")
    synth.write_images(right, tmp_path / "cams", pattern="cam1_{i}{ext}")
    return tmp_path, left, right


def test_pattern_per_camera_picks_its_frames(shared_folder):
    tmp, left, right = shared_folder
    spec = load_spec(_spec(tmp, {"left": {"images": "cams", "pattern": "cam0_*.png"},
                                 "right": {"images": "cams", "pattern": "cam1_*.png"}}))
    frames = spec["runs"][0]["frames"]
    assert frames["left"]["pattern"] == "cam0_*.png"
    ingest_frames(frames, tmp / "frames.zarr")
    fs = FrameStore(tmp / "frames.zarr")
    assert np.array_equal(fs.frames("left"), left) and np.array_equal(fs.frames("right"), right)


def test_mixed_folder_refused_naming_folder_and_pattern(shared_folder):
    """Before: the 24 files of both cameras were ingested as one camera of 24 frames."""
    tmp, _, _ = shared_folder
    run = load_spec(_spec(tmp))["runs"][0]
    with pytest.raises(DicvdError) as e:
        probe_source(run["frames"]["left"], what="frames.left")
    msg = str(e.value)
    assert str(tmp / "cams") in msg and "2 patterns" in msg
    assert "pattern: 'cam0_*.png'" in msg and "'cam1_#.png': 12 files" in msg
    with pytest.raises(DicvdError, match="no images .* matching 'cam2_\\*.png'"):
        probe_source({"images": str(tmp / "cams"), "pattern": "cam2_*.png"})


def test_mixed_image_sizes_refused(tmp_path):
    synth.write_images(synth.make_frames(4), tmp_path / "cams", pattern="f{i}{ext}")
    cv2.imwrite(str(tmp_path / "cams" / "f9.png"), np.zeros((30, 40), np.uint8))
    with pytest.raises(DicvdError, match="one size.*pattern"):
        probe_source({"images": str(tmp_path / "cams")})


def test_calibration_images_pattern_on_the_opencv_set(tmp_path):
    """The OpenCV sample set keeps left*.jpg and right*.jpg in one folder: refused as one camera,
    taken per camera with a pattern."""
    from tasks.calibrate import _images
    data = tmp_path / "calib"
    shutil.copytree(OPENCV_STEREO, data)
    tgt = {"type": "chessboard", "cols": 9, "rows": 6, "square_mm": 25.0}
    spec = load_spec(_spec(tmp_path, {"left": {"images": "calib", "pattern": "left*.jpg"}},
                           {"images": {"left": "calib"}, "target": tgt}))
    cal = spec["rig"]["calibration"]
    with pytest.raises(DicvdError) as e:
        _images(cal, "left")
    assert str(data) in str(e.value) and "pattern: 'left*.jpg'" in str(e.value)
    spec = load_spec(_spec(tmp_path, {"left": {"images": "calib", "pattern": "left*.jpg"}},
                           {"images": {"left": {"images": "calib", "pattern": "left*.jpg"},
                                       "right": {"images": "calib", "pattern": "right*.jpg"}},
                            "target": tgt}))
    cal = spec["rig"]["calibration"]
    left, right = _images(cal, "left"), _images(cal, "right")
    assert len(left) == len(right) == 13
    assert all(p.name.startswith("left") for p in left) and all(p.name.startswith("right") for p in right)
    with pytest.raises(DicvdError, match=r"rig.calibration.images.left.patern: unknown key; did you mean 'pattern'"):
        load_spec(_spec(tmp_path, None, {"images": {"left": {"images": "calib", "patern": "l*.jpg"}},
                                          "target": tgt}))


@pytest.mark.parametrize("how", ["csv", "csv by name", "names"])
def test_frame_ids_and_timestamps_from_the_spec(tmp_path, how):
    n = 10
    frames = synth.make_frames(n, seed=3)
    ids = np.array([5, 6, 7, 9, 10, 11, 12, 13, 14, 15])           # frame 8 dropped by the camera
    t_us = 1_000_000 + (ids - 5) * 500                               # 2 kHz camera clock
    if how == "names":
        folder = tmp_path / "cams"
        folder.mkdir()
        for k in range(n):
            cv2.imwrite(str(folder / f"img_{k:03d}_id{ids[k]}_t{t_us[k]}.png"), frames[k])
        ts = {"names": r"_id(?P<frame_id>\d+)_t(?P<time>\d+)", "unit": "us"}
    else:
        synth.write_images(frames, tmp_path / "cams")
        names = [f"frame_{k}.png" for k in range(n)]
        df = pd.DataFrame({"file": names, "id": ids, "t_ms": t_us / 1000.0})
        ts = {"file": "cams/frames.csv", "frame_id": "id", "time": {"channel": "t_ms", "unit": "ms"}}
        if how == "csv by name":
            df = df.iloc[::-1]          # rows in any order, matched by the image column
            ts["image"] = "file"
        df.to_csv(tmp_path / "cams" / "frames.csv", index=False)
    run = load_spec(_spec(tmp_path, {"left": {"images": "cams", "timestamps": ts}}))["runs"][0]
    info = probe_source(run["frames"]["left"])
    assert np.array_equal(info.frame_id, ids)
    assert np.array_equal(info.t_device_ns, t_us * 1000)
    ingest_frames(run["frames"], tmp_path / "frames.zarr", infos={"left": info})
    meta = FrameStore(tmp_path / "frames.zarr").meta("left")
    assert np.array_equal(meta["frame_id"], ids) and np.array_equal(meta["t_device_ns"], t_us * 1000)


def test_bad_timestamps_specs_refused(tmp_path):
    synth.write_images(synth.make_frames(4), tmp_path / "cams")
    pd.DataFrame({"id": [1, 2, 3], "t": [0.0, 0.1, 0.2]}).to_csv(tmp_path / "cams" / "frames.csv", index=False)

    def run(ts):
        return load_spec(_spec(tmp_path, {"left": {"images": "cams", "timestamps": ts}}))["runs"][0]

    with pytest.raises(DicvdError, match="has 3 rows for 4 images"):
        probe_source(run({"file": "cams/frames.csv", "frame_id": "id"})["frames"]["left"])
    with pytest.raises(DicvdError, match=r"frames.left.timestamps.time.channel: frames.csv has no column 'tt'"):
        probe_source(run({"file": "cams/frames.csv", "time": {"channel": "tt", "unit": "s"}})["frames"]["left"],
                     what="frames.left")
    with pytest.raises(DicvdError, match="timestamps.unit: missing"):
        run({"names": r"_t(?P<time>\d+)"})
    with pytest.raises(DicvdError, match="either file:"):
        run({"unit": "us"})
    with pytest.raises(DicvdError, match="does not match"):
        probe_source(run({"names": r"_t(?P<time>\d+)", "unit": "us"})["frames"]["left"])
