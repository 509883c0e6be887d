"""The README's campaign spec example is the contract: a user who copies it and edits only the
names of their own files and channels gets a simulated campaign processed."""
from __future__ import annotations

import re

import numpy as np
import pytest
import yaml

from tests.helpers import REPO, run_cli
from dicvd.spec import validate_spec
from storage.frames import FrameStore
from storage.store import Store
from storage.tables import read_table


def readme_example() -> str:
    blocks = re.findall(r"```yaml\n(.*?)```", (REPO / "README.md").read_text(), re.S)
    spec = [b for b in blocks if b.lstrip().startswith("# A dicvd campaign spec")]
    assert len(spec) == 1, "the README must hold exactly one campaign spec example"
    return spec[0]


def test_readme_example_is_the_documented_example():
    assert readme_example() == (REPO / "docs" / "campaign-spec.example.yaml").read_text()


def test_readme_example_validates_key_by_key(tmp_path):
    spec = yaml.safe_load(readme_example())
    # every path in it is missing here: the first one checked is named
    with pytest.raises(Exception, match=r"rig.file: file 'rig.yaml' not found"):
        validate_spec(spec, tmp_path)


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """The simulator's calibration scenario: rig.yaml, calib/left, run01/{cam0, daq.csv, correvit.csv}."""
    from dicvd.sim.scenarios import write_scenario
    out = tmp_path_factory.mktemp("sim") / "campaign"
    write_scenario("calibration", out, seed=3, overrides={"n_frames": 12, "calib_views": 8})
    return out


def test_spec_written_from_readme_processes_a_simulated_campaign(prefect, simulated, tmp_path):
    text = readme_example()
    # what a user edits: the DAQ channel their logger wrote, and the Correvit's clock offset
    text = text.replace("wheel_speed: {channel: wheel_rpm, unit: rpm}",
                        "speed: {channel: correvit_speed, unit: km/h}")
    (simulated / "campaign.yaml").write_text(text)
    store = tmp_path / "store"
    r = run_cli("campaign", "run", simulated / "campaign.yaml", store=store)
    assert r.exit_code == 0, r.output
    st = Store(store)
    truth = read_table(simulated / "run01" / "truth.parquet")
    fs = FrameStore(st.run_dir("skidpad-2026-12", "run01") / "frames.zarr")
    assert fs.n_frames("left") == 12
    # frame times from the trigger edges agree with the simulator's frame times to a DAQ sample
    np.testing.assert_allclose(fs.meta("left")["t_daq_s"], truth["t_s"], atol=1e-4)
    cal = st.manifest("skidpad-2026-12", "_rig", "calibrate")
    assert cal["status"] == "complete"
    import json
    summary = json.loads((st.stage_dir("skidpad-2026-12", "_rig", "calibrate") / "summary.json").read_text())
    rig = yaml.safe_load((simulated / "rig.yaml").read_text())
    assert summary["fx_px"] == pytest.approx(rig["cameras"]["left"]["K"][0][0], rel=0.005)
    ref = read_table(st.run_dir("skidpad-2026-12", "run01") / "reference" / "correvit.parquet")
    # Correvit speed on the DAQ time base: the simulated 10 km/h, through its noise
    assert ref["speed_m_s"].median() == pytest.approx(10 / 3.6, rel=0.02)
