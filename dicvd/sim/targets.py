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
from dataclasses import dataclass

import cv2
import numpy as np

from dicvd.calib.targets import TargetSpec, object_points
from dicvd.errors import DicvdError
from dicvd.sim.camera import Camera, StereoRig

__all__ = ["TargetLook", "TargetViews", "StereoTargetViews", "target_pattern", "target_extent_mm",
           "render_target", "random_target_poses", "coverage_target_poses", "simulate_mono_views",
           "simulate_stereo_views", "default_target_camera", "default_target_rig", "project_target",
           "corner_gaps_px", "POSE_PLANS"]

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


def coverage_target_poses(target: TargetSpec, camera: Camera, n: int, rng: np.random.Generator, *,
                          rig: StereoRig | None = None, fill_range: tuple[float, float] = (0.3, 0.6),
                          tilt_deg: tuple[float, float] | None = None, max_roll_deg: float = 10.0,
                          corner_share: float = 0.6, candidates: int = 10, margin_px: float = 4.0,
                          look: TargetLook = TargetLook()) -> tuple[np.ndarray, np.ndarray]:
    """A test engineer's calibration view plan (rvecs, tvecs, each (n, 3)), the whole board in view.

    Every board is tilted by 30-45 deg (``tilt_deg``; 30-40 deg for circle grids, which OpenCV's
    grid finder starts to miss beyond ~40 deg) about an oblique axis, i.e. about both the camera x
    and y axes (tilt makes focal length observable), and rolled a little in plane (``max_roll_deg``, so the grid numbering
    stays unambiguous); board sizes in the image (``fill_range``, board width / image width) are
    spread evenly over the plan, i.e. several distances.

    - ``corner_share`` of the views (a multiple of 4, per camera) are **corner views**: for each
      image corner in turn the board is wedged into it (slid along the diagonal, then sideways and
      up/down, until its outline touches the border ``margin_px`` away) and, of ``candidates``
      random tilts, the one whose nearest target point comes closest to the image corner is kept.
      The polynomial distortion model is only constrained where there are points, so these views
      are what makes the distortion field right over the whole image, corners included.
    - The rest are **edge views** (slid to the middle of each image edge in turn) and a few
      **centre views** at the near end of ``fill_range``.

    With ``rig`` both cameras get their own corner views (the board fully visible in that camera;
    in the other camera fully visible too, or clear of the image border so no cut circle can be
    detected) and the edge and centre views have the board fully visible in both cameras (the
    pairs the extrinsics come from).
    """
    if n < 4:
        raise DicvdError(f"coverage_target_poses: the coverage plan needs at least 4 views, got {n}")
    if tilt_deg is None:
        tilt_deg = (30.0, 45.0) if target.kind == "chessboard" else (30.0, 40.0)
    cams = [("left", camera)] if rig is None else [("left", rig.left), ("right", rig.right)]
    x0, x1, y0, y1 = target_extent_mm(target, look)
    centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    width_mm = x1 - x0
    obj = object_points(target).astype(float)

    def to_left(side, R, t):
        if side == "left":
            return R, t
        return rig.R.T @ R, rig.R.T @ (t - rig.t_mm)

    def ok_factory(side, R, both):
        cam = dict(cams)[side]

        def ok(t):
            if not _fits(target, cam, R, t, look, margin_px):
                return False
            if rig is None:
                return True
            Rl, tl = to_left(side, R, t)
            Ro, to = (rig.R @ Rl, rig.R @ tl + rig.t_mm) if side == "left" else (Rl, tl)
            other = rig.right if side == "left" else rig.left
            if both:
                return _fits(target, other, Ro, to, look, margin_px)
            return _clean_in(target, other, Ro, to, look, margin_px)
        return ok

    per_set = 4 * len(cams)  # one view per image corner of every camera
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

    out: list[tuple[np.ndarray, np.ndarray]] = []

    def place(side, fill, direction, both, score):
        """Best of ``candidates`` tilts: (R, t) in the ``side`` camera frame."""
        cam = dict(cams)[side]
        best, best_score = None, np.inf
        for attempt in range(candidates * 20):
            if best is not None and attempt >= candidates:
                break
            z = cam.fx_px * width_mm / (fill * cam.width_px) * (1.0 + 0.02 * (attempt // candidates))
            R = _tilted(rng, tilt_deg, max_roll_deg)
            ok = ok_factory(side, R, both)
            t = np.array([0.0, 0.0, z]) - R @ centre
            if not ok(t):
                continue
            t = direction(ok, t, cam)
            sc = score(cam, R, t)
            if sc < best_score:
                best, best_score = (R, t), sc
        if best is None:
            raise DicvdError(f"coverage_target_poses: could not place the {target.describe()} target in view; "
                             "use a smaller target or a smaller fill_range")
        return best

    # Corner views: per camera, per corner, at several distances.
    per_corner = n_corner // (4 * len(cams))
    for f in fills(per_corner):
        for side, cam in cams:
            for sx, sy in _CORNERS:
                c_px = _corner_px(cam, sx, sy)

                def score(cam, R, t, c_px=c_px):
                    uv = cam.project(obj @ R.T + t)
                    return float(np.linalg.norm(uv - c_px, axis=1).min())

                R, t = place(side, f, lambda ok, t, cam, sx=sx, sy=sy: _wedge(ok, t, sx, sy, cam), False, score)
                out.append(to_left(side, R, t))
    # Edge views: the middle of each image edge in turn, the board fully visible in every camera.
    edges = (np.array([-1.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), np.array([0, 1.0, 0]))
    for k, f in enumerate(fills(n_edge)):
        d = edges[k % 4]
        R, t = place("left", f, lambda ok, t, cam, d=d: _slide(ok, t, d), True, lambda *a: 0.0)
        out.append((R, t))
    # Centre views: big in the image (near), tilted, the board's centre near the optical axis.
    for k in range(n_centre):
        f = 0.5 * (lo + hi) + 0.5 * (hi - lo) * (k + 0.5) / n_centre
        R, t = place("left", f, lambda ok, t, cam: t, True, lambda *a: 0.0)
        out.append((R, t))
    rvecs = np.array([cv2.Rodrigues(R)[0].ravel() for R, _ in out])
    tvecs = np.array([t for _, t in out])
    return rvecs, tvecs


def _render_views(target, camera, rvecs, tvecs, rng, **kw) -> TargetViews:
    imgs = np.stack([render_target(target, camera, r, t, rng=rng, **kw) for r, t in zip(rvecs, tvecs)])
    pts = np.stack([project_target(target, camera, r, t) for r, t in zip(rvecs, tvecs)])
    return TargetViews(imgs, camera, target, np.asarray(rvecs), np.asarray(tvecs), pts)


def _poses(plan, target, camera, n, rng, rig, look, pose_kw):
    if plan == "random":
        return random_target_poses(target, camera, n, rng, rig=rig, look=look, **pose_kw)
    if plan == "coverage":
        return coverage_target_poses(target, camera, n, rng, rig=rig, look=look, **pose_kw)
    raise DicvdError(f"unknown view plan {plan!r}; use one of {list(POSE_PLANS)}")


def simulate_mono_views(target: TargetSpec, camera: Camera | None = None, n_views: int = 12, seed: int = 0, *,
                        supersample: int = 3, noise_sigma: float = 1.5, blur_sigma_px: float = 0.5,
                        look: TargetLook = TargetLook(), plan: str = "random", **pose_kw) -> TargetViews:
    """``n_views`` rendered views of ``target`` (seeded, reproducible).

    ``plan="random"``: :func:`random_target_poses`; ``plan="coverage"``: the view plan of
    :func:`coverage_target_poses` (boards in every image corner, tilted 30-45 deg, several
    distances), which is what a whole-image distortion model needs. ``pose_kw`` go to the planner.
    """
    camera = default_target_camera() if camera is None else camera
    rng = np.random.default_rng(seed)
    rv, tv = _poses(plan, target, camera, n_views, rng, None, look, pose_kw)
    return _render_views(target, camera, rv, tv, rng, supersample=supersample, noise_sigma=noise_sigma,
                         blur_sigma_px=blur_sigma_px, look=look)


def simulate_stereo_views(target: TargetSpec, rig: StereoRig | None = None, n_views: int = 12, seed: int = 0, *,
                          supersample: int = 3, noise_sigma: float = 1.5, blur_sigma_px: float = 0.5,
                          look: TargetLook = TargetLook(), plan: str = "random", **pose_kw) -> StereoTargetViews:
    """Simultaneous left/right views of ``target``.

    ``plan="random"``: the board fully visible in both cameras in every view.
    ``plan="coverage"``: :func:`coverage_target_poses` with the rig: corner views for each camera
    (the other camera may miss the board; such pairs only serve that camera's intrinsics, as on a
    real rig) and edge/centre views seen by both.
    """
    rig = default_target_rig() if rig is None else rig
    rng = np.random.default_rng(seed)
    rv, tv = _poses(plan, target, rig.left, n_views, rng, rig, look, pose_kw)
    rvr, tvr = [], []
    for r, t in zip(rv, tv):
        Rl, _ = cv2.Rodrigues(r)
        rvr.append(cv2.Rodrigues(rig.R @ Rl)[0].ravel())
        tvr.append(rig.R @ t + rig.t_mm)
    kw = dict(supersample=supersample, noise_sigma=noise_sigma, blur_sigma_px=blur_sigma_px, look=look)
    left = _render_views(target, rig.left, rv, tv, rng, **kw)
    right = _render_views(target, rig.right, np.array(rvr), np.array(tvr), rng, **kw)
    return StereoTargetViews(left, right, rig)
