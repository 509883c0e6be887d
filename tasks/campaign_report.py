"""campaign_report: the campaign page (``campaigns/<campaign>/report.html``) and the campaign's
Prefect artifacts.

The last step of the campaign flow, and `dicvd report CAMPAIGN`. It reads what the store holds of
every run of the campaign's spec into :class:`dicvd.campaign_report.RunSummary` records and
writes the page :mod:`dicvd.campaign_report` builds from them.

It is not a cached stage: it shows each run's state as it is now (a run that failed, one whose
results went stale), which changes without any input of its own changing, and it costs little
(small tables, a few plots), so it is rebuilt whenever it is called.

A run's state comes from its ``state.json`` (written by the campaign flow) when there is one, else
from this flow run's outcome, else from the stage manifests: complete, and each stage computed
from the versions of its inputs now stored (else ``Stale``, naming the stage).
"""
from __future__ import annotations

import dataclasses
import json
import re
import time
from pathlib import Path

from prefect import task
from prefect.cache_policies import NO_CACHE

from dicvd.campaign_report import RunSummary, campaign_html, campaign_markdown, campaign_sections, runs_table, \
    sideslip_table, table_5_1_across_runs
from dicvd.errors import DicvdError
from dicvd.report import Link
from storage.store import RIG_RUN, Store
from storage.tables import read_table
from tasks.prefect_env import note_task_run
from tasks.stage import library_versions

#: branch ends other than side-slip's compare: their summary's numbers are key figures on the page
OTHER_BRANCH_ENDS = ("compare_slip", "register", "profile")
OK = ("Completed", "Cached")


def _now_utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def stored_state(store: Store, campaign: str, run: str, infos: dict, rig_fps: dict) -> dict:
    """The run's state from its stage manifests alone: {state, reason, stage, finished_utc}.

    ``infos``: {stage: StageInfo} of the run; ``rig_fps``: {stage: fingerprint} of the campaign
    level stages (calibrate).
    """
    if not infos:
        return {"state": "Not processed", "reason": "nothing in the store for this run", "stage": None,
                "finished_utc": None}
    for name, info in infos.items():
        if info.status != "complete":
            return {"state": "Incomplete", "reason": f"stage {name!r} is {info.status} in the store",
                    "stage": name, "finished_utc": info.finished}
    current = {**rig_fps, **{n: i.fingerprint for n, i in infos.items()}}
    for name, info in infos.items():
        for up, fp in (info.manifest.get("inputs") or {}).items():
            if current.get(up) != fp:
                why = "no longer in the store" if up not in current else "stored now is a later version"
                return {"state": "Stale", "stage": name, "finished_utc": info.finished,
                        "reason": f"{name} was computed from another {up} (the {up} {why}); "
                                  f"rerun: dicvd run {campaign} {run}"}
    if "report" not in infos:
        return {"state": "Incomplete", "stage": "report", "finished_utc": None,
                "reason": f"no report in the store (stored: {', '.join(infos)}); rerun: dicvd run {campaign} {run}"}
    partial = (infos["acquire"].manifest.get("recording") or {}).get("status") == "partial" \
        if "acquire" in infos else False
    return {"state": "Completed", "stage": None, "finished_utc": infos["report"].finished,
            "reason": "a partial recording (the acquisition stopped on an error; see dicvd show "
                      f"{campaign} {run} acquire)" if partial else ""}


def run_state(store: Store, campaign: str, run: str, infos: dict, rig_fps: dict,
              flow_states: dict | None = None, failure: dict | None = None) -> dict:
    """{state, reason, stage, finished_utc}: state.json, else this flow run's outcome, else the store's."""
    stored = stored_state(store, campaign, run, infos, rig_fps)
    s = store.run_state(campaign, run)      # the campaign flow's record of the run's last processing
    if isinstance(s, dict) and s.get("state"):
        state = {"state": str(s["state"]), "reason": str(s.get("reason") or ""), "stage": s.get("stage"),
                 "finished_utc": s.get("finished_utc")}
        if state["state"] in OK and stored["state"] != "Completed":
            # the store changed since (a stage removed, recomputed by hand): never `Completed` over that
            stored["reason"] = f"{stored['reason']} (state.json: {state['state']} at {state['finished_utc']})"
            return stored
        return state
    if failure is not None:
        return {"state": "Failed", "reason": failure.get("message", ""), "stage": failure.get("stage"),
                "finished_utc": _now_utc()}
    if flow_states and stored["state"] == "Completed" and all(v in OK for v in flow_states.values()):
        stored["state"] = "Completed" if "Completed" in flow_states.values() else "Cached"
    return stored


def _scalars(summary: dict, prefix: str) -> dict:
    """The numbers (and short words) of a stage summary, as key figures ``<prefix> <key>``."""
    out = {}
    for k, v in (summary or {}).items():
        if isinstance(v, bool) or (isinstance(v, str) and len(v) <= 24):
            out[f"{prefix} {k}"] = str(v)
        elif isinstance(v, (int, float)):
            out[f"{prefix} {k}"] = v
    return out


def gather_run(store: Store, campaign: str, run_spec: dict, rig_fps: dict, flow_states: dict | None = None,
               failure: dict | None = None) -> RunSummary:
    """What the campaign page shows of one run, read from the store."""
    name = run_spec["name"]
    base = f"runs/{name}"
    meas = tuple((run_spec.get("measurements") or {}).keys())
    try:
        infos = ({s.stage: s for s in store.stages(campaign, name)}
                 if store.run_dir(campaign, name).is_dir() else {})
        st = run_state(store, campaign, name, infos, rig_fps, flow_states, failure)
        page = store.stage_dir(campaign, name, "report") / "report.html"
        plots = tuple(Link(f"{stage}/{png.stem}", f"{base}/stages/{stage}/{png.name}")
                      for stage in infos for png in sorted(store.stage_dir(campaign, name, stage).glob("*.png")))
        cmp_dir = store.stage_dir(campaign, name, "compare")
        comparison = read_table(cmp_dir / "comparison.parquet") if "compare" in infos and \
            (cmp_dir / "comparison.parquet").exists() else None
        truth = read_table(cmp_dir / "truth_errors.parquet") if "compare" in infos and \
            (cmp_dir / "truth_errors.parquet").exists() else None
        figures = {}
        for stage in OTHER_BRANCH_ENDS:
            if stage in infos:
                figures.update(_scalars(_read_json(store.stage_dir(campaign, name, stage) / "summary.json"), stage))
        ingest = _read_json(store.stage_dir(campaign, name, "ingest") / "summary.json") if "ingest" in infos else None
        frames = max((c.get("frames", 0) for c in (ingest or {}).get("cameras", {}).values()), default=None)
        return RunSummary(name, st["state"], reason=st["reason"], stage=st["stage"], finished_utc=st["finished_utc"],
                          measurements=meas, page=f"{base}/stages/report/report.html" if page.exists() else None,
                          plots=plots, figures=figures, comparison=comparison, truth_errors=truth,
                          durations_s={s: i.duration_s for s, i in infos.items() if i.duration_s is not None},
                          frames=frames, notes=run_spec.get("notes", ""))
    except (DicvdError, OSError, ValueError) as e:   # a damaged store: the run is shown so, the others go on
        return RunSummary(name, "Unreadable", reason=f"{type(e).__name__}: {e}" if not isinstance(e, DicvdError)
                          else str(e), measurements=meas)


def _calibration(store: Store, campaign: str) -> dict | None:
    d = store.stage_dir(campaign, RIG_RUN, "calibrate")
    s = _read_json(d / "summary.json")
    if not s:
        return None
    keys = ("source", "kind", "n_views", "rms_px", "fx_px", "fy_px", "cx_px", "cy_px", "baseline_mm")
    items = {k: s[k] for k in keys if k in s}
    items["warnings"] = "; ".join(s.get("warnings") or []) or "none"
    for png in sorted(d.glob("*.png")):
        items[f"plot {png.stem}"] = Link(f"plot {png.stem}", f"runs/{RIG_RUN}/stages/calibrate/{png.name}")
    return items


def _recorded_versions(store: Store, campaign: str, runs: list[str]) -> dict:
    out: dict = {}
    for run in [RIG_RUN] + runs:
        try:
            infos = store.stages(campaign, run) if store.run_dir(campaign, run).is_dir() else []
        except DicvdError:
            continue
        for info in infos:
            for lib, v in (info.manifest.get("libraries") or {}).items():
                out.setdefault(lib, {}).setdefault(v, 0)
                out[lib][v] += 1
    return out


def build_campaign_page(store: Store, campaign: str, spec: dict | None = None, flow_states: dict | None = None,
                        failures: list | None = None) -> tuple[Path, list[RunSummary], list]:
    """Read the store, write the campaign page; returns (page, runs, sections)."""
    spec = spec or store.load_spec(campaign)
    failed = {f["run"]: f for f in failures or ()}
    rig_fps = {}
    try:
        m = store.manifest(campaign, RIG_RUN, "calibrate", missing_ok=True)
        if m:
            rig_fps["calibrate"] = m["fingerprint"]
    except DicvdError:
        pass
    run_specs = list(spec.get("runs", []))
    named = {r["name"] for r in run_specs}
    # runs in the store the spec does not hold (a run whose inputs were refused is left out of the
    # stored spec, an earlier spec's runs): shown too, so no failed or old run disappears from view
    for extra in store.runs(campaign) if store.campaign_dir(campaign).is_dir() else []:
        if extra != RIG_RUN and extra not in named:
            run_specs.append({"name": extra, "notes": "not in the campaign's spec"})
    runs = [gather_run(store, campaign, r, rig_fps, (flow_states or {}).get(r["name"]), failed.get(r["name"]))
            for r in run_specs]
    kw = dict(spec=spec, versions=library_versions(),
              recorded_versions=_recorded_versions(store, campaign, [r.name for r in runs]),
              calibration=_calibration(store, campaign), generated_utc=_now_utc())
    sections = campaign_sections(campaign, runs, **kw)
    page = store.write_campaign_page(campaign, campaign_html(campaign, sections))
    # the Markdown summary links by absolute file URIs (the Prefect UI is not beside the store)
    root = store.campaign_dir(campaign).absolute()

    def absolute(link):
        return Link(link.text, (root / link.href).as_uri())
    md_runs = [dataclasses.replace(r, page=(root / r.page).as_uri() if r.page else None,
                                   plots=tuple(absolute(p) for p in r.plots)) for r in runs]
    md_sections = campaign_sections(campaign, md_runs, **{**kw, "calibration": None}, figures=False)
    return page, runs, md_sections


def _key(text: str) -> str:
    return re.sub(r"[^a-z0-9-]", "-", text.lower())


def _records(df) -> list[dict]:
    """A table as JSON-safe rows for a Prefect table artifact (links as their text, NaN as None)."""
    import math
    df = df.reset_index()
    df.columns = [" ".join(map(str, c)).strip() if isinstance(c, tuple) else str(c) for c in df.columns]
    rows = []
    for rec in df.to_dict("records"):
        rows.append({k: (None if isinstance(v, float) and not math.isfinite(v) else
                         str(v) if isinstance(v, Link) else round(v, 4) if isinstance(v, float) else v)
                     for k, v in rec.items()})
    return rows


def publish_artifacts(campaign: str, page: Path, runs: list[RunSummary], md_sections: list) -> None:
    """The campaign's Prefect artifacts: the Markdown summary, the runs and table 5.1 as tables, a
    link to the page."""
    from prefect.artifacts import create_link_artifact, create_markdown_artifact, create_table_artifact
    uri = page.absolute().as_uri()
    create_markdown_artifact(markdown=campaign_markdown(campaign, md_sections, links={f"campaign page: {page}": uri}),
                             key=_key(f"dicvd-{campaign}-campaign"), description="dicvd campaign summary")
    create_table_artifact(table=_records(runs_table(runs)), key=_key(f"dicvd-{campaign}-runs"),
                          description="runs of the campaign: state, reason, key figures")
    ss = sideslip_table(runs)
    if len(ss):
        create_table_artifact(table=_records(ss), key=_key(f"dicvd-{campaign}-sideslip"),
                              description="side-slip key figures per run (bias, STD in deg; speed error in %)")
    t51 = table_5_1_across_runs(runs, decimals=4)
    if len(t51):
        create_table_artifact(table=_records(t51), key=_key(f"dicvd-{campaign}-table-5-1"),
                              description="side-slip across runs (thesis table 5.1): RMS, mean, STD in deg")
    create_link_artifact(link=uri, link_text=f"campaign page {campaign}", key=_key(f"dicvd-{campaign}-page"),
                         description="the campaign's HTML page (runs, table 5.1, trends, links to run pages)")


@task(name="campaign_report", task_run_name="campaign_report-{campaign}", cache_policy=NO_CACHE, retries=0)
def campaign_report(store_root: str, campaign: str, spec: dict | None = None, flow_states: dict | None = None,
                    failures: list | None = None) -> dict:
    """Write the campaign page and its Prefect artifacts; returns {page, states: {run: state}}."""
    store = Store(store_root)
    page, runs, md_sections = build_campaign_page(store, campaign, spec, flow_states, failures)
    publish_artifacts(campaign, page, runs, md_sections)
    return {"page": str(page), "states": {r.name: r.state for r in runs}}


def write_campaign_page(store_root: str, campaign: str, spec: dict | None = None, flow_states: dict | None = None,
                        failures: list | None = None) -> dict:
    """Run :func:`campaign_report` as a Prefect task inside a flow (what the flows call)."""
    state = campaign_report(store_root, campaign, spec, flow_states, failures, return_state=True)
    note_task_run(state)   # the local Prefect server is stopped only once it has recorded it
    return state.result()
