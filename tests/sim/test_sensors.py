"""Reference-sensor models and the DAQ log."""

import numpy as np
import pandas as pd
import pytest

from dicvd.errors import DicvdError
from dicvd.sim import daqlog
from dicvd.sim import motion as mo
from dicvd.sim import sensors as se


def _steady(speed_km_h, slip_deg=5.0):
    return mo.straight_run(mo.constant_speed(speed_km_h), slip_deg)


# ---------------------------------------------------------------- Correvit
def test_correvit_noise_grows_at_low_speed():
    stds = {}
    for v in (5.0, 10.0, 40.0):
        rec = se.correvit(_steady(v), 0.0, 20.0, seed=3)
        a = rec.data["angle"].to_numpy()
        stds[v] = float(np.nanstd(a))
        assert abs(float(np.nanmean(a)) - 5.0) < 0.5
    assert stds[5.0] > 4 * stds[40.0]
    assert stds[10.0] > 2 * stds[40.0]
    assert 0.25 < stds[40.0] < 0.5          # comparable to the cameras at speed (table 5.1)
    # speed noise grows too
    lo = se.correvit(_steady(5.0), 0.0, 10.0, seed=1).data["v"].std()
    hi = se.correvit(_steady(40.0), 0.0, 10.0, seed=1).data["v"].std()
    assert lo > hi


def test_correvit_rate_and_blanking_below_min_speed():
    m = mo.straight_run(mo.speed_ramp(0.0, 20.0, 0.0, 2.0), 3.0)
    rec = se.correvit(m, 0.0, 2.0, se.CorrevitParams(min_speed_km_h=2.0), seed=0)
    assert rec.rate_hz == 250.0
    assert np.allclose(np.diff(rec.data["t"]), 1 / 250.0)
    v_true = m.sample(rec.daq_time_s - 0.004).speed_m_s * 3.6
    blank = rec.data["angle"].isna().to_numpy()
    assert np.array_equal(blank, v_true < 2.0)
    assert blank.sum() > 10 and (~blank).sum() > 100


def test_correvit_angle_range_blanked():
    rec = se.correvit(_steady(30.0, 25.0), 0.0, 1.0, seed=0)
    assert rec.data["angle"].isna().all()


def test_correvit_lag_and_clock_offset():
    m = mo.straight_run(mo.speed_ramp(10.0, 60.0, 0.0, 2.0), mo.Sine(4.0, 2.0, offset=5.0))
    p = se.CorrevitParams(clock_offset_s=-2.5, lag_s=0.01)
    rec = se.correvit(m, 0.0, 2.0, p, noise=False)
    ts = rec.data["t"].to_numpy()
    assert ts[0] == pytest.approx(2.5)                     # sensor clock = DAQ time - offset
    truth = m.sample(ts + p.clock_offset_s - p.lag_s)      # state at DAQ time minus the lag
    assert np.abs(rec.data["angle"] - truth.slip_angle_deg).max() < 1e-9
    assert np.abs(rec.data["v"] - truth.speed_m_s * 3.6).max() < 1e-9
    # ... and it really is lagged: without the lag the angle differs
    unlagged = m.sample(ts + p.clock_offset_s)
    assert np.abs(rec.data["angle"] - unlagged.slip_angle_deg).max() > 0.1


def test_correvit_sees_vertical_motion():
    road = lambda x, y: 10.0 * np.sin(2 * np.pi * x / 1500.0)  # noqa: E731
    m = mo.body_response(_steady(15.0, 0.0), road, 4.2)
    rough = se.correvit(m, 0.0, 4.0, noise=False, height_fn=road)
    flat = se.correvit(_steady(15.0, 0.0), 0.0, 4.0, noise=False)
    assert np.abs(flat.data["angle"]).max() < 1e-9
    assert np.nanstd(rough.data["angle"]) > 0.05        # spurious angle from heave
    assert np.std(rough.data["v"]) > 10 * np.std(flat.data["v"]) + 1e-3  # speed scales with the height


# ---------------------------------------------------------------- INS / GPS / wheel / WFT
def test_ins_rates_attitude_and_gps_jumps():
    m = mo.steady_circle(mo.constant_speed(30.0), 40.0, 2.0)
    rec = se.ins(m, 0.0, 5.0, se.InsParams(clock_offset_s=-100.0, jump_times_s=(2.0,), n_random_jumps=0,
                                           drift_mm_per_sqrt_s=0.0, position_noise_mm=0.0), seed=2)
    d = rec.data
    assert rec.rate_hz == 100.0 and len(d) == 501
    truth = m.sample(rec.daq_time_s)
    assert abs(float(np.mean(d["yaw_rate"] - truth.yaw_rate_deg_s)) - 0.02) < 0.02
    err = np.hypot(d["x"] * 1000 - truth.x_mm, d["y"] * 1000 - truth.y_mm)
    t = rec.daq_time_s
    assert err[t < 1.99].max() < 1e-6
    assert err[(t >= 2.0) & (t < 2.05)].min() > 300.0    # the jump
    assert err[t > 4.9].max() < 0.1 * 400.0              # and its recovery
    # drift is a random walk
    rec2 = se.ins(m, 0.0, 5.0, se.InsParams(n_random_jumps=0, position_noise_mm=0.0), seed=2)
    e2 = np.hypot(rec2.data["x"] * 1000 - truth.x_mm, rec2.data["y"] * 1000 - truth.y_mm)
    assert e2.iloc[-1] > 1.0


def test_gps_dropout_and_latency():
    m = mo.straight_run(mo.speed_ramp(10.0, 30.0, 0.0, 3.0), 0.0)
    p = se.GpsParams(latency_s=0.1, dropout_start_s=1.0, dropout_s=0.5)
    rec = se.gps_speed(m, 0.0, 3.0, p, noise=False)
    t = rec.daq_time_s
    truth = m.sample(t - 0.1).speed_m_s * 3.6
    inside = (t >= 1.0) & (t <= 1.5)
    assert np.abs(rec.data["speed"][~inside] - truth[~inside]).max() < 1e-9
    assert (rec.data["speed"][inside] < truth[inside] - 1e-9).sum() >= inside.sum() - 2
    assert (rec.data["n_sats"][inside] == p.n_sats - 1).all()
    gap = se.gps_speed(m, 0.0, 3.0, se.GpsParams(dropout_start_s=1.0, dropout_s=0.5, dropout_kind="gap"))
    assert gap.data["speed"].isna().sum() == inside.sum()


def test_wheel_speed_rim_artefacts():
    wm = mo.braked_wheel(mo.constant_speed(20.0), slip_max=-0.1, t_start_s=0.5, t_ramp_s=1.0)
    clean = se.wheel_speed(wm, 0.0, 3.0, se.WheelSpeedParams(once_per_rev_deg=0.0, arm_vibration_deg=0.0,
                                                             counts_per_rev=10**7), noise=False)
    st = wm.states(clean.daq_time_s)
    assert np.abs(clean.data["omega"][1:-1] - st.omega_rad_s[1:-1]).max() < 0.01
    # once per revolution: the speed error oscillates at the wheel rotation frequency
    rev = se.wheel_speed(wm, 0.0, 3.0, se.WheelSpeedParams(arm_vibration_deg=0.0, counts_per_rev=10**7,
                                                           once_per_rev_deg=0.5), noise=False)
    e = (rev.data["omega"] - st.omega_rad_s).to_numpy()[1:-1][:400]   # before braking: constant omega
    f = np.fft.rfftfreq(e.size, 1e-3)[np.argmax(np.abs(np.fft.rfft(e)))]
    assert abs(f - st.omega_rad_s[0] / (2 * np.pi)) < 2.5
    # quantisation: the angle moves in encoder counts
    q = se.wheel_speed(wm, 0.0, 1.0, se.WheelSpeedParams(counts_per_rev=256), noise=False)
    steps = np.diff(q.data["counts"])
    assert q.data["counts"].dtype.kind == "i" and set(np.unique(steps)) <= {0, 1, 2, 3, 4, 5}
    # arm vibration appears with the brake level
    arm = se.wheel_speed(wm, 0.0, 3.0, se.WheelSpeedParams(once_per_rev_deg=0.0, counts_per_rev=10**7,
                                                           arm_vibration_deg=0.3), noise=False)
    err = np.abs(arm.data["omega"] - st.omega_rad_s).to_numpy()
    t = arm.daq_time_s
    assert err[(t > 2.0) & (t < 2.9)].max() > 0.1 > err[(t > 0.05) & (t < 0.45)].max()


def test_wft_magic_formula():
    mf = se.MagicFormula()
    s = np.linspace(-0.5, 0.5, 1001)
    fx = se.magic_formula_fx(s, 4000.0, mf)
    assert np.all(np.sign(fx[s != 0]) == np.sign(s[s != 0]))
    assert abs(np.abs(fx).max() - mf.D * 4000.0) < 1.0      # D is the peak friction coefficient
    wm = mo.braked_wheel(mo.constant_speed(20.0), slip_max=-0.08, t_start_s=0.2, t_ramp_s=0.5)
    rec = se.wft(wm, 0.0, 2.0, se.WftParams(fz_bounce_n=0.0), seed=1, noise=False)
    late = rec.daq_time_s > 1.5
    assert np.allclose(rec.data["fx"][late], se.magic_formula_fx(-0.08, 4000.0), rtol=1e-3)


def test_sensors_seeded():
    m = _steady(20.0)
    a = se.correvit(m, 0.0, 1.0, seed=5).data
    b = se.correvit(m, 0.0, 1.0, seed=5).data
    c = se.correvit(m, 0.0, 1.0, seed=6).data
    pd.testing.assert_frame_equal(a, b)
    assert not a.equals(c)


@pytest.mark.parametrize("make, word", [
    (lambda: se.CorrevitParams(rate_hz=0.0), "rate_hz"),
    (lambda: se.CorrevitParams(lag_s=-1.0), "lag_s"),
    (lambda: se.InsParams(rate_hz=-100.0), "rate_hz"),
    (lambda: se.GpsParams(dropout_kind="x"), "dropout_kind"),
    (lambda: se.WheelSpeedParams(counts_per_rev=0), "counts_per_rev"),
    (lambda: se.WftParams(fz_n=-1.0), "fz_n"),
])
def test_bad_sensor_parameters(make, word):
    with pytest.raises(DicvdError, match=word):
        make()


# ---------------------------------------------------------------- DAQ
def test_daq_trigger_edges_at_frame_times(tmp_path):
    ft = daqlog.frame_times_s(50, 200.0, 10000.0, t0_s=0.02)
    log = daqlog.make_daq_log(ft, 10000.0, 200.0, duty=0.1, noise_v=0.01, seed=1)
    v = log.channels["trigger_V"]
    assert set(np.round(v[np.abs(v - 5.0) < 0.2])) == {5.0} and np.abs(v).min() < 0.1
    assert np.array_equal(daqlog.rising_edges_s(log.time_s, v), ft)
    # duty 10 %: 5 of the 50 samples per frame are high
    hi = v > 2.5
    assert hi.sum() == 50 * 5


def test_daq_missing_and_extra_pulses():
    ft = daqlog.frame_times_s(20, 100.0, 5000.0, t0_s=0.02)
    extra = [ft[5] + 0.004, ft[12] + 0.006]
    log = daqlog.make_daq_log(ft, 5000.0, 100.0, missing_pulses=[3, 17], extra_pulses_s=extra)
    edges = daqlog.rising_edges_s(log.time_s, log.channels["trigger_V"])
    want = np.sort(np.concatenate([np.delete(ft, [3, 17]), np.round(np.array(extra) * 5000.0) / 5000.0]))
    assert np.allclose(edges, want, atol=1e-12)
    assert log.missing_pulses == (3, 17)
    with pytest.raises(DicvdError, match="overlaps"):
        daqlog.make_daq_log(ft, 5000.0, 100.0, extra_pulses_s=[ft[2]])
    with pytest.raises(DicvdError, match="missing_pulses"):
        daqlog.make_daq_log(ft, 5000.0, 100.0, missing_pulses=[20])


def test_daq_csv_mf4_tdms_identical(tmp_path):
    from asammdf import MDF

    ft = daqlog.frame_times_s(40, 200.0, 10000.0, t0_s=0.02)
    rng = np.random.default_rng(0)
    log = daqlog.make_daq_log(ft, 10000.0, 200.0, noise_v=0.01, analog={
        "wheel_rpm": (lambda t: 300.0 + 5 * np.sin(40 * t) + rng.standard_normal(t.size), "rpm"),
        "fx": (lambda t: -3000.0 * t, "N")})
    daqlog.write_daq_csv(log, tmp_path / "daq.csv")
    daqlog.write_daq_mf4(log, tmp_path / "daq.mf4")
    daqlog.write_daq_tdms(log, tmp_path / "daq.tdms")
    csv = pd.read_csv(tmp_path / "daq.csv")
    assert list(csv.columns) == ["time_s", "trigger_V", "wheel_rpm", "fx"]
    with MDF(tmp_path / "daq.mf4") as mdf:
        for ch in ("trigger_V", "wheel_rpm", "fx"):
            sig = mdf.get(ch)
            assert np.array_equal(sig.timestamps, csv["time_s"].to_numpy())
            assert np.array_equal(sig.samples, csv[ch].to_numpy())
        assert mdf.get("wheel_rpm").unit == "rpm"
    tdms = daqlog.read_daq_log(tmp_path / "daq.tdms")
    assert np.array_equal(tdms.to_numpy(), csv.to_numpy())
    assert np.array_equal(csv.to_numpy(), log.to_frame().to_numpy())


@pytest.mark.parametrize("kw, word", [
    (dict(n_frames=1, fps=100.0, rate_hz=1000.0), "n_frames"),
    (dict(n_frames=5, fps=0.0, rate_hz=1000.0), "fps"),
    (dict(n_frames=5, fps=100.0, rate_hz=500.0), "rate_hz"),
])
def test_daq_impossible(kw, word):
    with pytest.raises(DicvdError, match=word):
        daqlog.frame_times_s(**kw)
