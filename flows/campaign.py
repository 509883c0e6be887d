"""The campaign flow: calibrate the rig once, then every run through the run flow.

    campaign.yaml ── validated before any work
        │
    calibrate ── once per campaign
        │
    run_flow(run) for each run
"""
from __future__ import annotations

from prefect import flow

from flows.run import rig_runner, run_flow
from storage.store import Store


@flow(name="dicvd-campaign", log_prints=False)
def campaign_flow(store_root: str, spec: dict, sets: dict | None = None,
                  force: list[str] | None = None, runs: list[str] | None = None) -> dict:
    """Process the runs of a validated campaign spec; returns {run: {stage: state}}."""
    rerun: set[str] = set()
    rig = rig_runner(Store(store_root), spec, sets, force, None, rerun)
    calibration = rig("calibrate")
    out = {"_rig": dict(rig.states)}
    for name in runs or [r["name"] for r in spec["runs"]]:
        out[name] = run_flow(store_root, spec, name, sets=sets, force=force,
                             calibration=calibration, rerun=sorted(rerun))
    return out
