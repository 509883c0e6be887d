"""The ``dicvd`` command.

It sits on top of the layers (it starts flows), so it lives in ``flows/``. Prefect is imported only
after :func:`tasks.prefect_env.configure_prefect` has set its offline defaults for this store.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path

import click

from dicvd.errors import DicvdError


_ADOPTED: dict = {}     # {"api": URL} once a command took this store's running `dicvd server`


def _store(ctx_obj, spec: dict | None = None, adopt_server: bool = True):
    from storage.store import Store
    from tasks.prefect_env import configure_prefect

    root = ctx_obj.get("store") or os.environ.get("DICVD_STORE")
    if not root and spec and spec.get("store"):
        root = str(Path(spec["base"]) / spec["store"])
    root = Path(root or "./dicvd-store")
    existed = root.exists()
    store = Store(root)
    store.created_here = not existed   # a refusal before any work removes it again (_forget_new_store)
    if adopt_server and not os.environ.get("PREFECT_API_URL"):   # this store's `dicvd server` is up: use it
        from flows.server import running_api_url
        api = running_api_url(store.root)
        if api:
            os.environ["PREFECT_API_URL"] = _ADOPTED["api"] = api
    configure_prefect(store.root)
    return store


def _forget_new_store(store) -> None:
    """Remove a store this command created when it refuses before any work: a refused command
    leaves the disk as it was (only Prefect's home can be in it by then)."""
    import shutil
    if getattr(store, "created_here", False) and {p.name for p in store.root.iterdir()} <= {".prefect"}:
        shutil.rmtree(store.root, ignore_errors=True)


class _QuietUserErrors:
    """Logging filter: user errors (DicvdError) reach the console once, as the CLI's one line,
    not also as Prefect's task and flow failure tracebacks. The Prefect API still gets them."""

    def filter(self, record) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        msg = str(record.getMessage())
        if "Failed to write result" in msg and "No space left on device" in msg:
            return False   # a full store: the CLI's one line says so, naming the stage
        return not (isinstance(exc, DicvdError) or "DicvdError" in msg)


def _quiet_prefect_console() -> None:
    import logging
    from prefect.logging.handlers import PrefectConsoleHandler
    for logger in [logging.getLogger()] + [logging.getLogger(n) for n in logging.root.manager.loggerDict]:
        for h in getattr(logger, "handlers", []):
            if isinstance(h, PrefectConsoleHandler) and not any(isinstance(f, _QuietUserErrors) for f in h.filters):
                h.addFilter(_QuietUserErrors())


def _announce_prefect() -> None:
    """Quiet Prefect's console and, in local mode, start this command's temporary Prefect server,
    saying when it starts and when it is up (it takes 8-25 s). The server ends with the command,
    however the command ends (tasks.prefect_env)."""
    _quiet_prefect_console()
    from prefect.settings import PREFECT_API_URL
    if _ADOPTED.get("api") and PREFECT_API_URL.value() == _ADOPTED["api"]:
        click.echo(f"using this store's Prefect server {_ADOPTED['api'].removesuffix('/api')} "
                   "(dicvd server status)", err=True)
    if PREFECT_API_URL.value():
        return
    from tasks.prefect_env import start_local_server
    click.echo("starting Prefect's local server (temporary, 8-25 s; export PREFECT_API_URL "
               "to use a running one) ...", err=True)
    t0 = time.perf_counter()
    server = start_local_server()
    if server is not None:
        click.echo(f"Prefect's local server is up on {server.address} ({time.perf_counter() - t0:.1f} s)",
                   err=True)


def _fmt_bytes(n: int) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000


def _print_states(states: dict, indent=""):
    for name, state in states.items():
        if isinstance(state, dict):
            click.echo(f"{indent}{name}:")
            _print_states(state, indent + "  ")
        else:
            click.echo(f"{indent}  {name:<12} {state}")


class _Group(click.Group):
    """Turns DicvdError, and a full (or read-only) disk, into one line on stderr and exit code 2."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except DicvdError as e:
            click.echo(f"dicvd: error: {e}", err=True)
            ctx.exit(2)
        except OSError as e:
            # a stage write converts this itself (naming the stage); this catches the writes
            # around the stages: the campaign spec, Prefect's results and database under the store
            from storage.store import _disk_error, _free
            err = _disk_error(e)
            if err is None:
                raise
            root = Path((ctx.obj or {}).get("store") or os.environ.get("DICVD_STORE") or "./dicvd-store")
            click.echo(f"dicvd: error: {err.strerror or err} writing "
                       f"{err.filename or 'to the store'} (store {root.resolve()}, {_free(root)} free); "
                       f"the stages already published are kept -- free space there or choose another "
                       f"store (--store / DICVD_STORE)", err=True)
            ctx.exit(2)


@click.group(cls=_Group, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--store", type=click.Path(), default=None,
              help="Artifact store root (default: $DICVD_STORE or ./dicvd-store).")
@click.pass_context
def main(ctx, store):
    """dicvd: vehicle-dynamics measurements from machine-vision cameras, as a cached pipeline."""
    ctx.ensure_object(dict)["store"] = store


def _sets(spec: dict, sets: tuple[str, ...]) -> dict:
    """Parse --set items and check them (with the spec's own params) against every run."""
    from tasks import register_all
    register_all()
    from dicvd.spec import parse_set
    from tasks.stage import merged_params

    parsed = parse_set(sets)
    merged_params(spec, None, parsed)
    for r in spec["runs"]:
        merged_params(spec, r, parsed, sizes=True)   # and the buffers they size, from a frame header
    return parsed


@main.command("run")
@click.argument("campaign")
@click.argument("run")
@click.option("--stage", "stage_name", default=None, help="Start at this stage (upstream stages are read from the store).")
@click.option("--force", is_flag=True, help="Recompute the stage (or all stages) and everything downstream.")
@click.option("--set", "sets", multiple=True, metavar="STAGE.PARAM=VALUE",
              help="Override a stage parameter (VALUE is YAML), e.g. report.max_channels=3 or "
                   "'track.pose={sampling: {min_motion_px: 40}}'.")
@click.pass_obj
def run_cmd(obj, campaign, run, stage_name, force, sets):
    """Process RUN of CAMPAIGN (whose spec was processed before with `dicvd campaign run`)."""
    from storage.store import check_name
    check_name("campaign", campaign)
    check_name("run", run)
    store = _store(obj)
    spec = store.load_spec(campaign)
    run_spec = next((r for r in spec["runs"] if r["name"] == run), None)
    if run_spec is None:
        raise DicvdError(f"campaign {campaign!r} has no run {run!r}; runs: {[r['name'] for r in spec['runs']]}")
    from tasks import register_all
    register_all()
    from tasks.stage import REGISTRY
    if stage_name and stage_name not in REGISTRY:
        raise DicvdError(f"--stage {stage_name!r}: no such stage; stages are {sorted(REGISTRY)}")
    parsed = _sets(spec, sets)
    force_list = [stage_name] if (force and stage_name) else (sorted(REGISTRY) if force else [])
    from flows.run import run_flow
    _announce_prefect()
    t0 = time.perf_counter()
    from flows.campaign import _failure
    from flows.runstate import flow_run_id_hooks, record_run
    fr_ids, hooks = flow_run_id_hooks()      # the run's state.json (dicvd ls) names this flow run
    try:
        states = run_flow.with_options(**hooks)(str(store.root), spec, run, sets=parsed, force=force_list,
                                                start_at=stage_name)
        record_run(store.root, campaign, run, states, flow_run_id=(fr_ids or [None])[0])
    except Exception as exc:
        # the stage runner put the run and stage on the exception (tasks.stage.StageRunner):
        # say them, with the states so far and the calibration's warnings, as `campaign run` does
        failed = getattr(exc, "dicvd_stage", None)
        if failed is None:
            raise
        where = getattr(exc, "dicvd_run", run)
        if where == run:
            record_run(store.root, campaign, run, getattr(exc, "dicvd_states", None) or {}, _failure(run, exc),
                       flow_run_id=(fr_ids or [None])[0])
        _print_states({where: {**(getattr(exc, "dicvd_states", None) or {}), failed: "Failed"}})
        _echo_calibration_warnings(store, campaign)
        if not isinstance(exc, DicvdError):   # a bug: keep its traceback, after the named line
            click.echo(f"dicvd: error: {campaign}/{where}: stage {failed!r} failed with an internal error "
                       f"({type(exc).__name__}: {exc})", err=True)
            raise
        named = f"{campaign}/{where}: stage {failed!r}"
        raise DicvdError(str(exc) if str(exc).startswith(named) else f"{named} failed: {exc}") from None
    _print_states({run: states})
    _echo_calibration_warnings(store, campaign)
    click.echo(f"done in {time.perf_counter() - t0:.1f} s; artifacts in {store.run_dir(campaign, run)}")
    if store.campaign_page(campaign).exists():
        click.echo(f"the campaign page shows the runs as of its last writing; refresh it: dicvd report {campaign}")


@main.group("campaign", cls=_Group)
def campaign_grp():
    """Process whole campaigns from a campaign spec (YAML)."""


def _echo_calibration_warnings(store, campaign: str) -> None:
    """The calibration's warnings on the console (they are in quality.json too), computed or cached."""
    from storage.store import RIG_RUN
    p = store.stage_dir(campaign, RIG_RUN, "calibrate") / "summary.json"
    try:
        warnings = json.loads(p.read_text()).get("warnings", []) if p.exists() else []
    except (OSError, json.JSONDecodeError):
        warnings = []
    for w in warnings:
        click.echo(f"calibrate WARNING: {w}", err=True)
    if warnings:
        click.echo(f"  (dicvd --store {store.root} show {campaign} {RIG_RUN} calibrate)", err=True)


@campaign_grp.command("run")
@click.argument("spec_path", metavar="SPEC.yaml", type=click.Path())
@click.option("--run", "runs", multiple=True, help="Only these runs (repeatable).")
@click.option("--force", "force", multiple=True, metavar="STAGE", help="Recompute STAGE and downstream (repeatable; 'all' for every stage).")
@click.option("--set", "sets", multiple=True, metavar="STAGE.PARAM=VALUE",
              help="Override a stage parameter for every run (VALUE is YAML), e.g. ingest.chunk_frames=32 "
                   "or 'estimate.pose={threshold_px: 0.8}'.")
@click.option("--workers", type=int, default=None, metavar="N",
              help="Process the runs at once on a local Dask cluster of N worker processes (0: one after "
                   "the other in this process; default: the spec's execution.workers, else 0).")
@click.option("--dask", "dask_address", default=None, metavar="tcp://HOST:PORT",
              help="Process the runs on an existing Dask scheduler's workers (they need the store's path "
                   "and dicvd installed).")
@click.pass_obj
def campaign_run(obj, spec_path, runs, force, sets, workers=None, dask_address=None):
    """Validate SPEC.yaml, then process its rig and runs."""
    from dicvd.spec import load_spec
    spec = load_spec(spec_path)       # refuses a bad spec before any work
    if workers is not None and dask_address is not None:
        raise DicvdError("--workers and --dask: give one (a local cluster of N workers, or an existing scheduler)")
    from dicvd.spec import resolve_execution   # (flows.campaign would import Prefect before _store)
    try:   # the spec's execution section was checked with the spec: only the options can be wrong
        execution = resolve_execution(spec, {"workers": workers, "dask": dask_address})
    except DicvdError as e:
        raise DicvdError(str(e).replace("execution.workers", "--workers").replace("execution.dask", "--dask")) from None
    store = _store(obj, spec)         # Prefect's settings for this store, before Prefect is imported
    from tasks import register_all
    register_all()
    from tasks.stage import REGISTRY
    try:
        for r in runs:
            if r not in [x["name"] for x in spec["runs"]]:
                raise DicvdError(f"--run {r!r}: not in {spec_path}; runs: {[x['name'] for x in spec['runs']]}")
        for f in force:
            if f != "all" and f not in REGISTRY:
                raise DicvdError(f"--force {f!r}: no such stage; stages are {sorted(REGISTRY)}")
        parsed = _sets(spec, sets)
    except DicvdError:
        _forget_new_store(store)
        raise
    from flows.campaign import CampaignFailed, campaign_flow, store_accepted_spec
    _announce_prefect()
    t0 = time.perf_counter()
    # The spec is stored after processing, without the runs whose inputs were refused: a refused
    # spec leaves the stored one (what `dicvd ls` and `dicvd run` read) as it was.
    try:
        states = campaign_flow(str(store.root), spec, sets=parsed,
                               force=sorted(REGISTRY) if "all" in force else list(force),
                               runs=list(runs) or None, execution=execution)
    except CampaignFailed as exc:
        store_accepted_spec(store, spec, exc.failures)
        _print_states(exc.states)
        _echo_calibration_warnings(store, spec["campaign"])
        click.echo(f"campaign {spec['campaign']}: {len(exc.failures)} failed run(s) after "
                   f"{time.perf_counter() - t0:.1f} s; artifacts in {store.campaign_dir(spec['campaign'])}")
        click.echo(f"campaign page: {store.campaign_page(spec['campaign'])}")
        raise
    store_accepted_spec(store, spec)
    _print_states(states)
    _echo_calibration_warnings(store, spec["campaign"])
    click.echo(f"campaign {spec['campaign']} done in {time.perf_counter() - t0:.1f} s; "
               f"artifacts in {store.campaign_dir(spec['campaign'])}")
    click.echo(f"campaign page: {store.campaign_page(spec['campaign'])}")
    click.echo(f"browse: dicvd --store {store.root} ls {spec['campaign']}")


@main.command("report")
@click.argument("campaign")
@click.pass_obj
def report_cmd(obj, campaign):
    """Write CAMPAIGN's page (campaigns/CAMPAIGN/report.html in the store) from what the store holds:
    every run's state, table 5.1 across runs, trends, links to the run pages; and its Prefect artifacts."""
    from storage.store import check_name
    check_name("campaign", campaign)
    store = _store(obj)
    store.load_spec(campaign)          # an unknown campaign is refused naming the ones there are
    from tasks import register_all
    register_all()
    from flows.campaign import campaign_report_flow
    _announce_prefect()
    out = campaign_report_flow(str(store.root), campaign)
    for run, state in out["states"].items():
        click.echo(f"  {run:<14} {state}")
    click.echo(f"campaign page: {out['page']}\nopen it in a browser: {Path(out['page']).as_uri()}")


@main.group("server", cls=_Group)
def server_grp():
    """A Prefect server and a worker for this machine's deployments (logs and PIDs in <store>/.prefect)."""


@server_grp.command("start")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address the server listens on (0.0.0.0 or this machine's address: other machines' workers).")
@click.option("--port", type=int, default=lambda: int(os.environ.get("DICVD_PREFECT_PORT", "4200")),
              show_default="4200 or $DICVD_PREFECT_PORT")
@click.option("--api", default=None, metavar="URL",
              help="Start only a worker, polling this server (e.g. http://HOST:4200/api of another machine).")
@click.option("--limit", type=int, default=None, help="At most this many flow runs at once.")
@click.pass_obj
def server_start(obj, host, port, api, limit):
    """Start the server and a worker polling pool dicvd-local; returns once the worker polls."""
    from flows.server import start
    start(_store(obj, adopt_server=False).root, host=host, port=port, api=api, limit=limit, say=click.echo)


@server_grp.command("stop")
@click.pass_obj
def server_stop(obj):
    """Stop the worker, then the server (SIGTERM, SIGKILL after $DICVD_STOP_GRACE_S, 20 s); returns when both have ended."""
    from flows.server import stop
    if not stop(_store(obj, adopt_server=False).root, say=click.echo):
        raise DicvdError("a process did not end even after SIGKILL; its pid file is kept")


@server_grp.command("status")
@click.pass_context
def server_status(ctx):
    """Server, worker, deployments (schedules on or off) and the last flow runs; exit code 1 when not running."""
    from flows.server import status
    if not status(_store(ctx.obj, adopt_server=False).root, say=click.echo):
        ctx.exit(1)


@server_grp.command("env")
@click.pass_obj
def server_env(obj):
    """Shell exports that make `prefect` (deploy, deployment run) use this store's server, offline."""
    import shlex
    from flows.server import api_url_of, prefect_env
    store = _store(obj, adopt_server=False)
    for k, v in prefect_env(store.root, api_url_of(store.root)).items():
        click.echo(f"export {k}={shlex.quote(v)}")


@server_grp.command("schedule")
@click.argument("deployment", metavar="DEPLOYMENT")
@click.argument("switch", type=click.Choice(["on", "off"]))
@click.pass_obj
def server_schedule(obj, deployment, switch):
    """Switch DEPLOYMENT's schedule on or off: campaign (nightly, 02:00 UTC), watch (every 10 min), or FLOW/NAME."""
    from flows.server import set_schedule
    set_schedule(_store(obj, adopt_server=False).root, deployment, switch == "on", say=click.echo)


@main.command("ls")
@click.argument("campaign", required=False)
@click.argument("run", required=False)
@click.pass_obj
def ls_cmd(obj, campaign, run):
    """List campaigns, runs, or the stages of a run (status, cache state, timings, sizes).

    Every stored file is checked for presence and size (and rewritten ones by digest): a damaged
    stage shows as `damaged` with the files and frames affected. `dicvd verify` reads everything.
    """
    store = _store(obj)
    if campaign is None:
        from storage.store import RIG_RUN
        for c in store.campaigns():
            runs = [r for r in store.runs(c) if r != RIG_RUN]
            failed = [r for r in runs if ((store.run_state(c, r) or {}).get("state")) == "Failed"]
            click.echo(f"{c:<24} {len(runs)} runs" + (f", {len(failed)} failed: {', '.join(failed)}" if failed else ""))
        return
    runs = [run] if run else store.runs(campaign)
    click.echo(f"{'run':<14} {'stage':<11} {'status':<9} {'cache':<8} {'time_s':>8} {'size':>9}  finished")
    spec = None
    try:
        spec = store.load_spec(campaign)
    except DicvdError:
        pass
    damaged, legacy = [], []
    for r in runs:
        for s in store.stages(campaign, r):
            status = s.status
            if status == "complete":   # sizes of every file, digests of the files changed since
                chk = store.check_stage(campaign, r, s.stage, manifest=s.manifest)
                if not chk.ok:
                    status = "damaged"
                    damaged.append((r, s.stage, chk))
                elif chk.method == "legacy":
                    legacy.append(f"{r}/{s.stage}")
                elif (s.manifest.get("recording") or {}).get("status") == "partial":
                    status = "partial"   # an acquisition that stopped on an error: what was kept
            cache = _cache_state(store, spec, campaign, r, s) if status != "damaged" else "-"
            t = f"{s.duration_s:.2f}" if s.duration_s is not None else "-"
            click.echo(f"{r:<14} {s.stage:<11} {status:<9} {cache:<8} {t:>8} "
                       f"{_fmt_bytes(s.bytes):>9}  {s.finished or '-'}")
    _print_run_states(store, campaign, runs)
    _print_damage(campaign, damaged)
    if legacy:
        click.echo(f"\nunverified (written before per-file digests; file counts and sizes checked): "
                   f"{', '.join(legacy)} -- dicvd verify {campaign} checks their content")


def _print_run_states(store, campaign: str, runs: list[str]) -> None:
    """The runs whose last processing failed (their state.json), with the stage and the reason."""
    rows = [(r, st) for r in runs for st in [store.run_state(campaign, r)]
            if st and st.get("state") not in ("Completed", "Cached")]
    if not rows:
        return
    click.echo("\nfailed in their last processing (the stages above are what the store holds):")
    for r, st in rows:
        where = f"  at {st['stage']}" if st.get("stage") else ""
        click.echo(f"  {r:<14} {st.get('state', '?'):<10} {st.get('finished_utc') or '-'}{where}")
        if st.get("reason"):
            for ln in str(st["reason"]).splitlines():
                click.echo(f"      {ln}")


def _print_damage(campaign: str, damaged: list) -> None:
    """The damaged artifacts found, what they hold, and how each is recomputed (or why it cannot be)."""
    if not damaged:
        return
    from storage.store import RIG_RUN
    from tasks import register_all
    register_all()
    from tasks.stage import REGISTRY
    click.echo("\ndamaged (never used; a run recomputes them):")
    for r, stage, chk in damaged:
        for d in chk.damage[:8]:
            click.echo(f"  {r} {stage}: {d}")
        if len(chk.damage) > 8:
            click.echo(f"  {r} {stage}: and {len(chk.damage) - 8} more")
        sdef = REGISTRY.get(stage)
        if sdef is not None and sdef.external:
            click.echo(f"    recorded frames cannot be recomputed: restore the acquisition from a copy, "
                       f"or record the run again (dicvd acquire {campaign} {r} ...)")
        elif r == RIG_RUN:
            click.echo("    recomputed by the next dicvd campaign run SPEC.yaml")
        else:
            click.echo(f"    recomputed by the next dicvd run {campaign} {r}")


@main.command("verify")
@click.argument("campaign")
@click.argument("run", required=False)
@click.pass_obj
def verify_cmd(obj, campaign, run):
    """Check every stored file of CAMPAIGN (or of one RUN) against the digests in its manifests.

    Reads everything: one line per artifact (ok / legacy / damaged, with the files and the frames
    affected), then interrupted writes left on disk. Exit code 1 when anything is damaged.
    """
    store = _store(obj)
    runs = [run] if run else store.runs(campaign)
    click.echo(f"{'run':<14} {'stage':<11} {'result':<9} {'files':>6} {'size':>9}")
    damaged, n, read, t0 = [], 0, 0, time.perf_counter()
    debris, legacy = [], False
    for r in runs:
        for s in store.stages(campaign, r):
            n += 1
            if s.status != "complete":
                why = ("its manifest is unreadable" if s.status == "corrupt" else f"status {s.status}")
                click.echo(f"{r:<14} {s.stage:<11} {s.status:<9} {'-':>6} {'-':>9}")
                damaged.append((r, s.stage, None))
                click.echo(f"    {why}: recompute it")
                continue
            chk = store.check_stage(campaign, r, s.stage, full=True, manifest=s.manifest)
            read += chk.digested_bytes
            result = "DAMAGED" if not chk.ok else ("legacy" if chk.method == "legacy" else "ok")
            legacy = legacy or chk.method == "legacy"
            click.echo(f"{r:<14} {s.stage:<11} {result:<9} {chk.files:>6} {_fmt_bytes(chk.bytes):>9}")
            if not chk.ok:
                damaged.append((r, s.stage, chk))
        debris += [(r, d) for d in store.sweep_debris(campaign, r, remove=False)]
    _print_damage(campaign, [d for d in damaged if d[2] is not None])
    for r, d in debris:
        click.echo(f"debris: {r} {Path(d['path']).name} ({_fmt_bytes(d['bytes'])}): {d['why']}")
    dt = time.perf_counter() - t0
    if legacy:
        click.echo("legacy: written before per-file digests; checked against one digest per output "
                   "(a damaged one is found, not which of its files)")
    click.echo(f"\n{n - len(damaged)} of {n} artifacts intact, {len(damaged)} damaged; "
               f"{_fmt_bytes(read)} read and checked in {dt:.1f} s")
    if damaged:
        sys.exit(1)


def _cache_state(store, spec, campaign, run, info) -> str:
    """'fresh' if the stored fingerprint is what the current spec would compute, else 'stale'."""
    if spec is None or info.status != "complete":
        return "-"
    from tasks import register_all
    register_all()
    from storage.store import RIG_RUN
    from tasks.stage import REGISTRY, StageRunner, merged_params
    if info.stage not in REGISTRY:
        return "?"
    if REGISTRY[info.stage].external:
        return "recorded"
    run_spec = spec["rig"] if run == RIG_RUN else next((x for x in spec["runs"] if x["name"] == run), None)
    if run_spec is None:
        return "?"
    try:
        ov = merged_params(spec, run_spec if run != RIG_RUN else None, None)
        runner = StageRunner(store, campaign, run, run_spec, ov)
        inputs = {}
        for up in info.manifest["inputs"]:   # the inputs it was computed from, optional ones included
            up_run = RIG_RUN if REGISTRY[up].campaign_level else run
            inputs[up] = {"stage": up, "fingerprint": store.manifest(campaign, up_run, up)["fingerprint"]}
        fp, _, _ = runner.fingerprint(info.stage, inputs)
    except (DicvdError, OSError, KeyError):
        return "?"
    return "fresh" if fp == info.fingerprint else "stale"


@main.command("show")
@click.argument("campaign")
@click.argument("run")
@click.argument("stage_name", metavar="STAGE")
@click.option("--rows", default=5, show_default=True, help="Rows of each table to print.")
@click.option("--manifest", "with_manifest", is_flag=True, help="Also print the whole manifest (JSON).")
@click.pass_obj
def show_cmd(obj, campaign, run, stage_name, rows, with_manifest):
    """Print a stage's results readably (calibration, sync, ...), and the head of its tables."""
    from flows import show
    store = _store(obj)
    m = store.manifest(campaign, run, stage_name)
    d = store.stage_dir(campaign, run, stage_name)

    def doc(name):
        p = d / name
        if not p.exists():
            return None
        try:
            return json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise DicvdError(f"{p}: corrupted ({e}); rerun the stage: dicvd run {campaign} {run} "
                             f"--stage {stage_name} --force") from None

    took = m.get("timings", {}).get("duration_s") if isinstance(m.get("timings"), dict) else None
    click.echo(f"{campaign}/{run} {stage_name}: {m.get('status')}, version {m.get('version')}, fingerprint "
               f"{str(m.get('fingerprint'))[:12]}" + (f", {took:.2f} s" if took is not None else ""))
    click.echo(f"parameters: {json.dumps(m.get('params', {}))}")
    shown = {"manifest.json"}
    if stage_name == "calibrate":
        lines = show.format_calibrate(doc("calibration.json"), doc("quality.json"), doc("rig.json"),
                                      doc("summary.json"))
        shown |= {"calibration.json", "quality.json", "rig.json", "summary.json"}
    elif stage_name == "ingest":
        lines = show.format_ingest(doc("summary.json"), doc("sync.json"))
        shown |= {"summary.json", "sync.json"}
    else:
        lines = []
    for p in sorted(d.glob("*.json")):
        if p.name not in shown:
            lines += show.format_json_doc(p.name, doc(p.name))
    for ln in lines:
        click.echo(ln)
    from storage.tables import read_table
    import pandas as pd
    for p in sorted(d.rglob("*.parquet")):
        df = read_table(p)
        click.echo(f"\n{p.relative_to(d)}  ({len(df)} rows; units {df.attrs['units']})")
        with pd.option_context("display.width", 160, "display.max_columns", 20):
            click.echo(df.head(rows).to_string())
    if with_manifest:
        click.echo("\nmanifest.json:")
        click.echo(json.dumps(m, indent=2))


@main.command("demo")
@click.option("--data", "data_dir", type=click.Path(), default="./dicvd-demo",
              show_default=True, help="Where the simulated campaign's recordings are written.")
@click.option("--seed", default=0, show_default=True)
@click.pass_context
def demo_cmd(ctx, data_dir, seed):
    """Simulate a small test campaign and process it end to end."""
    from dicvd.sim.demo import write_demo_campaign
    data_dir = Path(data_dir)
    spec_path = data_dir / "campaign.yaml"
    if not spec_path.exists():
        click.echo(f"simulating the demo campaign into {data_dir} ...")
        t0 = time.perf_counter()
        write_demo_campaign(data_dir, seed=seed)
        click.echo(f"  written in {time.perf_counter() - t0:.1f} s")
    else:
        click.echo(f"using the simulated campaign in {data_dir} (delete it to simulate anew)")
    ctx.invoke(campaign_run, spec_path=str(spec_path), runs=(), force=(), sets=())
    store = _store(ctx.obj)
    from dicvd.spec import load_spec
    spec = load_spec(spec_path)
    click.echo(f"\ncampaign page (every run, table 5.1 across runs, links to the reports):\n"
               f"  {store.campaign_page(spec['campaign'])}")
    click.echo("\nreports:")
    for r in spec["runs"]:
        rep = store.stage_dir(spec["campaign"], r["name"], "report") / "report.html"
        click.echo(f"  {rep}")
    click.echo(f"\nnext: dicvd --store {store.root} ls {spec['campaign']}      (stages, cache state, timings)")
    click.echo(f"      dicvd --store {store.root} show {spec['campaign']} {spec['runs'][0]['name']} ingest")


@main.command("sim")
@click.argument("scenario")
@click.option("--out", "out_dir", type=click.Path(), required=True, help="Folder to write the recordings into.")
@click.option("--seed", default=0, show_default=True)
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Override a scenario parameter.")
def sim_cmd(scenario, out_dir, seed, sets):
    """Write a simulated run (images, DAQ, reference sensors, truth, campaign.yaml)."""
    import yaml
    from dicvd.sim.scenarios import SCENARIOS, write_scenario
    if scenario not in SCENARIOS:
        raise DicvdError(f"no scenario {scenario!r}; scenarios are {sorted(SCENARIOS)}")
    overrides = {}
    for item in sets:
        if "=" not in item:
            raise DicvdError(f"--set {item!r}: write it as key=value")
        k, v = item.split("=", 1)
        overrides[k] = yaml.safe_load(v)
    spec = write_scenario(scenario, Path(out_dir), seed=seed, overrides=overrides)
    click.echo(f"wrote {scenario} to {out_dir}; process it with: dicvd campaign run {spec}")


def _in_range(lo, hi, lo_open=False, unit=""):
    """A click callback refusing a value outside [lo, hi] ((lo, hi] with ``lo_open``) or not
    finite, as a DicvdError naming the option: checked while the command line is parsed, before
    any camera is opened (a camera would only refuse some of them, after opening)."""
    def check(ctx, param, value):
        if value is None:
            return value
        low_ok = value > lo if lo_open else value >= lo
        if not (math.isfinite(value) and low_ok and value <= hi):
            raise DicvdError(f"{param.opts[0]} {value!r}: must be {'>' if lo_open else '>='} {lo:g} and "
                             f"<= {hi:g}{unit}")
        return value
    return check


# ranges of the camera options of `dicvd acquire` / `dicvd live`
FRAMES_RANGE = _in_range(1, 100_000_000)
SECONDS_RANGE = _in_range(0, 7 * 86400, lo_open=True, unit=" s")
SIZE_RANGE = _in_range(1, 65535, unit=" px")             # GenICam Width/Height registers
FPS_RANGE = _in_range(0, 1e6, lo_open=True, unit=" Hz")
EXPOSURE_RANGE = _in_range(0, 1e8, lo_open=True, unit=" us")  # up to 100 s
GAIN_RANGE = _in_range(-100, 100, unit=" dB")
TIMEOUT_RANGE = _in_range(0, 86400, lo_open=True, unit=" s")


@main.command("acquire")
@click.argument("campaign", required=False)
@click.argument("run", required=False)
@click.option("--camera", "cameras", multiple=True, metavar="ID",
              help="GenICam device id (twice for a stereo pair: left, then right); default: the spec's.")
@click.option("--frames", "n_frames", type=int, default=None, callback=FRAMES_RANGE, help="Stop after this many frames per camera.")
@click.option("--seconds", type=float, default=None, callback=SECONDS_RANGE, help="Stop after this long (else: Ctrl-C).")
@click.option("--width", type=int, default=None, callback=SIZE_RANGE, help="Region of interest width (px).")
@click.option("--height", type=int, default=None, callback=SIZE_RANGE, help="Region of interest height (px).")
@click.option("--pixel-format", default="Mono8", show_default=True, type=click.Choice(["Mono8", "Mono16"]))
@click.option("--exposure-us", type=float, default=None, callback=EXPOSURE_RANGE)
@click.option("--gain-db", type=float, default=None, callback=GAIN_RANGE)
@click.option("--fps", type=float, default=None, callback=FPS_RANGE, help="Frame rate (free run) or software-trigger rate.")
@click.option("--trigger", default="free", show_default=True, type=click.Choice(["free", "software", "hardware"]))
@click.option("--trigger-source", default="Line0", show_default=True, help="Hardware trigger line.")
@click.option("--compressor", default="none", show_default=True, type=click.Choice(["none", "lz4", "zstd"]))
@click.option("--startup-timeout", "startup_timeout_s", type=float, default=10.0, callback=TIMEOUT_RANGE, show_default=True,
              metavar="S", help="Stop with a message when a camera sends no frame within S seconds of the "
              "start (with --trigger hardware: the first pulse must come within it).")
@click.option("--list", "list_only", is_flag=True, help="List the cameras Aravis finds and exit.")
@click.pass_obj
def acquire_cmd(obj, campaign, run, cameras, n_frames, seconds, width, height, pixel_format, exposure_us,
                gain_db, fps, trigger, trigger_source, compressor, startup_timeout_s, list_only):
    """Record RUN of CAMPAIGN from live cameras into the store (Ctrl-C stops and keeps the frames).

    The run then processes like a recorded one: `dicvd run CAMPAIGN RUN`.
    """
    from dicvd.ingest.aravis import CameraConfig, ctrl_c_stops, list_cameras
    from storage.store import check_name
    if list_only:
        for c in list_cameras(fake=True):
            click.echo(f"{c.device_id:<32} {c.vendor} {c.model} serial {c.serial} {c.address} ({c.protocol})")
        click.echo("open one with: dicvd acquire CAMPAIGN RUN --camera ID")
        return
    if not campaign or not run:
        raise DicvdError("acquire: give CAMPAIGN and RUN (or --list to see the cameras)")
    check_name("campaign", campaign)
    check_name("run", run)
    if n_frames is None and seconds is None and not sys.stdin.isatty():
        raise DicvdError("acquire: give --frames N or --seconds S (Ctrl-C needs a terminal)")
    store = _store(obj)
    from tasks import register_all
    register_all()
    from tasks.acquire import AcquireParams, record
    spec = _live_spec(store, campaign, run, cameras, fps)
    ids = {cam: src["camera"] for cam, src in next(r for r in spec["runs"] if r["name"] == run)["frames"].items()}
    config = CameraConfig(width_px=width, height_px=height, pixel_format=pixel_format, exposure_us=exposure_us,
                          gain_db=gain_db, frame_rate_hz=fps, trigger=trigger, trigger_source=trigger_source,
                          startup_timeout_s=startup_timeout_s)
    with ctrl_c_stops():  # from here to the saved spec, Ctrl-C stops the acquisition, never the bookkeeping
        click.echo(f"acquiring {ids} into {store.run_dir(campaign, run)} (Ctrl-C stops and keeps the frames) ...")
        summary = record(store, campaign, run, ids, config, n_frames=n_frames, seconds=seconds,
                         params=AcquireParams(compressor=compressor))
        store.save_spec(spec)
    click.echo(summary.report())
    _refuse_partial(store, campaign, run, summary)
    if not summary.ok:
        click.echo("WARNING: frames were lost or incomplete; they are listed in the acquire stage's "
                   f"acquisition.json (dicvd show {campaign} {run} acquire)")
    click.echo(f"next: dicvd run {campaign} {run}")


@main.command("live")
@click.argument("campaign")
@click.argument("run")
@click.option("--camera", "camera_id", required=True, metavar="ID", help="GenICam device id.")
@click.option("--rig", "rig_file", type=click.Path(), default=None,
              help="Rig file for K and the mount when the campaign has no calibration in the store.")
@click.option("--frames", "n_frames", type=int, default=None, callback=FRAMES_RANGE, help="Stop after this many frames.")
@click.option("--seconds", type=float, default=None, callback=SECONDS_RANGE, help="Stop after this long (else: Ctrl-C).")
@click.option("--width", type=int, default=None, callback=SIZE_RANGE)
@click.option("--height", type=int, default=None, callback=SIZE_RANGE)
@click.option("--exposure-us", type=float, default=None, callback=EXPOSURE_RANGE)
@click.option("--fps", type=float, default=None, callback=FPS_RANGE)
@click.option("--trigger", default="free", show_default=True, type=click.Choice(["free", "software", "hardware"]))
@click.option("--method", "methods", multiple=True, type=click.Choice(["planar", "pose"]),
              help="Estimators to run live (default: planar and pose).")
@click.option("--startup-timeout", "startup_timeout_s", type=float, default=10.0, callback=TIMEOUT_RANGE, show_default=True,
              metavar="S", help="Stop with a message when the camera sends no frame within S seconds.")
@click.pass_obj
def live_cmd(obj, campaign, run, camera_id, rig_file, n_frames, seconds, width, height, exposure_us, fps,
             trigger, methods, startup_timeout_s):
    """Record RUN from a live camera and print slip angle and speed as the frames arrive."""
    import threading
    from dicvd.ingest.aravis import CameraConfig, ctrl_c_stops
    from dicvd.sideslip.live import LiveSideslip, format_sample
    from storage.store import check_name
    check_name("campaign", campaign)
    check_name("run", run)
    if n_frames is None and seconds is None and not sys.stdin.isatty():
        raise DicvdError("live: give --frames N or --seconds S (Ctrl-C needs a terminal)")
    store = _store(obj)
    K, dist, mount = _live_intrinsics(store, campaign, rig_file)
    from tasks import register_all
    register_all()
    from tasks.acquire import record
    spec = _live_spec(store, campaign, run, (camera_id,), fps)
    live = LiveSideslip(K, dist, mount, methods or ("planar", "pose"))
    t0 = []

    def on_frame(cam, image, frame_id, t_dev_ns):
        if not t0:
            t0.append(t_dev_ns)
        live.offer(image, (t_dev_ns - t0[0]) * 1e-9)

    stop = threading.Event()
    worker = threading.Thread(target=live.run, args=(stop, lambda m, row: click.echo(format_sample(m, row))),
                              name="dicvd-live", daemon=True)
    worker.start()
    config = CameraConfig(width_px=width, height_px=height, exposure_us=exposure_us, frame_rate_hz=fps,
                          trigger=trigger, startup_timeout_s=startup_timeout_s)
    with ctrl_c_stops():  # a Ctrl-C up to the saved spec stops the acquisition, never the bookkeeping
        try:
            summary = record(store, campaign, run, {"left": camera_id}, config, n_frames=n_frames,
                             seconds=seconds, progress=False, on_frame=on_frame)
        finally:
            stop.set()
            worker.join(timeout=30)
        store.save_spec(spec)
    click.echo(summary.report())
    _refuse_partial(store, campaign, run, summary)
    click.echo(f"live estimates on {live.n_offered - live.n_skipped} of {live.n_offered} frames "
               f"({live.n_skipped} skipped while the estimators were busy; all frames recorded)")
    click.echo(f"next: dicvd run {campaign} {run}")


def _refuse_partial(store, campaign, run, summary) -> None:
    """An acquisition that stopped on an error was published as a partial recording: say so as
    the command's error (rc 2), naming what was kept and where."""
    if summary.error:
        raise DicvdError(f"acquire {campaign}/{run}: stopped on an error ({summary.error}); the "
                         f"{summary.frames_kept} frames written before it are kept and published as a "
                         f"partial recording in {store.stage_dir(campaign, run, 'acquire')} (marked "
                         f"partial in its manifest); process them with: dicvd run {campaign} {run}")


def _live_intrinsics(store, campaign, rig_file):
    """K, dist and mount for live estimates: the campaign's calibration, else the rig file."""
    import json
    import numpy as np
    from storage.store import RIG_RUN
    cal_dir = store.stage_dir(campaign, RIG_RUN, "calibrate") if campaign in store.campaigns() else None
    if cal_dir is not None and (cal_dir / "calibration.json").exists() and not rig_file:
        from dicvd.calib.io import load_calibration
        cal = load_calibration(cal_dir / "calibration.json")
        cal = getattr(cal, "left", cal)
        mount = json.loads((cal_dir / "rig.json").read_text())["mount"]
        if mount:
            return np.asarray(cal.K), np.asarray(cal.dist), mount
    if not rig_file:
        raise DicvdError(f"live: campaign {campaign!r} has no calibration and mount in the store; "
                         "give --rig RIGFILE (camera K or lens + pixel size, and the mount)")
    from dicvd.rig import load_rig
    rig = load_rig(rig_file)
    cam = rig.cameras["left"] if "left" in rig.cameras else next(iter(rig.cameras.values()))
    return cam.K_array, np.asarray(cam.dist or [0.0] * 5, float), {
        "height_mm": rig.mount.height_mm, "rpy_deg": list(rig.mount.rpy_deg)}


def _live_spec(store, campaign, run, cameras, fps) -> dict:
    """The campaign's stored spec with RUN as a live run (created if new): what `dicvd run` reads."""
    try:
        spec = store.load_spec(campaign)
    except DicvdError:
        spec = {"campaign": campaign, "description": "live acquisitions", "base": str(Path.cwd()),
                "store": None, "rig": {}, "defaults": {}, "runs": []}
    entry = next((r for r in spec["runs"] if r["name"] == run), None)
    if entry is not None and not cameras:
        if not all("camera" in src for src in entry["frames"].values()):
            raise DicvdError(f"run {run!r} of campaign {campaign!r} is a recorded run; give --camera ID")
        return spec
    if not cameras:
        raise DicvdError(f"run {run!r} is not in campaign {campaign!r}'s spec; give --camera ID (dicvd acquire --list)")
    if len(cameras) > 2:
        raise DicvdError("acquire: at most two --camera (left, right)")
    frames = {name: {"camera": cid} for name, cid in zip(("left", "right"), cameras)}
    new = {"name": run, "frames": frames, "fps": fps, "notes": "live acquisition", "reference": {},
           "measurements": {}, "params": {}}
    spec["runs"] = [r for r in spec["runs"] if r["name"] != run] + [new]
    return spec


@main.command("export")
@click.argument("campaign")
@click.argument("run")
@click.argument("stage_name", metavar="STAGE", type=click.Choice(["stereo", "profile"]))
@click.option("--sample", "sample", type=int, default=None,
              help="stereo: sample index (samples.parquet's 'sample').")
@click.option("--ply", "ply_path", type=click.Path(dir_okay=False), default=None,
              help="PLY file to write (stereo: the sample's cloud; profile: the grid's measured nodes, mm).")
@click.option("--crg", "crg_file", type=click.Path(dir_okay=False), default=None,
              help="profile: OpenCRG file of the detrended terrain grid (for vehicle-simulation tools).")
@click.option("--parquet", "parquet_file", type=click.Path(dir_okay=False), default=None,
              help="profile: Parquet table of the longitudinal profiles.")
@click.option("--step-mm", "step_mm", type=float, default=None,
              help="profile: average the grid to this step (a whole multiple of its own) for --crg / --ply.")
@click.pass_obj
def export_cmd(obj, campaign, run, stage_name, sample, ply_path, crg_file, parquet_file, step_mm):
    """Export a stage's results to files other tools read: stereo --sample N --ply FILE (one sample's
    point cloud, valid points, grey as colour, mm); profile --crg / --ply / --parquet FILE."""
    if stage_name == "stereo":
        if sample is None or ply_path is None or crg_file or parquet_file or step_mm is not None:
            raise DicvdError("dicvd export ... stereo: give --sample N and --ply FILE (and nothing else)")
        from tasks.terrain_stereo import export_ply
        r = export_ply(_store(obj), campaign, run, sample, ply_path)
        click.echo(f"{campaign}/{run} stereo sample {sample} (frame {r['frame']}, t = {r['t_s']:.4f} s): "
                   f"{r['points']} points -> {r['path']}")
        return
    if sample is not None:
        raise DicvdError("dicvd export ... profile: --sample is for the stereo stage")
    from tasks import register_all
    from tasks.terrain_profile import export_profile
    register_all()
    for line in export_profile(_store(obj), campaign, run, crg=crg_file, ply=ply_path, parquet=parquet_file,
                               step_mm=step_mm):
        click.echo(line)


@main.command("rig")
@click.argument("rigfile", type=click.Path())
def rig_cmd(rigfile):
    """Print the rig design figures of RIGFILE (depth of field, resolution, maximum speed, footprint)."""
    from dicvd.rig import format_rig_report, load_rig, rig_report
    click.echo(format_rig_report(rig_report(load_rig(rigfile))))


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
