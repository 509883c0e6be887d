"""Simulated ground-camera clips with exact truth for the side-slip tests and the benchmark.

``dicvd.sim.scenarios`` (sideslip_flat, sideslip_rough, stereo_sideslip) is not in the tree yet,
so the clips are put together here from the simulator's parts: ``sim.motion`` (straight run
with a slip set point, ride response to Belgian paving), ``sim.ground`` (renderer, motion blur)
and ``sim.camera`` (camera, stereo rig). Only the frames a test needs are rendered, and each
clip is rendered once per session (``functools.lru_cache``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from dicvd.sim import heightfield, textures
from dicvd.sim.camera import Camera, StereoRig
from dicvd.sim.ground import Imaging, render_ground, render_stereo
from dicvd.sim.motion import (Mount, Motion, Scaled, Trajectory, body_response, camera_poses, constant_speed,
                              steady_circle, straight_run)
from dicvd.sim.motion import setpoints as sim_setpoints

#: light sensor noise, no vignetting/shading (shading of a height field is kept for rough clips)
IMAGING = Imaging(supersample=1, read_noise_dn=1.0, full_well_e=10000.0, vignetting=0.0, shading=False)


@dataclass(frozen=True, eq=False)
class Clip:
    frames: np.ndarray          # [N, H, W] uint8 (left camera for stereo clips)
    right: np.ndarray | None    # [N, H, W] right camera or None
    t_s: np.ndarray             # frame times (s)
    truth: Trajectory           # vehicle truth at the frame times
    motion: Motion
    camera: Camera
    mount: Mount
    rig: StereoRig | None
    height_fn: object | None    # road height h(x, y) (rough clips)


def _texture(name: str, seed: int):
    return {"asphalt": textures.asphalt, "concrete": textures.concrete, "speckle": textures.speckle,
            "paving": textures.belgian_paving}[name](seed)


@functools.lru_cache(maxsize=64)
def clip(speed_km_h: float = 20.0, slip_deg: float = 0.0, n_frames: int = 24, *, fps: float = 500.0,
         size: tuple = (640, 480), hfov_deg: float = 62.0, height_mm: float = 300.0, rough: bool = False,
         stereo: bool = False, baseline_mm: float = 100.0, texture: str = "asphalt", exposure_s: float = 1e-4,
         n_sub: int = 1, t0_s: float = 0.5, mount_rpy_deg: tuple = (180.0, 0.0, -90.0), imaging: Imaging = IMAGING,
         seed: int = 0, gain: float = 1.0, ride_gain: float = 1.0, yaw_rate_deg_s: float = 0.0,
         setpoints: tuple = (), transition_s: float = 0.05) -> Clip:
    """Render a straight run at a constant speed and slip set point (the thesis' gimbal test, 5.5).

    ``rough=True`` drives over Belgian paving (``sim.heightfield.belgian_paving``) with the
    body's heave/roll/pitch from ``sim.motion.body_response``, multiplied by ``ride_gain``.

    Why a gain: the simulator's ride is a modal model of the sprung body (1.3-1.8 Hz modes) on
    the paving's low-frequency ISO-B base profile; the setts themselves (7-15 cycles/m, 40 Hz at
    20 km/h) are filtered out, so the camera sees roll/pitch rates of only ~1 deg/s RMS and
    ~2 mm of heave. A camera away from the CG or a stiffer vehicle sees several times that
    (thesis fig. 5.15: near the wheel the slip oscillations are much larger); ``ride_gain=4``
    gives ~4 deg/s roll and pitch rates, the ride that biases the planar method.

    ``yaw_rate_deg_s`` != 0: a steady circle (``sim.motion.steady_circle``, radius V / yaw rate)
    at ``slip_deg``, cornering to the left. ``setpoints``: slip levels held for equal parts of the
    clip, joined by ``transition_s`` smooth moves (the gimbal test of ``sideslip_flat``).
    """
    cam = Camera.from_fov(size[0], size[1], hfov_deg)
    mount = Mount(height_mm, mount_rpy_deg)
    t = t0_s + np.arange(n_frames) / fps
    if yaw_rate_deg_s:
        v = float(constant_speed(speed_km_h).value(0.0))
        motion = steady_circle(v, v / np.radians(abs(yaw_rate_deg_s)), float(slip_deg), left=yaw_rate_deg_s > 0)
    elif setpoints:
        n = len(setpoints)
        hold = (t[-1] - t[0] - (n - 1) * transition_s) / n
        motion = straight_run(constant_speed(speed_km_h), sim_setpoints(setpoints, hold, transition_s, t0_s=t[0]))
    else:
        motion = straight_run(constant_speed(speed_km_h), float(slip_deg))
    if rough:
        surface = heightfield.belgian_paving(seed)
        motion = body_response(motion, surface.height_mm, t[-1] + 0.1)
        if ride_gain != 1.0:
            motion = motion.with_body(Scaled(motion.heave_mm, ride_gain), Scaled(motion.roll_deg, ride_gain),
                                      Scaled(motion.pitch_deg, ride_gain))
        tex = _texture("paving" if texture == "asphalt" else texture, seed)
        height_fn = surface.height_mm
    else:
        surface = heightfield.flat()
        tex = _texture(texture, seed)
        height_fn = None
    truth = motion.sample(t)
    # sub-poses across each exposure (box shutter centred on the frame time): motion blur
    off = exposure_s * ((np.arange(n_sub) + 0.5) / n_sub - 0.5) if n_sub > 1 else np.zeros(1)
    sub = motion.sample((t[:, None] + off[None, :]).ravel())
    poses = camera_poses(sub, mount)
    rig = StereoRig.canonical(cam, baseline_mm) if stereo else None
    left, right = [], []
    for i in range(n_frames):
        ps = poses[i * len(off):(i + 1) * len(off)]
        ps = ps[0] if len(ps) == 1 else ps
        if stereo:
            fl, fr = render_stereo(rig, ps, surface, tex, imaging=imaging, seed=seed * 100003 + i, gain=gain)
            left.append(fl.image)
            right.append(fr.image)
        else:
            left.append(render_ground(cam, ps, surface, tex, imaging=imaging, seed=seed * 100003 + i, gain=gain).image)
    frames = np.stack(left)
    frames.setflags(write=False)
    r = None
    if stereo:
        r = np.stack(right)
        r.setflags(write=False)
    return Clip(frames, r, t, truth, motion, cam, mount, rig, height_fn)


def truth_at(c: Clip, t_s) -> Trajectory:
    """Vehicle truth at arbitrary times (sample mid-points)."""
    return c.motion.sample(np.asarray(t_s, dtype=float))


def interval_truth(c: Clip, t0_s, t1_s, n: int = 9) -> dict:
    """Truth averaged over each sample interval [t0, t1] (what a two-frame estimate measures).

    Velocities: mean over the interval (Gauss-Legendre nodes), rates likewise; the slip angle
    from the mean velocity.
    """
    t0 = np.asarray(t0_s, dtype=float)
    t1 = np.asarray(t1_s, dtype=float)
    x, w = np.polynomial.legendre.leggauss(n)
    tt = 0.5 * (t0 + t1)[:, None] + 0.5 * (t1 - t0)[:, None] * x[None, :]
    tr = c.motion.sample(tt.ravel())
    out = {}
    for k in ("vx_m_s", "vy_m_s", "vz_m_s", "roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s", "roll_deg",
              "pitch_deg", "speed_m_s"):
        out[k] = (getattr(tr, k).reshape(tt.shape) * w[None, :]).sum(axis=1) / 2.0
    out["slip_angle_deg"] = np.degrees(np.arctan2(out["vy_m_s"], out["vx_m_s"]))
    return out


def rate_truth(c: Clip, ta_s, tb_s) -> np.ndarray:
    """(N, 3) body roll/pitch/yaw rates (deg/s) over the windows [ta, tb]: the rotation vector of
    ``R_world_body(ta)^T R_world_body(tb)`` over ``tb - ta``.

    This is what a camera's relative rotation between two frames measures (sim.motion: the rates
    are the body angular velocity, not Euler-angle derivatives), and it is the window mean of the
    body angular velocity to second order in the rotation (~0.2 deg over a window). Exact for
    any ride content, which a quadrature of the 1 kHz ride spline over a 50 ms window is not.
    """
    ta = np.asarray(ta_s, dtype=float)
    tb = np.asarray(tb_s, dtype=float)
    Ra = c.motion.sample(ta).rotations()
    Rb = c.motion.sample(tb).rotations()
    R = np.einsum("nji,njk->nik", Ra, Rb)  # Ra^T Rb: body b in body a
    ang = np.arccos(np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    axis = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.where(ang > 1e-12, ang / np.maximum(2.0 * np.sin(ang), 1e-300), 0.5)
    return np.degrees(axis * s[:, None]) / (tb - ta)[:, None]


def angle_error_deg(measured_deg, truth_deg) -> np.ndarray:
    d = np.asarray(measured_deg, dtype=float) - np.asarray(truth_deg, dtype=float)
    return (d + 180.0) % 360.0 - 180.0


def errors(c: Clip, df) -> dict:
    """Errors of a method's good samples against the interval-averaged truth."""
    g = df[df["quality_ok"]]
    tru = interval_truth(c, g["t0_s"].to_numpy(), g["t1_s"].to_numpy())
    e = angle_error_deg(g["slip_angle_deg"].to_numpy(), tru["slip_angle_deg"])
    out = {"n": int(len(g)), "slip_rms_deg": float(np.sqrt(np.mean(e ** 2))), "slip_bias_deg": float(np.mean(e)),
           "speed_err_pct": float(100 * np.mean(g["speed_m_s"].to_numpy() / tru["speed_m_s"] - 1))}
    # rates against the body angular velocity over the window each rate covers (the stereo method's
    # rate_t0_s/rate_t1_s, e.g. 50 ms; else the sample interval)
    if "rate_t0_s" in g:
        ta, tb = g["rate_t0_s"].to_numpy(float), g["rate_t1_s"].to_numpy(float)
    else:
        ta, tb = g["t0_s"].to_numpy(float), g["t1_s"].to_numpy(float)
    w = rate_truth(c, ta, tb)
    for j, k in enumerate(("roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s")):
        d = g[k].to_numpy() - w[:, j]
        out[k] = float(np.sqrt(np.nanmean(d ** 2))) if np.isfinite(d).any() else float("nan")
    return out
