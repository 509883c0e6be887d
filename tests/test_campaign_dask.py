"""A campaign's runs on Dask workers (prefect-dask): the same results, caching, failures and readable
console lines as one after the other in one process, and a worker killed mid-stage leaves the store as a killed process
does (the previous version intact, the run resumable)."""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import zarr

from dicvd.errors import DicvdError
from dicvd.spec import execution
from storage.store import Store
from tests.helpers import REPO, run_cli, write_sideslip_campaign

SMALL = {"n_frames": 40, "width_px": 320, "height_px": 240, "speed_start_km_h": 20.0, "speed_end_km_h": 20.0}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory) -> Path:
    """Three small side-slip runs; run03's 6th image is corrupt, so its ingest refuses it."""
    out = tmp_path_factory.mktemp("dask")
    spec = write_sideslip_campaign(out / "sim", 3, SMALL, seed=1, methods=["planar"])
    images = sorted((out / "sim" / "run03").rglob("cam0/*.png"))
    images[5].write_bytes(b"not a png")
    return spec


@pytest.fixture(scope="module")
def serial(prefect, campaign, tmp_path_factory):
    """The campaign processed in this process, one run after the other: (store, command output)."""
    store = tmp_path_factory.mktemp("serial") / "store"
    r = run_cli("campaign", "run", campaign, store=store)
    assert r.exit_code == 2, r.output      # run03 is refused
    return store, r.output


def stored_outputs(root: Path, campaign: str, runs) -> dict:
    """Every stage's fingerprint, Parquet table and zarr array of ``runs`` (and the rig)."""
    st = Store(root)
    out = {}
    for run in ["_rig", *runs]:
        for info in st.stages(campaign, run):
            d = st.stage_dir(campaign, run, info.stage)
            out[(run, info.stage, "fingerprint")] = info.fingerprint
            for p in sorted(d.rglob("*.parquet")):
                out[(run, info.stage, str(p.relative_to(d)))] = pq.read_table(p).to_pandas()
            for z in sorted(d.rglob("zarr.json")):
                node = zarr.open(z.parent, mode="r")
                if isinstance(node, zarr.Array):
                    out[(run, info.stage, str(z.parent.relative_to(d)))] = node[...]
    return out


def assert_same_outputs(a: dict, b: dict) -> None:
    assert a.keys() == b.keys(), sorted(set(a) ^ set(b))
    for k, v in a.items():
        if isinstance(v, pd.DataFrame):
            pd.testing.assert_frame_equal(v, b[k], check_exact=True, obj=str(k))
        elif isinstance(v, np.ndarray):
            np.testing.assert_array_equal(v, b[k], err_msg=str(k))
        else:
            assert v == b[k], k


STAGES = ("ingest", "track", "estimate", "compare", "report")


def listed_states(output: str, run: str) -> dict:
    """{stage: state} of ``run`` in the states the command lists at the end."""
    block = output.split(f"\n{run}:\n", 1)[1]
    out = {}
    for line in block.splitlines():
        if not line.startswith("    "):
            break
        stage, state = line.split()
        out[stage] = state
    return out


def failure_rows(output: str) -> list[str]:
    """The CampaignFailed listing: one line per failed run."""
    lines = output.splitlines()
    i = next(i for i, ln in enumerate(lines) if "runs failed (the others were processed)" in ln)
    return [ln for ln in lines[i + 1:] if ln.startswith("  ")]


def test_runs_on_a_local_cluster_give_the_serial_results(prefect, campaign, serial, tmp_path):
    serial_store, serial_output = serial
    par = run_cli("campaign", "run", campaign, "--workers", "2", store=tmp_path / "dask",
                  env={"DICVD_PROGRESS": "1"})
    # one failing run does not stop the others, and is listed as in a serial campaign
    assert par.exit_code == 2, par.output
    assert "3 run(s) on a local Dask cluster of 2 worker(s)" in par.output
    rows = failure_rows(par.output)
    assert rows == failure_rows(serial_output) and len(rows) == 1 and rows[0].split()[:2] == ["run03", "ingest"]
    for run in ("run01", "run02"):
        assert listed_states(par.output, run) == dict.fromkeys(STAGES, "Completed")
        # the workers' status lines reach the console whole, one per stage, whatever ran at once
        status = [ln for ln in par.output.splitlines() if re.match(rf"  {run} {{2,}}\w+ +[A-Z]", ln)]
        assert [ln.split()[1] for ln in status] == list(STAGES), par.output
        assert all(re.fullmatch(rf"  {run} +\w+ +Completed in \d+\.\d s", ln) for ln in status), status
    # identical results: every fingerprint, Parquet table and zarr array
    assert_same_outputs(stored_outputs(serial_store, "multi", ["run01", "run02"]),
                        stored_outputs(tmp_path / "dask", "multi", ["run01", "run02"]))
    # the refused run's inputs are not kept with the campaign, as in a serial campaign
    assert [r["name"] for r in Store(tmp_path / "dask").load_spec("multi")["runs"]] == ["run01", "run02"]


def test_execution_section_and_options_are_checked(tmp_path, campaign):
    assert execution({"workers": 2}) == {"workers": 2, "threads_per_worker": 1, "dask": None}
    for bad, msg in (({"workers": -1}, "execution.workers: expected an integer from 0"),
                     ({"workers": True}, "execution.workers: expected an integer"),
                     ({"dask": "localhost:8786"}, "execution.dask: expected a Dask scheduler address"),
                     ({"dask": "tcp://h:99999"}, "execution.dask: expected a Dask scheduler address"),
                     ({"dask": "tcp://h:8786", "workers": 2}, "execution.workers: give either"),
                     ({"worker": 2}, "execution.worker: unknown key; did you mean 'workers'")):
        with pytest.raises(DicvdError, match=msg):
            execution(bad)
    import yaml
    spec = yaml.safe_load(campaign.read_text())
    spec["execution"] = {"workers": "two"}
    path = campaign.with_name("bad_execution.yaml")
    path.write_text(yaml.safe_dump(spec))
    r = run_cli("campaign", "run", path, store=tmp_path / "s")
    assert r.exit_code == 2 and "execution.workers: expected an integer" in r.output
    r = run_cli("campaign", "run", campaign, "--dask", "nowhere", store=tmp_path / "s")
    assert r.exit_code == 2 and "--dask: expected a Dask scheduler address" in r.output
    assert not (tmp_path / "s").exists()     # refused before any work


# --- a real scheduler and two worker processes on 127.0.0.1 ----------------------------------------

@pytest.fixture
def dask_cluster(tmp_path):
    """``dask scheduler`` and two ``dask worker`` processes (no nanny: a killed worker stays dead),
    started and stopped here by PID. A task whose worker dies is not retried (allowed-failures 0),
    so the kill shows in the campaign. Yields (address, [worker pids])."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0",
           "DASK_LOGGING__DISTRIBUTED": "warning"}
    sched_file = tmp_path / "scheduler.json"
    logs = [open(tmp_path / f"dask-{i}.log", "wb") for i in range(3)]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file", str(sched_file)],
                              env=env, stdout=logs[0], stderr=subprocess.STDOUT)]
    try:
        for i in (1, 2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(sched_file),
                 "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny", "--no-dashboard",
                 "--name", f"w{i}"], env=env, stdout=logs[i], stderr=subprocess.STDOUT, cwd=tmp_path))
        from distributed import Client
        with Client(scheduler_file=str(sched_file), timeout=180) as client:
            client.wait_for_workers(2, timeout=180)
            address = client.scheduler.address
        yield address, [p.pid for p in procs[1:]]
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in logs:
            f.close()


def _writing_track(store: Path) -> tuple[str, Path] | None:
    """(run, directory) of a track version being written (no manifest yet), if any."""
    for d in store.glob("campaigns/multi/runs/*/stages/.versions/track-*"):
        if not (d / "manifest.json").exists():
            return d.parents[2].name, d
    return None


def test_a_worker_killed_mid_stage_leaves_the_store_as_a_killed_process(prefect, campaign, serial,
                                                                        dask_cluster, tmp_path):
    address, worker_pids = dask_cluster
    store = tmp_path / "store"
    shutil.copytree(serial[0], store, symlinks=True)    # processed before, one run after the other
    runs = ["--run", "run01", "--run", "run02"]
    st = Store(store)
    before = {r: st.manifest("multi", r, "track") for r in ("run01", "run02")}
    published = {r: os.readlink(st.run_dir("multi", r) / "stages" / "track") for r in before}
    outputs = stored_outputs(store, "multi", ["run01", "run02"])

    env = {**os.environ, "PREFECT_API_URL": prefect, "PYTHONPATH": str(REPO), "DICVD_PROGRESS": "0"}
    cmd = subprocess.Popen([sys.executable, "-m", "flows.cli", "--store", str(store), "campaign", "run",
                            str(campaign), "--dask", address, *runs, "--force", "track"],
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        while (hit := _writing_track(store)) is None and cmd.poll() is None:
            time.sleep(0.005)
        assert hit is not None, "the forced track stage was never seen being written"
        killed_run, partial = hit
        owner = (st.run_dir("multi", killed_run) / "stages" / ".locks" / "track.owner").read_text()
        pid = int(owner.split()[1])
        assert pid in worker_pids, owner      # the stage is written by a worker, not by the command
        os.kill(pid, signal.SIGKILL)
        out, _ = cmd.communicate(timeout=600)
    finally:
        if cmd.poll() is None:
            cmd.kill()
            cmd.wait()
    assert cmd.returncode == 2, out
    row = next(r for r in failure_rows(out) if r.split()[0] == killed_run)
    assert row.split()[1] == "track" and "the Dask worker processing it died" in row, out
    # the killed run: the previous track version still published, intact; the partial write kept aside
    assert os.readlink(st.run_dir("multi", killed_run) / "stages" / "track") == published[killed_run]
    assert st.manifest("multi", killed_run, "track") == before[killed_run]
    assert st.check_stage("multi", killed_run, "track", full=True).ok
    assert partial.is_dir() and not (partial / "manifest.json").exists()
    # the other run was processed on the other worker
    other = "run02" if killed_run == "run01" else "run01"
    assert st.manifest("multi", other, "track")["fingerprint"] == before[other]["fingerprint"]
    assert os.readlink(st.run_dir("multi", other) / "stages" / "track") != published[other]

    # resumable: the next pass (on the worker left) removes the partial write; nothing is recomputed,
    # the cache holds on the workers as in one process
    again = run_cli("campaign", "run", campaign, "--dask", address, *runs, store=store)
    assert again.exit_code == 0, again.output
    assert f"{killed_run}: removed 1 interrupted write(s) (track)" in again.output
    for run in ("run01", "run02"):
        assert listed_states(again.output, run) == dict.fromkeys(STAGES, "Cached"), again.output
    assert not partial.exists()
    assert_same_outputs(outputs, stored_outputs(store, "multi", ["run01", "run02"]))
    assert json.loads((st.campaign_dir("multi") / "spec.json").read_text())["campaign"] == "multi"
