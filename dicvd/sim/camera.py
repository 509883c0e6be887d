"""Pinhole cameras with OpenCV lens distortion, 6-DoF poses and stereo rigs for the simulator.

Conventions
-----------
* Camera frame: OpenCV -- x right, y down, z along the optical axis; lengths in mm.
* World frame of the simulated scenes: x forward (direction of travel), y left, z up; the road
  surface is z = h(x, y) and the camera is above it.
* ``Pose`` stores the camera-to-world transform: ``R_world_cam`` has the camera axes as its
  columns (expressed in world coordinates) and ``t_world_mm`` is the camera centre in world
  coordinates, so ``X_world = R_world_cam @ X_cam + t_world_mm`` and
  ``X_cam = R_world_cam.T @ (X_world - t_world_mm)``.
* ``StereoRig`` stores the right camera relative to the left one the way ``cv2.stereoCalibrate``
  returns it: ``X_right = R @ X_left + t`` (``t`` in mm).

Examples
--------
>>> cam = Camera.from_fov(640, 480, hfov_deg=62.3)
>>> pose = Pose.looking_down(height_mm=300.0)
>>> uv = cam.project(pose.to_cam(np.array([[0.0, 0.0, 0.0]])))
>>> np.allclose(uv, [[cam.cx_px, cam.cy_px]])
True
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from dicvd.errors import DicvdError

__all__ = [
    "Camera",
    "Pose",
    "StereoRig",
    "rotation_from_euler_deg",
    "euler_deg_from_rotation",
]


@dataclass(frozen=True)
class Camera:
    """Intrinsics of a pinhole camera with Brown-Conrady distortion in OpenCV's convention.

    Parameters
    ----------
    fx_px, fy_px : float
        Focal lengths in pixels (must be > 0).
    cx_px, cy_px : float
        Principal point in pixels (pixel centres at integer coordinates, as in OpenCV).
    width_px, height_px : int
        Image size.
    k1, k2, p1, p2, k3 : float
        Distortion coefficients, the order of OpenCV's ``distCoeffs``.
    pixel_size_um : float
        Sensor pixel pitch (Flea3 FL3-U3-03S2: 5.6 um); used only to convert focal lengths.

    Examples
    --------
    >>> cam = Camera(530.0, 530.0, 319.5, 239.5, 640, 480)
    >>> float(cam.K[0, 0]), cam.dist.shape
    (530.0, (5,))
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int = 640
    height_px: int = 480
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0
    pixel_size_um: float = 5.6

    def __post_init__(self) -> None:
        for name in ("fx_px", "fy_px"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise DicvdError(f"Camera: {name} must be a positive focal length in pixels, got {v!r}")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if int(v) != v or v < 2:
                raise DicvdError(f"Camera: {name} must be an integer >= 2, got {v!r}")
        if not np.isfinite(self.pixel_size_um) or self.pixel_size_um <= 0:
            raise DicvdError(f"Camera: pixel_size_um must be positive, got {self.pixel_size_um!r}")
        for name in ("cx_px", "cy_px", "k1", "k2", "p1", "p2", "k3"):
            if not np.isfinite(getattr(self, name)):
                raise DicvdError(f"Camera: {name} must be finite, got {getattr(self, name)!r}")

    # -- constructors ---------------------------------------------------------------------------
    @classmethod
    def from_fov(cls, width_px: int = 640, height_px: int = 480, hfov_deg: float = 62.3, **dist) -> "Camera":
        """Square-pixel camera with the principal point at the image centre and a horizontal FOV.

        Examples
        --------
        >>> round(Camera.from_fov(640, 480, 62.2).fx_px)
        530
        """
        if not 0 < hfov_deg < 180:
            raise DicvdError(f"Camera.from_fov: hfov_deg must be in (0, 180), got {hfov_deg!r}")
        f = 0.5 * width_px / np.tan(0.5 * np.radians(hfov_deg))
        return cls(f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0, width_px, height_px, **dist)

    @classmethod
    def from_lens(cls, focal_mm: float, pixel_size_um: float = 5.6, width_px: int = 640, height_px: int = 480,
                  **dist) -> "Camera":
        """Camera from a lens focal length and the sensor pixel pitch (thesis: Flea3 + 3.5-6 mm lenses).

        Examples
        --------
        >>> round(Camera.from_lens(3.0, 5.6).fx_px, 1)
        535.7
        """
        if not np.isfinite(focal_mm) or focal_mm <= 0:
            raise DicvdError(f"Camera.from_lens: focal_mm must be positive, got {focal_mm!r}")
        f = focal_mm * 1000.0 / pixel_size_um
        return cls(f, f, (width_px - 1) / 2.0, (height_px - 1) / 2.0, width_px, height_px,
                   pixel_size_um=pixel_size_um, **dist)

    # -- matrices -------------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """Distortion coefficients (k1, k2, p1, p2, k3) as OpenCV wants them."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3], dtype=float)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    @property
    def focal_mm(self) -> float:
        return self.fx_px * self.pixel_size_um / 1000.0

    def without_distortion(self) -> "Camera":
        """Same intrinsics with zero distortion (an ideal, rectified camera)."""
        return Camera(self.fx_px, self.fy_px, self.cx_px, self.cy_px, self.width_px, self.height_px,
                      pixel_size_um=self.pixel_size_um)

    # -- projection -----------------------------------------------------------------------------
    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Project (N, 3) points in the camera frame (mm) to distorted pixel coordinates (N, 2).

        Points with z <= 0 (behind the camera) come back as NaN.

        Examples
        --------
        >>> cam = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)
        >>> cam.project(np.array([[10.0, 0.0, 100.0]]))
        array([[370., 240.]])
        """
        p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        out = np.full((p.shape[0], 2), np.nan)
        ok = p[:, 2] > 0
        if np.any(ok):
            uv, _ = cv2.projectPoints(p[ok].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist)
            out[ok] = uv.reshape(-1, 2)
        return out

    def pixel_rays(self, uv_px: np.ndarray) -> np.ndarray:
        """Rays (N, 3) through distorted pixels, normalised to z = 1, in the camera frame.

        Inverts the distortion with ``cv2.undistortPoints`` (iterative), so
        ``project(pixel_rays(uv) * Z)`` returns ``uv`` to well below 1e-3 px for moderate distortion.

        Examples
        --------
        >>> cam = Camera(500.0, 500.0, 320.0, 240.0, 640, 480)
        >>> cam.pixel_rays(np.array([[370.0, 240.0]]))
        array([[0.1, 0. , 1. ]])
        """
        uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 1, 2)
        if self.has_distortion:
            # Default criteria stop after 5 iterations, far too loose near the image corners.
            xy = cv2.undistortPointsIter(uv, self.K, self.dist, None, None,
                                         (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12))
        else:
            xy = cv2.undistortPoints(uv, self.K, self.dist)
        xy = xy.reshape(-1, 2)
        return np.column_stack([xy, np.ones(len(xy))])

    def ray_grid(self, supersample: int = 1) -> np.ndarray:
        """Rays (H*s, W*s, 3) with z = 1 through a regular grid of s x s sub-pixel samples.

        Sample (i, j) sits at pixel coordinates ((j + 0.5) / s - 0.5, (i + 0.5) / s - 0.5), so each
        pixel's samples are centred on the pixel centre. Cached per (camera, s): the renderers
        call this every frame.

        Examples
        --------
        >>> Camera.from_fov(64, 48, 60.0).ray_grid(2).shape
        (96, 128, 3)
        """
        if int(supersample) != supersample or supersample < 1:
            raise DicvdError(f"ray_grid: supersample must be a positive integer, got {supersample!r}")
        return _ray_grid_cached(self, int(supersample))

    def pixel_grid(self, supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) pixel coordinates of the samples of :meth:`ray_grid`, each (H*s, W*s)."""
        s = int(supersample)
        u = (np.arange(self.width_px * s) + 0.5) / s - 0.5
        v = (np.arange(self.height_px * s) + 0.5) / s - 0.5
        return np.meshgrid(u, v)


@functools.lru_cache(maxsize=16)
def _ray_grid_cached(camera: Camera, supersample: int) -> np.ndarray:
    uu, vv = camera.pixel_grid(supersample)
    rays = camera.pixel_rays(np.column_stack([uu.ravel(), vv.ravel()]))
    rays = rays.reshape(uu.shape + (3,))
    rays.setflags(write=False)
    return rays


def rotation_from_euler_deg(roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll): body-to-world rotation of a vehicle (x fwd, y left, z up).

    Examples
    --------
    >>> np.round(rotation_from_euler_deg(yaw_deg=90.0) @ [1.0, 0.0, 0.0], 12)
    array([0., 1., 0.])
    """
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def euler_deg_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_from_euler_deg`: (roll_deg, pitch_deg, yaw_deg)."""
    R = np.asarray(R, dtype=float)
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return float(np.degrees(roll)), float(np.degrees(pitch)), float(np.degrees(yaw))


# Camera axes of a camera looking straight down from a vehicle, expressed in the vehicle
# (body) frame: image right = vehicle right (-y), image down = vehicle backward (-x), optical
# axis = down (-z). So the top of the image points in the direction of travel.
R_BODY_CAM_DOWN = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]).T


@dataclass(frozen=True)
class Pose:
    """Camera-to-world rigid transform: ``X_world = R_world_cam @ X_cam + t_world_mm``.

    ``t_world_mm`` is the camera centre in world coordinates (mm); the columns of ``R_world_cam``
    are the camera x (right), y (down) and z (optical) axes in world coordinates.

    Examples
    --------
    >>> p = Pose.looking_down(height_mm=300.0, x_mm=10.0)
    >>> p.to_cam(np.array([[10.0, 0.0, 0.0]]))
    array([[  0.,   0., 300.]])
    """

    R_world_cam: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_world_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        R = np.array(self.R_world_cam, dtype=float).reshape(3, 3)
        t = np.array(self.t_world_mm, dtype=float).reshape(3)
        if not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
            raise DicvdError("Pose: R_world_cam and t_world_mm must be finite")
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise DicvdError("Pose: R_world_cam must be a proper rotation matrix (orthonormal, det +1)")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R_world_cam", R)
        object.__setattr__(self, "t_world_mm", t)

    # Frozen dataclasses with arrays need explicit equality/hash to be usable as cache keys.
    def __eq__(self, other: object) -> bool:
        return (isinstance(other, Pose) and np.array_equal(self.R_world_cam, other.R_world_cam)
                and np.array_equal(self.t_world_mm, other.t_world_mm))

    def __hash__(self) -> int:
        return hash((self.R_world_cam.tobytes(), self.t_world_mm.tobytes()))

    # -- constructors ---------------------------------------------------------------------------
    @classmethod
    def looking_down(cls, height_mm: float, x_mm: float = 0.0, y_mm: float = 0.0, *, roll_deg: float = 0.0,
                     pitch_deg: float = 0.0, yaw_deg: float = 0.0, ground_z_mm: float = 0.0) -> "Pose":
        """Ground-facing camera on a vehicle at (x, y), ``height_mm`` above ``ground_z_mm``.

        The vehicle attitude (roll, pitch, yaw; x forward, y left, z up) rotates the camera about
        its own centre; with zero angles the optical axis points straight down and the top of
        the image points forward (+x world).
        """
        R_world_body = rotation_from_euler_deg(roll_deg, pitch_deg, yaw_deg)
        return cls(R_world_body @ R_BODY_CAM_DOWN, np.array([x_mm, y_mm, ground_z_mm + height_mm]))

    @classmethod
    def from_body(cls, position_mm, roll_deg: float = 0.0, pitch_deg: float = 0.0, yaw_deg: float = 0.0,
                  R_body_cam: np.ndarray | None = None, t_body_cam_mm=(0.0, 0.0, 0.0)) -> "Pose":
        """Camera pose from a vehicle body pose and the camera's mounting on the body.

        ``R_body_cam`` / ``t_body_cam_mm`` are the camera-to-body mounting (default: looking
        straight down at the body origin).
        """
        R_world_body = rotation_from_euler_deg(roll_deg, pitch_deg, yaw_deg)
        R_bc = R_BODY_CAM_DOWN if R_body_cam is None else np.asarray(R_body_cam, dtype=float)
        t = np.asarray(position_mm, dtype=float) + R_world_body @ np.asarray(t_body_cam_mm, dtype=float)
        return cls(R_world_body @ R_bc, t)

    @classmethod
    def look_at(cls, eye_mm, target_mm, up=(0.0, 0.0, 1.0)) -> "Pose":
        """Camera at ``eye_mm`` with the optical axis through ``target_mm`` and image-up along ``up``.

        Examples
        --------
        >>> p = Pose.look_at([0, -500, 100], [0, 0, 0])
        >>> bool(np.allclose(p.to_cam(np.array([[0.0, 0.0, 0.0]]))[0, :2], 0.0))
        True
        """
        eye = np.asarray(eye_mm, dtype=float)
        z = np.asarray(target_mm, dtype=float) - eye
        if np.linalg.norm(z) == 0:
            raise DicvdError("Pose.look_at: eye_mm and target_mm coincide")
        z /= np.linalg.norm(z)
        x = np.cross(z, np.asarray(up, dtype=float))  # camera x = right; y = down = z x x
        if np.linalg.norm(x) < 1e-9:
            raise DicvdError("Pose.look_at: 'up' is parallel to the viewing direction; pass another up")
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        return cls(np.column_stack([x, y, z]), eye)

    # -- transforms -----------------------------------------------------------------------------
    @property
    def R_cam_world(self) -> np.ndarray:
        return self.R_world_cam.T

    @property
    def centre_mm(self) -> np.ndarray:
        return self.t_world_mm

    def to_cam(self, points_world: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera frame (N, 3)."""
        p = np.asarray(points_world, dtype=float).reshape(-1, 3)
        return (p - self.t_world_mm) @ self.R_world_cam

    def to_world(self, points_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N, 3) -> world (N, 3)."""
        p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        return p @ self.R_world_cam.T + self.t_world_mm

    def compose(self, R_cam_new: np.ndarray, t_cam_new_mm) -> "Pose":
        """Pose of a frame given relative to this camera: ``X_cam = R_cam_new @ X_new + t``."""
        R = self.R_world_cam @ np.asarray(R_cam_new, dtype=float)
        t = self.R_world_cam @ np.asarray(t_cam_new_mm, dtype=float) + self.t_world_mm
        return Pose(R, t)

    def translated(self, dt_world_mm) -> "Pose":
        """Same orientation, centre moved by ``dt_world_mm`` (world frame)."""
        return Pose(self.R_world_cam, self.t_world_mm + np.asarray(dt_world_mm, dtype=float))

    def interpolate(self, other: "Pose", alpha: float) -> "Pose":
        """Pose a fraction ``alpha`` of the way to ``other`` (linear in t, slerp in R)."""
        rel = self.R_world_cam.T @ other.R_world_cam
        rvec, _ = cv2.Rodrigues(rel)
        dR, _ = cv2.Rodrigues(rvec * float(alpha))
        t = (1.0 - alpha) * self.t_world_mm + alpha * other.t_world_mm
        return Pose(self.R_world_cam @ dR, t)

    def projection_matrix(self, camera: Camera) -> np.ndarray:
        """3x4 matrix K [R_cam_world | -R_cam_world C] (undistorted projection)."""
        Rcw = self.R_cam_world
        return camera.K @ np.column_stack([Rcw, -Rcw @ self.t_world_mm])


@dataclass(frozen=True)
class StereoRig:
    """Two cameras with the right camera given relative to the left: ``X_right = R @ X_left + t``.

    This is the convention of ``cv2.stereoCalibrate``/``cv2.stereoRectify``. For a canonical
    side-by-side rig (right camera at +B along the left camera's x axis) ``t = (-B, 0, 0)``.

    Examples
    --------
    >>> cam = Camera.from_fov(640, 480, 62.3)
    >>> rig = StereoRig.canonical(cam, baseline_mm=120.0)
    >>> rig.baseline_mm
    120.0
    >>> right = rig.right_pose(Pose.looking_down(300.0))
    >>> np.round(right.t_world_mm, 9)  # right camera = vehicle's right = -y world
    array([   0., -120.,  300.])
    """

    left: Camera
    right: Camera
    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t_mm: np.ndarray = field(default_factory=lambda: np.array([-100.0, 0.0, 0.0]))

    def __post_init__(self) -> None:
        R = np.array(self.R, dtype=float).reshape(3, 3)
        t = np.array(self.t_mm, dtype=float).reshape(3)
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise DicvdError("StereoRig: R must be a proper rotation matrix")
        if not np.linalg.norm(t) > 0:
            raise DicvdError("StereoRig: t_mm must be non-zero (baseline_mm > 0)")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t_mm", t)

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, StereoRig) and self.left == other.left and self.right == other.right
                and np.array_equal(self.R, other.R) and np.array_equal(self.t_mm, other.t_mm))

    def __hash__(self) -> int:
        return hash((self.left, self.right, self.R.tobytes(), self.t_mm.tobytes()))

    @classmethod
    def canonical(cls, camera: Camera, baseline_mm: float, toe_in_deg: float = 0.0,
                  right: Camera | None = None) -> "StereoRig":
        """Side-by-side rig, right camera at +``baseline_mm`` along the left camera's x axis.

        ``toe_in_deg`` turns each camera by half of it about its own y axis towards the other
        (converging optical axes); 0 gives a rectified canonical rig.
        """
        if not np.isfinite(baseline_mm) or baseline_mm <= 0:
            raise DicvdError(f"StereoRig.canonical: baseline_mm must be positive, got {baseline_mm!r}")
        if not -90.0 < toe_in_deg < 90.0:
            raise DicvdError(f"StereoRig.canonical: toe_in_deg must be in (-90, 90), got {toe_in_deg!r}")
        a = np.radians(toe_in_deg) / 2.0

        def ry(angle: float) -> np.ndarray:
            return np.array([[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0],
                             [-np.sin(angle), 0.0, np.cos(angle)]])

        # Camera-to-left-rig-frame rotations: left turns towards +x (right), right towards -x.
        R_rig_left, R_rig_right = ry(a), ry(-a)
        c_right = np.array([baseline_mm, 0.0, 0.0])
        # X_rig = R_rig_left X_left; X_rig = R_rig_right X_right + c_right
        R = R_rig_right.T @ R_rig_left
        t = -R_rig_right.T @ c_right
        # Express relative to the left camera's own frame (the rig frame is the untoed left frame).
        # X_left = R_rig_left.T X_rig; we built R, t mapping X_left -> X_right already.
        return cls(camera, camera if right is None else right, R, t)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.t_mm))

    def right_pose(self, left_pose: Pose) -> Pose:
        """World pose of the right camera given the left camera's pose."""
        # X_left = R.T (X_right - t)  ->  right-to-left rotation R.T, right centre at -R.T t.
        return left_pose.compose(self.R.T, -self.R.T @ self.t_mm)

    def rectify(self) -> dict:
        """``cv2.stereoRectify`` of this rig: dict with R1, R2, P1, P2, Q."""
        size = (self.left.width_px, self.left.height_px)
        R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(self.left.K, self.left.dist, self.right.K, self.right.dist,
                                                    size, self.R, self.t_mm.reshape(3, 1), alpha=0)
        return {"R1": R1, "R2": R2, "P1": P1, "P2": P2, "Q": Q}
