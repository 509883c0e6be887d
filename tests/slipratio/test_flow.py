"""The slip-ratio branch of the run flow on a short simulated run: track_contact -> classify ->
slip -> compare_slip -> report; a new clustering threshold reruns classify and downstream only."""
from __future__ import annotations

import numpy as np
import pytest

from storage.store import Store
from storage.tables import read_table
from tests.helpers import run_cli

STAGES = ("track_contact", "classify", "slip", "compare_slip")


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    from dicvd.sim.scenarios import write_scenario
    out = tmp_path_factory.mktemp("sr")
    # a short clip at 320x240 keeps the suite's budget; the full-size figures are in bench/
    return write_scenario("slip_ratio_brake", out / "sim", seed=0,
                          overrides={"n_frames": 12, "width_px": 320, "height_px": 240})


def test_slip_ratio_flow_end_to_end_and_cached_upstream(prefect, short_run, tmp_path):
    store = tmp_path / "store"
    r = run_cli("campaign", "run", short_run, store=store)
    assert r.exit_code == 0, r.output
    for stage in STAGES + ("report",):
        assert f"{stage:<12} Completed" in r.output or f"{stage} Completed" in r.output, r.output
    st = Store(store)
    camp = st.campaigns()[0]
    s = read_table(st.stage_dir(camp, "run01", "slip") / "samples.parquet")
    assert len(s) == 11
    for col in ("t_s", "slip_ratio", "v_road_m_s", "v_tyre_m_s", "rolling_radius_mm", "contact_row_px",
                "quality_ok", "reason"):
        assert col in s
    # a flagged sample is NaN with its reason, never a number
    bad = s[~s["quality_ok"]]
    assert bad["slip_ratio"].isna().all() and bad["v_road_m_s"].isna().all()
    assert (bad["reason"].str.len() > 0).all()
    good = s[s["quality_ok"]]
    assert good["slip_ratio"].notna().all() and (good["reason"] == "").all()
    d = st.stage_dir(camp, "run01", "compare_slip")
    assert (d / "truth_errors.parquet").exists() and (d / "fig_6_11_slip.png").exists()
    html = (st.stage_dir(camp, "run01", "report") / "report.html").read_text()
    assert "Slip ratio (thesis figures 6.8-6.12)" in html
    # a new clustering threshold: classify and downstream recompute, tracking is Cached
    r = run_cli("run", camp, "run01", "--set", "classify.threshold=0.9", store=store)
    assert r.exit_code == 0, r.output
    assert "track_contact Cached" in r.output
    for stage in ("classify", "slip", "compare_slip"):
        assert f"{stage:<12} Completed" in r.output, r.output
    assert st.manifest(camp, "run01", "classify")["params"]["threshold"] == 0.9
