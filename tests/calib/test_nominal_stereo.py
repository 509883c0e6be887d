"""A stereo rig given only by its rig file (no target images) gets its nominal stereo calibration,
said on the console, so the stereo stages run on it instead of refusing a mono calibration."""
from __future__ import annotations

import numpy as np
import pytest

from dicvd.calib.stereo import nominal_geometry
from dicvd.sim.camera import Camera, StereoRig
from storage.store import Store
from storage.tables import read_table
from tests.helpers import run_cli


@pytest.mark.parametrize("toe_in_deg", [0.0, 2.0, -1.5])
def test_nominal_geometry_is_the_rig_the_simulator_builds(toe_in_deg):
    rig = StereoRig.canonical(Camera.from_fov(320, 240, 60.0), 120.0, toe_in_deg)
    R, T = nominal_geometry(120.0, toe_in_deg)
    assert np.allclose(R, rig.R, atol=1e-12) and np.allclose(T.ravel(), rig.t_mm, atol=1e-9)


def test_terrain_run_on_a_rig_file_only_stereo_rig(prefect, tmp_path):
    from dicvd.sim.scenarios import write_scenario
    spec = write_scenario("terrain_profile", tmp_path / "sim", seed=3,
                          overrides={"n_frames": 3, "width_px": 320, "height_px": 240})   # calib_views: 0
    store = tmp_path / "store"
    r = run_cli("campaign", "run", spec, "--set", "stereo.stride=2", store=store)
    assert r.exit_code == 0, r.output
    assert "calibrate WARNING: stereo: not calibrated: R and T are" in r.output, r.output
    assert "stereo       Completed" in r.output, r.output
    st = Store(store)
    camp = st.campaigns()[0]
    samples = read_table(st.stage_dir(camp, "run01", "stereo") / "samples.parquet")
    # the simulated rig is exactly the nominal one: the ground is where the mount puts it (600 mm
    # camera height, a 60 mm sinusoid under it), within the sinusoid's amplitude
    assert len(samples) == 2 and (samples["valid_share"] > 0.3).all(), samples   # 0.48 at 320x240
    assert np.all(np.abs(samples["depth_median_mm"] - 600.0) < 70.0), samples


def test_stereo_sideslip_on_a_rig_file_only_stereo_rig(prefect, tmp_path):
    # the stereo side-slip method on the same nominal calibration: exact rig, so exact slip
    from dicvd.sim.scenarios import write_scenario
    spec = write_scenario("stereo_sideslip", tmp_path / "sim", seed=0, overrides={"n_frames": 40})
    store = tmp_path / "store"
    r = run_cli("campaign", "run", spec, store=store)
    assert r.exit_code == 0, r.output
    assert "calibrate WARNING: stereo: not calibrated" in r.output, r.output
    st = Store(store)
    camp = st.campaigns()[0]
    errors = read_table(st.stage_dir(camp, "run01", "compare") / "truth_errors.parquet")
    whole = errors[errors["source"] == "stereo"]
    assert len(whole) and (whole["slip_rms_error_deg"] <= 0.1).all(), errors
