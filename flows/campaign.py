"""The campaign flow: calibrate the rig once, then every run through the run flow.

    campaign.yaml ── validated before any work
        │
    calibrate ── once per campaign (a failure here stops the campaign: every run needs it)
        │
    run_flow(run) for each run ── a run that fails does not stop the others
        │
    spec.json ── stored with the campaign once its inputs were accepted (store_accepted_spec)
"""
from __future__ import annotations

from prefect import flow

from dicvd.errors import DicvdError
from flows.run import rig_runner, run_flow
from storage.store import Store
from tasks.prefect_env import spec_flow_run_name

#: stages that read the run's recorded inputs: a failure there means the spec's inputs were refused
INPUT_STAGES = ("acquire", "ingest")


class CampaignFailed(DicvdError):
    """Some runs of a campaign failed; the others were processed.

    ``states`` is the campaign flow's {run: {stage: state}}, ``failures`` one
    ``{"run", "stage", "message"}`` per failed run (stage None when it is not known).
    """

    def __init__(self, campaign: str, states: dict, failures: list[dict], n_runs: int):
        self.states, self.failures = states, failures
        rows = "\n".join(f"  {f['run']:<14} {f['stage'] or '?':<11} {f['message']}" for f in failures)
        super().__init__(f"campaign {campaign}: {len(failures)} of {n_runs} runs failed (the others were "
                         f"processed); run, stage, reason:\n{rows}\nfix these runs' inputs or parameters, then "
                         f"`dicvd run {campaign} RUN` (a run whose inputs were refused: `dicvd campaign run` again)")


def _failure(run: str, exc: BaseException) -> dict:
    msg = str(exc) if isinstance(exc, DicvdError) else f"internal error {type(exc).__name__}: {exc}"
    return {"run": run, "stage": getattr(exc, "dicvd_stage", None), "message": msg}


@flow(name="dicvd-campaign", log_prints=False, flow_run_name="{spec[campaign]}")
def campaign_flow(store_root: str, spec: dict, sets: dict | None = None,
                  force: list[str] | None = None, runs: list[str] | None = None) -> dict:
    """Process the runs of a validated campaign spec; returns {run: {stage: state}}.

    Every run is attempted; when some fail, :class:`CampaignFailed` is raised at the end with
    the states of all runs and the failed ones (run, stage, message), so the flow run ends
    ``Failed``, never ``Completed`` over a run that was not processed. A failed calibration
    raises at once: every run needs it.
    """
    rerun: set[str] = set()
    rig = rig_runner(Store(store_root), spec, sets, force, None, rerun)
    calibration = rig("calibrate")
    out = {"_rig": dict(rig.states)}
    names = runs or [r["name"] for r in spec["runs"]]
    failures = []
    for name in names:
        try:
            out[name] = run_flow(store_root, spec, name, sets=sets, force=force,
                                 calibration=calibration, rerun=sorted(rerun))
        except Exception as exc:   # noqa: BLE001 - the other runs go on; every failure is listed at the end
            failures.append(_failure(name, exc))
            out[name] = dict(getattr(exc, "dicvd_states", None) or {}) or {failures[-1]["stage"] or "run": "Failed"}
    if failures:
        raise CampaignFailed(spec["campaign"], out, failures, len(names))
    return out


def store_accepted_spec(store: Store, spec: dict, failures: list[dict] = ()) -> bool:
    """Keep the spec with the campaign, except the runs whose inputs were refused.

    A run that failed in an input stage (:data:`INPUT_STAGES`: its frames, DAQ or reference
    files were refused) keeps the entry of the stored spec, or is left out if it had none, so
    `dicvd ls` and `dicvd run` go on reading the inputs that were accepted. Runs that failed
    later (inputs fine, e.g. too few features) are stored: `dicvd run CAMPAIGN RUN --set ...`
    reruns them. Nothing is written when that leaves the stored spec as it is, or when no run
    was accepted and none is stored. Returns whether spec.json was written.
    """
    refused = {f["run"] for f in failures if f.get("stage") in INPUT_STAGES or f.get("stage") is None}
    try:
        old = store.load_spec(spec["campaign"])
    except DicvdError:
        old = None
    if not refused:
        merged = spec
    else:
        old_runs = {r["name"]: r for r in (old or {}).get("runs", [])}
        kept = []
        for r in spec["runs"]:
            if r["name"] not in refused:
                kept.append(r)
            elif r["name"] in old_runs:
                kept.append(old_runs[r["name"]])
        merged = {**spec, "runs": kept}
        if old is None and not any(r["name"] not in refused for r in spec["runs"]):
            return False
    if merged == old:
        return False
    store.save_spec(merged)
    return True


@flow(name="dicvd-campaign-spec", log_prints=False, flow_run_name=spec_flow_run_name)
def campaign_from_spec(spec_path: str, store_root: str | None = None, sets: dict | None = None,
                       force: list[str] | None = None, runs: list[str] | None = None) -> dict:
    """Deployment entry point: validate the spec file, process it, keep its accepted part with the campaign."""
    from dicvd.spec import load_spec
    from storage.store import default_root
    from tasks.stage import merged_params

    spec = load_spec(spec_path)
    for r in spec["runs"]:
        merged_params(spec, r, sets, sizes=True)
    store = Store(store_root or spec.get("store") or default_root())
    try:
        out = campaign_flow(str(store.root), spec, sets=sets, force=force, runs=runs)
    except CampaignFailed as exc:
        store_accepted_spec(store, spec, exc.failures)
        raise
    store_accepted_spec(store, spec)
    return out
