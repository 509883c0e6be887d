"""The registration chain on clouds made from the renderer's own geometry (exact depth at every
pixel of the left camera, a pinhole without distortion), so any error is the registration's:
LK + Kabsch chain, ICP by overlap, and the ISS/FPFH fallback on blanked images.

320 x 240 from 600 mm (a 240 x 180 mm footprint), 50 mm between samples: ICP every second sample
at the default 50 % overlap. Tolerances are a tenth of the acceptance figures (0.5 % drift,
0.1 deg, 1 mm), since these clouds carry no stereo noise.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dicvd.sim import ground, heightfield as hf, motion as mo, textures as tx
from dicvd.sim.camera import Camera
from dicvd.terrain.register import (ChainParams, RegisterParams, pose_errors, reference_poses,
                                    register_run)

W, H = 320, 240
MOUNT = {"height_mm": 600.0, "rpy_deg": [180.0, 0.0, -90.0]}
STEP_S = 0.05        # 1 m/s: 50 mm between samples


def scene(variant: str, n: int, seed: int = 0):
    """(samples list, truth frame, K) of ``n`` samples over ``variant`` with the body's response."""
    surf = {"flat": hf.flat(), "sinusoid": hf.sinusoid(60.0, 1800.0), "belgian": hf.belgian_paving(seed)}[variant]
    tex = {"flat": tx.asphalt(seed), "sinusoid": tx.speckle(seed), "belgian": tx.belgian_paving(seed)}[variant]
    cam = Camera.from_lens(6.0, 7.5, W, H)
    mount = mo.Mount(600.0, (180.0, 0.0, -90.0))
    t = 0.02 + np.arange(n) * STEP_S
    motion = mo.straight_run(mo.constant_speed(3.6), 0.0)
    if variant != "flat":
        motion = mo.body_response(motion, surf.height_mm, t[-1] + 0.2, t_start_s=0.0)
    tr = motion.sample(t)
    K = cam.K
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones((H, W))], axis=-1)
    samples = []
    for k, pose in enumerate(mo.camera_poses(tr, mount)):
        f = ground.render_ground(cam, pose, surf, tex, imaging=ground.Imaging(supersample=2), seed=k)
        samples.append((k, k, float(t[k]), (rays * f.depth_mm[..., None]).astype(np.float32), f.image))
    truth = pd.DataFrame({"t_s": t, "x_mm": tr.position_mm[:, 0], "y_mm": tr.position_mm[:, 1],
                          "z_mm": tr.position_mm[:, 2], "roll_deg": tr.roll_deg, "pitch_deg": tr.pitch_deg,
                          "yaw_deg": tr.yaw_deg,
                          "ride_height_mm": mo.camera_height_above_ground(tr, mount, surf.height_mm)})
    return samples, truth, K


def errors(poses, truth):
    err, summ = pose_errors(poses, reference_poses(truth, truth["t_s"]), "truth")
    return err, summ.set_index("quantity")


@pytest.fixture(scope="module")
def sinusoid():
    return scene("sinusoid", 9)


@pytest.fixture(scope="module")
def belgian():
    return scene("belgian", 7)


def test_chain_and_icp_on_the_sinusoid(sinusoid):
    samples, truth, K = sinusoid
    poses, T = register_run(samples, MOUNT, RegisterParams(), K=K)
    # ICP at 44 % overlap (two samples after the key), the key moving on each time
    assert poses["method"].tolist() == ["chain"] + ["chain", "chain+icp"] * 4
    assert T.shape == (9, 4, 4) and np.isfinite(T).all()
    err, summ = errors(poses, truth)
    print(summ.round(4).to_string())
    assert summ.loc["position drift", "max_abs"] <= 0.05          # % of distance
    for q in ("roll", "pitch", "yaw"):
        assert summ.loc[q, "max_abs"] <= 0.01                     # deg
    assert (poses.loc[poses["method"].eq("chain+icp"), "fitness"] > 0.3).all()
    # the vehicle's own height over the ground (levelled by the truth's first attitude, as the
    # stage does with the INS)
    from dicvd.mount import rotation_rpy_deg
    R_level = rotation_rpy_deg(truth["roll_deg"][0], truth["pitch_deg"][0], 0.0)
    lv, _ = register_run(samples, MOUNT, RegisterParams(use_icp=False), K=K, R_level=R_level)
    h = lv["height_mm"] - truth["ride_height_mm"]
    assert float(np.sqrt(np.mean(h ** 2))) <= 0.1


def test_chain_only_is_the_thesis_first_path(sinusoid):
    samples, truth, K = sinusoid
    poses, _ = register_run(samples, MOUNT, RegisterParams(use_icp=False), K=K)
    assert set(poses["method"]) == {"chain"} and poses["n_inliers"].iloc[1:].min() >= 100


def test_blanked_images_take_the_fpfh_path(belgian):
    """Blank left images (a flash, a dropped exposure) with their clouds intact: the chain fails on
    them, ISS + FPFH + RANSAC + ICP registers them to the last pose, and the chain resumes from the
    last usable image across the gap."""
    samples, truth, K = belgian
    blank = {2, 5}
    run = [(s, f, t, xyz, np.full_like(g, 128) if s in blank else g) for s, f, t, xyz, g in samples]
    poses, T = register_run(run, MOUNT, RegisterParams(), K=K)
    print(poses[["method", "fitness", "reason"]].to_string())
    assert poses.loc[list(blank), "method"].eq("fpfh+icp").all()
    assert poses.loc[list(blank), "reason"].str.startswith("chain failed: blank").all()
    assert not poses["method"].eq("none").any()
    assert poses.loc[[3, 6], "method"].isin(["chain", "chain+icp"]).all()   # bridged from 1 and 4
    err, summ = errors(poses, truth)
    print(summ.round(4).to_string())
    # the acceptance figures: the chain on paving drifts ~0.02 deg a step in pitch even on exact
    # clouds (the shading of the setts moves with the light), and two steps are bridged here
    assert summ.loc["position drift", "max_abs"] <= 0.5
    for q in ("roll", "pitch", "yaw"):
        assert summ.loc[q, "max_abs"] <= 0.1


def test_fallback_refuses_flat_ground():
    """On flat ground the shape fixes neither position in the plane nor heading: a blanked image
    there gets no pose (and says why) instead of one FPFH + ICP makes up with a high fitness."""
    samples, truth, K = scene("flat", 4)
    run = [(s, f, t, xyz, np.zeros_like(g) if s == 2 else g) for s, f, t, xyz, g in samples]
    poses, T = register_run(run, MOUNT, RegisterParams(), K=K)
    assert poses.loc[2, "method"] == "none" and np.isnan(T[2]).all()
    assert "FPFH+ICP failed" in poses.loc[2, "reason"]
    assert poses.loc[3, "method"] in ("chain", "chain+icp")       # the chain bridges the gap
    err, summ = errors(poses, truth)
    assert summ.loc["position drift", "max_abs"] <= 0.05


def test_icp_keeps_the_seed_where_flat_ground_says_nothing():
    """Point-to-plane ICP on a plane: the in-plane translations and the heading are undetermined
    (their 1-sigma is infinite), so a seed 5 mm off along the plane stays where it is, while its
    height and tilt are corrected; the FPFH fallback refuses such an answer."""
    import cv2
    from dicvd.terrain.register import IcpParams, direction_sigmas, icp_refine, prepare_target, strided
    rng = np.random.default_rng(0)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    plane = np.stack([(u - 160) * 0.75, (v - 120) * 0.75, np.full((H, W), 600.0)], axis=-1)
    plane[..., 2] += rng.normal(0, 0.02, (H, W))
    tgt = prepare_target(strided(plane, 1), IcpParams())
    seed = np.eye(4)
    seed[:3, :3] = cv2.Rodrigues(np.array([np.radians(0.05), 0.0, 0.0]))[0]
    seed[:3, 3] = [5.0, -3.0, 0.4]
    res = icp_refine(strided(plane, 2), tgt, seed, IcpParams())
    assert np.allclose(res.T[:2, 3], [5.0, -3.0], atol=0.05)       # in-plane: the seed's
    assert abs(res.T[2, 3]) < 0.05                                  # height: corrected
    assert abs(np.degrees(np.arccos(res.T[2, 2]))) < 0.005           # tilt: corrected
    assert not res.sigma_mm < 1e3
    pts = strided(plane, 4)
    sig, _, _ = direction_sigmas(pts, pts, np.tile([0.0, 0.0, -1.0], (len(pts), 1)))
    assert np.isinf(sig).sum() == 3


def test_parameters_are_checked():
    from dicvd.errors import DicvdError
    with pytest.raises(DicvdError, match="overlap"):
        RegisterParams(overlap=1.5)
    with pytest.raises(DicvdError, match="min_inliers"):
        RegisterParams(chain=ChainParams(min_inliers=2))
    with pytest.raises(DicvdError, match="unknown field 'treshold_mm'"):
        RegisterParams(chain={"treshold_mm": 1.0})
