"""Rendered calibration targets with known truth (chessboard, symmetric and asymmetric circle grids).

Images are rendered by inverse mapping, so lens distortion is exact: every output sub-pixel
sample is turned into its ray with the camera's distortion model inverted
(:meth:`dicvd.sim.camera.Camera.ray_grid`, cached per camera), the ray is intersected with
the target plane, and the target pattern is evaluated at the hit point; an optional
Gaussian blur (lens PSF) is applied to the sub-samples, ``supersample`` x ``supersample`` of them
are averaged per pixel (pixel integration), then Gaussian noise is added. Everything is seeded: the same call
gives the same bytes.

Target frame: the object points of :func:`dicvd.calib.targets.object_points` (Z = 0, mm);
poses are OpenCV's target-to-camera ``X_cam = R(rvec) X_target + tvec``.

Example
-------
>>> from dicvd.calib.targets import TargetSpec
>>> views = simulate_mono_views(TargetSpec("chessboard", 9, 6, 20.0), n_views=2, seed=1)  # doctest: +SKIP
>>> views.images.shape, views.points_px.shape                                            # doctest: +SKIP
((2, 480, 640), (2, 54, 2))
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, replace

import cv2
import numpy as np

from dicvd.calib.targets import TargetSpec, object_points
from dicvd.errors import DicvdError
from dicvd.sim.camera import Camera, StereoRig

__all__ = ["TargetLook", "TargetViews", "StereoTargetViews", "target_pattern", "target_extent_mm",
           "render_target", "random_target_poses", "coverage_target_poses", "simulate_mono_views",
           "simulate_stereo_views", "default_target_camera", "default_target_rig", "project_target",
           "corner_gaps_px", "retake_coverage_views", "RetakeLog", "POSE_PLANS"]

POSE_PLANS = ("random", "coverage")


@dataclass(frozen=True)
class TargetLook:
    """Grey levels (0-255) and sizes of the printed target and its surroundings."""

    white: float = 215.0
    black: float = 35.0
    background: float = 95.0
    margin_squares: float = 0.5      # white border around the pattern, in squares / spacings
    circle_radius: float = 0.3       # symmetric grid: radius as a fraction of the spacing
    acircle_radius: float = 0.35     # asymmetric grid: radius as a fraction of s (neighbours s*sqrt(2) apart)


@dataclass(frozen=True, eq=False)
class TargetViews:
    """Rendered views of a target by one camera with their truth.

    ``images`` (N, H, W) uint8; ``rvecs``/``tvecs`` (N, 3) target-to-camera (mm);
    ``points_px`` (N, n, 2) exact projections of the object points (with distortion).
    """

    images: np.ndarray
    camera: Camera
    target: TargetSpec
    rvecs: np.ndarray
    tvecs: np.ndarray
    points_px: np.ndarray
    retakes: "RetakeLog | None" = None  # coverage plan: what was retaken (None: shot once)

    @property
    def names(self) -> list[str]:
        return [f"sim{k:03d}" for k in range(len(self.images))]


@dataclass(frozen=True, eq=False)
class StereoTargetViews:
    """Simultaneous left/right views; ``rig`` holds the truth (X_right = R X_left + t_mm)."""

    left: TargetViews
    right: TargetViews
    rig: StereoRig


def default_target_camera(*, right: bool = False) -> Camera:
    """A Flea3-like 640x480 camera with a ~4 mm lens and visible barrel distortion (truth for tests)."""
    if right:
        return Camera(548.0, 547.0, 316.5, 243.0, 640, 480, k1=-0.26, k2=0.07, p1=-0.0006, p2=0.0009)
    return Camera(540.0, 538.5, 324.0, 236.5, 640, 480, k1=-0.28, k2=0.09, p1=0.0008, p2=-0.0005)


def default_target_rig(baseline_mm: float = 120.0) -> StereoRig:
    """Near-parallel stereo rig of two :func:`default_target_camera` cameras, slightly toed in."""
    rvec = np.radians([0.4, -2.0, 0.3])
    R, _ = cv2.Rodrigues(rvec)
    t = R @ np.array([-baseline_mm, 0.0, 0.0]) + np.array([0.0, 0.8, 1.5])
    t = t / np.linalg.norm(t) * baseline_mm
    return StereoRig(default_target_camera(), default_target_camera(right=True), R, t)


def target_extent_mm(target: TargetSpec, look: TargetLook = TargetLook()) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of the printed board (pattern + white margin), target frame."""
    s = float(target.square_mm)
    m = look.margin_squares * s
    if target.kind == "chessboard":
        return (-s - m, target.cols * s + m, -s - m, target.rows * s + m)
    x_max = (2 * (target.cols - 1) + 1) * s if target.kind == "acircles" else (target.cols - 1) * s
    pad = s + m  # one spacing around the outer circle centres plus the margin
    return (-pad, x_max + pad, -pad, (target.rows - 1) * s + pad)


def target_pattern(target: TargetSpec, x_mm: np.ndarray, y_mm: np.ndarray,
                   look: TargetLook = TargetLook(), footprint_mm: tuple | None = None) -> np.ndarray:
    """Grey level of the target at target-frame points (same shape as ``x_mm``), background outside.

    ``footprint_mm`` = (wx, wy), arrays like ``x_mm`` or scalars: half-extent along x and y of the
    area each sample stands for. Given, the black/white edges of the pattern become linear ramps
    of that half-width (the box-filtered step, i.e. analytic anti-aliasing), so the edges are not
    quantised to the sample grid; None gives hard edges.
    """
    x = np.asarray(x_mm)
    y = np.asarray(y_mm)
    s = float(target.square_mm)
    x0, x1, y0, y1 = target_extent_mm(target, look)
    on_board = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
    dt = x.dtype if x.dtype.kind == "f" else np.dtype(float)
    if footprint_mm is None:
        wx = wy = None
    else:
        wx = np.maximum(np.asarray(footprint_mm[0], dt), dt.type(1e-6))
        wy = np.maximum(np.asarray(footprint_mm[1], dt), dt.type(1e-6))
    if target.kind == "chessboard":
        a = np.floor(x / s)
        b = np.floor(y / s)
        in_squares = (a >= -1) & (a <= target.cols - 1) & (b >= -1) & (b <= target.rows - 1)
        # Square (a, b) is black when a + b is even, so inner corner (0, 0) is a black/white saddle.
        if wx is None:
            dark = (in_squares & (((a + b) % 2) == 0)).astype(dt)
        else:
            # +-1 square parity along each axis, ramped over the footprint at each grid line.
            def ramp(u, w, k):
                du = u - k * dt.type(s)                    # distance past the line on the left
                d = np.minimum(du, dt.type(s) - du)        # to the nearest grid line, >= 0
                sign = np.where((k % 2) == 0, dt.type(1), dt.type(-1))
                return sign * np.minimum(d / w, dt.type(1))
            px = ramp(x, wx, a)
            py = ramp(y, wy, b)
            # Outside the squares (the white margin) the parity is white; ramp at the outer lines.
            ox = np.clip(np.minimum(x - dt.type(-s), dt.type(target.cols * s) - x) / wx, -1, 1)
            oy = np.clip(np.minimum(y - dt.type(-s), dt.type(target.rows * s) - y) / wy, -1, 1)
            inside = np.clip(np.minimum(ox, oy), 0, 1)
            dark = inside * (0.5 * (1 + px * py))
    else:
        if target.kind == "circles":
            ci = np.clip(np.round(x / s), 0, target.cols - 1)
            cj = np.clip(np.round(y / s), 0, target.rows - 1)
            dx, dy, r = x - ci * s, y - cj * s, look.circle_radius * s
        else:  # acircles: circle j of row i at ((2 j + i % 2) s, i s)
            i = np.clip(np.round(y / s), 0, target.rows - 1)
            off = i % 2
            j = np.clip(np.round((x / s - off) / 2.0), 0, target.cols - 1)
            dx, dy, r = x - (2 * j + off) * s, y - i * s, look.acircle_radius * s
        if wx is None:
            dark = (dx ** 2 + dy ** 2 < r * r).astype(dt)
        else:
            rho = np.sqrt(dx ** 2 + dy ** 2)
            # Footprint along the radial direction.
            w = np.sqrt((wx * dx) ** 2 + (wy * dy) ** 2) / np.maximum(rho, dt.type(1e-6))
            dark = np.clip(0.5 + 0.5 * (dt.type(r) - rho) / np.maximum(w, dt.type(1e-6)), 0, 1)
    out = dt.type(look.white) + dark.astype(dt) * dt.type(look.black - look.white)
    return np.where(on_board, out, dt.type(look.background))


def render_target(target: TargetSpec, camera: Camera, rvec, tvec, *, supersample: int = 3,
                  noise_sigma: float = 1.5, blur_sigma_px: float = 0.5, rng: np.random.Generator | None = None,
                  look: TargetLook = TargetLook(), antialias: bool = True) -> np.ndarray:
    """Render one view of the target as uint8 (H, W).

    Example
    -------
    >>> img = render_target(TargetSpec("chessboard", 9, 6, 20.0), default_target_camera(),
    ...                     [0.0, 0.0, 0.0], [-80.0, -50.0, 400.0], rng=np.random.default_rng(0))  # doctest: +SKIP
    """
    rx, ry = _ray_xy(camera, int(supersample))  # ray (rx, ry, 1) of every sub-pixel sample
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))
    t = np.asarray(tvec, float).reshape(3)
    # Hit point of ray r on the plane through t with normal n = R[:, 2]: lam r with lam = n.t / n.r.
    # Its target-frame coordinates are R^T (lam r - t), i.e. x = lam (r.R0) - t.R0, y likewise; every
    # dot product with r is linear in (rx, ry), so the whole grid costs a few float32 passes.
    n, r0, r1 = R[:, 2], R[:, 0], R[:, 1]
    denom = (rx * np.float32(n[0]) + ry * np.float32(n[1])) + np.float32(n[2])
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = np.float32(n @ t) / denom
    valid = np.isfinite(lam) & (lam > 0)
    lam = np.where(valid, lam, np.float32(0.0))
    xb = lam * ((rx * np.float32(r0[0]) + ry * np.float32(r0[1])) + np.float32(r0[2])) - np.float32(r0 @ t)
    yb = lam * ((rx * np.float32(r1[0]) + ry * np.float32(r1[1])) + np.float32(r1[2])) - np.float32(r1 @ t)
    # Half-extent of each sub-sample's footprint on the board (for the anti-aliased pattern).
    fx_ = 0.5 * (np.abs(np.gradient(xb, axis=1)) + np.abs(np.gradient(xb, axis=0)))
    fy_ = 0.5 * (np.abs(np.gradient(yb, axis=1)) + np.abs(np.gradient(yb, axis=0)))
    grey = target_pattern(target, xb, yb, look, footprint_mm=(fx_, fy_) if antialias else None)
    grey = np.where(valid, grey, np.float32(look.background))
    h, w = camera.height_px, camera.width_px
    s = int(supersample)
    if blur_sigma_px > 0:
        # The lens PSF acts on the optical image, before the pixels integrate it: blurring the
        # sub-samples (then box-averaging them) smooths the s x s point-sampled edges, whose
        # 1/s px steps would otherwise remain as a ~0.06 px "pixel-locking" of chessboard corners.
        grey = cv2.GaussianBlur(np.ascontiguousarray(grey, np.float32), (0, 0), blur_sigma_px * s)
    img = grey.reshape(h, s, w, s).mean(axis=(1, 3), dtype=np.float64)
    if noise_sigma > 0:
        if rng is None:
            raise DicvdError("render_target: pass rng=np.random.default_rng(seed) when noise_sigma > 0")
        img = img + rng.normal(0.0, noise_sigma, img.shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=8)
def _ray_xy(camera: Camera, supersample: int) -> tuple[np.ndarray, np.ndarray]:
    rays = camera.ray_grid(supersample)
    rx = np.ascontiguousarray(rays[..., 0], np.float32)
    ry = np.ascontiguousarray(rays[..., 1], np.float32)
    rx.setflags(write=False)
    ry.setflags(write=False)
    return rx, ry


def project_target(target: TargetSpec, camera: Camera, rvec, tvec) -> np.ndarray:
    """Exact (distorted) pixel positions (n, 2) of the object points."""
    pts, _ = cv2.projectPoints(object_points(target).astype(float), np.asarray(rvec, float),
                               np.asarray(tvec, float), camera.K, camera.dist)
    return pts.reshape(-1, 2)


def _rot(rx, ry, rz):
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


@functools.lru_cache(maxsize=16)
def _corner_radius(camera: Camera) -> float:
    """Largest undistorted normalised radius seen in the image (at its corners)."""
    w, h = camera.width_px - 1, camera.height_px - 1
    rays = camera.pixel_rays(np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]]))
    return float(np.hypot(rays[:, 0], rays[:, 1]).max())


def _fits(target, camera, R, t, look, margin_px) -> bool:
    x0, x1, y0, y1 = target_extent_mm(target, look)
    # Sample the board outline densely: distortion bends straight edges.
    e = np.linspace(0, 1, 9)
    outline = np.concatenate([np.column_stack([x0 + (x1 - x0) * e, np.full(9, y0)]),
                              np.column_stack([x0 + (x1 - x0) * e, np.full(9, y1)]),
                              np.column_stack([np.full(9, x0), y0 + (y1 - y0) * e]),
                              np.column_stack([np.full(9, x1), y0 + (y1 - y0) * e])])
    pts = np.column_stack([outline, np.zeros(len(outline))]) @ R.T + t
    if np.any(pts[:, 2] <= 10.0):
        return False
    # Only trust projections inside the undistorted field where the polynomial model is monotone.
    xn = pts[:, :2] / pts[:, 2:3]
    r_max = 1.25 * _corner_radius(camera)
    if np.any(np.hypot(xn[:, 0], xn[:, 1]) > r_max):
        return False
    uv = camera.project(pts)
    return bool(np.all((uv[:, 0] >= margin_px) & (uv[:, 0] <= camera.width_px - 1 - margin_px)
                       & (uv[:, 1] >= margin_px) & (uv[:, 1] <= camera.height_px - 1 - margin_px)))


def random_target_poses(target: TargetSpec, camera: Camera, n: int, rng: np.random.Generator, *,
                        fill_range: tuple[float, float] = (0.45, 0.8), max_tilt_deg: float = 35.0,
                        max_roll_deg: float = 15.0, margin_px: float = 4.0, rig: StereoRig | None = None,
                        edge_fraction: float = 0.7, look: TargetLook = TargetLook(),
                        max_tries: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Random plausible target poses (rvecs, tvecs, each (n, 3)) with the whole board in view.

    The board width covers a random ``fill_range`` fraction of the image width, is tilted up to
    ``max_tilt_deg`` about the camera x and y axes (tilt is what makes focal length observable)
    and turned up to ``max_roll_deg`` in plane (small, so the grid numbering stays unambiguous),
    and is placed anywhere it fits so corners reach the image edges, where distortion is
    largest. A fraction ``edge_fraction`` of the views is then slid parallel to the image plane,
    in a random direction, as far as it still fits, so the corners of the image get covered too
    (the polynomial distortion model is worst constrained there). With ``rig`` the board must
    also fit the right camera.
    """
    x0, x1, y0, y1 = target_extent_mm(target, look)
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    width_mm = x1 - x0
    rvecs, tvecs = [], []
    tries = 0
    while len(rvecs) < n:
        tries += 1
        if tries > max_tries:
            raise DicvdError(f"random_target_poses: could not place the {target.describe()} target in view "
                             f"after {max_tries} tries; use a smaller target or a smaller fill_range")
        tilt = np.radians(max_tilt_deg)
        R = _rot(rng.uniform(-tilt, tilt), rng.uniform(-tilt, tilt), np.radians(rng.uniform(-max_roll_deg, max_roll_deg)))
        fill = rng.uniform(*fill_range)
        z = camera.fx_px * width_mm / (fill * camera.width_px)
        u = rng.uniform(0, camera.width_px - 1)
        v = rng.uniform(0, camera.height_px - 1)
        ray = camera.pixel_rays(np.array([[u, v]]))[0]
        t = ray * z - R @ centre
        if not _fits(target, camera, R, t, look, margin_px):
            continue
        if rig is not None and not _fits(target, rig.right, rig.R @ R, rig.R @ t + rig.t_mm, look, margin_px):
            continue
        if rng.uniform() < edge_fraction:
            # Into a random image corner, sideways then up/down: the corners are the hardest part
            # of the image to cover and where the distortion is largest.
            sx, sy = rng.choice([-1.0, 1.0], size=2)
            t = _push_to_edge(target, camera, R, t, 0.0 if sx > 0 else np.pi, rig, look, margin_px)
            t = _push_to_edge(target, camera, R, t, np.pi / 2 if sy > 0 else -np.pi / 2, rig, look, margin_px)
        rvecs.append(cv2.Rodrigues(R)[0].ravel())
        tvecs.append(t)
    return np.array(rvecs), np.array(tvecs)


def _push_to_edge(target, camera, R, t, angle, rig, look, margin_px) -> np.ndarray:
    """Slide the board along (cos a, sin a, 0) in the camera frame to the last position where it fits."""
    d = np.array([np.cos(angle), np.sin(angle), 0.0])

    def ok(step):
        tt = t + step * d
        if not _fits(target, camera, R, tt, look, margin_px):
            return False
        return rig is None or _fits(target, rig.right, rig.R @ R, rig.R @ tt + rig.t_mm, look, margin_px)

    lo, hi = 0.0, float(t[2])
    if ok(hi):
        return t + hi * d
    for _ in range(20):  # bisection to ~1e-6 of the depth
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return t + lo * d


# -- coverage view plan ----------------------------------------------------------------------------

_CORNERS = ((-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0))  # (sx, sy): top-left, top-right, ...


def _corner_px(camera: Camera, sx: float, sy: float) -> np.ndarray:
    return np.array([0.0 if sx < 0 else camera.width_px - 1.0, 0.0 if sy < 0 else camera.height_px - 1.0])


def corner_gaps_px(points_px, image_size_px: tuple[int, int]) -> np.ndarray:
    """Distance (px) from each image corner (top-left, top-right, bottom-left, bottom-right) to the nearest point."""
    pts = np.asarray(points_px, float).reshape(-1, 2)
    w, h = image_size_px
    corners = np.array([[0.0, 0.0], [w - 1.0, 0.0], [0.0, h - 1.0], [w - 1.0, h - 1.0]])
    if len(pts) == 0:
        return np.full(4, np.inf)
    return np.linalg.norm(corners[:, None, :] - pts[None, :, :], axis=2).min(axis=1)


def _clean_in(target, camera, R, t, look, margin_px) -> bool:
    """The board is fully in view, or no pattern point is near the image border (no half-cut circle/corner).

    A view planned for one camera of a rig may show the board partly in the other camera; a
    circle cut by the image border still makes a blob with a biased centre, so a detector that
    happens to find the grid would feed a wrong point into that camera's calibration.
    """
    if _fits(target, camera, R, t, look, margin_px):
        return True
    pts = object_points(target).astype(float) @ R.T + t
    if np.any(pts[:, 2] <= 10.0):
        return True  # the board reaches behind the camera: it is far from this camera's view
    xn = pts[:, :2] / pts[:, 2:3]
    seen = np.hypot(xn[:, 0], xn[:, 1]) <= 1.25 * _corner_radius(camera)
    if not seen.any():
        return True
    uv = camera.project(pts[seen])
    band = 1.5 * float(target.square_mm) * camera.fx_px / float(np.median(pts[seen, 2]))
    w, h = camera.width_px - 1, camera.height_px - 1
    inside_x = (uv[:, 0] > -band) & (uv[:, 0] < w + band)
    inside_y = (uv[:, 1] > -band) & (uv[:, 1] < h + band)
    near_x = inside_y & ((np.abs(uv[:, 0]) < band) | (np.abs(uv[:, 0] - w) < band))
    near_y = inside_x & ((np.abs(uv[:, 1]) < band) | (np.abs(uv[:, 1] - h) < band))
    return not bool(np.any(near_x | near_y))


def _slide(ok, t: np.ndarray, d: np.ndarray, steps: int = 16) -> np.ndarray:
    """Move ``t`` along unit ``d`` to the last position where ``ok`` holds (``ok(t)`` assumed true)."""
    lo, hi = 0.0, float(t[2])
    if ok(t + hi * d):
        return t + hi * d
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(t + mid * d) else (lo, mid)
    return t + lo * d


def _wedge(ok, t: np.ndarray, sx: float, sy: float, camera: Camera, rounds: int = 3) -> np.ndarray:
    """Push the board into image corner (sx, sy): along the diagonal, then sideways and up/down, repeated."""
    diag = np.array([sx * camera.width_px, sy * camera.height_px, 0.0])
    diag /= np.linalg.norm(diag)
    for _ in range(rounds):
        t = _slide(ok, t, diag)
        t = _slide(ok, t, np.array([sx, 0.0, 0.0]))
        t = _slide(ok, t, np.array([0.0, sy, 0.0]))
    return t


def _tilted(rng, tilt_deg, max_roll_deg) -> np.ndarray:
    """Rotation tilted by ``tilt_deg`` (range) about an oblique in-plane axis, rolled up to ``max_roll_deg``.

    The tilt axis is 20-70 deg off the camera x axis in a random quadrant, so every board is tilted
    about both the x and the y axis (a 45 deg tilt about the diagonal is ~32 deg about each).
    """
    theta = np.radians(rng.uniform(*tilt_deg))
    phi = np.radians(rng.uniform(20.0, 70.0) + 90.0 * rng.integers(4))
    Rt, _ = cv2.Rodrigues(theta * np.array([np.cos(phi), np.sin(phi), 0.0]))
    return Rt @ _rot(0.0, 0.0, np.radians(rng.uniform(-max_roll_deg, max_roll_deg)))


@dataclass(frozen=True, eq=False)
class _Goal:
    """One view of the coverage plan: what it is for, so a lost view can be retaken for the same goal."""

    kind: str                  # "corner", "edge" or "centre"
    side: str                  # camera the board is placed for ("left" or "right")
    fill: float                # board width / image width
    corner: int = -1           # index into _CORNERS for corner views
    edge: int = -1             # index into the edge directions for edge views
    both: bool = False         # the board must be fully visible in both cameras of a rig

    def needs(self, sides) -> tuple[str, ...]:
        """Cameras that must detect the board for the view to serve its goal."""
        return tuple(sides) if self.both else (self.side,)


_EDGES = (np.array([-1.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), np.array([0, 1.0, 0]))


class _CoveragePlanner:
    """The goals of the coverage plan and a placer that draws a new pose for any goal (see coverage_target_poses)."""

    def __init__(self, target, camera, n, rng, *, rig=None, fill_range=(0.3, 0.6), tilt_deg=None,
                 max_roll_deg=10.0, corner_share=0.6, candidates=10, margin_px=4.0, look=TargetLook(),
                 corner_margin_squares=0.0, other_camera="clean"):
        if n < 4:
            raise DicvdError(f"coverage_target_poses: the coverage plan needs at least 4 views, got {n}")
        if tilt_deg is None:
            tilt_deg = (30.0, 45.0) if target.kind == "chessboard" else (30.0, 40.0)
        self.target, self.rig, self.rng, self.look = target, rig, rng, look
        self.other_camera = other_camera  # corner views of a rig: "clean" (see _clean_in) or "free"
        # Corner views may cut the board's white margin at the image border (the pattern and
        # ``corner_margin_squares`` of it stay in view), as one does to get a point into a corner.
        self.corner_look = replace(look, margin_squares=min(float(corner_margin_squares), look.margin_squares))
        self.tilt_deg, self.max_roll_deg, self.candidates, self.margin_px = tilt_deg, max_roll_deg, candidates, margin_px
        self.cams = {"left": camera} if rig is None else {"left": rig.left, "right": rig.right}
        x0, x1, y0, y1 = target_extent_mm(target, look)
        self.centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
        self.width_mm = x1 - x0
        self.obj = object_points(target).astype(float)
        per_set = 4 * len(self.cams)  # one view per image corner of every camera
        n_corner = min(max(1, int(round(corner_share * n / per_set))), max(1, n // per_set)) * per_set
        if n_corner > n:
            raise DicvdError(f"coverage_target_poses: the coverage plan needs at least {per_set} views "
                             f"(one per image corner of each camera), got {n}")
        n_rest = n - n_corner
        n_centre = n_rest // 3
        n_edge = n_rest - n_centre
        lo, hi = fill_range

        def fills(k):
            return [lo + (hi - lo) * (i + 0.5) / k for i in range(k)] if k else []

        goals: list[_Goal] = []
        # Corner views: per camera, per corner, at several distances.
        for f in fills(n_corner // per_set):
            for side in self.cams:
                goals += [_Goal("corner", side, f, corner=c) for c in range(4)]
        # Edge views: the middle of each image edge in turn, the board fully visible in every camera.
        goals += [_Goal("edge", "left", f, edge=k % 4, both=True) for k, f in enumerate(fills(n_edge))]
        # Centre views: big in the image (near), tilted, the board's centre near the optical axis.
        goals += [_Goal("centre", "left", 0.5 * (lo + hi) + 0.5 * (hi - lo) * (k + 0.5) / n_centre, both=True)
                  for k in range(n_centre)]
        self.goals = goals

    def to_left(self, side, R, t):
        if side == "left":
            return R, t
        return self.rig.R.T @ R, self.rig.R.T @ (t - self.rig.t_mm)

    def _ok_factory(self, side, R, both, fit_look=None):
        cam, rig, target, look, margin_px = self.cams[side], self.rig, self.target, self.look, self.margin_px
        fit_look = look if fit_look is None else fit_look

        def ok(t):
            if not _fits(target, cam, R, t, fit_look, margin_px):
                return False
            if rig is None:
                return True
            Rl, tl = self.to_left(side, R, t)
            Ro, to = (rig.R @ Rl, rig.R @ tl + rig.t_mm) if side == "left" else (Rl, tl)
            other = rig.right if side == "left" else rig.left
            if both:
                return _fits(target, other, Ro, to, look, margin_px)
            return self.other_camera == "free" or _clean_in(target, other, Ro, to, look, margin_px)
        return ok

    def corner_gap(self, goal: _Goal, R, t) -> float:
        """Distance (px) from the goal's image corner to the nearest target point, in the goal's camera."""
        cam = self.cams[goal.side]
        uv = cam.project(self.obj @ R.T + t)
        return float(np.linalg.norm(uv - _corner_px(cam, *_CORNERS[goal.corner]), axis=1).min())

    def place(self, goal: _Goal, *, candidates: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """A new pose (R, t; left-camera frame) for ``goal``: the best of ``candidates`` random tilts."""
        cam = self.cams[goal.side]
        candidates = self.candidates if candidates is None else int(candidates)
        best, best_score = None, np.inf
        for attempt in range(candidates * 20):
            if best is not None and attempt >= candidates:
                break
            z = cam.fx_px * self.width_mm / (goal.fill * cam.width_px) * (1.0 + 0.02 * (attempt // candidates))
            R = _tilted(self.rng, self.tilt_deg, self.max_roll_deg)
            ok = self._ok_factory(goal.side, R, goal.both, self.corner_look if goal.kind == "corner" else None)
            t = np.array([0.0, 0.0, z]) - R @ self.centre
            if not ok(t):
                continue
            if goal.kind == "corner":
                sx, sy = _CORNERS[goal.corner]
                t = _wedge(ok, t, sx, sy, cam)
                sc = self.corner_gap(goal, R, t)
            elif goal.kind == "edge":
                t = _slide(ok, t, _EDGES[goal.edge])
                sc = 0.0
            else:
                sc = 0.0
            if sc < best_score:
                best, best_score = (R, t), sc
        if best is None:
            raise DicvdError(f"coverage_target_poses: could not place the {self.target.describe()} target in view; "
                             "use a smaller target or a smaller fill_range")
        return self.to_left(goal.side, *best)


def coverage_target_poses(target: TargetSpec, camera: Camera, n: int, rng: np.random.Generator, *,
                          rig: StereoRig | None = None, fill_range: tuple[float, float] = (0.3, 0.6),
                          tilt_deg: tuple[float, float] | None = None, max_roll_deg: float = 10.0,
                          corner_share: float = 0.6, candidates: int = 10, margin_px: float = 4.0,
                          look: TargetLook = TargetLook(), corner_margin_squares: float = 0.0
                          ) -> tuple[np.ndarray, np.ndarray]:
    """A test engineer's calibration view plan (rvecs, tvecs, each (n, 3)), the whole board in view.

    Every board is tilted by 30-45 deg (``tilt_deg``; 30-40 deg for circle grids, which OpenCV's
    grid finder starts to miss beyond ~40 deg) about an oblique axis, i.e. about both the camera x
    and y axes (tilt makes focal length observable), and rolled a little in plane (``max_roll_deg``, so the grid numbering
    stays unambiguous); board sizes in the image (``fill_range``, board width / image width) are
    spread evenly over the plan, i.e. several distances.

    - ``corner_share`` of the views (a multiple of 4, per camera) are **corner views**: for each
      image corner in turn the board is wedged into it (slid along the diagonal, then sideways and
      up/down, until the pattern with ``corner_margin_squares`` of its white margin touches the
      border ``margin_px`` away: the rest of the margin may be cut, as one does to get a point
      into a corner) and, of ``candidates``
      random tilts, the one whose nearest target point comes closest to the image corner is kept.
      The polynomial distortion model is only constrained where there are points, so these views
      are what makes the distortion field right over the whole image, corners included.
    - The rest are **edge views** (slid to the middle of each image edge in turn) and a few
      **centre views** at the near end of ``fill_range``.

    With ``rig`` both cameras get their own corner views (the board fully visible in that camera;
    in the other camera fully visible too, or clear of the image border so no cut circle can be
    detected) and the edge and centre views have the board fully visible in both cameras (the
    pairs the extrinsics come from).

    These are poses only; a planned view may still be lost (no detection, or excluded as an
    outlier). :func:`simulate_mono_views` / :func:`simulate_stereo_views` with ``plan="coverage"``
    retake such views (see :func:`retake_coverage_views`).
    """
    planner = _CoveragePlanner(target, camera, n, rng, rig=rig, fill_range=fill_range, tilt_deg=tilt_deg,
                               max_roll_deg=max_roll_deg, corner_share=corner_share, candidates=candidates,
                               margin_px=margin_px, look=look, corner_margin_squares=corner_margin_squares)
    out = [planner.place(g) for g in planner.goals]
    rvecs = np.array([cv2.Rodrigues(R)[0].ravel() for R, _ in out])
    tvecs = np.array([t for _, t in out])
    return rvecs, tvecs


@dataclass(frozen=True)
class RetakeLog:
    """What the retaking did: per round, the views retaken and why; the final corner gaps per camera (px)."""

    rounds: tuple[tuple[tuple[int, str], ...], ...]
    corner_gaps_px: dict
    n_renders: int

    @property
    def n_retakes(self) -> int:
        return sum(len(r) for r in self.rounds)


def retake_coverage_views(target: TargetSpec, n: int, rng: np.random.Generator, *, camera: Camera | None = None,
                          rig: StereoRig | None = None, render_kw: dict | None = None,
                          corner_goal_px: float = 50.0, max_rounds: int = 8, look: TargetLook = TargetLook(),
                          mono_params=None, detection=None, **pose_kw):
    """The coverage plan shot like a test engineer does it: every lost view is retaken.

    Each planned view is rendered (per camera of a rig) and the detector run on it. A view is
    retaken, i.e. placed again with a new random pose for the same goal (the same image corner,
    edge or centre, camera and distance) and rendered again, when

    - a camera it is meant for did not detect the board (corner views: the camera they are
      planned for; edge and centre views: both cameras of a rig),
    - the calibration would exclude it as an outlier (the views are calibrated as the caller
      would, ``mono_params``, default ``MonoParams(exclude_outliers=True)``; for a rig
      :func:`dicvd.calib.calibrate_stereo`, so pairs excluded from the extrinsics count too),
    - or an image corner of a camera is still not reached: the kept detections of that camera
      leave a gap above ``corner_goal_px`` to the corner; then that corner's view with the
      largest gap is retaken (best of three times as many tilts, kept only if it gets nearer
      the corner; at most three such tries per corner).

    With a rig, a corner view planned for one camera may show the board cut by the other
    camera's border (``other_camera="free"``, the default here; the plan alone keeps it "clean",
    see :func:`coverage_target_poses`): that camera's frame of the shot is then discarded (a
    uniform background frame, as if capped), so it only serves the camera it was taken for and
    no cut grid can be detected in the other. Without this, the outer image corners of a rig
    (left camera's left corners, right camera's right corners) stayed 160-180 px from any point.

    Repeats for at most ``max_rounds`` rounds. Returns ``(rvecs, tvecs, images, log)``: poses in
    the left-camera frame, ``images`` a dict side -> list of uint8 images, ``log`` a :class:`RetakeLog`.
    """
    from dicvd.calib.mono import MonoParams, calibrate_mono  # calib imports nothing from sim: no cycle
    from dicvd.calib.stereo import StereoParams, calibrate_stereo
    from dicvd.calib.targets import DetectionParams, detect_target

    mono_params = MonoParams(exclude_outliers=True) if mono_params is None else mono_params
    detection = DetectionParams() if detection is None else detection
    render_kw = dict(render_kw or {})
    camera = (default_target_camera() if rig is None else rig.left) if camera is None else camera
    pose_kw.setdefault("other_camera", "free")
    planner = _CoveragePlanner(target, camera, n, rng, rig=rig, look=look, **pose_kw)
    goals = planner.goals
    sides = tuple(planner.cams)
    poses: list = [None] * len(goals)
    images = {s: [None] * len(goals) for s in sides}
    dets = {s: [None] * len(goals) for s in sides}
    n_renders = 0

    def in_side(side, R, t):
        if side == "left":
            return R, t
        return rig.R @ R, rig.R @ t + rig.t_mm

    def gap_of(i, pose):
        return planner.corner_gap(goals[i], *in_side(goals[i].side, *pose))

    def shoot(i, candidates=None, closer=False):
        nonlocal n_renders
        R, t = planner.place(goals[i], candidates=candidates)
        if closer and gap_of(i, (R, t)) >= gap_of(i, poses[i]):
            return  # the new pose would not get nearer the corner: keep the shot already taken
        poses[i] = (R, t)
        for s in sides:
            Rs, ts = in_side(s, R, t)
            if s != goals[i].side and not goals[i].both and not _fits(target, planner.cams[s], Rs, ts, look,
                                                                       planner.margin_px):
                # A corner view of the other camera that this camera sees cut by its border: its
                # frame of the shot is not used (as if capped), so no cut circle/corner is detected.
                cam = planner.cams[s]
                img = np.full((cam.height_px, cam.width_px), look.background)
                sigma = render_kw.get("noise_sigma", 1.5)
                if sigma > 0:
                    img = img + rng.normal(0.0, sigma, img.shape)
                img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            else:
                img = render_target(target, planner.cams[s], cv2.Rodrigues(Rs)[0].ravel(), ts, rng=rng, look=look,
                                    **render_kw)
            images[s][i] = img
            dets[s][i] = detect_target(img, target, name=f"sim{i:03d}", params=detection)
            n_renders += 1

    for i in range(len(goals)):
        shoot(i)
    rounds = []
    gaps_out = {}
    gap_tries: dict = {}
    for _ in range(max_rounds + 1):
        redo: dict[int, str] = {}
        for i, g in enumerate(goals):
            missed = [s for s in g.needs(sides) if not dets[s][i].found]
            if missed:
                redo[i] = "not detected in " + "/".join(missed)
        cals = {}
        try:
            if rig is None:
                cals["left"] = calibrate_mono(dets["left"], target, mono_params)
                excluded = {(s, nm) for s in sides for nm in cals[s].excluded_views}
            else:
                st = calibrate_stereo(dets["left"], dets["right"], target, StereoParams(mono=mono_params))
                cals = {"left": st.left, "right": st.right}
                excluded = {(s, nm) for s in sides for nm in cals[s].excluded_views}
                excluded |= {("pair", nm) for nm in st.excluded_views}
        except DicvdError:
            excluded = set()
        for s, nm in sorted(excluded):
            i = int(nm[3:])
            redo.setdefault(i, f"excluded as an outlier ({s})")
        retake_wider = set()
        for s in sides:
            if s not in cals:
                continue
            gaps = corner_gaps_px(cals[s].image_points_px, cals[s].image_size_px)
            gaps_out[s] = [round(float(g), 1) for g in gaps]
            for c in range(4):
                if gaps[c] <= corner_goal_px:
                    continue
                mine = [i for i, g in enumerate(goals) if g.kind == "corner" and g.side == s and g.corner == c]
                if any(i in redo for i in mine) or gap_tries.get((s, c), 0) >= 3:
                    continue  # a view of this corner is being retaken anyway, or three tries did not help
                gap_tries[(s, c)] = gap_tries.get((s, c), 0) + 1
                worst = max(mine, key=lambda i: gap_of(i, poses[i]))
                redo[worst] = f"{s} corner {c} gap {gaps[c]:.0f} px > {corner_goal_px:.0f} px"
                retake_wider.add(worst)
        if not redo or len(rounds) == max_rounds:
            break
        rounds.append(tuple(sorted(redo.items())))
        for i in sorted(redo):
            wider = i in retake_wider
            shoot(i, candidates=3 * planner.candidates if wider else None, closer=wider)
    rvecs = np.array([cv2.Rodrigues(R)[0].ravel() for R, _ in poses])
    tvecs = np.array([t for _, t in poses])
    return rvecs, tvecs, images, RetakeLog(tuple(rounds), gaps_out, n_renders)


def _render_views(target, camera, rvecs, tvecs, rng, *, images=None, retakes=None, **kw) -> TargetViews:
    if images is None:
        imgs = np.stack([render_target(target, camera, r, t, rng=rng, **kw) for r, t in zip(rvecs, tvecs)])
    else:
        imgs = np.stack(images)
    pts = np.stack([project_target(target, camera, r, t) for r, t in zip(rvecs, tvecs)])
    return TargetViews(imgs, camera, target, np.asarray(rvecs), np.asarray(tvecs), pts, retakes)


def _poses(plan, target, camera, n, rng, rig, look, pose_kw):
    if plan == "random":
        return random_target_poses(target, camera, n, rng, rig=rig, look=look, **pose_kw)
    if plan == "coverage":
        return coverage_target_poses(target, camera, n, rng, rig=rig, look=look, **pose_kw)
    raise DicvdError(f"unknown view plan {plan!r}; use one of {list(POSE_PLANS)}")


def _right_poses(rig, rv, tv):
    rvr, tvr = [], []
    for r, t in zip(rv, tv):
        Rl, _ = cv2.Rodrigues(r)
        rvr.append(cv2.Rodrigues(rig.R @ Rl)[0].ravel())
        tvr.append(rig.R @ t + rig.t_mm)
    return np.array(rvr), np.array(tvr)


def simulate_mono_views(target: TargetSpec, camera: Camera | None = None, n_views: int = 12, seed: int = 0, *,
                        supersample: int = 3, noise_sigma: float = 1.5, blur_sigma_px: float = 0.5,
                        look: TargetLook = TargetLook(), plan: str = "random", retake: bool = True,
                        retake_kw: dict | None = None, **pose_kw) -> TargetViews:
    """``n_views`` rendered views of ``target`` (seeded, reproducible).

    ``plan="random"``: :func:`random_target_poses`; ``plan="coverage"``: the view plan of
    :func:`coverage_target_poses` (boards in every image corner, tilted 30-45 deg, several
    distances), which is what a whole-image distortion model needs; with ``retake`` (default)
    lost views are retaken until the plan's goals are met (:func:`retake_coverage_views`, its
    options in ``retake_kw``; the log in ``TargetViews.retakes``). ``pose_kw`` go to the planner.
    """
    camera = default_target_camera() if camera is None else camera
    rng = np.random.default_rng(seed)
    render_kw = dict(supersample=supersample, noise_sigma=noise_sigma, blur_sigma_px=blur_sigma_px)
    if plan == "coverage" and retake:
        rv, tv, imgs, log = retake_coverage_views(target, n_views, rng, camera=camera, render_kw=render_kw,
                                                  look=look, **(retake_kw or {}), **pose_kw)
        return _render_views(target, camera, rv, tv, rng, images=imgs["left"], retakes=log)
    rv, tv = _poses(plan, target, camera, n_views, rng, None, look, pose_kw)
    return _render_views(target, camera, rv, tv, rng, look=look, **render_kw)


def simulate_stereo_views(target: TargetSpec, rig: StereoRig | None = None, n_views: int = 12, seed: int = 0, *,
                          supersample: int = 3, noise_sigma: float = 1.5, blur_sigma_px: float = 0.5,
                          look: TargetLook = TargetLook(), plan: str = "random", retake: bool = True,
                          retake_kw: dict | None = None, **pose_kw) -> StereoTargetViews:
    """Simultaneous left/right views of ``target``.

    ``plan="random"``: the board fully visible in both cameras in every view.
    ``plan="coverage"``: :func:`coverage_target_poses` with the rig: corner views for each camera
    (the other camera may miss the board; such pairs only serve that camera's intrinsics, as on a
    real rig) and edge/centre views seen by both; with ``retake`` (default) lost views are
    retaken until every camera's corners are reached (:func:`retake_coverage_views`).
    """
    rig = default_target_rig() if rig is None else rig
    rng = np.random.default_rng(seed)
    render_kw = dict(supersample=supersample, noise_sigma=noise_sigma, blur_sigma_px=blur_sigma_px)
    if plan == "coverage" and retake:
        rv, tv, imgs, log = retake_coverage_views(target, n_views, rng, rig=rig, render_kw=render_kw,
                                                  look=look, **(retake_kw or {}), **pose_kw)
        rvr, tvr = _right_poses(rig, rv, tv)
        left = _render_views(target, rig.left, rv, tv, rng, images=imgs["left"], retakes=log)
        right = _render_views(target, rig.right, rvr, tvr, rng, images=imgs["right"], retakes=log)
        return StereoTargetViews(left, right, rig)
    rv, tv = _poses(plan, target, rig.left, n_views, rng, rig, look, pose_kw)
    rvr, tvr = _right_poses(rig, rv, tv)
    left = _render_views(target, rig.left, rv, tv, rng, look=look, **render_kw)
    right = _render_views(target, rig.right, rvr, tvr, rng, look=look, **render_kw)
    return StereoTargetViews(left, right, rig)
