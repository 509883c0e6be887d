"""Serialisation round trips, OpenCV FileStorage interop, quality report + plots, undistortion."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import yaml

from dicvd.calib import (MonoParams, StereoParams, TargetSpec, calibrate_mono_images, calibrate_stereo_images,
                         coverage, load_calibration, load_opencv_intrinsics, load_opencv_stereo, plot_coverage,
                         plot_view_errors, quality_report, remap_stack, save_calibration, save_opencv_filestorage,
                         stereo_quality_report, undistort_maps, undistort_points)
from dicvd.calib.targets import detect_target, object_points
from dicvd.calib.io import calibration_from_dict, calibration_to_dict
from dicvd.calib.undistort import distort_points
from dicvd.errors import DicvdError
from dicvd.sim.targets import default_target_camera, project_target, render_target

SPEC = TargetSpec("chessboard", 9, 6, 25.0)


@pytest.fixture(scope="module")
def real_stereo(left_images, right_images):
    return calibrate_stereo_images(left_images, right_images, SPEC, StereoParams())


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_stereo_round_trip(real_stereo, tmp_path, suffix):
    path = save_calibration(real_stereo, tmp_path / f"cal{suffix}")
    text = path.read_text()
    d = json.loads(text) if suffix == ".json" else yaml.safe_load(text)
    assert d["kind"] == "stereo" and {"M1", "D1", "M2", "D2", "R", "T", "R1", "P1", "Q"} <= set(d)
    back = load_calibration(path)
    for a in ("R", "T", "E", "F", "R1", "R2", "P1", "P2", "Q"):
        assert np.allclose(getattr(back, a), getattr(real_stereo, a))
    assert np.allclose(back.left.K, real_stereo.left.K) and np.allclose(back.right.dist, real_stereo.right.dist)
    assert back.baseline_mm == pytest.approx(real_stereo.baseline_mm)
    assert back.view_names == real_stereo.view_names
    assert stereo_quality_report(back)["epipolar"]["rectified_row_mean_px"] == pytest.approx(
        stereo_quality_report(real_stereo)["epipolar"]["rectified_row_mean_px"], abs=1e-3)


def test_mono_round_trip(real_stereo):
    cal = real_stereo.left
    back = calibration_from_dict(calibration_to_dict(cal))
    assert np.allclose(back.K, cal.K) and np.allclose(back.rvecs, cal.rvecs) and back.target == cal.target
    assert np.allclose(back.per_view_rms_px, cal.per_view_rms_px)


def test_opencv_filestorage_round_trip(real_stereo, tmp_path):
    paths = save_opencv_filestorage(real_stereo, tmp_path)
    assert [p.name for p in paths] == ["intrinsics.yml", "extrinsics.yml"]
    assert paths[0].read_text().startswith("%YAML:1.0")
    back = load_opencv_stereo(*paths)
    assert np.allclose(back.left.K, real_stereo.left.K) and np.allclose(back.Q, real_stereo.Q)
    assert isinstance(load_opencv_intrinsics(paths[0]).R, np.ndarray)  # extrinsics.yml found beside it
    mono = save_opencv_filestorage(real_stereo.left, tmp_path / "mono")[0]
    m = load_calibration(mono)
    assert np.allclose(m.K, real_stereo.left.K) and m.n_views == real_stereo.left.n_views


def test_published_opencv_files(opencv_stereo_dir):
    cal = load_opencv_intrinsics(opencv_stereo_dir / "left_intrinsics.yml")
    assert cal.K[0, 0] == pytest.approx(535.91573396163199) and cal.image_size_px == (640, 480)
    with pytest.raises(DicvdError, match="no extrinsics.yml beside it"):
        load_opencv_intrinsics(opencv_stereo_dir / "intrinsics.yml")


def test_load_errors(tmp_path):
    with pytest.raises(DicvdError, match="does not exist"):
        load_calibration(tmp_path / "nope.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("kind: mono\nimage_width: 640\n")
    with pytest.raises(DicvdError, match="missing key 'camera_matrix'"):
        load_calibration(p)


def test_quality_report_and_plots(real_stereo, tmp_path):
    rep = stereo_quality_report(real_stereo)
    left = rep["left"]
    assert left["n_views"] == 13 and 0.3 < left["coverage"]["hull_fraction"] < 1.0
    assert set(left["per_view_rms_px"]) == set(real_stereo.left.view_names)
    assert rep["baseline_mm"] == pytest.approx(real_stereo.baseline_mm)
    yaml.safe_dump(rep)  # plain types only
    for f in (plot_view_errors(real_stereo.left, tmp_path / "err.png"),
              plot_coverage(real_stereo.left, tmp_path / "cov.png")):
        assert f.stat().st_size > 5000 and f.read_bytes()[:4] == b"\x89PNG"


def test_coverage_counts_cells():
    pts = np.array([[10, 10], [630, 10], [10, 470], [630, 470]], float)
    cov = coverage(pts, (640, 480), grid=(2, 2))
    assert cov["cells_fraction"] == 1.0 and cov["hull_fraction"] == pytest.approx(620 * 460 / (640 * 480))


def test_points_match_remapped_image():
    """Undistorting feature points == detecting on the remapped (undistorted) frame."""
    cam = default_target_camera()
    spec = TargetSpec("chessboard", 9, 6, 20.0)
    rvec, tvec = np.radians([10.0, -15.0, 5.0]), np.array([-90.0, -60.0, 420.0])
    img = render_target(spec, cam, rvec, tvec, blur_sigma_px=1.0, rng=np.random.default_rng(3))
    raw = project_target(spec, cam, rvec, tvec)
    ideal, _ = cv2.projectPoints(object_points(spec).astype(float), rvec, tvec, cam.K, None)
    ideal = ideal.reshape(-1, 2)
    # Point route: exact inversion of the distortion model.
    assert np.abs(undistort_points(raw, cam.K, cam.dist) - ideal).max() < 1e-4
    assert np.abs(distort_points(ideal, cam.K, cam.dist) - raw).max() < 1e-6
    # Frame route: remap the frame, detect there.
    maps = undistort_maps(cam.K, cam.dist, (640, 480))
    und = remap_stack(img[None], maps)[0]
    d = detect_target(und, spec)
    assert d.found
    err = np.linalg.norm(d.corners_px - ideal, axis=1)
    assert np.sqrt(np.mean(err ** 2)) < 0.1


def test_remap_stack_chunks_and_checks_size():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    maps = undistort_maps(K, [-0.2, 0.05, 0, 0, 0], (640, 480))
    frames = np.random.default_rng(0).integers(0, 255, (5, 480, 640), dtype=np.uint8)
    a = remap_stack(frames, maps, chunk=2)
    b = np.stack([cv2.remap(f, maps.map1, maps.map2, cv2.INTER_LINEAR) for f in frames])
    assert np.array_equal(a, b)
    with pytest.raises(DicvdError, match="calibration is for 640x480"):
        remap_stack(np.zeros((2, 240, 320), np.uint8), maps)


def test_k3_option(left_images):
    a = calibrate_mono_images(left_images, SPEC, MonoParams(k3=False))
    b = calibrate_mono_images(left_images, SPEC, MonoParams(k3=True))
    assert a.dist[4] == 0.0 and b.dist[4] != 0.0
    assert "k3" in b.std_intrinsics
