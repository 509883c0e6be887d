"""The ingest library takes the campaign spec's pieces as validated by dicvd.spec, unchanged."""
from __future__ import annotations

import numpy as np
import pandas as pd
import yaml

from dicvd.ingest import ingest_frames, read_daq, read_references, sync_frames
from storage.fingerprint import stat_fingerprint as source_fingerprint
from dicvd.spec import load_spec
from storage.frames import FrameStore
from tests.ingest import synth


def test_spec_run_ingests(tmp_path):
    n = 60
    frames = synth.make_frames(n, seed=4)
    synth.write_images(frames, tmp_path / "run01" / "cam0", ".png")
    edges = synth.edge_times(n)
    df = synth.daq_frame(edges, duration_s=edges[-1] + 0.005)
    synth.write_csv(df, tmp_path / "run01" / "daq.csv")
    t_c = np.arange(0.0, 0.04, 0.002)  # Correvit on its own clock, 5 ms behind
    pd.DataFrame({"t": t_c, "v": 36 + 2 * np.sin(2 * np.pi * 1.3 * (t_c + 0.005)),
                  "angle": np.full_like(t_c, 0.5)}).to_csv(tmp_path / "run01" / "correvit.csv", index=False)
    spec = {"campaign": "contract", "runs": [{
        "name": "run01", "fps": synth.TRIGGER_HZ,
        "frames": {"left": {"images": "run01/cam0"}},
        "daq": {"file": "run01/daq.csv", "time": {"channel": "time_s", "unit": "s"},
                "trigger": {"channel": "trigger_V", "threshold": 2.5, "hysteresis": 0.5},
                "channels": {"wheel_speed": {"channel": "wheel_rpm", "unit": "rpm"}}},
        "reference": {"correvit": {"file": "run01/correvit.csv", "time": {"channel": "t", "unit": "s"},
                                   "clock_offset_s": 0.005,
                                   "channels": {"speed": {"channel": "v", "unit": "km/h"},
                                                "slip_angle": {"channel": "angle", "unit": "deg"}}}}}]}
    (tmp_path / "campaign.yaml").write_text(yaml.safe_dump(spec))
    run = load_spec(tmp_path / "campaign.yaml")["runs"][0]

    daq = read_daq(run["daq"])
    refs = read_references(run["reference"], daq)
    sync = sync_frames(daq, n_frames=n, fps=run["fps"])
    assert sync.ok, sync.report()
    out = ingest_frames(run["frames"], tmp_path / "frames.zarr", t_daq_s={"left": sync.t_daq_s})
    assert out["left"].n_frames == n
    fs = FrameStore(tmp_path / "frames.zarr")
    assert np.array_equal(fs.frames("left"), frames)
    assert np.max(np.abs(fs.meta("left")["t_daq_s"] - edges)) < 0.2 / synth.DAQ_RATE_HZ
    assert list(daq.table.columns) == ["t_s", "trigger", "wheel_speed_deg_s"]
    assert np.allclose(refs["correvit"].table.t_s, t_c + 0.005)
    srcs = [next(iter(s.values())) for s in run["frames"].values()] + [run["daq"]["file"]]
    assert source_fingerprint(srcs) == source_fingerprint(srcs)
