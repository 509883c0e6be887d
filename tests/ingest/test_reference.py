"""Reference sensors on the DAQ clock: stated offset, sync pulses (with drift), cross-correlation."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dicvd.errors import DicvdError
from dicvd.ingest.daq import read_daq
from dicvd.ingest.reference import read_reference, read_references
from tests.ingest import synth

DAQ_HZ = 2000.0
T = 12.0


@pytest.fixture
def daq(tmp_path):
    """A 12 s DAQ log at 2 kHz: vehicle speed (km/h), a 1 Hz sync pulse train, a camera trigger."""
    t = np.arange(int(T * DAQ_HZ)) / DAQ_HZ
    speed = _speed_kmh(t)
    sync_edges = np.array([1.0, 2.5, 3.2, 5.0, 6.1, 8.0, 9.7, 11.0])  # irregular: unambiguous
    df = pd.DataFrame({"time_s": t, "speed_kmh": speed,
                       "sync_V": synth.ttl(t, sync_edges, high_s=0.05, rise_s=2 / DAQ_HZ),
                       "trigger_V": synth.ttl(t, np.arange(0.01, T - 0.01, 0.01), high_s=2e-3,
                                              rise_s=2 / DAQ_HZ)})
    path = synth.write_csv(df, tmp_path / "daq.csv")
    log = read_daq({"file": str(path), "time": {"channel": "time_s", "unit": "s"},
                    "trigger": {"channel": "trigger_V", "threshold": 2.5, "hysteresis": 0.5},
                    "channels": {"speed": {"channel": "speed_kmh", "unit": "km/h"}}})
    return tmp_path, log, sync_edges


def _speed_kmh(t_daq):
    return 40 + 8 * np.sin(0.9 * t_daq) + 3 * np.sin(2.7 * t_daq + 1) + 1.5 * np.sin(7.1 * t_daq)


def test_stated_offset(daq):
    tmp, log, _ = daq
    ts = np.arange(0, 10, 0.004)  # 250 Hz Correvit clock, 3.25 s behind the DAQ
    pd.DataFrame({"t": ts, "v": _speed_kmh(ts + 3.25), "angle": np.zeros_like(ts)}).to_csv(
        tmp / "correvit.csv", index=False)
    ref = read_reference("correvit", {"file": "correvit.csv", "time": {"channel": "t", "unit": "s"},
                                      "clock_offset_s": 3.25,
                                      "channels": {"speed": {"channel": "v", "unit": "km/h"},
                                                   "slip_angle": {"channel": "angle", "unit": "deg"}}},
                         daq=log, base_dir=tmp)
    assert list(ref.table.columns) == ["t_s", "t_sensor_s", "speed_m_s", "slip_angle_deg"]
    assert ref.sync.method == "offset" and ref.sync.offset_s == 3.25
    assert np.allclose(ref.table.t_s, ts + 3.25)
    assert np.allclose(ref.table.speed_m_s, _speed_kmh(ref.table.t_s) / 3.6)
    ref.table.to_parquet(tmp / "correvit.parquet")


def test_cross_correlation_finds_the_offset(daq):
    tmp, log, _ = daq
    offset = -2.3456  # the GPS clock is ahead
    ts = np.arange(2.4, 14.0, 0.01)  # 100 Hz, own clock
    rng = np.random.default_rng(3)
    df = pd.DataFrame({"gps_t": ts, "gps_speed": _speed_kmh(ts + offset) / 3.6 + rng.normal(0, 0.02, len(ts))})
    df.to_parquet(tmp / "gps.parquet")
    ref = read_reference("gps", {"file": str(tmp / "gps.parquet"),
                                 "time": {"channel": "gps_t", "unit": "s"},
                                 "channels": {"speed": {"channel": "gps_speed", "unit": "m/s"}},
                                 "sync": {"channel": "gps_speed", "daq_channel": "speed"}}, daq=log)
    assert ref.sync.method == "xcorr"
    assert abs(ref.sync.offset_s - offset) < 1e-3, ref.sync
    assert ref.sync.quality > 0.95


def test_sync_pulses_with_drift_from_mdf(daq):
    tmp, log, sync_edges = daq
    from asammdf import MDF, Signal
    rate, offset = 1 + 150e-6, 0.7312  # t_daq = offset + rate * t_sensor
    ts = np.arange(0, 12, 1e-3)
    sensor_edges = (sync_edges - offset) / rate
    sensor_edges = sensor_edges[sensor_edges > 0]
    mdf = MDF(version="4.10")
    mdf.append([Signal(synth.ttl(ts, sensor_edges, high_s=0.05, rise_s=2e-3, v=1.0), ts, name="sync_in"),
                Signal(np.full_like(ts, 1200.0), ts, name="wheel", unit="rpm")])
    mdf.save(tmp / "wheel.mf4", overwrite=True)
    refs = read_references({"wheel": {"file": str(tmp / "wheel.mf4"), "time": {"channel": "time", "unit": "s"},
                                      "channels": {"wheel_speed": {"channel": "wheel"}},
                                      "sync": {"channel": "sync_in", "daq_channel": "sync_V"}}}, daq=log)
    r = refs["wheel"].sync
    assert r.method == "pulses" and r.n_pulses == len(sensor_edges)
    assert abs(r.offset_s - offset) < 1e-5 and abs(r.drift_ppm - 150) < 1
    assert np.allclose(refs["wheel"].table.wheel_speed_deg_s, 7200.0)


def test_bad_reference_input(daq):
    tmp, log, _ = daq
    ts = np.arange(0, 5, 0.01)
    pd.DataFrame({"t": ts, "v": np.ones_like(ts)}).to_csv(tmp / "ins.csv", index=False)
    base = {"file": str(tmp / "ins.csv"), "time": {"channel": "t", "unit": "s"}}
    with pytest.raises(DicvdError, match=r"reference\.ins\.channels: ins\.csv: no channel 'yaw'.*\['t', 'v'\]"):
        read_reference("ins", {**base, "channels": {"yaw": {"channel": "yaw", "unit": "deg"}}})
    with pytest.raises(DicvdError, match=r"reference\.ins\.sync: needs the run's DAQ log"):
        read_reference("ins", {**base, "channels": {"v": {"channel": "v", "unit": "m/s"}},
                               "sync": {"channel": "v", "daq_channel": "speed"}})
    with pytest.raises(DicvdError, match=r"no clear cross-correlation|constant"):
        read_reference("ins", {**base, "channels": {"v": {"channel": "v", "unit": "m/s"}},
                               "sync": {"channel": "v", "daq_channel": "speed"}}, daq=log)
    with pytest.raises(DicvdError, match=r"'nope' is neither a DAQ column"):
        read_reference("ins", {**base, "channels": {"v": {"channel": "v", "unit": "m/s"}},
                               "sync": {"channel": "v", "daq_channel": "nope"}}, daq=log)
    pd.DataFrame({"t": ts[::-1], "v": ts}).to_csv(tmp / "back.csv", index=False)
    with pytest.raises(DicvdError, match=r"back\.csv: time channel 't' is not strictly increasing"):
        read_reference("ins", {"file": str(tmp / "back.csv"), "time": {"channel": "t", "unit": "s"},
                               "channels": {"v": {"channel": "v", "unit": "m/s"}}})
