"""The camera-to-vehicle mount: one definition for the rig file, the simulator and the measurements.

Convention (rig.yaml and the campaign spec): ``height_mm`` of the optical centre above the
ground, ``rpy_deg`` rotating camera axes (OpenCV: x right, y down, z optical axis) into vehicle
axes (x forward, y left, z up) as ``R_body_cam = Rz(yaw) Ry(pitch) Rx(roll)``, and optional
``x_mm``/``y_mm`` of the optical centre from the vehicle origin. The columns of ``R_body_cam``
are the camera axes in vehicle axes. The default (180, 0, -90) gives
``R_body_cam = [[0, -1, 0], [-1, 0, 0], [0, 0, -1]]``: looking straight down, image x (camera +x)
to the vehicle's right (-y), the top of the image (camera -y) forward (+x), so travel runs
along the image height (480 px of a 640 x 480 sensor; the ground moves down the image when
driving forward). (180, 0, 0) puts image x forward instead (travel along the 640 px width,
the thesis' worked example of eqs 5.26-5.31), the top of the image to the left.

Examples
--------
>>> Mount(300.0).R_body_cam @ [0.0, 0.0, 1.0]   # the optical axis points down
array([ 0.,  0., -1.])
>>> Mount(300.0).R_body_cam @ [0.0, -1.0, 0.0]  # the top of the image points forward
array([1., 0., 0.])
>>> Mount(300.0).R_body_cam @ [1.0, 0.0, 0.0]   # image x points to the vehicle's right
array([ 0., -1.,  0.])
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dicvd.errors import DicvdError

__all__ = ["Mount", "as_mount", "rotation_rpy_deg"]


def rotation_rpy_deg(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (same convention as the simulator and the INS).

    Examples
    --------
    >>> np.round(rotation_rpy_deg(0, 0, 90) @ [1.0, 0, 0], 12).tolist()
    [0.0, 1.0, 0.0]
    """
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    R = rz @ ry @ rx
    return np.where(np.abs(R) < 1e-15, 0.0, R)


@dataclass(frozen=True)
class Mount:
    """Camera-to-vehicle mounting of a ground-facing camera (the left camera of a stereo rig).

    Parameters
    ----------
    height_mm : float
        Height of the optical centre above the (nominal, flat) ground.
    rpy_deg : tuple of 3 floats
        Rotation camera axes -> vehicle axes, ``R_body_cam = Rz(y) Ry(p) Rx(r)``.
    x_mm, y_mm : float
        Position of the optical centre relative to the vehicle origin (x forward, y left).
        The vehicle origin is on the ground below it when both are 0.

    Examples
    --------
    >>> Mount(350.0).R_body_cam @ [0.0, 0.0, 1.0]   # optical axis points down
    array([ 0.,  0., -1.])
    """

    height_mm: float = 300.0
    rpy_deg: tuple = (180.0, 0.0, -90.0)
    x_mm: float = 0.0
    y_mm: float = 0.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.height_mm) or self.height_mm <= 0:
            raise DicvdError(f"Mount: height_mm must be > 0 (camera above the ground), got {self.height_mm!r}")
        rpy = tuple(float(v) for v in self.rpy_deg)
        if len(rpy) != 3 or not all(np.isfinite(rpy)):
            raise DicvdError(f"Mount: rpy_deg must be three finite angles, got {self.rpy_deg!r}")
        object.__setattr__(self, "rpy_deg", rpy)

    @property
    def R_body_cam(self) -> np.ndarray:
        return rotation_rpy_deg(*self.rpy_deg)

    @property
    def R_vehicle_cam(self) -> np.ndarray:
        """Same as :attr:`R_body_cam`: columns are the camera axes in the vehicle frame."""
        return self.R_body_cam

    @property
    def t_body_cam_mm(self) -> np.ndarray:
        """Optical centre in the vehicle frame (mm)."""
        return np.array([self.x_mm, self.y_mm, self.height_mm])

    def to_dict(self) -> dict:
        """``{height_mm, rpy_deg}`` for rig.yaml / campaign.yaml (plus ``xyz_mm`` when off the origin)."""
        d = {"height_mm": float(self.height_mm), "rpy_deg": [float(v) for v in self.rpy_deg]}
        if self.x_mm or self.y_mm:
            d["xyz_mm"] = [float(self.x_mm), float(self.y_mm), float(self.height_mm)]
        return d

    @property
    def t_body_cam_m(self) -> np.ndarray:
        """Optical centre in the vehicle frame (m), the lever arm of the rotation correction."""
        return np.array([self.x_mm, self.y_mm, self.height_mm]) / 1000.0

    @classmethod
    def from_dict(cls, d: dict) -> "Mount":
        """From rig.yaml / campaign-spec ``mount:`` (``height_mm``, ``rpy_deg``, optional ``xyz_mm``).

        Examples
        --------
        >>> Mount.from_dict({"height_mm": 320, "rpy_deg": [180, 0, -90]}).height_mm
        320.0
        """
        if "height_mm" not in d:
            raise DicvdError(f"mount: 'height_mm' missing (keys are {sorted(d)}); add the camera height above the ground")
        xyz = d.get("xyz_mm", (d.get("x_mm", 0.0), d.get("y_mm", 0.0), 0.0))
        return cls(float(d["height_mm"]), tuple(d.get("rpy_deg", (180.0, 0.0, -90.0))), float(xyz[0]), float(xyz[1]))


def as_mount(mount) -> Mount:
    """A :class:`Mount` from a Mount, a dict, or any object with ``height_mm`` and ``rpy_deg``
    (e.g. :class:`dicvd.sim.motion.Mount`)."""
    if isinstance(mount, Mount):
        return mount
    if isinstance(mount, dict):
        return Mount.from_dict(mount)
    if hasattr(mount, "height_mm") and hasattr(mount, "rpy_deg"):
        return Mount(float(mount.height_mm), tuple(mount.rpy_deg), float(getattr(mount, "x_mm", 0.0)),
                     float(getattr(mount, "y_mm", 0.0)))
    raise DicvdError(f"mount: expected a Mount, a dict with height_mm/rpy_deg, got {type(mount).__name__}")
