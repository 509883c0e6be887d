"""The run flow: one recorded (or live) run through the stages of the design card.

    calibrate (campaign rig, shared by every run)
        │
    [acquire] ── live runs only: frames recorded from GenICam cameras by `dicvd acquire`
        │
    ingest ── frames.zarr, daq.parquet, reference/*.parquet
        │
        ├── side-slip (measurements.sideslip):  track ── estimate ── compare (Correvit, INS, truth)
        ├── slip ratio (measurements.slip_ratio): track_contact ── classify ── slip ── compare_slip
        ├── terrain (measurements.terrain):     stereo (organised point cloud per sample) ── register
        │                                         ── subsample (height grid) ── detrend ── profile
        │
    report ── report.html per run

Slip-ratio and terrain measurements join as further branches; this file stays the readable DAG.
"""
from __future__ import annotations

from prefect import flow

from dicvd.errors import DicvdError
from tasks import register_all
from storage.store import RIG_RUN, Store
from tasks.stage import StageRunner, merged_params

register_all()


def find_run(spec: dict, run: str) -> dict:
    """The run's section of the spec, or a DicvdError listing the campaign's runs."""
    run_spec = next((r for r in spec.get("runs", []) if r.get("name") == run), None)
    if run_spec is None:
        raise DicvdError(f"campaign {spec.get('campaign')!r} has no run {run!r}; "
                         f"runs: {[r.get('name') for r in spec.get('runs', [])]}")
    return run_spec


def rig_runner(store: Store, spec: dict, sets, force, start_at, rerun) -> StageRunner:
    return StageRunner(store, spec["campaign"], RIG_RUN, spec["rig"], merged_params(spec, None, sets),
                       force, start_at, rerun)


@flow(name="dicvd-run", log_prints=False, flow_run_name="{spec[campaign]}/{run}")
def run_flow(store_root: str, spec: dict, run: str, sets: dict | None = None,
             force: list[str] | None = None, start_at: str | None = None,
             calibration: dict | None = None, rerun: list[str] | None = None) -> dict:
    """Process one run of a campaign; returns {stage: Prefect state name}.

    ``sets`` are parameter overrides {stage: {param: value}} on top of the spec's.

    ``calibration`` (and ``rerun``) come from the campaign flow, which calibrates the rig once.
    """
    store = Store(store_root)
    run_spec = find_run(spec, run)
    done = set(rerun or ())
    states = {}
    if calibration is None:
        rig = rig_runner(store, spec, sets, force, start_at, done)
        calibration = rig("calibrate")
        states.update(rig.states)
    runner = StageRunner(store, spec["campaign"], run, run_spec, merged_params(spec, run_spec, sets),
                         force, start_at, done)

    live = any("camera" in src for src in run_spec["frames"].values())
    frames = [runner("acquire")] if live else []   # live runs: recorded by `dicvd acquire`
    ingest = runner("ingest", *frames)
    measured = []
    if "sideslip" in run_spec.get("measurements", {}):
        tracks = runner("track", ingest, calibration)
        samples = runner("estimate", tracks, calibration)
        measured.append(runner("compare", samples, ingest))
    if "slip_ratio" in run_spec.get("measurements", {}):
        contact = runner("track_contact", ingest, calibration)
        classified = runner("classify", contact)
        slip = runner("slip", classified, ingest, calibration)
        measured.append(runner("compare_slip", slip, ingest))
    if "terrain" in run_spec.get("measurements", {}):
        clouds = runner("stereo", ingest, calibration)
        poses = runner("register", clouds, ingest, calibration)
        measured.append(poses)
        grid = runner("subsample", clouds, poses, calibration)
        detrended = runner("detrend", grid, ingest)
        measured.append(runner("profile", detrended))
    runner("report", ingest, calibration, *measured)

    return {**states, **runner.states}


@flow(name="dicvd-run-stored", log_prints=False, flow_run_name="{campaign}/{run}")
def run_stored(campaign: str, run: str, store_root: str | None = None, sets: dict | None = None,
               force: list[str] | None = None, start_at: str | None = None) -> dict:
    """Deployment entry point: one run of a campaign whose spec is already in the store."""
    from storage.store import default_root
    store = Store(store_root or default_root())
    spec = store.load_spec(campaign)
    # an unknown run, a bad parameter or a buffer too large is refused before any stage
    merged_params(spec, find_run(spec, run), sets, sizes=True)
    return run_flow(str(store.root), spec, run, sets=sets, force=force, start_at=start_at)
