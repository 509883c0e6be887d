"""The side-slip flow on a simulated run: ingest -> calibrate -> track -> estimate -> compare -> report,
measured against the simulator's exact motion."""
from __future__ import annotations

import pytest

from storage.store import Store
from storage.tables import read_table
from tests.helpers import run_cli


@pytest.fixture(scope="module")
def flat_run(tmp_path_factory):
    from dicvd.sim.scenarios import write_scenario
    out = tmp_path_factory.mktemp("ss")
    # set points 0/2/5/10 deg at a steady 20 km/h; 160 frames at 200 fps, lens distortion on
    spec = write_scenario("sideslip_flat", out / "sim", seed=4,
                          overrides={"n_frames": 160, "speed_start_km_h": 20.0, "speed_end_km_h": 20.0})
    return spec


def test_sideslip_flow_against_truth(prefect, flat_run, tmp_path):
    store = tmp_path / "store"
    r = run_cli("campaign", "run", flat_run, store=store)
    assert r.exit_code == 0, r.output
    for stage in ("track", "estimate", "compare", "report"):
        assert f"{stage:<12} Completed" in r.output
    st = Store(store)
    camp = st.campaigns()[0]
    d = st.stage_dir(camp, "run01", "compare")
    errors = read_table(d / "truth_errors.parquet")
    held = errors[errors["part"] == "held set points"].set_index("source")
    assert set(held.index) == {"planar", "pose"}
    # issue 6: slip-angle RMS error <= 0.1 deg and bias <= 0.05 deg while a set point is held
    assert (held["slip_rms_error_deg"] <= 0.1).all(), held
    assert (held["slip_bias_deg"].abs() <= 0.05).all(), held
    table = read_table(d / "table_5_1.parquet")
    assert {"correvit RMS", "planar RMS", "pose RMS"} <= set(table.columns)
    assert sorted(table["setpoint_deg"]) == [0.0, 2.0, 5.0, 10.0]
    html = (st.stage_dir(camp, "run01", "report") / "report.html").read_text()
    assert "Side-slip: error against ground truth" in html and "thesis table 5.1" in html
    # flat asphalt: planar is trusted, and nothing is said about the ground on the console
    assert "flat enough for the planar method" in html and "rough ground" not in r.output
    # a new estimator parameter reruns estimate and downstream, not tracking
    r = run_cli("run", camp, "run01", "--set", "estimate.pose={threshold_px: 0.8}", store=store)
    assert r.exit_code == 0, r.output
    assert "track        Cached" in r.output and "estimate     Completed" in r.output
    m = st.manifest(camp, "run01", "estimate")
    assert m["params"]["pose"] == {"threshold_px": 0.8}
    # tracking settings on the estimate stage are refused with the fix named
    r = run_cli("run", camp, "run01", "--set", "estimate.pose={sampling: {min_motion_px: 30}}", store=store)
    assert r.exit_code == 2 and "tracking settings belong to the track stage" in r.output


def test_sideslip_without_calibration_says_why(prefect, flat_run, tmp_path):
    import yaml
    spec = yaml.safe_load(flat_run.read_text())
    spec["rig"].pop("file")
    path = flat_run.with_name("nocal.yaml")
    path.write_text(yaml.safe_dump(spec))
    r = run_cli("campaign", "run", path, store=tmp_path / "store")
    assert r.exit_code == 2
    assert "side-slip needs camera intrinsics" in r.output


def test_force_of_compare_reruns_the_report(prefect, flat_run, tmp_path):
    store = tmp_path / "store"
    assert run_cli("campaign", "run", flat_run, store=store).exit_code == 0
    camp = Store(store).campaigns()[0]
    r = run_cli("run", camp, "run01", "--stage", "compare", "--force", store=store)
    assert r.exit_code == 0, r.output
    assert "estimate     Stored" in r.output and "compare      Completed" in r.output
    assert "report       Completed" in r.output


def test_a_new_library_default_recomputes(prefect, flat_run, tmp_path, monkeypatch):
    """Upgrading dicvd with another default tracking setting must not serve the old tracks."""
    import dataclasses
    import dicvd.sideslip as ss
    store = tmp_path / "store"
    assert run_cli("campaign", "run", flat_run, store=store).exit_code == 0
    camp = Store(store).campaigns()[0]
    real = ss.tracking_params

    def newer(method, params=None):
        tp, sp = real(method, params)
        return tp, dataclasses.replace(sp, min_motion_px=sp.min_motion_px + 5)

    monkeypatch.setattr(ss, "tracking_params", newer)
    r = run_cli("run", camp, "run01", store=store)
    assert r.exit_code == 0, r.output
    assert "ingest       Cached" in r.output and "track        Completed" in r.output


def test_planar_over_rough_ground_is_told_on_every_run(prefect, tmp_path):
    # issue 17: the demo's rough run (Belgian paving, 5-15 km/h) on a mono rig runs planar and pose
    # by default; planar's slip is not trusted there, and the console, the compare summary and the
    # report say so and name pose -- also when every stage is Cached
    from dicvd.sim.scenarios import write_scenario
    spec = write_scenario("sideslip_rough", tmp_path / "sim", seed=1, overrides={"n_frames": 40})
    store = tmp_path / "store"
    for state in ("Completed", "Cached"):
        r = run_cli("campaign", "run", spec, store=store)
        assert r.exit_code == 0, r.output
        assert f"estimate     {state}" in r.output, r.output
        assert "run01          estimate    WARNING: rough ground under the camera" in r.output, r.output
        assert "read pose on this run" in r.output
    st = Store(store)
    camp = st.campaigns()[0]
    ref = st.manifest(camp, "run01", "compare")
    assert ref["status"] == "complete"
    html = (st.stage_dir(camp, "run01", "report") / "report.html").read_text()
    assert "Side-slip: ground under the camera" in html and "read pose on this run" in html
    # the samples table says what its columns mean (the frame of vx/vy/vz, its signs)
    cols = read_table(st.stage_dir(camp, "run01", "estimate") / "samples_pose.parquet").attrs["meta"]["columns"]
    assert "vehicle frame at the sample's mean heading" in cols["vx_m_s"] and "left" in cols["vy_m_s"]
