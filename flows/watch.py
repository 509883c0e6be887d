"""The watch flow: process the runs of a campaign folder that appeared or changed since the last pass.

    campaign.yaml ── validated (a refused spec fails the pass with its reason; nothing recorded)
        │
    look at every run: its spec entry, the campaign's shared settings (rig, defaults) and the
    name, size and mtime of its source files ── compared with the last pass (watch.json)
        │
    changed runs: looked at again after ``quiet_s``; one still changing (a camera file being
    copied) is left for the next pass
        │
    campaign_flow(runs=changed) ── the cache makes the unchanged stages of those runs free
        │
    watch.json ── the looks of the runs processed (a run that failed for a passing reason, or
                  was left waiting, is looked at again next pass)

The watcher's own state is ``campaigns/<campaign>/watch.json`` in the store. Deployed with a
schedule by deploy/prefect.yaml (``watch``); each pass is one flow run.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from prefect import flow

from dicvd.errors import DicvdError
from flows.campaign import CampaignFailed, campaign_flow, store_accepted_spec
from storage.fingerprint import hash_json, stat_fingerprint
from storage.store import Store, _atomic_write_text
from tasks.prefect_env import spec_flow_run_name

WATCH_STATE = "watch.json"
_sleep = time.sleep     # the wait between the two looks (a test makes a copy go on meanwhile)


def _sources(spec_section: dict, campaign_level: bool) -> list[Path]:
    from tasks import register_all
    register_all()
    from tasks.stage import product_stages
    out: list[Path] = []
    for sdef in product_stages().values():
        if sdef.sources is not None and sdef.campaign_level == campaign_level:
            out += sdef.sources(spec_section)
    return out


def run_looks(spec: dict) -> dict[str, str]:
    """{run: look}: one hash of what processing the run reads that can change between passes --
    its spec entry, the campaign's rig and defaults, and its (and the rig's) source files by
    name, size and mtime. A missing source file gives ``"missing: PATH"``."""
    shared = {"rig": spec.get("rig"), "defaults": spec.get("defaults")}
    try:
        shared["rig_files"] = stat_fingerprint(_sources(spec.get("rig") or {}, True))
    except DicvdError as e:
        return {r["name"]: f"missing: {e}" for r in spec["runs"]}
    looks = {}
    for r in spec["runs"]:
        try:
            files = stat_fingerprint(_sources(r, False))
        except DicvdError as e:
            looks[r["name"]] = f"missing: {e}"
            continue
        looks[r["name"]] = hash_json({"run": r, "shared": shared, "files": files})
    return looks


def load_watch_state(store: Store, campaign: str) -> dict:
    path = store.campaign_dir(campaign) / WATCH_STATE
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {"runs": {}}
    except (OSError, json.JSONDecodeError) as e:   # a damaged record: every run is looked at anew
        print(f"  watch: {path} unreadable ({e}); every run counts as changed", flush=True)
        return {"runs": {}}


@flow(name="dicvd-watch", log_prints=True, flow_run_name=spec_flow_run_name)
def watch_campaign(spec_path: str, store_root: str | None = None, quiet_s: float = 10.0,
                   sets: dict | None = None) -> dict:
    """One pass over the campaign of ``spec_path``: process the runs that appeared or changed.

    Returns ``{"processed": [...], "failed": {run: reason}, "waiting": {run: why},
    "unchanged": [...]}``. The flow run ends Failed when a processed run failed (the others are
    processed and recorded), so a pass is never Completed over a run that was not.
    """
    from dicvd.spec import load_spec
    from storage.store import default_root
    from tasks.stage import merged_params

    spec = load_spec(spec_path)
    for r in spec["runs"]:
        merged_params(spec, r, sets, sizes=True)
    store = Store(store_root or spec.get("store") or default_root())
    campaign = spec["campaign"]
    state = load_watch_state(store, campaign)
    seen = state.get("runs", {})
    looks = run_looks(spec)
    waiting = {r: look for r, look in looks.items() if look.startswith("missing: ")}
    changed = [r for r, look in looks.items() if r not in waiting and seen.get(r, {}).get("look") != look]
    if changed and quiet_s > 0:   # a file still being copied shows as a second, different look
        _sleep(quiet_s)
        again = run_looks(spec)
        for r in list(changed):
            if again[r] != looks[r]:
                waiting[r] = f"its files still changing after {quiet_s:g} s (still being copied?)"
                changed.remove(r)
    unchanged = [r for r in looks if r not in changed and r not in waiting]
    print(f"watch {campaign}: {len(changed)} new or changed run(s) {changed}, {len(unchanged)} unchanged, "
          f"{len(waiting)} waiting {sorted(waiting)}")
    failed: dict[str, str] = {}
    passing: set[str] = set()     # failed for a reason that passes by itself (TransientError)
    if changed:
        try:
            campaign_flow(str(store.root), spec, sets=sets, runs=changed)
            store_accepted_spec(store, spec)
        except CampaignFailed as exc:
            store_accepted_spec(store, spec, exc.failures)
            failed = {f["run"]: f["message"] for f in exc.failures}
            passing = {f["run"] for f in exc.failures if f.get("passing") or f.get("lost")}   # lost: a Dask worker died
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    for r in changed:   # a run that failed for a lasting reason waits for its inputs to change
        if r not in passing:
            seen[r] = {"look": looks[r], "processed_utc": now, "state": "Failed" if r in failed else "done"}
    for r in list(seen):
        if r not in looks:
            seen.pop(r)     # a run removed from the spec
    store.campaign_dir(campaign).mkdir(parents=True, exist_ok=True)
    _atomic_write_text(store.campaign_dir(campaign) / WATCH_STATE,
                       json.dumps({"spec_path": str(Path(spec_path).resolve()), "last_pass_utc": now,
                                   "runs": seen}, indent=2))
    out = {"processed": [r for r in changed if r not in failed], "failed": failed,
           "waiting": {r: w.removeprefix("missing: ") for r, w in waiting.items()}, "unchanged": unchanged}
    if failed:
        rows = "\n".join(f"  {r}: {m}" for r, m in failed.items())
        raise DicvdError(f"watch {campaign}: {len(failed)} of {len(changed)} changed run(s) failed (the others "
                         f"were processed):\n{rows}")
    return out
