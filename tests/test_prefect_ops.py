"""The local Prefect server of a `dicvd` command, as a user meets it.

* It ends with the command, however the command ends: after a kill -9 no process the command
  started survives (before: Prefect's uvicorn child ran on as an orphan for minutes).
* It is stopped only once it has recorded the command's task runs: a cached campaign prints no
  server tracebacks (before: 3 of 4 cached runs printed `task_run_recorder - Error flushing 1
  events` tracebacks with rc 0) and Prefect's history has every Cached task run.
"""
from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from tests.recorded import make_run, spec_dict, write_spec

DICVD = str(Path(sys.executable).with_name("dicvd"))
N_RUNS = 5          # the tiny run five times over: 1 + 5 x 2 task runs per command


def offline_env() -> dict:
    """The user's shell: no Prefect settings at all (dicvd's local mode)."""
    return {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_") and k != "DO_NOT_TRACK"}


def multi_run_spec(folder: Path) -> Path:
    make_run(folder)
    spec = spec_dict(folder)
    spec["runs"] = [dict(spec["runs"][0], name=f"run{i:02d}") for i in range(1, N_RUNS + 1)]
    return write_spec(folder, spec)


def _descendants(pid: int) -> list[psutil.Process]:
    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.NoSuchProcess:
        return []


def _alive(p: psutil.Process) -> bool:
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _server_port(procs: list[psutil.Process]) -> int | None:
    for p in procs:
        try:
            cmd = p.cmdline()
        except psutil.Error:
            continue
        if any("prefect.server.api.server:create_app" in c for c in cmd) and "--port" in cmd:
            return int(cmd[cmd.index("--port") + 1])
    return None


def _healthy(port: int) -> bool:
    import httpx
    try:
        return httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=10).status_code == 200
    except httpx.HTTPError:
        return False


def test_kill_9_of_a_command_leaves_no_prefect_server(tmp_path):
    spec = multi_run_spec(tmp_path)
    cmd = subprocess.Popen([DICVD, "--store", str(tmp_path / "store"), "campaign", "run", str(spec)],
                           env=offline_env(), cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    seen: dict[int, psutil.Process] = {}
    try:
        # wait until the command's Prefect server answers: the moment the orphan used to be left
        deadline = time.monotonic() + 300
        port, up = None, False
        while time.monotonic() < deadline and cmd.poll() is None and not up:
            seen.update({p.pid: p for p in _descendants(cmd.pid)})
            port = port or _server_port(list(seen.values()))
            up = bool(port) and _healthy(port)
            time.sleep(0.2)
        assert up and cmd.poll() is None, "the command's Prefect server never came up"
        seen.update({p.pid: p for p in _descendants(cmd.pid)})
        os.kill(cmd.pid, signal.SIGKILL)
        cmd.wait()
        deadline = time.monotonic() + 30    # bounded wait for the children to notice
        while time.monotonic() < deadline and any(_alive(p) for p in seen.values()):
            time.sleep(0.2)
        survivors = [(p.pid, " ".join(p.cmdline())[:120]) for p in seen.values() if _alive(p)]
        assert not survivors, f"still running 30 s after kill -9 of dicvd (pid {cmd.pid}): {survivors}"
        assert not _healthy(port)
    finally:
        if cmd.poll() is None:
            cmd.kill()
            cmd.wait()
        for p in seen.values():          # only what this test started
            if _alive(p):
                p.kill()


def _task_runs_in_state(store: Path, state_name: str) -> int:
    """Stage task runs (not the stand-ins Prefect makes for subflow calls) in Prefect's database."""
    with sqlite3.connect(store / ".prefect" / "prefect.db") as db:
        return db.execute("select count(*) from task_run where state_name = ? and id not in "
                          "(select parent_task_run_id from flow_run where parent_task_run_id is not null)",
                          (state_name,)).fetchone()[0]


def test_cached_campaign_runs_print_no_server_tracebacks(tmp_path):
    spec = multi_run_spec(tmp_path)
    store = tmp_path / "store"
    n_tasks = 1 + 2 * N_RUNS             # calibrate, then ingest and report per run
    runs = []
    for i in range(4):                   # the first computes, the next three are fully cached
        r = subprocess.run([DICVD, "--store", str(store), "campaign", "run", str(spec)], env=offline_env(),
                           cwd=tmp_path, capture_output=True, text=True, timeout=600)
        runs.append(r)
        assert r.returncode == 0, r.stdout + r.stderr
        assert r.stdout.count("Cached") == (n_tasks if i else 0), r.stdout
    bad = {i + 1: [ln for ln in r.stderr.splitlines() if re.search(r"Traceback|ERROR|Error flushing", ln)]
           for i, r in enumerate(runs)}
    assert not any(bad.values()), {i: f"{len(b)} lines: {b[:3]}" for i, b in bad.items() if b}
    for r in runs:     # what the user sees instead: when Prefect's server starts and when it is up
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 2 and "starting Prefect's local server" in lines[0] and "is up on" in lines[1], lines
    assert not list((store / ".prefect").glob("server-*.log")), "a server log with errors was kept"
    # and the server recorded every one of those task runs before it was stopped
    assert _task_runs_in_state(store, "Cached") == 3 * n_tasks
    assert _task_runs_in_state(store, "Completed") == n_tasks
