"""Ground truth for the stereo tests: a rendered pair of the terrain rig and the true depth of
each cloud point (shared by tests/terrain/test_stereo*.py and bench/bench_terrain_stereo.py)."""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import map_coordinates

from dicvd.calib.stereo import stereo_rectify
from dicvd.sim import heightfield as hf
from dicvd.sim import motion as mo
from dicvd.sim import textures as tx
from dicvd.sim.camera import Camera, StereoRig
from dicvd.sim.ground import Imaging, render_stereo
from dicvd.terrain.stereo import rectify_maps

#: the terrain scenario's rig (dicvd.sim.scenarios.TerrainParams): 6 mm lenses, 7.5 um pixels,
#: 120 mm baseline, 600 mm above the ground, looking straight down
FOCAL_MM, PIXEL_UM, BASELINE_MM, HEIGHT_MM = 6.0, 7.5, 120.0, 600.0
DIST = dict(k1=-0.12, k2=0.03)


def surface(variant: str, seed: int = 0):
    """The terrain scenario's surfaces and textures (as dicvd.sim.scenarios builds them)."""
    return {"flat": (hf.flat(), tx.asphalt(seed)),
            "sinusoid": (hf.sinusoid(60.0, 1800.0), tx.speckle(seed)),
            "belgian": (hf.belgian_paving(seed), tx.belgian_paving(seed)),
            "iso8608_B": (hf.iso8608_road("B", seed), tx.asphalt(seed)),
            "iso8608_C": (hf.iso8608_road("C", seed), tx.asphalt(seed))}[variant]


@dataclass
class Pair:
    left: np.ndarray
    right: np.ndarray
    depth_mm: np.ndarray      # true depth Z at the raw left pixel centres
    camera: Camera
    maps: object


def render_pair(variant: str, width_px: int = 320, height_px: int = 240, x_mm: float = 300.0, seed: int = 0) -> Pair:
    """One stereo pair over ``variant`` at ``x_mm`` along the track, with the exact rectification."""
    cam = Camera.from_lens(FOCAL_MM, PIXEL_UM, width_px, height_px, **DIST)
    rig = StereoRig.canonical(cam, BASELINE_MM)
    surf, tex = surface(variant, seed)
    tr = mo.straight_run(1.0, 0.0).sample(np.array([x_mm / 1000.0]))
    pose = mo.camera_poses(tr, mo.Mount(HEIGHT_MM, (180.0, 0.0, -90.0)))[0]
    fl, fr = render_stereo(rig, pose, surf, tex, imaging=Imaging(supersample=2), seed=seed)
    R1, R2, P1, P2, Q, _, _ = stereo_rectify(cam.K, cam.dist, cam.K, cam.dist, (width_px, height_px), rig.R,
                                             rig.t_mm)
    maps = rectify_maps(cam.K, cam.dist, cam.K, cam.dist, R1, R2, P1, P2, Q, (width_px, height_px))
    return Pair(fl.image, fr.image, fl.depth_mm.astype(np.float32), cam, maps)


def depth_errors_mm(xyz_rect: np.ndarray, valid: np.ndarray, R1: np.ndarray, K: np.ndarray, dist: np.ndarray,
                    depth_mm: np.ndarray) -> np.ndarray:
    """Measured minus true depth (camera z, mm) of every valid cloud point.

    A point of the rectified frame is turned back into the left camera frame (X = R1^T p) and
    projected through the lens into the raw image; the renderer's depth there (bilinear between
    pixel centres) is the truth. Points whose four neighbouring truths differ by more than 2 mm
    (paving joints, where the bilinear truth is not the surface) are left out."""
    P = xyz_rect[valid].astype(np.float64) @ np.asarray(R1, float)
    uv, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), np.asarray(K, float),
                              np.asarray(dist, float))
    uv = uv.reshape(-1, 2).astype(np.float32)
    h, w = depth_mm.shape
    at = np.stack([uv[:, 1], uv[:, 0]])
    truth = map_coordinates(depth_mm, at, order=1, mode="constant", cval=np.nan)
    lo = cv2.erode(depth_mm, np.ones((3, 3), np.uint8))
    hi = cv2.dilate(depth_mm, np.ones((3, 3), np.uint8))
    rough = map_coordinates(hi - lo, at, order=0, mode="constant", cval=np.nan)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    keep = inside & np.isfinite(truth) & (rough <= 2.0 + 0.02 * np.nanmedian(depth_mm))
    return (P[:, 2] - truth)[keep]


def run_depth_errors_mm(xyz_rect: np.ndarray, valid: np.ndarray, R1: np.ndarray, truth_row, mount,
                        heights) -> np.ndarray:
    """Measured minus true depth (camera z, mm) of a stored sample of a ``dicvd sim
    terrain_profile`` run, from its truth.parquet row (the vehicle pose at the frame's time), the
    rig mount and truth_height.npz (``heights``): each point's ray from the left camera is
    followed to where it meets the true height map (bilinear on its 2 mm raster)."""
    from scipy.interpolate import RegularGridInterpolator
    from dicvd.mount import rotation_rpy_deg
    Rwb = rotation_rpy_deg(truth_row["roll_deg"], truth_row["pitch_deg"], truth_row["yaw_deg"])
    Rwc = Rwb @ mount.R_body_cam
    c = np.array([truth_row["x_mm"], truth_row["y_mm"], truth_row["z_mm"]]) + Rwb @ mount.t_body_cam_mm
    h = RegularGridInterpolator((heights["y_mm"], heights["x_mm"]), heights["height_mm"].astype(float),
                                bounds_error=False)     # the raster is (y, x)
    P = xyz_rect[valid].astype(np.float64) @ np.asarray(R1, float)   # X_cam = R1^T p, as rows
    u = P / np.linalg.norm(P, axis=1, keepdims=True)
    uw = u @ Rwc.T
    t = np.full(len(P), float(c[2]))
    for _ in range(30):   # fixed point t = (c_z - h(c + t u)) / -u_z: converges for slopes << the view angle
        hit = c + t[:, None] * uw
        t = (c[2] - h(hit[:, 1::-1])) / (-uw[:, 2])
    e = P[:, 2] - t * u[:, 2]
    return e[np.isfinite(e)]
