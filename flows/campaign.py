"""The campaign flow: calibrate the rig once, then every run through the run flow.

    campaign.yaml ── validated before any work
        │
    calibrate ── once per campaign (a failure here stops the campaign: every run needs it)
        │
    run_flow(run) for each run ── a run that fails does not stop the others
        │                         in this process one after the other, or on Dask workers at once
        │
    campaign_report ── campaigns/<campaign>/report.html: every run's state, table 5.1 across runs, trends
        │
    spec.json ── stored with the campaign once its inputs were accepted (store_accepted_spec)

Execution (the spec's ``execution:`` section, ``dicvd campaign run --workers N / --dask ADDRESS``):
without workers the runs go through this process one after the other. With them, each run is one
Prefect task (:func:`run_on_worker`) submitted through prefect-dask's ``DaskTaskRunner`` to a local
cluster of N worker processes, or to an existing scheduler; the task calls the run flow, so the run
is still a flow run of its own (a child of the campaign's) with its stage tasks, all executed in the
worker's process. Whole runs are distributed, not stages or frames: a Prefect task on Dask costs
0.2-0.4 s (bench/bench_campaign_dask.py), a stage's Prefect task in-process 5-12 ms. Workers need
the store's path and the package, nothing else: stage inputs and outputs are in the store, the
task's arguments are the spec and small references. The calibration is computed here before any
run is submitted, so no two workers ever write one stage (each run's stages are its own; the
store's stage locks back that up).
"""
from __future__ import annotations

import os
import uuid
from contextlib import contextmanager

from prefect import flow, task

from dicvd.errors import DicvdError, TransientError
from dicvd.spec import resolve_execution   # pure: the CLI checks the options before Prefect is imported
from flows.run import rig_runner, run_flow
from flows.runstate import record_run
from storage.store import Store
from tasks.campaign_report import write_campaign_page
from tasks.prefect_env import note_task_run, spec_flow_run_name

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
    return {"run": run, "stage": getattr(exc, "dicvd_stage", None), "message": msg,
            "passing": isinstance(exc, TransientError)}   # a busy lock, a file being copied: the watcher retries


def _failed_states(exc: BaseException, failure: dict) -> dict:
    return dict(getattr(exc, "dicvd_states", None) or {}) or {failure["stage"] or "run": "Failed"}


def distributed(ex: dict) -> bool:
    return bool(ex.get("dask") or ex.get("workers"))


@flow(name="dicvd-campaign", log_prints=False, flow_run_name="{spec[campaign]}")
def campaign_flow(store_root: str, spec: dict, sets: dict | None = None,
                  force: list[str] | None = None, runs: list[str] | None = None,
                  execution: dict | None = None) -> dict:
    """Process the runs of a validated campaign spec; returns {run: {stage: state}}.

    Every run is attempted; when some fail, :class:`CampaignFailed` is raised at the end with
    the states of all runs and the failed ones (run, stage, message), so the flow run ends
    ``Failed``, never ``Completed`` over a run that was not processed. A failed calibration
    raises at once: every run needs it. ``execution`` overrides the spec's ``execution:``
    (``{"workers": N}`` or ``{"dask": "tcp://HOST:PORT"}``; see :func:`resolve_execution`):
    the runs then go to Dask workers, at once, with the same results, caching and failures.
    """
    ex = resolve_execution(spec, execution)
    rerun: set[str] = set()
    rig = rig_runner(Store(store_root), spec, sets, force, None, rerun)
    names = list(dict.fromkeys(runs or [r["name"] for r in spec["runs"]]))   # each run once
    try:
        calibration = rig("calibrate")
    except Exception as exc:   # every run needs it: each run's record says so (dicvd ls, campaign page)
        for name in names:
            record_run(store_root, spec["campaign"], name, {}, _failure(name, exc))
        raise
    out = {"_rig": dict(rig.states)}
    failures = []
    if distributed(ex):
        for name, (states, failure) in _runs_on_dask(ex, store_root, spec, names, sets, force,
                                                     calibration, sorted(rerun)).items():
            out[name] = states
            if failure is not None:
                failures.append(failure)
    else:
        for name in names:
            try:
                out[name] = run_flow(store_root, spec, name, sets=sets, force=force,
                                     calibration=calibration, rerun=sorted(rerun))
            except Exception as exc:   # noqa: BLE001 - the other runs go on; every failure is listed at the end
                failures.append(_failure(name, exc))
                out[name] = _failed_states(exc, failures[-1])
    failed = {f["run"]: f for f in failures}
    for name in names:     # each run's state.json: dicvd ls, the campaign page
        record_run(store_root, spec["campaign"], name, out[name], failed.get(name))
    # the campaign page, failed runs with their reasons included (tasks/campaign_report.py)
    write_campaign_page(store_root, spec["campaign"], spec, out, failures)
    if failures:
        raise CampaignFailed(spec["campaign"], out, failures, len(names))
    return out


# --- runs on Dask workers ------------------------------------------------------------------------

class RunFailed(DicvdError):
    """A run processed on a Dask worker failed: ``failure`` {run, stage, message} and its
    ``states``. Picklable whatever the original exception was (it crosses to the client)."""

    def __init__(self, failure: dict, states: dict):
        super().__init__(failure["message"])
        self.failure, self.states = failure, states

    def __reduce__(self):
        return (RunFailed, (self.failure, self.states))


@task(name="dicvd-run-on-worker", task_run_name="{run}", persist_result=False, retries=0)
def run_on_worker(store_root: str, spec: dict, run: str, sets: dict | None, force: list[str] | None,
                  calibration: dict, rerun: list[str], console_topic: str, progress: bool) -> dict:
    """One run on a Dask worker: the run flow, its console lines sent to the campaign's client.

    Returns {"states", "task_runs"} (the stage task runs, so the command's local Prefect server is
    stopped only once it has recorded them); a failed run raises :class:`RunFailed`.
    """
    from tasks import prefect_env
    from tasks.stage import worker_console
    _quiet_worker_console()
    before = set(prefect_env._task_runs)
    try:
        with worker_console(console_topic, progress):
            try:
                states = run_flow(store_root, spec, run, sets=sets, force=force,
                                  calibration=calibration, rerun=rerun)
            except Exception as exc:   # noqa: BLE001 - reported to the campaign, which lists it
                failure = _failure(run, exc)
                raise RunFailed(failure, _failed_states(exc, failure)) from None
        return {"states": states,
                "task_runs": {k: v for k, v in prefect_env._task_runs.items() if k not in before}}
    finally:
        prefect_env._drain_clients()   # this worker's events reach the server before the run is done


class _QuietRunFailures:
    """Logging filter on a worker: a failed run is listed by the campaign (run, stage, reason), not
    also logged by every worker as a failed task; the events still being sent when a run ends
    are not news either."""

    def filter(self, record) -> bool:
        msg = str(record.getMessage())
        return "RunFailed" not in msg and not msg.startswith("Still processing items")


def _quiet_worker_console() -> None:
    """Dask's and Prefect's console on a worker as on the command: warnings only, user errors
    once (the campaign lists them), not as tracebacks of every worker."""
    import logging
    from prefect.logging.handlers import PrefectConsoleHandler
    logging.getLogger("distributed").setLevel(logging.WARNING)
    from flows.cli import _quiet_prefect_console
    _quiet_prefect_console()
    for logger in [logging.getLogger()] + [logging.getLogger(n) for n in logging.root.manager.loggerDict]:
        for h in getattr(logger, "handlers", []):
            if isinstance(h, PrefectConsoleHandler) and not any(isinstance(f, _QuietRunFailures) for f in h.filters):
                h.addFilter(_QuietRunFailures())


def dask_task_runner(ex: dict):
    """prefect-dask's task runner for ``ex``: the scheduler at ``dask``, or a local cluster of
    ``workers`` processes on 127.0.0.1 with ``threads_per_worker`` threads each (its HTTP server on
    a free port: a fixed one may be taken by another cluster)."""
    from prefect_dask import DaskTaskRunner
    if ex.get("dask"):
        return DaskTaskRunner(address=ex["dask"])
    return DaskTaskRunner(cluster_kwargs={
        "n_workers": ex["workers"], "threads_per_worker": ex["threads_per_worker"], "processes": True,
        "host": "127.0.0.1", "dashboard_address": ":0"})


def _runs_on_dask(ex: dict, store_root: str, spec: dict, names: list[str], sets, force, calibration,
                  rerun: list[str]) -> dict:
    """Submit every run to Dask at once; {run: (states, failure or None)} once all have ended."""
    import logging
    from tasks import prefect_env
    from tasks.stage import console, progress_enabled
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")   # local workers inherit it
    logging.getLogger("distributed").setLevel(logging.WARNING)
    topic = f"dicvd-console-{uuid.uuid4().hex[:12]}"   # this campaign's lines only
    where = ex["dask"] or f"a local Dask cluster of {ex['workers']} worker(s)"
    runner = dask_task_runner(ex)
    results: dict = {}
    # a local worker still ending its Python 4 s after the campaign is done is killed by its nanny:
    # the runs are complete and their events sent (run_on_worker drains them), so that is no news
    logging.getLogger("distributed.nanny").setLevel(logging.ERROR)
    with _api_url_for_workers(), runner:
        try:
            client = runner.client
        except Exception as exc:   # noqa: BLE001 - OSError, TimeoutError, ValueError from distributed
            raise DicvdError(f"execution: could not reach {where}: {type(exc).__name__}: {exc}; "
                             f"start the scheduler (dask scheduler --host HOST) or check the address") from None
        client.subscribe_topic(topic, lambda event: console(str(event[1])))
        console(f"campaign {spec['campaign']}: {len(names)} run(s) on {where}")
        futures = {name: runner.submit(run_on_worker, parameters=dict(
            store_root=store_root, spec=spec, run=name, sets=sets, force=force, calibration=calibration,
            rerun=rerun, console_topic=topic, progress=progress_enabled())) for name in names}
        for name, fut in futures.items():
            try:
                res = fut.result()
            except RunFailed as exc:
                results[name] = (exc.states, exc.failure)
            except Exception as exc:   # noqa: BLE001 - the worker died, the scheduler went away...
                failure = _lost_run(Store(store_root), spec["campaign"], name, exc)
                results[name] = ({failure["stage"]: "Failed"}, failure)
                _crashed(fut.task_run_id, failure["message"])
            else:
                # the worker's stage task runs: the command's local server waits until it recorded them
                prefect_env._task_runs.update({k: tuple(v) for k, v in res.get("task_runs", {}).items()})
                results[name] = (res["states"], None)
            final = getattr(fut, "_final_state", None)
            if final is not None:
                note_task_run(final)
    return results


@contextmanager
def _api_url_for_workers():
    """Prefect settings the workers get (prefect-dask sends the submitting context's): the URL of
    this command's local Prefect server. Its clients here find it without one, but a worker
    without a URL would start a server of its own on the same database."""
    from prefect.settings import PREFECT_API_URL, temporary_settings
    if PREFECT_API_URL.value():
        yield
        return
    from prefect.server.api.server import SubprocessASGIServer
    server = SubprocessASGIServer._instances.get(None)
    if server is None or not getattr(server, "running", False):
        yield
        return
    with temporary_settings({PREFECT_API_URL: server.api_url}):
        yield


def _crashed(task_run_id, message: str) -> None:
    """The run's task run ends ``Crashed`` in Prefect (nobody else will say: its worker is gone)."""
    try:
        from prefect.client.orchestration import get_client
        from prefect.states import Crashed
        with get_client(sync_client=True) as client:
            client.set_task_run_state(task_run_id, Crashed(message=message[:500]), force=True)
    except Exception:   # noqa: BLE001 - Prefect's history only; the campaign's listing says it
        pass


def _lost_run(store: Store, campaign: str, run: str, exc: BaseException) -> dict:
    """A run whose worker died (or whose scheduler went away): what was being written is left
    unpublished, as by a killed process; the next run of it removes that and goes on."""
    import distributed
    try:
        stages = sorted({d["stage"] for d in store.sweep_debris(campaign, run, remove=False)})
    except OSError:
        stages = []
    if isinstance(exc, distributed.KilledWorker):
        why = "the Dask worker processing it died"
    elif isinstance(exc, (ImportError, AttributeError)):
        why = "a Dask worker could not load the dicvd code (install the package on every worker)"
    else:
        why = "it was lost on Dask"
    left = (f"{', '.join(stages)} left unpublished, the previous version kept" if stages
            else "nothing was left half-written")
    return {"run": run, "stage": stages[0] if stages else "worker", "lost": True,
            "message": f"{why} ({type(exc).__name__}: {str(exc)[:300]}); {left}; "
                       f"`dicvd campaign run SPEC.yaml --run {run}` resumes it"}


@flow(name="dicvd-campaign-report", log_prints=False, flow_run_name="{campaign}/report")
def campaign_report_flow(store_root: str, campaign: str) -> dict:
    """`dicvd report CAMPAIGN`: the campaign page and artifacts from what the store holds now."""
    return write_campaign_page(store_root, campaign)


def store_accepted_spec(store: Store, spec: dict, failures: list[dict] = ()) -> bool:
    """Keep the spec with the campaign, except the runs whose inputs were refused.

    A run that failed in an input stage (:data:`INPUT_STAGES`: its frames, DAQ or reference
    files were refused) keeps the entry of the stored spec, or is left out if it had none, so
    `dicvd ls` and `dicvd run` go on reading the inputs that were accepted. Runs that failed
    later (inputs fine, e.g. too few features) are stored: `dicvd run CAMPAIGN RUN --set ...`
    reruns them. Nothing is written when that leaves the stored spec as it is, or when no run
    was accepted and none is stored. Returns whether spec.json was written.
    """
    refused = {f["run"] for f in failures if (f.get("stage") in INPUT_STAGES or f.get("stage") is None)
               and not f.get("lost")}   # a run lost with its Dask worker: its inputs were not refused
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
