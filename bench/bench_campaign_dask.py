"""A campaign's runs on Dask workers (issue 16): prints figures, asserts nothing.

    .venv/bin/python bench/bench_campaign_dask.py [--runs 8] [--frames 120] [--tasks 20] [--no-serial]

* a campaign of ``--runs`` simulated side-slip runs (``sideslip_flat``, 320x240, planar + pose),
  processed into a fresh store three times: in this process one run after the other (the plain
  path), on a local Dask cluster of 1 worker, and of 2 workers; the speed-up of 2 workers over 1
  (target >= 1.6x on a 2-core machine) and the Dask path's cost over the plain one. Wall times
  include starting the local cluster (measured alone too);
* the cost of one Prefect task on Dask against the same task called in a flow (the plain path) and
  a plain Python call: ``--tasks`` trivial tasks one after the other on a 1-worker cluster.

The machine's load average is printed before and after each measurement: on a shared machine the
figures mean little when it is far above the number of cores.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("DICVD_PROGRESS", "0")


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"load {one:.1f} (5 min {five:.1f}) on {os.cpu_count()} cores"


def trivial(i: int) -> dict:
    return {"i": i}


def bench_campaign(work: Path, n_runs: int, n_frames: int, serial: bool) -> None:
    from flows.campaign import campaign_flow
    from dicvd.spec import load_spec
    from tests.helpers import write_sideslip_campaign
    t = time.perf_counter()
    spec_path = write_sideslip_campaign(work / "sim", n_runs, {
        "n_frames": n_frames, "width_px": 320, "height_px": 240,
        "speed_start_km_h": 20.0, "speed_end_km_h": 20.0}, seed=1, campaign="bench")
    print(f"campaign: {n_runs} simulated side-slip runs, {n_frames} frames of 320x240 each "
          f"(simulated in {time.perf_counter() - t:.0f} s)")
    spec = load_spec(spec_path)
    modes = ([("in this process (plain)", None)] if serial else []) + \
        [("local Dask cluster, 1 worker", {"workers": 1}), ("local Dask cluster, 2 workers", {"workers": 2})]
    times = {}
    for label, ex in modes:
        store = work / f"store-{len(times)}"
        before = load()
        t = time.perf_counter()
        out = campaign_flow(str(store), spec, execution=ex)
        times[label] = time.perf_counter() - t
        states = {s for r, st in out.items() if r != "_rig" for s in st.values()}
        print(f"  {label:<32} {times[label]:7.1f} s  ({times[label] / n_runs:5.1f} s a run; states {sorted(states)}; "
              f"{before} -> {load()})")
    one, two = times["local Dask cluster, 1 worker"], times["local Dask cluster, 2 workers"]
    print(f"  speed-up 2 workers over 1: {one / two:.2f}x (target >= 1.6x) -> {'met' if one / two >= 1.6 else 'NOT met'}")
    if serial:
        plain = times["in this process (plain)"]
        print(f"  1 Dask worker against the plain path: {one - plain:+.1f} s ({(one - plain) / n_runs:+.2f} s a run, "
              f"cluster start included)")


def bench_task_overhead(n_tasks: int) -> None:
    from prefect import flow, task
    from prefect_dask import DaskTaskRunner
    tiny = task(name="bench-trivial", persist_result=False)(trivial)

    t = time.perf_counter()
    for i in range(n_tasks):
        trivial(i)
    plain_call = (time.perf_counter() - t) / n_tasks

    @flow(name="bench-plain-tasks")
    def plain_flow(n: int) -> float:
        tiny(-1)   # warm
        t0 = time.perf_counter()
        for i in range(n):
            tiny(i)
        return (time.perf_counter() - t0) / n

    @flow(name="bench-dask-tasks")
    def dask_flow(n: int) -> tuple[float, float, float]:
        from flows.campaign import _api_url_for_workers   # the workers report to this command's server
        t0 = time.perf_counter()
        with _api_url_for_workers(), DaskTaskRunner(cluster_kwargs={"n_workers": 1, "threads_per_worker": 1, "processes": True,
                                            "host": "127.0.0.1", "dashboard_address": ":0"}) as runner:
            runner.client          # the cluster starts here
            start = time.perf_counter() - t0
            runner.submit(tiny, parameters={"i": -1}).result()    # the worker imports Prefect
            t1 = time.perf_counter()
            for i in range(n):
                runner.submit(tiny, parameters={"i": i}).result()
            one_by_one = (time.perf_counter() - t1) / n
            t2 = time.perf_counter()
            futures = [runner.submit(tiny, parameters={"i": i}) for i in range(n)]
            for f in futures:
                f.result()
            at_once = (time.perf_counter() - t2) / n
        return start, one_by_one, at_once

    before = load()
    in_flow = plain_flow(n_tasks)
    start, one_by_one, at_once = dask_flow(n_tasks)
    print(f"per-task cost ({n_tasks} trivial tasks; {before} -> {load()}):")
    print(f"  plain Python call            {plain_call * 1e3:8.3f} ms")
    print(f"  Prefect task in a flow       {in_flow * 1e3:8.1f} ms   (the plain path: every stage)")
    print(f"  Prefect task on Dask         {one_by_one * 1e3:8.1f} ms one after the other, "
          f"{at_once * 1e3:.1f} ms each submitted at once  (+{(one_by_one - in_flow) * 1e3:.0f} ms a task: "
          f"why whole runs are distributed)")
    print(f"  local cluster of 1 worker starts in {start:.1f} s")


def quiet_dask() -> None:
    import logging
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "warning")   # the workers
    for name in ("distributed", "distributed.nanny"):
        logging.getLogger(name).setLevel(logging.ERROR if name.endswith("nanny") else logging.WARNING)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--tasks", type=int, default=20)
    ap.add_argument("--no-serial", action="store_true", help="skip the in-process baseline campaign")
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one, removed)")
    args = ap.parse_args()
    work = args.out or Path(tempfile.mkdtemp(prefix="dicvd-bench-dask-"))
    work.mkdir(parents=True, exist_ok=True)
    from tasks.prefect_env import configure_prefect
    configure_prefect(work / "prefect-store")
    from tasks.prefect_env import start_local_server
    server = start_local_server()
    quiet_dask()
    try:
        bench_task_overhead(args.tasks)
        bench_campaign(work, args.runs, args.frames, not args.no_serial)
    finally:
        if server is not None:
            server.stop()
        if args.out is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
