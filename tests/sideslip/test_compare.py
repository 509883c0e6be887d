"""Comparison with the simulated Correvit and INS (dicvd.sim.sensors), table 5.1, lag, PSD, plots."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dicvd.errors import DicvdError
from dicvd.sideslip import plots
from dicvd.sideslip.compare import (CompareParams, compare, correvit_frame, estimate_lag, find_lag, ins_frame,
                                    segments_from_setpoints, slip_vz_psd, table_5_1)
from dicvd.sim import sensors
from dicvd.sim.motion import Constant, Sine, Sum, setpoints, straight_run

LEVELS = [0.0, 2.0, 5.0, 10.0]
HOLD, TRANS = 1.5, 0.3


@pytest.fixture(scope="module")
def run():
    # 12-22 km/h with a speed oscillation (something to correlate), slip set points as the gimbal test
    speed = Sum((Constant(17.0 / 3.6), Sine(5.0 / 3.6, 0.4)))
    motion = straight_run(speed, setpoints(LEVELS, HOLD, TRANS))
    t_end = len(LEVELS) * (HOLD + TRANS)
    rng = np.random.default_rng(5)

    def camera_method(rate_hz, slip_noise_deg, speed_noise):
        t = np.arange(0.0, t_end, 1.0 / rate_hz)
        tr = motion.sample(t)
        n = len(t)
        return pd.DataFrame({"t_s": t, "speed_m_s": tr.speed_m_s * (1 + speed_noise * rng.standard_normal(n)),
                             "slip_angle_deg": tr.slip_angle_deg + slip_noise_deg * rng.standard_normal(n),
                             "vz_m_s": tr.vz_m_s, "roll_rate_deg_s": tr.roll_rate_deg_s + 0.1 * rng.standard_normal(n),
                             "pitch_rate_deg_s": tr.pitch_rate_deg_s, "yaw_rate_deg_s": tr.yaw_rate_deg_s,
                             "quality_ok": True})

    methods = {"planar": camera_method(300.0, 0.05, 0.002), "stereo": camera_method(120.0, 0.03, 0.001)}
    lag = 0.020
    rec = sensors.correvit(motion, 0.0, t_end, sensors.CorrevitParams(lag_s=lag), seed=3)
    ins = sensors.ins(motion, 0.0, t_end, sensors.InsParams(n_random_jumps=0), seed=3)
    return motion, methods, correvit_frame(rec.data, rec.clock_offset_s), ins_frame(ins.data, ins.clock_offset_s), lag


def test_lag_found_within_one_sample(run):
    _, methods, cv, _, lag = run
    for df in methods.values():
        est = estimate_lag(df["t_s"], df["speed_m_s"], cv["t_s"], cv["speed_m_s"])
        assert abs(est - lag) <= 1.0 / 250.0, est


def test_table_5_1_structure(run):
    _, methods, cv, ins, lag = run
    segs = segments_from_setpoints(LEVELS, HOLD, TRANS, margin_s=0.05)
    res = compare(methods, cv, ins, segs)
    t = res.table
    assert set(t["source"]) == {"planar", "stereo", "correvit"}
    assert len(t) == len(LEVELS) * 3
    wide = table_5_1(t)
    assert list(wide.index) == LEVELS
    assert [c[0] for c in wide.columns[::3]] == ["correvit", "planar", "stereo"]
    assert [c[1] for c in wide.columns[:3]] == ["RMS", "Mean", "STD"]
    cam = t[t["source"] != "correvit"]
    assert (cam["slip_mean_error_deg"].abs() < 0.02).all()
    assert (cam["slip_std_deg"] < 0.1).all()
    assert (cam["speed_error_pct"].abs() < 0.3).all()
    corr = t[t["source"] == "correvit"]
    # the reference is noisier than the cameras (table 5.1)
    assert (corr["slip_std_deg"].to_numpy() > cam.groupby("setpoint_deg")["slip_std_deg"].max().to_numpy()).all()
    lags = res.lags[res.lags["reference"] == "correvit"]["lag_s"]
    assert np.all(np.abs(lags - lag) <= 1.0 / 250.0)
    assert {"ref_speed_m_s", "ref_slip_angle_deg", "ins_roll_rate_deg_s"} <= set(res.aligned["planar"].columns)
    rr = res.ins_errors[(res.ins_errors["source"] == "planar") & (res.ins_errors["quantity"] == "roll_rate_deg_s")]
    assert float(rr["rms_error"].iloc[0]) < 0.2  # 0.1 method noise + 0.05 INS noise + bias


def test_fixed_lag_and_errors(run):
    _, methods, cv, _, _ = run
    res = compare({"planar": methods["planar"]}, cv, params=CompareParams(estimate_lag=False, correvit_lag_s=0.02))
    assert res.lags["lag_s"].tolist() == [0.02]
    with pytest.raises(DicvdError, match="t_s"):
        compare({"x": pd.DataFrame({"t": [0.0, 1.0]})})
    with pytest.raises(DicvdError, match="constant"):
        t = np.arange(0, 2, 0.01)
        estimate_lag(t, np.ones_like(t), t, np.ones_like(t))


def test_psd_of_slip_and_vz():
    # slip oscillation driven by the vertical velocity (fig. 5.14): same spectrum, high coherence
    fs, f0 = 200.0, 1.5
    t = np.arange(0, 20, 1 / fs)
    rng = np.random.default_rng(0)
    vz = 0.02 * np.sin(2 * np.pi * f0 * t) + 0.002 * rng.standard_normal(len(t))
    slip = 5.0 + 10.0 * vz + 0.01 * rng.standard_normal(len(t))
    psd = slip_vz_psd(pd.DataFrame({"t_s": t, "slip_angle_deg": slip, "vz_m_s": vz, "quality_ok": True}))
    k_s = psd["f_hz"].iloc[int(np.argmax(psd["slip_psd_deg2_hz"]))]
    k_v = psd["f_hz"].iloc[int(np.argmax(psd["vz_psd_m2_s2_hz"]))]
    assert abs(k_s - f0) < 1.0 and k_s == k_v
    assert psd.loc[(psd["f_hz"] - f0).abs().idxmin(), "coherence"] > 0.9
    with pytest.raises(DicvdError, match="vz"):
        slip_vz_psd(pd.DataFrame({"t_s": t[:5], "slip_angle_deg": slip[:5], "vz_m_s": np.nan}))


def test_plots(run, tmp_path):
    _, methods, cv, ins, _ = run
    res = compare(methods, cv, ins, segments_from_setpoints(LEVELS, HOLD, TRANS, margin_s=0.05))
    t = np.arange(0, 10, 0.005)
    psd = slip_vz_psd(pd.DataFrame({"t_s": t, "slip_angle_deg": np.sin(3 * t), "vz_m_s": np.cos(3 * t)}))
    figs = {"slip_speed": plots.plot_slip_speed(methods, cv), "rates": plots.plot_rates(methods, ins),
            "comparison": plots.plot_comparison(res.table), "psd": plots.plot_psd(psd)}
    for name, fig in figs.items():
        p = tmp_path / f"{name}.png"
        fig.savefig(p, dpi=50)
        assert p.stat().st_size > 1000


def _ramp_run(seed: int, lag_s: float = 0.004, wiggle_km_h: float = 0.0):
    """The demo's flat run without images: 200 frames at 200 fps while the speed ramps linearly
    5 -> 30 km/h (``sideslip_flat``), a Correvit ``lag_s`` late, and a camera method sampling
    the true speed at the frame mid-points with 0.1 % noise."""
    from dicvd.sim.motion import speed_ramp
    ft = 0.1 + np.arange(200) / 200.0
    speed = speed_ramp(5.0, 30.0, ft[0], ft[-1])
    if wiggle_km_h:
        speed = Sum((speed, Sine(wiggle_km_h / 3.6, 4.0)))
    motion = straight_run(speed, 5.0)
    rec = sensors.correvit(motion, ft[0] - 0.02, ft[-1] + 0.02, sensors.CorrevitParams(lag_s=lag_s), seed=seed)
    t = 0.5 * (ft[1:] + ft[:-1])
    tr = motion.sample(t)
    rng = np.random.default_rng(seed)
    cam = pd.DataFrame({"t_s": t, "speed_m_s": tr.speed_m_s * (1 + 0.001 * rng.standard_normal(len(t))),
                        "slip_angle_deg": tr.slip_angle_deg, "quality_ok": True})
    return cam, correvit_frame(rec.data, rec.clock_offset_s)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lag_on_a_linear_ramp_falls_back_and_says_so(seed):
    # issue 11: a shifted straight line is a straight line, so the correlation was flat and its
    # peak came out at the search bound (0.1 s for the true 4 ms: seeds 0 and 1), putting the
    # camera speed 8-23 % off the Correvit in the table. Now: not found, configured lag (0)
    # used, the reason in the lags table and the table's method rows.
    cam, cv = _ramp_run(seed)
    r = find_lag(cam["t_s"], cam["speed_m_s"], cv["t_s"], cv["speed_m_s"])
    assert not r.ok and "flat correlation" in r.reason, r
    with pytest.raises(DicvdError, match="flat correlation"):
        estimate_lag(cam["t_s"], cam["speed_m_s"], cv["t_s"], cv["speed_m_s"])
    res = compare({"planar": cam}, cv)
    lag = res.lags.iloc[0]
    assert lag["lag_s"] == 0.0 and not lag["estimated"] and "compare.correvit_lag_s=0" in lag["reason"], lag
    row = res.table[res.table["source"] == "planar"].iloc[0]
    assert row["lag_note"] == lag["reason"] and row["lag_s"] == 0.0
    # 4 ms of unmodelled lag on 6.9 m/s^2 is ~0.6 % of the mean speed (was 8-23 % at the bound)
    assert abs(row["speed_error_pct"]) < 1.0, row
    cvrow = res.table[res.table["source"] == "correvit"].iloc[0]
    assert cvrow["lag_note"] == ""


def test_lag_on_a_ramp_with_real_variation_is_found():
    # the same ramp with a 4 Hz, 0.5 km/h speed oscillation: the lag is determined again
    cam, cv = _ramp_run(0, lag_s=0.012, wiggle_km_h=0.5)
    r = find_lag(cam["t_s"], cam["speed_m_s"], cv["t_s"], cv["speed_m_s"])
    assert r.ok and abs(r.lag_s - 0.012) <= 1.0 / 250.0, r
    res = compare({"planar": cam}, cv)
    assert bool(res.lags["estimated"].iloc[0]) and res.lags["reason"].iloc[0] == ""
    assert res.table["lag_note"].eq("").all()


def test_lag_beyond_the_search_bound_is_not_taken(run):
    # a true lag outside +-max_lag_s puts the peak on the bound: not found, with that reason
    _, methods, cv, _, lag = run
    df = methods["planar"]
    r = find_lag(df["t_s"], df["speed_m_s"], cv["t_s"], cv["speed_m_s"], max_lag_s=0.012)
    assert not r.ok and "search bound" in r.reason, r
    r = find_lag(df["t_s"], df["speed_m_s"], cv["t_s"], cv["speed_m_s"])
    assert r.ok and abs(r.lag_s - lag) <= 1.0 / 250.0 and r.peak_corr > 0.9, r


def test_a_method_with_one_sample_is_compared(run, tmp_path):
    # issue 17: a short run gave pose one sample and compare crashed ("'t_s' must hold >= 2
    # strictly increasing times"); now it is compared, its lag falls back with the reason
    _, methods, cv, ins, lag = run
    one = methods["stereo"].iloc[[100]].reset_index(drop=True)
    res = compare({"planar": methods["planar"], "pose": one}, cv, ins)
    t = res.table
    row = t[t["source"] == "pose"].iloc[0]
    assert row["n"] == 1 and np.isfinite(row["slip_mean_deg"]) and np.isfinite(row["speed_error_pct"]), row
    lags = res.lags.set_index(["source", "reference"])
    assert not lags.loc[("pose", "correvit"), "estimated"] and "4 finite samples" in lags.loc[("pose", "correvit"), "reason"]
    assert abs(lags.loc[("planar", "correvit"), "lag_s"] - lag) <= 1.0 / 250.0
    fig = plots.plot_slip_speed({"pose": one}, cv)
    fig.savefig(tmp_path / "one.png", dpi=40)
    with pytest.raises(DicvdError, match="no good sample"):
        compare({"pose": one.assign(quality_ok=False)}, cv)


@pytest.mark.parametrize("offset_s", [3e-5, -3e-5, 0.0])
def test_truth_errors_read_the_truth_on_time(offset_s):
    # issue 17: the truth comparison matched sample intervals to truth rows with a 1 ns tolerance;
    # frame times from DAQ trigger edges sit a fraction of a DAQ sample (0.1 ms at 10 kHz) off the
    # truth's, which moved the window by a frame and read the truth half a frame late (-1.28 %
    # speed error for an unbiased method on the demo's 25 km/h/s ramp). Exact samples now score 0.
    from dicvd.sideslip.compare import truth_errors
    from dicvd.sim.motion import speed_ramp
    ft = 0.1 + np.arange(200) / 200.0
    motion = straight_run(speed_ramp(5.0, 30.0, ft[0], ft[-1]), setpoints([0.0, 5.0], 0.45, 0.095, t0_s=ft[0]))
    tr = motion.sample(ft)
    truth = pd.DataFrame({"t_s": ft, "vx_m_s": tr.vx_m_s, "vy_m_s": tr.vy_m_s, "speed_m_s": tr.speed_m_s,
                          "setpoint_deg": np.where(np.abs(tr.slip_angle_deg - np.round(tr.slip_angle_deg)) < 1e-9,
                                                   tr.slip_angle_deg, np.nan)})
    k = np.arange(0, 198, 2)
    t0, t1 = ft[k] + offset_s, ft[k + 2] + offset_s
    # exact interval-mean motion of each sample (fine quadrature of the true motion)
    x, w = np.polynomial.legendre.leggauss(12)
    tt = 0.5 * (t0 + t1)[:, None] + 0.5 * (t1 - t0)[:, None] * x
    m = motion.sample(tt.ravel())
    vx = (m.vx_m_s.reshape(tt.shape) * w).sum(1) / 2
    vy = (m.vy_m_s.reshape(tt.shape) * w).sum(1) / 2
    samples = pd.DataFrame({"t0_s": t0, "t1_s": t1, "t_s": 0.5 * (t0 + t1), "speed_m_s": np.hypot(vx, vy),
                            "slip_angle_deg": np.degrees(np.arctan2(vy, vx)), "quality_ok": True})
    rows = {r["part"]: r for r in truth_errors("exact", samples, truth)}
    assert abs(rows["whole run"]["speed_error_pct"]) < 0.01, rows
    assert rows["held set points"]["slip_rms_error_deg"] < 0.01 and rows["held set points"]["n"] < len(samples), rows
