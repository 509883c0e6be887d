"""Contact-patch renders: tread and road features move as the rolling-tyre kinematics predict."""

import cv2
import numpy as np
import pytest

from dicvd.errors import DicvdError
from dicvd.sim.contact_patch import (ROAD, SIDEWALL, TREAD, ContactState, Tyre, contact_patch_sequence,
                                     default_contact_camera, render_contact_patch, slip_ratio)
from dicvd.sim.ground import Imaging

LOW_NOISE = Imaging(read_noise_dn=0.5, full_well_e=0.0, vignetting=0.0, shading=False)


def _predict(frame_a, p, label, dx_road_mm, dtheta_rad, R, pose, cam):
    """Where the material point under pixel p (frame a) is seen after the road / wheel moved."""
    X = np.stack([cv2.remap(frame_a.points_mm[..., k].astype(np.float32), p[:, 0:1].astype(np.float32),
                            p[:, 1:2].astype(np.float32), cv2.INTER_LINEAR)[:, 0] for k in range(3)], axis=1)
    X = X.astype(float)
    if label == ROAD:
        X[:, 0] -= dx_road_mm  # the road moves backwards under the carrier
    else:
        # a tread element at angle phi (from the contact point, positive ahead) moves to phi - dtheta
        phi = np.arctan2(X[:, 0], R - X[:, 2]) - dtheta_rad
        X[:, 0] = R * np.sin(phi)
        X[:, 2] = R - R * np.cos(phi)
    return cam.project(pose.to_cam(X))


def test_tread_and_road_move_at_v_tyre_and_v_road():
    tyre = Tyre()
    cam, pose = default_contact_camera(tyre)
    v_road, slip, fps = 1.0, -0.2, 400.0  # braking: tread at 0.8 m/s
    frames = list(contact_patch_sequence(cam, pose, tyre=tyre, v_road_m_s=v_road, slip=slip, fps=fps, n_frames=2,
                                         imaging=LOW_NOISE, seed=1))
    (a, ta), (b, tb) = frames
    assert ta["slip"] == pytest.approx(slip) and ta["v_tyre_m_s"] == pytest.approx(v_road * (1 + slip))
    assert slip_ratio(ta["v_road_m_s"], ta["v_tyre_m_s"]) == pytest.approx(slip)
    dx = b.state.road_offset_mm - a.state.road_offset_mm
    dth = np.radians(b.state.wheel_angle_deg - a.state.wheel_angle_deg)
    assert dx == pytest.approx(v_road * 1000 / fps, rel=1e-6)
    assert dth * tyre.radius_mm == pytest.approx(ta["v_tyre_m_s"] * 1000 / fps, rel=1e-6)
    pts = cv2.goodFeaturesToTrack(a.image, 600, 0.01, 7, blockSize=7).reshape(-1, 2)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(a.image, b.image, pts.reshape(-1, 1, 2), None, winSize=(21, 21), maxLevel=3)
    p1, st = p1.reshape(-1, 2), st.ravel() == 1
    # label of the surface under each feature; keep features well inside one surface
    lab = a.label
    er = {k: cv2.erode((lab == k).astype(np.uint8), np.ones((15, 15), np.uint8)) for k in (ROAD, TREAD)}
    ui, vi = np.rint(pts[:, 0]).astype(int), np.rint(pts[:, 1]).astype(int)
    for k, name in ((ROAD, "road"), (TREAD, "tread")):
        sel = st & (er[k][vi, ui] == 1)
        assert sel.sum() >= 20, f"too few {name} features ({sel.sum()})"
        pred = _predict(a, pts[sel], k, dx, dth, tyre.radius_mm, pose, cam)
        err = np.linalg.norm(p1[sel] - pred, axis=1)
        assert np.median(err) < 0.1, f"{name}: median error {np.median(err):.3f} px"
        # and the motion is what the speed predicts, not zero: at least a few pixels
        assert np.median(np.linalg.norm(p1[sel] - pts[sel], axis=1)) > 1.5


def test_contact_row_is_where_tyre_meets_road():
    tyre = Tyre()
    cam, pose = default_contact_camera(tyre)
    fr = render_contact_patch(cam, pose, ContactState(), tyre, imaging=Imaging(supersample=1))
    col = int(round(cam.cx_px))
    column = fr.label[:, col]
    assert column[-1] == ROAD
    boundary = np.nonzero(column != ROAD)[0].max() + 0.5  # lowest tyre pixel's lower edge
    assert abs(boundary - fr.contact_row_px) <= 0.55
    assert column[int(fr.contact_row_px) - 3] in (TREAD, SIDEWALL)
    # more load -> smaller rolling radius -> the axle drops and the contact row moves (here: rises,
    # the bulge ahead of the contact shrinks)
    fr2 = render_contact_patch(cam, pose, ContactState(rolling_radius_mm=295.0), tyre, imaging=Imaging(supersample=1))
    assert abs(fr2.contact_row_px - fr.contact_row_px) > 0.5
    col2 = fr2.label[:, col]
    assert abs(np.nonzero(col2 != ROAD)[0].max() + 0.5 - fr2.contact_row_px) <= 0.55


def test_contact_renders_reproducible_and_validated():
    tyre = Tyre()
    cam, pose = default_contact_camera(tyre)
    st = ContactState(12.5, 3.0, 310.0)
    a = render_contact_patch(cam, pose, st, tyre, seed=4)
    b = render_contact_patch(cam, pose, st, tyre, seed=4)
    assert np.array_equal(a.image, b.image)
    with pytest.raises(DicvdError, match="v_road_m_s"):
        next(contact_patch_sequence(cam, pose, v_road_m_s=-1.0))
    with pytest.raises(DicvdError, match="radius_mm"):
        Tyre(radius_mm=0.0)
    with pytest.raises(DicvdError, match="rolling_radius_mm"):
        render_contact_patch(cam, pose, ContactState(rolling_radius_mm=-3.0), tyre)
    with pytest.raises(DicvdError, match="exposure_s"):
        next(contact_patch_sequence(cam, pose, exposure_s=1.0, fps=100.0))


def test_default_textures_lazy_and_seeded(monkeypatch):
    from dicvd.sim import contact_patch as cp
    from dicvd.sim import textures

    tyre = Tyre(radius_mm=300.0, width_mm=150.0)
    cam, pose = default_contact_camera(tyre)
    im = Imaging(supersample=1, read_noise_dn=0.0, full_well_e=0.0)
    flat = textures.uniform(0.5)
    # every texture passed: no default is built
    built = []
    for name in ("_default_road", "_default_tread", "_default_sidewall"):
        real = getattr(cp, name)
        monkeypatch.setattr(cp, name, lambda *a, _n=name, _r=real: built.append(_n) or _r(*a))
    render_contact_patch(cam, pose, ContactState(), tyre, flat, flat, flat, imaging=im)
    assert built == []
    # only the tread defaulted: only the tread is built, and its seed changes the image
    a = render_contact_patch(cam, pose, ContactState(), tyre, flat, None, flat, imaging=im, texture_seed=1)
    assert built == ["_default_tread"]
    b = render_contact_patch(cam, pose, ContactState(), tyre, flat, None, flat, imaging=im, texture_seed=2)
    c = render_contact_patch(cam, pose, ContactState(), tyre, flat, None, flat, imaging=im, texture_seed=1)
    tread = a.label == TREAD
    assert np.array_equal(a.image, c.image)
    assert not np.array_equal(a.image[tread], b.image[tread])
    assert np.array_equal(a.image[a.label == ROAD], b.image[a.label == ROAD])
