"""Rig design calculators against the thesis' worked example and hand-computed values, rig file loader."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from dicvd.errors import DicvdError
from dicvd.rig import (depth_of_field, depth_resolution_canonical_mm, depth_resolution_convergent_mm,
                       footprint_mm, format_rig_report, hyperfocal_distance_mm, load_rig, max_speed_blur_m_s,
                       max_speed_m_s, max_speed_overlap_m_s, mm_per_px, rig_report, rotation_rpy_deg)

RIG = {
    "cameras": {
        "left": {"width_px": 640, "height_px": 480, "pixel_size_um": 7.5, "fps": 500, "exposure_ms": 0.006,
                 "focal_length_mm": 4.0, "f_number": 2.8},
        "right": {"width_px": 640, "height_px": 480, "pixel_size_um": 7.5, "fps": 500, "exposure_ms": 0.006,
                  "focal_length_mm": 4.0, "f_number": 2.8},
    },
    "stereo": {"baseline_mm": 120.0, "toe_in_deg": 0.0},
    "mount": {"height_mm": 300.0, "rpy_deg": [180, 0, 0]},  # image x along the direction of travel
    "design": {"overlap": 0.5, "blur_px": 1.0, "circle_of_confusion_mm": 0.0075, "focus_distance_mm": 300},
}


def test_thesis_worked_example():
    # Section 5.6: 4.8 mm / 640 px sensor, Z = 300 mm, f = 4 mm, 500 fps, 0.006 ms, 50 % overlap.
    assert max_speed_overlap_m_s(4.8, 300.0, 4.0, 500.0, overlap=0.5) == pytest.approx(90.0)
    assert max_speed_blur_m_s(4.8, 300.0, 4.0, 640, exposure_ms=0.006) == pytest.approx(93.75)
    assert max_speed_m_s(4.8, 300.0, 4.0, 500.0, 640, 0.006, overlap=0.5) == pytest.approx(90.0)
    assert footprint_mm(4.8, 300.0, 4.0) == pytest.approx(360.0)
    assert mm_per_px(0.0075, 300.0, 4.0) == pytest.approx(0.5625)


def test_thesis_worked_example_from_rig_file(tmp_path):
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(RIG))
    rep = rig_report(load_rig(p))
    assert rep["max_speed_overlap_m_s"] == pytest.approx(90.0)
    assert rep["max_speed_blur_m_s"] == pytest.approx(93.75)
    assert rep["max_speed_m_s"] == pytest.approx(90.0) and rep["speed_limited_by"] == "overlap"
    assert rep["footprint_width_mm"] == pytest.approx(360.0) and rep["footprint_height_mm"] == pytest.approx(270.0)
    assert rep["mm_per_px"] == pytest.approx(0.5625)
    text = format_rig_report(rep)
    assert "max speed (eq 5.26)" in text and "90 m/s" in text and "mm/px" in text


def test_travel_along_the_short_side():
    # The campaign default mount (yaw -90): the image's 480 px side points forward.
    from dicvd.rig import rig_from_dict
    d = dict(RIG, mount={"height_mm": 300.0, "rpy_deg": [180, 0, -90]})
    rep = rig_report(rig_from_dict(d))
    assert rep["pixels_along_travel"] == pytest.approx(480.0)
    assert rep["max_speed_overlap_m_s"] == pytest.approx(0.5 * 270.0 * 500 / 1000)  # 67.5 m/s
    assert rep["max_speed_blur_m_s"] == pytest.approx(93.75)  # blur does not depend on the axis


def test_overlap_fraction_means_kept_overlap():
    # 75 % overlap kept -> a frame may advance a quarter of its length.
    assert max_speed_overlap_m_s(4.8, 300.0, 4.0, 500.0, overlap=0.75) == pytest.approx(45.0)


def test_depth_of_field_hand_computed():
    # Eqs 2.1-2.2, Z = 300, f = 4, N = 2.8, CoC = 0.0075 mm: N c (Z - f) = 0.021 * 296 = 6.216.
    d = depth_of_field(300.0, 4.0, 2.8, 0.0075)
    assert d.near_mm == pytest.approx(300 * 16 / (16 + 6.216))   # 216.06 mm
    assert d.far_mm == pytest.approx(300 * 16 / (16 - 6.216))    # 490.60 mm
    assert d.near_mm == pytest.approx(216.0605, abs=1e-3) and d.far_mm == pytest.approx(490.5969, abs=1e-3)
    # Smaller aperture -> deeper field (thesis Fig 2.9b).
    assert depth_of_field(300.0, 4.0, 8.0, 0.0075).depth_mm > d.depth_mm
    # At the hyperfocal distance the far limit reaches infinity.
    H = hyperfocal_distance_mm(4.0, 2.8, 0.0075)
    assert H == pytest.approx(4 + 16 / 0.021)
    assert math.isinf(depth_of_field(H + 1.0, 4.0, 2.8, 0.0075).far_mm)
    with pytest.raises(DicvdError):
        depth_of_field(3.0, 4.0, 2.8, 0.0075)


def test_depth_resolution_canonical_hand_computed():
    # Z = 300, t = 120, f = 4, one 7.5 um pixel: 0.0075 * 300^2 / (120 * 4 + 300 * 0.0075) = 675 / 482.25.
    assert depth_resolution_canonical_mm(300.0, 120.0, 4.0, 0.0075) == pytest.approx(1.399689, abs=1e-6)
    # Exact one-step change of eq 4.15, Z = f t / d.
    d = 4.0 * 120.0 / 300.0
    assert depth_resolution_canonical_mm(300.0, 120.0, 4.0, 0.0075) == pytest.approx(300.0 - 4.0 * 120.0 / (d + 0.0075))
    # Quadratic growth with distance (Fig 4.6).
    assert depth_resolution_canonical_mm(600.0, 120.0, 4.0, 0.0075) > 3.9 * depth_resolution_canonical_mm(
        300.0, 120.0, 4.0, 0.0075)


def test_depth_resolution_convergent_hand_computed():
    # Pan 0 reduces to the canonical first-order Z^2 dd / (t f) = 675 / 480 at every x.
    for x in (-2.0, 0.0, 1.5):
        assert depth_resolution_convergent_mm(300.0, 120.0, 4.0, 0.0075, 0.0, x) == pytest.approx(1.40625)
    # Pan 10 deg, x = 0: beta = atan(120/300) = 21.801 deg, cos^2(-11.801 deg) = 0.958172,
    # A + B = 187.5 + 30 = 217.5, dd = 0.0075 -> 1.63125 * 0.958172 = 1.563017 mm.
    assert depth_resolution_convergent_mm(300.0, 120.0, 4.0, 0.0075, 10.0, 0.0) == pytest.approx(1.563017, abs=1e-5)


def test_depth_resolution_convergent_matches_triangulation():
    """Finite-difference check of eq 4.17 on a toed-in rig: right camera at (t, 0, 0) panned by phi."""
    Z, t, f, phi = 300.0, 120.0, 4.0, math.radians(10.0)
    for x in (-1.0, 0.0, 1.2):
        def x_right(Zp):
            X = Zp * x / f  # the point on the left pixel's ray
            return f * math.tan(phi + math.atan((X - t) / Zp))
        h = 1e-3
        dxdZ = (x_right(Z + h) - x_right(Z - h)) / (2 * h)
        expected = 0.0075 / abs(dxdZ)
        assert depth_resolution_convergent_mm(Z, t, f, 0.0075, 10.0, x) == pytest.approx(expected, rel=1e-5)


def test_rotation_matches_simulator_convention():
    from dicvd.sim.camera import rotation_from_euler_deg
    for rpy in ([180, 0, -90], [3, -5, 20]):
        assert np.allclose(rotation_rpy_deg(rpy), rotation_from_euler_deg(*rpy))


def test_mount_convention_image_axes_match_the_simulator():
    """(180, 0, -90): top of the image forward, image x to the vehicle's right, as the simulator renders it
    (tests/sim/test_render_ground.py: driving forward moves the ground down the image)."""
    from dicvd.mount import Mount
    from dicvd.rig import image_axes_in_vehicle
    from dicvd.sim.camera import R_BODY_CAM_DOWN, Pose
    R = Mount(300.0).R_body_cam
    assert np.allclose(R, R_BODY_CAM_DOWN) and np.allclose(R, Pose.looking_down(300.0).R_world_cam)
    assert np.allclose(R @ [0, -1, 0], [1, 0, 0])   # camera -y (image up) -> vehicle +x
    assert np.allclose(R @ [1, 0, 0], [0, -1, 0])   # camera +x (image right) -> vehicle -y (right)
    assert image_axes_in_vehicle(R) == {"image_x": "right (-y)", "image_top": "forward (+x)"}
    assert image_axes_in_vehicle(rotation_rpy_deg([180, 0, 0])) == {"image_x": "forward (+x)", "image_top": "left (+y)"}
    assert image_axes_in_vehicle(rotation_rpy_deg([180, 0, 180])) == {"image_x": "rearward (-x)",
                                                                      "image_top": "right (-y)"}
    assert image_axes_in_vehicle(rotation_rpy_deg([180, 0, -80]))["image_top"] == "10 deg off forward (+x)"


@pytest.mark.parametrize("patch, key", [
    ({"cameras": {"left": {**RIG["cameras"]["left"], "fps": "fast"}}, "stereo": None}, "cameras.left.fps"),
    ({"cameras": {"left": {k: v for k, v in RIG["cameras"]["left"].items() if k != "exposure_ms"}},
      "stereo": None}, "'exposure_ms'"),
    ({"mount": {"rpy_deg": [180, 0, 0]}}, "height_mm"),
    ({"mount": {"height_mm": 300, "rpy_deg": [180, 0]}}, "mount.rpy_deg"),
    ({"stereo": {"baseline": 120}}, "stereo: unknown key"),
    ({"design": {"overlap": 1.5}}, "design.overlap"),
    ({"cameras": {"left": {**RIG["cameras"]["left"], "K": [[1, 0], [0, 1]]}}, "stereo": None}, "cameras.left.K"),
    ({"stereo": None}, "no 'stereo' section"),
])
def test_rig_file_errors_name_the_key(tmp_path, patch, key):
    d = {**RIG, **patch}
    d = {k: v for k, v in d.items() if v is not None}
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(DicvdError) as exc:
        load_rig(p)
    assert key in str(exc.value) and str(p) in str(exc.value)


def test_rig_with_calibration_and_convergence(tmp_path):
    left = {**RIG["cameras"]["left"], "K": [[540.0, 0, 320], [0, 540.0, 240], [0, 0, 1]], "dist": [-0.2, 0.05, 0, 0]}
    d = {**RIG, "cameras": {"left": left, "right": RIG["cameras"]["right"]},
         "stereo": {"baseline_mm": 120.0, "toe_in_deg": 10.0}, "design": {"disparity_step_px": 0.0625}}
    p = tmp_path / "rig.yaml"
    p.write_text(yaml.safe_dump(d))
    rig = load_rig(p)
    assert rig.cameras["left"].dist == (-0.2, 0.05, 0.0, 0.0)
    rep = rig_report(rig)
    assert rep["calibrated_mm_per_px"] == pytest.approx(300 / 540)
    assert rep["depth_resolution_mm"] == pytest.approx(depth_resolution_canonical_mm(300, 120, 4, 0.0075 / 16))
    assert rep["depth_resolution_convergent_min_mm"] < rep["depth_resolution_convergent_max_mm"]
    assert rep["circle_of_confusion_mm"] == pytest.approx(0.0075)  # default: the pixel size
    assert "depth resolution (eq 4.16)" in format_rig_report(rep)
