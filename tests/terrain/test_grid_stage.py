"""The subsample and detrend stages on stereo-stage outputs laid out as the stereo contract says
(clouds.zarr, samples.parquet, rectification.json), made from the simulator's exact geometry and
placed by the true poses (``poses: truth``), and against truth: the acceptance figures of
issue 15 for the grid and the detrend (smooth surfaces <= 1 mm RMS after detrending, a 120 mm
peak-to-peak sinusoid within 5 % of its amplitude), and the chunked store."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import zarr

from dicvd.errors import DicvdError
from dicvd.sim import heightfield as hf
from storage.grid_store import GridReader
from storage.store import Store
from tasks.stage import StageContext
from tests.terrain.grid_scenes import truth_scene

MOUNT = {"height_mm": 600.0, "rpy_deg": [180.0, 0.0, -90.0]}


def _write_stereo(d, scene, R1=None, t0_s=0.02, dt_s=0.1):
    """clouds.zarr / samples.parquet / rectification.json of the stereo contract (rectified left
    camera frame; R1 identity: the simulated rig is canonical)."""
    d.mkdir(parents=True)
    n = len(scene.clouds_cam)
    H, W, _ = scene.clouds_cam[0].shape
    g = zarr.open_group(str(d / "clouds.zarr"), mode="w")
    a = g.create_array("xyz_mm", shape=(n, H, W, 3), chunks=(1, H, W, 3), dtype=np.float32, fill_value=np.nan)
    R1 = np.eye(3) if R1 is None else R1
    for k, c in enumerate(scene.clouds_cam):
        a[k] = c @ R1.T            # X_rect = R1 X_cam
    valid = np.stack([np.isfinite(c[..., 0]) for c in scene.clouds_cam])
    g.create_array("valid", data=valid, chunks=(1, H, W))
    pd.DataFrame({"sample": np.arange(n), "frame": 2 * np.arange(n), "t_s": t0_s + dt_s * np.arange(n),
                  "valid_share": valid.mean(axis=(1, 2))}).to_parquet(d / "samples.parquet")
    (d / "rectification.json").write_text(json.dumps({"R1": R1.tolist(), "size": [W, H]}))


def _write_truth(path, scene, roll, pitch, yaw, dt_s=0.1):
    n = len(scene.clouds_cam)
    frames = 2 * np.arange(n)
    pd.DataFrame({"frame": frames, "t_s": 0.02 + dt_s * np.arange(n), "x_mm": scene.x_vehicle_mm,
                  "y_mm": np.zeros(n), "z_mm": scene.z_vehicle_mm, "roll_deg": roll, "pitch_deg": pitch,
                  "yaw_deg": yaw}).to_parquet(path)


def _ctx(tmp, stage_name, params, inputs, spec):
    from tasks import terrain_grid as tgr
    store = Store(tmp)
    out = tmp / "out" / stage_name
    out.mkdir(parents=True)
    cls = {"subsample": tgr.SubsampleStageParams, "detrend": tgr.DetrendStageParams}[stage_name]
    refs = {k: {"path": str(v.relative_to(tmp)), "run": "run01", "fingerprint": k} for k, v in inputs.items()}
    return StageContext(store, "c", "run01", stage_name, cls(**params), out, refs, spec)


def _run(tmp, scene, attitude, sub_params=None, det_params=None, truth=True):
    from tasks import terrain_grid as tgr
    _write_stereo(tmp / "stereo", scene)
    (tmp / "calibrate").mkdir()
    (tmp / "calibrate" / "rig.json").write_text(json.dumps({"mount": MOUNT}))
    spec = {"name": "run01"}
    if truth:
        _write_truth(tmp / "truth.parquet", scene, *attitude)
        spec["truth"] = str(tmp / "truth.parquet")
    ctx = _ctx(tmp, "subsample", {"poses": "truth", "chunk_mm": 500.0, **(sub_params or {})},
               {"stereo": tmp / "stereo", "calibrate": tmp / "calibrate"}, spec)
    s_sum = tgr.subsample(ctx)
    ctx2 = _ctx(tmp, "detrend", det_params or {}, {"subsample": ctx.out}, spec)
    d_sum = tgr.detrend(ctx2)
    return ctx.out, ctx2.out, s_sum, d_sum


def _truth_on(reader, surface):
    gx, gy = np.meshgrid(reader.x_mm(), reader.y_mm(), indexing="ij")
    return np.asarray(surface.height_mm(gx, gy), float)


def _poly2_residual(x_mm, e):
    """RMS of e (nodes, any) after removing a 2nd-degree polynomial of x: the error 'after detrending'."""
    ok = np.isfinite(e)
    xx = np.broadcast_to(x_mm[:, None], e.shape)[ok] / 1000.0
    c = np.polyfit(xx, e[ok], 2)
    return float(np.sqrt(np.mean((e[ok] - np.polyval(c, xx)) ** 2)))


@pytest.fixture(scope="module")
def sinusoid_run(tmp_path_factory):
    """The thesis' sinusoid (60 mm amplitude: 120 mm peak to peak, 1800 mm wavelength) over 5.6 m,
    driven with heave, pitch and roll (rig motion), clouds with 10 % holes."""
    tmp = tmp_path_factory.mktemp("sinus")
    n = 40
    rng = np.random.default_rng(3)
    att = (rng.normal(0, 1.0, n), rng.normal(0, 1.0, n), np.zeros(n))
    scene = truth_scene(hf.sinusoid(60.0, 1800.0), n_samples=n, spacing_mm=140.0, roll_deg=att[0],
                        pitch_deg=att[1], heave_mm=rng.normal(0, 5, n), hole_share=0.1, seed=3)
    return (*_run(tmp, scene, att, sub_params={"radius_mm": 5.0}), scene)


def test_subsample_matches_truth_and_writes_the_chunked_grid(sinusoid_run):
    sub, det, s_sum, d_sum, scene = sinusoid_run
    r = GridReader(sub / "grid.zarr")
    assert r["height_mm"].chunks == (500, r.ny) and r["height_mm"].dtype == np.float32
    assert r.nx == s_sum["nx"] and s_sum["poses"] == "truth" and s_sum["clouds"] == 40
    h = r["height_mm"][:]
    meas = np.isfinite(h) & ~r["extrapolated"][:]
    assert meas.mean() > 0.9
    err = h - _truth_on(r, scene.surface)
    # exact geometry and poses: what is left is the IDW's averaging over R = 5 mm (one-sided at cloud
    # edges: up to the slope 0.21 x R there)
    assert float(np.sqrt(np.mean(err[meas] ** 2))) < 0.1
    assert float(np.max(np.abs(err[meas]))) < 0.21 * 5.0 + 0.1
    # extrapolated nodes (edges where roll/pitch moved the footprint) stay near the surface
    ext = r["extrapolated"][:]
    assert ext.any() and float(np.nanmax(np.abs(err[ext]))) < 0.5 * 60.0 * 2 * np.pi / 1800 * 50 + 1
    assert np.all(r["count"][:][meas] > 0) and np.all(r["count"][:][ext] == 0)
    track = pd.read_parquet(sub / "track.parquet")
    # the vehicle origin back from the camera poses and the mount: the true trajectory
    np.testing.assert_allclose(track["x_mm"], scene.x_vehicle_mm, atol=1e-6)
    np.testing.assert_allclose(track["z_mm"], scene.z_vehicle_mm, atol=1e-6)


def test_detrend_poly2_keeps_the_sinusoid_amplitude_and_smooth_error(sinusoid_run):
    sub, det, s_sum, d_sum, scene = sinusoid_run
    r = GridReader(det / "grid.zarr")
    assert json.loads((det / "detrend.json").read_text())["method"] == "poly2"
    h, trend = r["height_mm"][:], r["trend_mm"][:]
    raw = GridReader(sub / "grid.zarr")["height_mm"][:]
    np.testing.assert_allclose(h + trend, raw, atol=1e-4)         # the removed trend is kept
    meas = np.isfinite(h) & ~r["extrapolated"][:]
    x = r.x_mm()
    err = np.where(meas, h - _truth_on(r, scene.surface), np.nan)
    assert _poly2_residual(x, err) <= 1.0                         # acceptance: <= 1 mm after detrending
    # acceptance: the 120 mm peak-to-peak sinusoid within 5 % of its amplitude, on the centre line
    j = int(np.argmin(np.abs(r.y_mm())))
    ok = meas[:, j]
    xs = x[ok]
    A = np.column_stack([np.sin(2 * np.pi * xs / 1800), np.cos(2 * np.pi * xs / 1800), np.ones(xs.size)])
    c, *_ = np.linalg.lstsq(A, h[ok, j], rcond=None)
    amp = float(np.hypot(c[0], c[1]))
    assert abs(amp - 60.0) <= 0.05 * 60.0, amp


def test_register_poses_with_drift_and_the_ins_constraint(sinusoid_run, tmp_path):
    """Poses from a register stage whose heights drift 80 mm (quadratic) over the run; the INS
    heights (10 mm noise at 100 Hz) give the long wavelengths back: the sinusoid and its level
    within 3 mm RMS of the truth (but for a constant), where poly2 would have removed them."""
    from tasks import terrain_grid as tgr
    *_, scene = sinusoid_run
    n = len(scene.clouds_cam)
    _write_stereo(tmp_path / "stereo", scene)
    (tmp_path / "calibrate").mkdir()
    (tmp_path / "calibrate" / "rig.json").write_text(json.dumps({"mount": MOUNT}))
    reg = tmp_path / "register"
    reg.mkdir()
    T = scene.T_world_cam.copy()
    drift = 80.0 * (scene.x_vehicle_mm / scene.x_vehicle_mm[-1]) ** 2
    T[:, 2, 3] += drift
    np.save(reg / "transforms.npy", T)
    pd.DataFrame({"sample": np.arange(n), "frame": 2 * np.arange(n), "t_s": 0.02 + 0.1 * np.arange(n)}
                 ).to_parquet(reg / "poses.parquet")
    ref = tmp_path / "ingest" / "reference"
    ref.mkdir(parents=True)
    t_ins = np.arange(-0.5, 4.5, 0.01)
    # the vehicle rides over the surface (truth_scene: z = surface under the origin + heave)
    z_ins = np.interp(t_ins, 0.02 + 0.1 * np.arange(n), scene.z_vehicle_mm) / 1000.0 + 123.0
    z_ins += np.random.default_rng(5).normal(0, 0.010, t_ins.size)
    pd.DataFrame({"t_s": t_ins, "z_m": z_ins}).to_parquet(ref / "ins.parquet")
    spec = {"name": "run01"}
    ctx = _ctx(tmp_path, "subsample", {"poses": "register", "radius_mm": 5.0, "step_mm": 2.0},
               {"stereo": tmp_path / "stereo", "register": reg, "calibrate": tmp_path / "calibrate"}, spec)
    assert tgr.subsample(ctx)["poses"] == "register"
    ctx2 = _ctx(tmp_path, "detrend", {"method": "ins", "cutoff_wavelength_mm": 2000.0},
                {"subsample": ctx.out, "ingest": tmp_path / "ingest"}, spec)
    doc = tgr.detrend(ctx2)
    assert doc["method"] == "ins" and 60.0 < doc["drift_max_mm"] < 100.0
    r = GridReader(ctx2.out / "grid.zarr")
    h = r["height_mm"][:]
    meas = np.isfinite(h) & ~r["extrapolated"][:]
    e = (h - _truth_on(r, scene.surface))[meas]
    raw = (GridReader(ctx.out / "grid.zarr")["height_mm"][:] - _truth_on(r, scene.surface))[meas]
    assert float(np.std(raw)) > 15.0                     # the drift, before
    assert float(np.std(e)) < 3.0                        # after: INS noise low-passed at 2 m, and the IDW


def test_poses_truth_refused_without_truth(tmp_path):
    scene = truth_scene(n_samples=2)
    with pytest.raises(DicvdError, match="poses=truth needs the run's truth file"):
        _run(tmp_path, scene, (np.zeros(2),) * 3, truth=False)


def test_grid_stages_registered_with_their_parameters():
    from tasks import register_all
    from tasks.stage import REGISTRY, parse_params
    register_all()
    assert REGISTRY["subsample"].upstream == ("stereo",) and "register" in REGISTRY["subsample"].optional
    assert REGISTRY["detrend"].upstream == ("subsample",)
    with pytest.raises(DicvdError, match="subsample.poses"):
        parse_params(REGISTRY["subsample"], {"poses": "gps"})
    with pytest.raises(DicvdError, match="detrend.method"):
        parse_params(REGISTRY["detrend"], {"method": "poly3"})


def test_terrain_measurement_keys_are_refused(tmp_path):
    """measurements.terrain has no keys: a typo there is refused naming it, not ignored."""
    from dicvd.spec import validate_spec
    for d in ("l", "r"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "000000.png").write_bytes(b"")
    spec = {"campaign": "c", "rig": {"stereo_baseline_mm": 120.0},
            "runs": [{"name": "run01", "frames": {"left": {"images": "l"}, "right": {"images": "r"}},
                      "measurements": {"terrain": {}}}]}
    validate_spec(spec, tmp_path)
    spec["runs"][0]["measurements"]["terrain"] = {"step_mm": 2}
    with pytest.raises(DicvdError, match=r"runs\[0\]\.measurements\.terrain\.step_mm: unknown key.*--set subsample"):
        validate_spec(spec, tmp_path)


def test_a_sample_without_points_is_left_out_and_said(tmp_path):
    from tasks import terrain_grid as tgr
    scene = truth_scene(n_samples=3, spacing_mm=100.0)
    scene.clouds_cam[1][:] = np.nan                       # stereo found nothing in this sample
    _write_stereo(tmp_path / "stereo", scene)
    (tmp_path / "calibrate").mkdir()
    (tmp_path / "calibrate" / "rig.json").write_text(json.dumps({"mount": MOUNT}))
    _write_truth(tmp_path / "truth.parquet", scene, *(np.zeros(3),) * 3)
    ctx = _ctx(tmp_path, "subsample", {"poses": "truth", "step_mm": 2.0, "radius_mm": 5.0},
               {"stereo": tmp_path / "stereo", "calibrate": tmp_path / "calibrate"},
               {"name": "run01", "truth": str(tmp_path / "truth.parquet")})
    s = tgr.subsample(ctx)
    assert s["clouds"] == 2 and s["clouds_left_out"] == 1
    assert s["console_warnings"] == ["left out sample 1: no valid point"]
    track = pd.read_parquet(ctx.out / "track.parquet")
    assert track["used"].tolist() == [True, False, True]
