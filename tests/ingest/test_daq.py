"""DAQ logs: four file formats, units, trigger edges, frame matching, bad input."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from dicvd.errors import DicvdError
from dicvd.ingest.daq import find_edges, match_frames, read_daq, sync_frames, unwrap_frame_ids
from dicvd.ingest.units import canonical_name, convert, to_canonical
from tests.ingest import synth

N = 200


@pytest.fixture
def run(tmp_path):
    edges = synth.edge_times(N)
    df = synth.daq_frame(edges, duration_s=edges[-1] + 0.005)
    return tmp_path, edges, df


# -- units --------------------------------------------------------------------------------

def test_units_canonical_and_names():
    assert to_canonical([3000.0], "rpm")[1] == "deg/s"
    assert np.allclose(to_canonical([3000.0], "rpm")[0], 18000.0)
    assert np.allclose(to_canonical([72.0], "km/h")[0], 20.0)
    assert np.allclose(to_canonical([1.0], "mph")[0], 0.44704)
    assert np.allclose(to_canonical([np.pi], "rad")[0], 180.0)
    assert np.allclose(to_canonical([1.0], "rad/s")[0], 180 / np.pi)
    assert np.allclose(to_canonical([1500.0, 2.0], "ms")[0], [1.5, 0.002])
    assert np.allclose(to_canonical([7.0], "us")[0], 7e-6)
    assert np.allclose(to_canonical([9.0], "ns")[0], 9e-9)
    assert np.allclose(to_canonical([250.0], "mV")[0], 0.25)
    assert np.allclose(to_canonical([2.0], "kN")[0], 2000.0)
    assert np.allclose(to_canonical([25.0], "mm")[0], 0.025)
    assert np.allclose(to_canonical([2.0], "kHz")[0], 2000.0)
    assert np.allclose(convert([1.0], "m/s", "km/h"), 3.6)
    assert canonical_name("wheel_speed", "rpm") == "wheel_speed_deg_s"
    assert canonical_name("speed", "km/h") == "speed_m_s"
    assert canonical_name("speed_m_s", "mph") == "speed_m_s"
    assert canonical_name("trigger", "mV") == "trigger_V"
    assert canonical_name("slip", "%") == "slip"
    with pytest.raises(DicvdError, match="'furlong'"):
        to_canonical([1.0], "furlong", "daq.channels.x")
    with pytest.raises(DicvdError, match="cannot convert"):
        convert([1.0], "m/s", "deg")


# -- edges --------------------------------------------------------------------------------

def test_edges_subsample_exact_and_noise_rejected(run):
    _, edges, df = run
    found = find_edges(df.time_s.to_numpy(), df.trigger_V.to_numpy(), 2.5, 0.5)
    assert len(found) == N
    # the ramps are linear through 2.5 V at the edge time; noise (0.05 V rms) moves it a little
    assert np.max(np.abs(found - edges)) < 0.2 / synth.DAQ_RATE_HZ


def test_edges_hysteresis_and_debounce():
    t = np.arange(40) * 1e-3
    # a noisy edge wiggling around the threshold: one edge with hysteresis, several without
    v = np.array([0, 0, 2.4, 2.6, 2.4, 2.6, 2.45, 5, 5, 5] * 4, float)
    assert len(find_edges(t, v, 2.5, 0.0)) == 12
    assert len(find_edges(t, v, 2.5, 1.0)) == 4
    # contact bounce: debounce in seconds or samples keeps the first edge of each burst
    b = np.array([0, 5, 0, 5, 0, 0, 0, 0, 0, 0] * 4, float)
    assert len(find_edges(t, b, 2.5, 0.5)) == 8
    assert len(find_edges(t, b, 2.5, 0.5, debounce_s=3e-3)) == 4
    assert len(find_edges(t, b, 2.5, 0.5, debounce_samples=3)) == 4
    # falling edges; a signal that starts high has no rising edge at t=0
    assert len(find_edges(t, 5 - b, 2.5, 0.5, edge="falling")) == 8
    assert len(find_edges(t[:3], np.array([5.0, 5.0, 5.0]), 2.5, 0.5)) == 0


# -- the four formats give one table ------------------------------------------------------

@pytest.mark.parametrize("fmt", ["csv", "parquet", "mf4", "tdms"])
def test_formats_same_table_and_edges(run, fmt):
    tmp, edges, df = run
    path = getattr(synth, f"write_{fmt}")(df, tmp / f"daq.{fmt}")
    spec = synth.daq_spec(path)
    if fmt == "mf4":
        spec["time"] = {"channel": "time", "unit": "s"}  # the master channel
    log = read_daq(spec)
    assert list(log.table.columns) == ["t_s", "trigger", "wheel_speed_deg_s", "speed_m_s"]
    assert log.units["wheel_speed_deg_s"] == "deg/s" and log.units["speed_m_s"] == "m/s"
    assert np.allclose(log.table.t_s, df.time_s, atol=1e-12)
    assert np.allclose(log.table.wheel_speed_deg_s, df.wheel_rpm * 6.0)
    assert np.allclose(log.table.speed_m_s, df.speed_kmh / 3.6)
    assert len(log.edges_s) == N and np.max(np.abs(log.edges_s - edges)) < 0.2 / synth.DAQ_RATE_HZ
    # ready for Parquet
    log.table.to_parquet(tmp / f"out_{fmt}.parquet")


def test_time_units_and_mdf_channels_on_other_rasters(tmp_path):
    from asammdf import MDF, Signal
    t = np.arange(0, 0.1, 1e-5)
    edges = synth.edge_times(50)
    slow_t = np.arange(0, 0.1, 1e-3)
    mdf = MDF(version="4.10")
    mdf.append([Signal(synth.ttl(t, edges), t, name="trig", unit="V")])
    mdf.append([Signal(slow_t * 100.0, slow_t, name="speed", unit="km/h")])  # a 1 kHz group
    mdf.save(tmp_path / "two.mf4", overwrite=True)
    log = read_daq({"file": str(tmp_path / "two.mf4"), "time": {"channel": "time", "unit": "s"},
                    "trigger": {"channel": "trig"},
                    "channels": {"speed": {"channel": "speed"}}})  # unit from the file
    assert len(log.table) == len(t)
    inside = t <= slow_t[-1]
    assert np.allclose(log.table.speed_m_s[inside], t[inside] * 100 / 3.6, atol=1e-9)
    assert np.isnan(log.table.speed_m_s[~inside]).all()  # not extrapolated
    # a CSV with time in ms
    df = pd.DataFrame({"t_ms": t * 1e3, "trig": synth.ttl(t, edges)})
    df.to_csv(tmp_path / "ms.csv", index=False)
    log = read_daq({"file": str(tmp_path / "ms.csv"), "time": {"channel": "t_ms", "unit": "ms"},
                    "trigger": {"channel": "trig", "threshold": 2.5, "hysteresis": 0.5}})
    assert np.allclose(log.table.t_s, t) and len(log.edges_s) == 50


def test_tdms_waveform_time_and_group_names(tmp_path):
    from nptdms import ChannelObject, TdmsWriter
    rate = 20_000.0
    t = np.arange(4000) / rate
    edges = synth.edge_times(20, hz=500.0)
    props = {"wf_increment": 1 / rate, "wf_start_offset": 0.0, "unit_string": "V"}
    with TdmsWriter(str(tmp_path / "wf.tdms")) as w:
        w.write_segment([ChannelObject("fast", "trig", synth.ttl(t, edges, rise_s=2 / rate), properties=props),
                         ChannelObject("fast", "v", np.full_like(t, 3.6), properties=props),
                         ChannelObject("other", "v", np.zeros(10))])
    log = read_daq({"file": str(tmp_path / "wf.tdms"), "time": {"channel": "@waveform", "unit": "s"},
                    "trigger": {"channel": "fast/trig"},
                    "channels": {"speed": {"channel": "fast/v", "unit": "km/h"}}})
    assert np.allclose(log.table.t_s, t) and np.allclose(log.table.speed_m_s, 1.0)
    assert np.max(np.abs(log.edges_s - edges)) < 0.2 / rate
    with pytest.raises(DicvdError, match=r"'v' is in several groups; write it as group/channel"):
        read_daq({"file": str(tmp_path / "wf.tdms"), "time": {"channel": "@waveform", "unit": "s"},
                  "channels": {"speed": {"channel": "v", "unit": "km/h"}}})


# -- frames <-> edges ---------------------------------------------------------------------

def test_edges_map_to_frames_exactly(run):
    tmp, edges, df = run
    log = read_daq(synth.daq_spec(synth.write_csv(df, tmp / "daq.csv")))
    sync = sync_frames(log, n_frames=N, fps=synth.TRIGGER_HZ)
    assert sync.ok, sync.report()
    assert np.array_equal(sync.edge_index, np.arange(N))
    assert np.max(np.abs(sync.t_daq_s - edges)) < 0.2 / synth.DAQ_RATE_HZ


@pytest.mark.parametrize("timestamps", [False, True])
def test_one_missing_one_extra_pulse_reported(tmp_path, timestamps):
    edges = synth.edge_times(N)
    period = 1 / synth.TRIGGER_HZ
    logged = np.sort(np.append(np.delete(edges, 77), edges[140] + 0.45 * period))
    df = synth.daq_frame(logged, duration_s=edges[-1] + 0.005)
    log = read_daq(synth.daq_spec(synth.write_csv(df, tmp_path / "daq.csv")))
    assert len(log.edges_s) == N  # one lost, one gained: the count alone cannot tell
    if timestamps:  # camera clock: other offset, 80 ppm fast, 1 us jitter
        rng = np.random.default_rng(5)
        t_dev = (12.0 + (edges - edges[0]) * (1 + 80e-6)) * 1e9 + rng.normal(0, 1e3, N)
        sync = match_frames(log.edges_s, frame_id=np.arange(1000, 1000 + N), t_device_ns=t_dev)
        assert sync.method == "camera timestamps"
    else:
        sync = sync_frames(log, n_frames=N, fps=synth.TRIGGER_HZ)
        assert sync.method == "frame ids + nominal period"
    assert sync.missing_pulse_frames == (77,)
    assert sync.extra_pulse_after_frame == (140,)
    assert len(sync.extra_pulse_edges) == 1
    assert not sync.ambiguous_frames
    assert "missing pulses at frames [77]" in sync.report()
    # every frame still gets its true time; the missing one interpolated on the camera clock
    assert np.max(np.abs(sync.t_daq_s - edges)) < 5e-6


def test_dropped_frames_keep_their_edges(run):
    _, edges, _ = run
    ids = np.delete(np.arange(65500, 65500 + N), [10, 11, 120])
    raw = (ids - 1) % 65535 + 1  # 16-bit GigE block ids wrap 65535 -> 1
    assert np.array_equal(unwrap_frame_ids(raw), ids)
    sync = match_frames(edges, frame_id=raw, fps=synth.TRIGGER_HZ)
    assert sync.ok, sync.report()
    assert len(sync.dropped_frame_edges) == 3 and not sync.extra_pulse_edges
    assert np.allclose(sync.t_daq_s, np.delete(edges, [10, 11, 120]))


def test_leading_pulses_and_ambiguity_reported():
    edges = synth.edge_times(60)
    sync = match_frames(edges[1:], n_frames=60, fps=synth.TRIGGER_HZ)
    # a missing *first* pulse is indistinguishable from a shift by one: said so, not hidden
    assert sync.missing_pulse_frames == (59,) and sync.ambiguous_frames == (59,)
    sync = match_frames(edges, n_frames=50, fps=synth.TRIGGER_HZ)
    assert sync.ok and sync.n_edges_after == 10


# -- bad input: DicvdError naming the file/channel ----------------------------------------

def test_missing_trigger_channel_lists_available(run):
    tmp, _, df = run
    path = synth.write_csv(df, tmp / "daq.csv")
    spec = synth.daq_spec(path, trigger={"channel": "trig_V", "threshold": 2.5})
    with pytest.raises(DicvdError, match=r"daq\.csv.*'trig_V'.*did you mean 'trigger_V'.*"
                                         r"\['speed_kmh', 'time_s', 'trigger_V', 'wheel_rpm'\]"):
        read_daq(spec)


@pytest.mark.parametrize("fmt", ["csv", "parquet", "mf4", "tdms"])
def test_unknown_channel_lists_available(run, fmt):
    tmp, _, df = run
    path = getattr(synth, f"write_{fmt}")(df, tmp / f"daq.{fmt}")
    spec = synth.daq_spec(path, channels={"steer": {"channel": "steering_deg", "unit": "deg"}})
    with pytest.raises(DicvdError, match=rf"daq\.{fmt}: no channel 'steering_deg'.*channels are"):
        read_daq(spec)


def test_non_monotonic_time(run):
    tmp, _, df = run
    df = df.copy()
    df.loc[1000, "time_s"] = df.loc[998, "time_s"]
    with pytest.raises(DicvdError, match=r"daq\.csv.*'time_s' is not strictly increasing at row 1000"):
        read_daq(synth.daq_spec(synth.write_csv(df, tmp / "daq.csv")))


def test_no_edges_missing_file_corrupt_file_bad_unit(run):
    tmp, _, df = run
    flat = df.assign(trigger_V=0.1)
    with pytest.raises(DicvdError, match=r"'trigger_V' has no rising edge.*signal spans"):
        read_daq(synth.daq_spec(synth.write_csv(flat, tmp / "flat.csv")))
    with pytest.raises(DicvdError, match=r"nope\.csv: file not found"):
        read_daq(synth.daq_spec(tmp / "nope.csv"))
    (tmp / "bad.mf4").write_bytes(b"MDF     garbage" * 10)
    with pytest.raises(DicvdError, match=r"bad\.mf4: cannot read the file"):
        read_daq(synth.daq_spec(tmp / "bad.mf4"))
    (tmp / "bad.parquet").write_bytes(b"PAR1 not really")
    with pytest.raises(DicvdError, match=r"bad\.parquet: cannot read the file"):
        read_daq(synth.daq_spec(tmp / "bad.parquet"))
    spec = synth.daq_spec(synth.write_csv(df, tmp / "daq.csv"),
                          channels={"speed": {"channel": "speed_kmh", "unit": "kmh"}})
    with pytest.raises(DicvdError, match=r"daq\.channels\.speed: unit 'kmh' unknown"):
        read_daq(spec)
    text = df.head(100).astype(object)
    text.loc[50, "wheel_rpm"] = "n/a?"
    text.to_csv(tmp / "text.csv", index=False)
    with pytest.raises(DicvdError, match=r"text\.csv: channel 'wheel_rpm' is not numeric \(row 50"):
        read_daq(synth.daq_spec(tmp / "text.csv"))
