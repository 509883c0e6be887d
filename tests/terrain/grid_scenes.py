"""Organised clouds from the simulator's exact geometry (ray cast of a height field from true
camera poses): the subsample/detrend tests' and bench's input until (and besides) stereo clouds.

Each cloud is in the camera frame (x right, y down, z forward, mm; NaN where invalid), with the
true ``T_world_cam`` of its sample from :func:`dicvd.terrain.grid.poses_from_trajectory`, so the
world is the first sample's ground frame, which is the simulator's world when the run starts at
x = y = 0 heading along x (as here).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dicvd.mount import Mount
from dicvd.sim import heightfield as hf
from dicvd.sim.camera import Camera, Pose
from dicvd.sim.ground import intersect_surface
from dicvd.terrain.grid import poses_from_trajectory


@dataclass
class Scene:
    clouds_cam: list          # (H, W, 3) float32 per sample
    T_world_cam: np.ndarray   # (n, 4, 4)
    surface: object           # the height field (height_mm(x, y))
    x_vehicle_mm: np.ndarray
    z_vehicle_mm: np.ndarray


def truth_scene(surface=None, n_samples: int = 6, spacing_mm: float = 120.0, width_px: int = 96,
                height_px: int = 72, focal_mm: float = 6.0, pixel_size_um: float = 5.6 * 640 / 96,
                height_mm: float = 600.0, roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, heave_mm=0.0,
                hole_share: float = 0.0, seed: int = 0) -> Scene:
    """n_samples clouds spacing_mm apart along x over ``surface`` (default: the thesis sinusoid).

    The default camera is the terrain scenario's (6 mm lens, 600 mm up) at a coarse pixel, so a
    cloud covers the same ~360 x 270 mm with few points. roll/pitch/yaw/heave: per-sample arrays or
    scalars of the vehicle's attitude (deg) and height (mm). ``hole_share``: that share of the
    points (random blobs) set invalid, as stereo leaves them.
    """
    surface = hf.sinusoid(60.0, 1800.0) if surface is None else surface
    cam = Camera.from_lens(focal_mm, pixel_size_um, width_px, height_px)
    n = n_samples
    x = spacing_mm * np.arange(n)
    b = np.broadcast_arrays
    roll, pitch, yaw, heave = (np.broadcast_to(np.asarray(v, float), (n,)).copy() for v in
                               (roll_deg, pitch_deg, yaw_deg, heave_mm))
    y = np.zeros(n)
    z = np.asarray(surface.height_mm(x, y), float) + heave   # the vehicle rides over the surface
    mount = Mount(height_mm)
    T = poses_from_trajectory(x, y, z, roll, pitch, yaw, mount)
    rng = np.random.default_rng(seed)
    clouds = []
    for k in range(n):
        pose = Pose(T[k, :3, :3], T[k, :3, 3])
        depth, rays, _ = intersect_surface(cam, pose, surface)
        hit = pose.t_world_mm + depth[..., None].astype(np.float64) * rays.astype(np.float64)
        # exact surface heights at the hit points (the raster's interpolant is ~0.01 mm off)
        hit[..., 2] = surface.height_mm(hit[..., 0], hit[..., 1])
        pc = (hit - pose.t_world_mm) @ pose.R_world_cam      # world -> camera: R^T (X - t)
        if hole_share > 0:
            mask = np.zeros(depth.shape, bool)
            while mask.mean() < hole_share:
                ci, cj = rng.integers(0, depth.shape[0]), rng.integers(0, depth.shape[1])
                r = rng.integers(1, 4)
                mask[max(ci - r, 0):ci + r, max(cj - r, 0):cj + r] = True
            pc[mask] = np.nan
        clouds.append(pc.astype(np.float32))
    del b
    return Scene(clouds, T, surface, x, z)
