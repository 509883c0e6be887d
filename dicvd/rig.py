"""Rig design calculators (thesis eqs 2.1-2.2, 4.15-4.18, 5.26-5.31) and the rig file loader.

All lengths in mm unless the name says otherwise; speeds in m/s.

Notes on the thesis equations (each checked by derivation; tests pin the numbers):

- Eq 4.16 is printed as ``dZ = -dd Z^2 / (t f + dZ)``, which is dimensionally inconsistent
  (mm^2 + mm). Differentiating/stepping eq 4.15 ``Z = f t / d`` by one disparity step ``dd`` gives
  ``dZ = -dd Z^2 / (t f + Z dd)`` (Grewe & Kak), used here; for ``Z dd << t f`` both tend
  to ``Z^2 dd / (t f)``.
- Eq 4.17-4.18 (convergent rig, pan angle ``phi``) is printed with ``[A - B]``; the derivative
  of the right-image coordinate with respect to depth gives ``[A + B]`` (with ``b = t``,
  ``z = Z``), and only ``A + B`` reduces to the canonical ``Z^2 dd / (t f)`` at ``phi = 0``,
  independent of ``x``, as the thesis' Figure 4.7 shows. ``A + B`` is used here.
- Eq 5.27 multiplies the frame length by the required overlap ``f_overlap``; the distance a
  frame may advance while keeping that overlap is ``(1 - f_overlap) L_frame``. Both agree at
  the thesis' 50 % (its 90 m/s example); ``(1 - overlap)`` is used here.

Example
-------
>>> round(max_speed_overlap_m_s(4.8, 300.0, 4.0, 500.0, overlap=0.5), 2)
90.0
>>> round(max_speed_blur_m_s(4.8, 300.0, 4.0, 640, exposure_ms=0.006), 2)
93.75
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dicvd.errors import DicvdError
from dicvd.mount import Mount
from dicvd.mount import rotation_rpy_deg as _rotation_rpy

__all__ = [
    "DepthOfField", "depth_of_field", "hyperfocal_distance_mm",
    "depth_resolution_canonical_mm", "depth_resolution_convergent_mm",
    "max_speed_overlap_m_s", "max_speed_blur_m_s", "max_speed_m_s",
    "footprint_mm", "mm_per_px", "rotation_rpy_deg", "image_axes_in_vehicle",
    "CameraSpec", "StereoSpec", "Mount", "Design", "Rig", "load_rig", "rig_from_dict",
    "rig_report", "format_rig_report",
]


# --------------------------------------------------------------------------------------------
# Calculators
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DepthOfField:
    """Near and far limits of acceptable sharpness (mm); ``far_mm`` is inf beyond the hyperfocal distance."""

    near_mm: float
    far_mm: float
    hyperfocal_mm: float

    @property
    def depth_mm(self) -> float:
        return self.far_mm - self.near_mm


def hyperfocal_distance_mm(focal_length_mm: float, f_number: float, coc_mm: float) -> float:
    """Focus distance from which the far limit of eq 2.2 is at infinity: Z = f + f^2 / (N c)."""
    return focal_length_mm + focal_length_mm ** 2 / (f_number * coc_mm)


def depth_of_field(focus_distance_mm: float, focal_length_mm: float, f_number: float,
                   coc_mm: float) -> DepthOfField:
    """Thesis eqs 2.1-2.2: D_N = Z f^2 / (f^2 + N c (Z - f)), D_F = Z f^2 / (f^2 - N c (Z - f)).

    Example
    -------
    >>> d = depth_of_field(300.0, 4.0, 2.8, 0.0075)
    >>> round(d.near_mm, 1), round(d.far_mm, 1)
    (216.1, 490.6)
    """
    Z, f, N, c = float(focus_distance_mm), float(focal_length_mm), float(f_number), float(coc_mm)
    if Z <= f:
        raise DicvdError(f"depth of field: focus distance {Z} mm must exceed the focal length {f} mm")
    near = Z * f * f / (f * f + N * c * (Z - f))
    den = f * f - N * c * (Z - f)
    far = Z * f * f / den if den > 0 else math.inf
    return DepthOfField(near, far, hyperfocal_distance_mm(f, N, c))


def depth_resolution_canonical_mm(distance_mm: float, baseline_mm: float, focal_length_mm: float,
                                  disparity_step_mm: float) -> float:
    """Depth step for one disparity step in a parallel rig (eq 4.16 as derived from 4.15):
    |dZ| = dd Z^2 / (t f + Z dd).

    ``disparity_step_mm`` is the disparity resolution on the sensor: pixels x pixel size
    (1 px, or 1/16 px with sub-pixel block matching, thesis section 4.2.1).

    Example
    -------
    >>> round(depth_resolution_canonical_mm(300.0, 120.0, 4.0, 0.0075), 4)
    1.3997
    """
    Z, t, f, dd = map(float, (distance_mm, baseline_mm, focal_length_mm, disparity_step_mm))
    return dd * Z * Z / (t * f + Z * dd)


def depth_resolution_convergent_mm(distance_mm: float, baseline_mm: float, focal_length_mm: float,
                                   disparity_step_mm: float, pan_deg: float, x_mm: float = 0.0) -> float:
    """Depth step for one disparity step in a convergent rig (eqs 4.17-4.18, with A + B, see module doc).

    dZ = dd cos^2(phi - beta) [Z^2/(t f) + (t/f) (1 - Z x/(t f))^2], beta = atan((t - Z x / f) / Z)

    ``x_mm`` is the horizontal sensor position of the point in the left image (mm from the
    principal point), ``pan_deg`` the right camera's pan towards the left one (toe-in).
    At ``pan_deg = 0`` this equals ``Z^2 dd / (t f)`` for every ``x``.

    Example
    -------
    >>> round(depth_resolution_convergent_mm(300.0, 120.0, 4.0, 0.0075, 0.0), 4)
    1.4062
    """
    Z, t, f, dd = map(float, (distance_mm, baseline_mm, focal_length_mm, disparity_step_mm))
    phi = math.radians(pan_deg)
    beta = math.atan((t - Z * x_mm / f) / Z)
    A = Z * Z / (t * f)
    B = (t / f) * (1.0 - Z * x_mm / (t * f)) ** 2
    return dd * math.cos(phi - beta) ** 2 * (A + B)


def footprint_mm(sensor_length_mm: float, distance_mm: float, focal_length_mm: float) -> float:
    """Ground length seen along one sensor side: L_frame = L_sensor Z / f (eq 5.28)."""
    return float(sensor_length_mm) * float(distance_mm) / float(focal_length_mm)


def mm_per_px(pixel_size_mm: float, distance_mm: float, focal_length_mm: float) -> float:
    """Ground length seen by one pixel: L_pixel = pixel size x Z / f (eq 5.29-5.30)."""
    return float(pixel_size_mm) * float(distance_mm) / float(focal_length_mm)


def max_speed_overlap_m_s(sensor_length_mm: float, distance_mm: float, focal_length_mm: float, fps: float,
                          overlap: float = 0.5) -> float:
    """Eq 5.27-5.28 with the advance per frame (1 - overlap) L_frame (see module doc), in m/s."""
    if not 0.0 <= overlap < 1.0:
        raise DicvdError(f"overlap must be a fraction in [0, 1), got {overlap}")
    return (1.0 - overlap) * footprint_mm(sensor_length_mm, distance_mm, focal_length_mm) * float(fps) / 1000.0


def max_speed_blur_m_s(sensor_length_mm: float, distance_mm: float, focal_length_mm: float, n_pixels: int,
                       exposure_ms: float, blur_px: float = 1.0) -> float:
    """Eq 5.29-5.31: V = blur_px L_pixel / t_exposure (the thesis allows one pixel of blur), in m/s."""
    if exposure_ms <= 0:
        raise DicvdError(f"exposure_ms must be > 0, got {exposure_ms}")
    l_pixel = footprint_mm(sensor_length_mm, distance_mm, focal_length_mm) / float(n_pixels)
    return float(blur_px) * l_pixel / (float(exposure_ms) * 1e-3) / 1000.0


def max_speed_m_s(sensor_length_mm: float, distance_mm: float, focal_length_mm: float, fps: float, n_pixels: int,
                  exposure_ms: float, overlap: float = 0.5, blur_px: float = 1.0) -> float:
    """Eq 5.26: the lower of the overlap and the motion-blur limits."""
    return min(max_speed_overlap_m_s(sensor_length_mm, distance_mm, focal_length_mm, fps, overlap),
               max_speed_blur_m_s(sensor_length_mm, distance_mm, focal_length_mm, n_pixels, exposure_ms, blur_px))


def rotation_rpy_deg(rpy_deg) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (extrinsic x-y-z), the campaign spec's camera->vehicle mounting."""
    return _rotation_rpy(*rpy_deg)


# --------------------------------------------------------------------------------------------
# Rig file
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraSpec:
    """One camera of the rig (rig file ``cameras.<name>``)."""

    width_px: int
    height_px: int
    pixel_size_um: float
    fps: float
    exposure_ms: float
    focal_length_mm: float
    f_number: float
    K: tuple | None = None      # 3x3 rows, calibrated [px]
    dist: tuple | None = None   # k1, k2, p1, p2[, k3]

    @property
    def pixel_size_mm(self) -> float:
        return self.pixel_size_um / 1000.0

    @property
    def sensor_mm(self) -> tuple[float, float]:
        return self.width_px * self.pixel_size_mm, self.height_px * self.pixel_size_mm

    @property
    def K_array(self) -> np.ndarray:
        """Calibrated K if given, else the nominal one from the lens (principal point at the centre)."""
        if self.K is not None:
            return np.asarray(self.K, float)
        f = self.focal_length_mm / self.pixel_size_mm
        return np.array([[f, 0.0, (self.width_px - 1) / 2], [0.0, f, (self.height_px - 1) / 2], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class StereoSpec:
    baseline_mm: float
    toe_in_deg: float = 0.0


@dataclass(frozen=True)
class Design:
    """Design targets (rig file ``design``, optional).

    ``circle_of_confusion_mm`` None -> the pixel size (a blur spot within one pixel is sharp
    for a machine-vision sensor); ``focus_distance_mm`` None -> the distance to the ground
    along the optical axis; ``disparity_step_px`` the disparity resolution (1 px; block
    matching reaches 1/16 px).
    """

    overlap: float = 0.5
    blur_px: float = 1.0
    circle_of_confusion_mm: float | None = None
    focus_distance_mm: float | None = None
    disparity_step_px: float = 1.0


@dataclass(frozen=True)
class Rig:
    cameras: dict = field(default_factory=dict)   # name -> CameraSpec ("left" first)
    mount: Mount = Mount(300.0)
    stereo: StereoSpec | None = None
    design: Design = Design()
    source: str = "rig"

    @property
    def primary(self) -> CameraSpec:
        return self.cameras["left"] if "left" in self.cameras else next(iter(self.cameras.values()))


def _num(d: dict, key: str, where: str, *, positive: bool = True, default=None, integer: bool = False):
    if key not in d or d[key] is None:
        if default is not None:
            return default
        raise DicvdError(f"{where}: missing key {key!r}")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DicvdError(f"{where}.{key}: expected a number, got {v!r}")
    if not math.isfinite(v) or (positive and v <= 0):
        raise DicvdError(f"{where}.{key}: must be a finite {'positive ' if positive else ''}number, got {v!r}")
    if integer:
        if int(v) != v:
            raise DicvdError(f"{where}.{key}: must be an integer, got {v!r}")
        return int(v)
    return float(v)


def _check_keys(d: dict, allowed: set, where: str):
    if not isinstance(d, dict):
        raise DicvdError(f"{where}: expected a mapping, got {type(d).__name__}")
    extra = sorted(set(d) - allowed)
    if extra:
        raise DicvdError(f"{where}: unknown key(s) {extra}; allowed: {sorted(allowed)}")


def _camera(d: dict, where: str) -> CameraSpec:
    _check_keys(d, {"width_px", "height_px", "pixel_size_um", "fps", "exposure_ms", "focal_length_mm",
                    "f_number", "K", "dist"}, where)
    K = d.get("K")
    if K is not None:
        try:
            Ka = np.asarray(K, float)
        except (TypeError, ValueError):
            raise DicvdError(f"{where}.K: expected 3x3 numbers [[fx,0,cx],[0,fy,cy],[0,0,1]]") from None
        if Ka.shape != (3, 3) or not np.all(np.isfinite(Ka)) or Ka[0, 0] <= 0 or Ka[1, 1] <= 0:
            raise DicvdError(f"{where}.K: expected 3x3 [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {K!r}")
        K = tuple(map(tuple, Ka.tolist()))
    dist = d.get("dist")
    if dist is not None:
        try:
            da = np.asarray(dist, float).ravel()
        except (TypeError, ValueError):
            raise DicvdError(f"{where}.dist: expected [k1, k2, p1, p2] or [k1, k2, p1, p2, k3]") from None
        if da.size not in (4, 5) or not np.all(np.isfinite(da)):
            raise DicvdError(f"{where}.dist: expected 4 or 5 numbers [k1, k2, p1, p2, k3], got {dist!r}")
        dist = tuple(da.tolist())
    return CameraSpec(width_px=_num(d, "width_px", where, integer=True), height_px=_num(d, "height_px", where, integer=True),
                      pixel_size_um=_num(d, "pixel_size_um", where), fps=_num(d, "fps", where),
                      exposure_ms=_num(d, "exposure_ms", where), focal_length_mm=_num(d, "focal_length_mm", where),
                      f_number=_num(d, "f_number", where), K=K, dist=dist)


def rig_from_dict(d: dict, *, source: str = "rig") -> Rig:
    """Validate a rig mapping (the rig-file shape) into a :class:`Rig`; DicvdError names the key."""
    _check_keys(d, {"cameras", "stereo", "mount", "design"}, source)
    cams = d.get("cameras")
    if not isinstance(cams, dict) or not cams:
        raise DicvdError(f"{source}: missing key 'cameras' (a mapping with at least 'left')")
    _check_keys(cams, {"left", "right"}, f"{source}: cameras")
    if "left" not in cams:
        raise DicvdError(f"{source}: cameras: missing key 'left'")
    cameras = {name: _camera(c, f"{source}: cameras.{name}") for name, c in cams.items()}
    stereo = None
    if d.get("stereo") is not None:
        s = d["stereo"]
        _check_keys(s, {"baseline_mm", "toe_in_deg"}, f"{source}: stereo")
        if "right" not in cameras:
            raise DicvdError(f"{source}: stereo: given but cameras.right is missing; add the right camera or drop 'stereo'")
        stereo = StereoSpec(_num(s, "baseline_mm", f"{source}: stereo"),
                            _num(s, "toe_in_deg", f"{source}: stereo", positive=False, default=0.0))
    elif "right" in cameras:
        raise DicvdError(f"{source}: cameras.right given but no 'stereo' section; add stereo: {{baseline_mm: ...}}")
    m = d.get("mount")
    if m is None:
        raise DicvdError(f"{source}: missing key 'mount' ({{height_mm: ..., rpy_deg: [r, p, y]}})")
    _check_keys(m, {"height_mm", "rpy_deg", "xyz_mm"}, f"{source}: mount")
    xyz = m.get("xyz_mm", [0.0, 0.0, 0.0])   # optical centre off the vehicle origin (a contact-patch camera)
    if not isinstance(xyz, (list, tuple)) or len(xyz) != 3 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in xyz):
        raise DicvdError(f"{source}: mount.xyz_mm: expected [x, y, z] in mm, got {xyz!r}")
    rpy = m.get("rpy_deg", [180.0, 0.0, -90.0])
    if not isinstance(rpy, (list, tuple)) or len(rpy) != 3 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in rpy):
        raise DicvdError(f"{source}: mount.rpy_deg: expected [roll, pitch, yaw] in degrees, got {rpy!r}")
    mount = Mount(_num(m, "height_mm", f"{source}: mount"), tuple(float(v) for v in rpy), float(xyz[0]), float(xyz[1]))
    ds = d.get("design") or {}
    _check_keys(ds, {"overlap", "blur_px", "circle_of_confusion_mm", "focus_distance_mm", "disparity_step_px"},
                f"{source}: design")
    overlap = _num(ds, "overlap", f"{source}: design", positive=False, default=0.5)
    if not 0.0 <= overlap < 1.0:
        raise DicvdError(f"{source}: design.overlap: a fraction in [0, 1), got {overlap}")
    design = Design(overlap=overlap, blur_px=_num(ds, "blur_px", f"{source}: design", default=1.0),
                    circle_of_confusion_mm=_num(ds, "circle_of_confusion_mm", f"{source}: design") if ds.get(
                        "circle_of_confusion_mm") is not None else None,
                    focus_distance_mm=_num(ds, "focus_distance_mm", f"{source}: design") if ds.get(
                        "focus_distance_mm") is not None else None,
                    disparity_step_px=_num(ds, "disparity_step_px", f"{source}: design", default=1.0))
    return Rig(cameras=cameras, mount=mount, stereo=stereo, design=design, source=source)


def load_rig(path: str | Path) -> Rig:
    """Read and validate a rig YAML file.

    Example
    -------
    >>> rig = load_rig("rig.yaml")          # doctest: +SKIP
    >>> print(format_rig_report(rig_report(rig)))   # doctest: +SKIP
    """
    from dicvd.spec import read_yaml
    path = Path(path)
    d = read_yaml(path, "rig file")
    if not isinstance(d, dict):
        raise DicvdError(f"rig file {path}: expected a mapping with cameras, mount (stereo, design optional)")
    return rig_from_dict(d, source=str(path))


def _travel_axis(R_vc: np.ndarray) -> tuple[float, float, float]:
    """Direction of travel (vehicle +x) in the image plane: (cos, sin) of its angle to image x, optical-axis tilt."""
    fwd_cam = R_vc.T @ np.array([1.0, 0.0, 0.0])  # vehicle x in camera coordinates
    down_cam = R_vc.T @ np.array([0.0, 0.0, -1.0])
    tilt = math.degrees(math.acos(np.clip(down_cam[2], -1.0, 1.0)))
    v = fwd_cam[:2]
    n = float(np.linalg.norm(v))
    if n < 1e-9:
        return 1.0, 0.0, tilt
    return float(v[0] / n), float(v[1] / n), tilt


_VEHICLE_AXES = (((1, 0, 0), "forward (+x)"), ((-1, 0, 0), "rearward (-x)"), ((0, 1, 0), "left (+y)"),
                 ((0, -1, 0), "right (-y)"), ((0, 0, 1), "up (+z)"), ((0, 0, -1), "down (-z)"))


def image_axes_in_vehicle(R_vc: np.ndarray) -> dict:
    """Where the image axes point on the vehicle: ``{"image_x": ..., "image_top": ...}``.

    Image x is the camera's +x column of ``R_vehicle_cam`` (to the right in the image), the top of
    the image its -y column (OpenCV's y points down the image). Each is named by the vehicle
    axis it lies on (x forward, y left, z up), or given with its angle to the nearest one.

    Examples
    --------
    >>> image_axes_in_vehicle(rotation_rpy_deg((180, 0, -90)))   # the default mount
    {'image_x': 'right (-y)', 'image_top': 'forward (+x)'}
    >>> image_axes_in_vehicle(rotation_rpy_deg((180, 0, 0)))     # image x along travel
    {'image_x': 'forward (+x)', 'image_top': 'left (+y)'}
    """
    R = np.asarray(R_vc, float)
    out = {}
    for key, v in (("image_x", R[:, 0]), ("image_top", -R[:, 1])):
        cos = [float(np.dot(v, a)) for a, _ in _VEHICLE_AXES]
        k = int(np.argmax(cos))
        off_deg = math.degrees(math.acos(min(1.0, cos[k])))
        out[key] = _VEHICLE_AXES[k][1] if off_deg < 0.5 else f"{off_deg:.0f} deg off {_VEHICLE_AXES[k][1]}"
    return out


def rig_report(rig: Rig) -> dict:
    """All design figures of the rig, keys named with units (for ``dicvd rig RIGFILE``).

    Figures use the left camera's nominal lens (focal_length_mm, pixel size); ``Z`` is the distance
    to the ground along the optical axis (mount height / cos(tilt)); lengths along the direction
    of travel follow the mount's yaw (vehicle x projected into the image). ``image_x`` and
    ``image_top`` say where the image axes point on the vehicle (:func:`image_axes_in_vehicle`):
    the default mount (180, 0, -90) has the top of the image forward, so travel runs along the
    image height; the thesis' 90 m/s example (640 px along travel) needs image x forward, (180, 0, 0).
    """
    cam = rig.primary
    des = rig.design
    c, s, tilt = _travel_axis(rig.mount.R_vehicle_cam)
    if tilt >= 80.0:
        raise DicvdError(f"{rig.source}.mount.rpy_deg: the optical axis is {tilt:.0f} deg from straight down; "
                         "a ground camera must look down (rpy_deg [180, 0, yaw] is straight down)")
    Z = rig.mount.height_mm / math.cos(math.radians(tilt))
    f = cam.focal_length_mm
    p = cam.pixel_size_mm
    w_mm, h_mm = footprint_mm(cam.sensor_mm[0], Z, f), footprint_mm(cam.sensor_mm[1], Z, f)
    # Length of the image rectangle along the travel direction, and its pixel count.
    l_travel = min(w_mm / abs(c) if abs(c) > 1e-9 else math.inf, h_mm / abs(s) if abs(s) > 1e-9 else math.inf)
    px_travel = l_travel / mm_per_px(p, Z, f)
    sensor_travel = px_travel * p
    v_ov = max_speed_overlap_m_s(sensor_travel, Z, f, cam.fps, des.overlap)
    v_bl = max_speed_blur_m_s(sensor_travel, Z, f, px_travel, cam.exposure_ms, des.blur_px)
    coc = des.circle_of_confusion_mm if des.circle_of_confusion_mm is not None else p
    focus = des.focus_distance_mm if des.focus_distance_mm is not None else Z
    dof = depth_of_field(focus, f, cam.f_number, coc)
    rep = {
        "camera": "left" if "left" in rig.cameras else next(iter(rig.cameras)),
        "sensor_width_mm": cam.sensor_mm[0], "sensor_height_mm": cam.sensor_mm[1],
        "distance_to_ground_mm": Z, "optical_axis_tilt_deg": tilt,
        "footprint_width_mm": w_mm, "footprint_height_mm": h_mm,
        **image_axes_in_vehicle(rig.mount.R_vehicle_cam),
        "footprint_along_travel_mm": l_travel, "pixels_along_travel": px_travel,
        "mm_per_px": mm_per_px(p, Z, f),
        "overlap": des.overlap, "blur_px": des.blur_px,
        "max_speed_overlap_m_s": v_ov, "max_speed_blur_m_s": v_bl,
        "max_speed_m_s": min(v_ov, v_bl), "max_speed_km_h": 3.6 * min(v_ov, v_bl),
        "speed_limited_by": "overlap" if v_ov <= v_bl else "motion blur",
        "focus_distance_mm": focus, "circle_of_confusion_mm": coc, "f_number": cam.f_number,
        "depth_of_field_near_mm": dof.near_mm, "depth_of_field_far_mm": dof.far_mm,
        "depth_of_field_mm": dof.depth_mm, "hyperfocal_distance_mm": dof.hyperfocal_mm,
    }
    if cam.K is not None:
        K = cam.K_array
        rep["calibrated_focal_length_mm"] = float(K[0, 0]) * p
        rep["calibrated_mm_per_px"] = Z / float(K[0, 0])
    if rig.stereo is not None:
        dd_mm = des.disparity_step_px * p
        t = rig.stereo.baseline_mm
        rep.update({
            "baseline_mm": t, "toe_in_deg": rig.stereo.toe_in_deg, "disparity_step_px": des.disparity_step_px,
            "disparity_at_ground_px": f * t / Z / p,
            "depth_resolution_mm": depth_resolution_canonical_mm(Z, t, f, dd_mm),
            "depth_resolution_subpixel_1_16_mm": depth_resolution_canonical_mm(Z, t, f, p / 16.0),
        })
        if rig.stereo.toe_in_deg != 0.0:
            half_w = cam.sensor_mm[0] / 2
            vals = [depth_resolution_convergent_mm(Z, t, f, dd_mm, rig.stereo.toe_in_deg, x)
                    for x in np.linspace(-half_w, half_w, 33)]
            rep["depth_resolution_convergent_min_mm"] = float(min(vals))
            rep["depth_resolution_convergent_max_mm"] = float(max(vals))
        # Ground seen by both cameras of a parallel rig (along the baseline).
        rep["stereo_overlap_width_mm"] = max(0.0, w_mm - t)
    return rep


_LABELS = {
    "camera": "camera", "sensor_width_mm": "sensor width", "sensor_height_mm": "sensor height",
    "distance_to_ground_mm": "distance to ground (optical axis)", "optical_axis_tilt_deg": "optical axis tilt",
    "footprint_width_mm": "ground footprint, image width", "footprint_height_mm": "ground footprint, image height",
    "image_x": "image x (rightwards) points", "image_top": "top of the image points",
    "footprint_along_travel_mm": "footprint along travel", "pixels_along_travel": "pixels along travel",
    "mm_per_px": "ground resolution", "overlap": "required overlap", "blur_px": "allowed blur",
    "max_speed_overlap_m_s": "max speed (overlap, eq 5.27)", "max_speed_blur_m_s": "max speed (blur, eq 5.29)",
    "max_speed_m_s": "max speed (eq 5.26)", "max_speed_km_h": "max speed", "speed_limited_by": "limited by",
    "focus_distance_mm": "focus distance", "circle_of_confusion_mm": "circle of confusion", "f_number": "f-number",
    "depth_of_field_near_mm": "depth of field near (eq 2.1)", "depth_of_field_far_mm": "depth of field far (eq 2.2)",
    "depth_of_field_mm": "depth of field", "hyperfocal_distance_mm": "hyperfocal distance",
    "calibrated_focal_length_mm": "calibrated focal length", "calibrated_mm_per_px": "calibrated ground resolution",
    "baseline_mm": "stereo baseline", "toe_in_deg": "toe-in", "disparity_step_px": "disparity step",
    "disparity_at_ground_px": "disparity at ground", "depth_resolution_mm": "depth resolution (eq 4.16)",
    "depth_resolution_subpixel_1_16_mm": "depth resolution at 1/16 px",
    "depth_resolution_convergent_min_mm": "depth resolution convergent min (eq 4.17)",
    "depth_resolution_convergent_max_mm": "depth resolution convergent max (eq 4.17)",
    "stereo_overlap_width_mm": "width seen by both cameras",
}
_UNITS = (("_m_s", "m/s"), ("_km_h", "km/h"), ("_mm", "mm"), ("_deg", "deg"), ("_px", "px"))


def format_rig_report(report: dict) -> str:
    """Aligned text table of :func:`rig_report`, one figure per line with its unit.

    Example
    -------
    >>> print(format_rig_report({"max_speed_m_s": 90.0}))
    max speed (eq 5.26)  90 m/s
    """
    rows = []
    for key, val in report.items():
        unit = next((u for suf, u in _UNITS if key.endswith(suf)), "")
        if key == "mm_per_px" or key == "calibrated_mm_per_px":
            unit = "mm/px"
        if key == "overlap":
            val, unit = 100.0 * val, "%"
        if isinstance(val, float):
            txt = "inf" if math.isinf(val) else f"{val:.4g}"
        else:
            txt = str(val)
        rows.append((_LABELS.get(key, key), f"{txt} {unit}".rstrip()))
    width = max((len(a) for a, _ in rows), default=0)
    return "\n".join(f"{a:<{width}}  {b}" for a, b in rows)
