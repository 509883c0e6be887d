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


@flow(name="dicvd-campaign-spec", log_prints=False)
def campaign_from_spec(spec_path: str, store_root: str | None = None, sets: dict | None = None,
                       force: list[str] | None = None, runs: list[str] | None = None) -> dict:
    """Deployment entry point: validate the spec file, keep it with the campaign, process it."""
    from dicvd.spec import load_spec
    from storage.store import default_root
    from tasks.stage import merged_params

    spec = load_spec(spec_path)
    for r in spec["runs"]:
        merged_params(spec, r, sets)
    store = Store(store_root or spec.get("store") or default_root())
    store.save_spec(spec)
    return campaign_flow(str(store.root), spec, sets=sets, force=force, runs=runs)
