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
N_RUNS = 5          # the tiny run five times over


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


@pytest.fixture(scope="module")
def sideslip_spec(tmp_path_factory) -> Path:
    from dicvd.sim.scenarios import write_scenario
    return write_scenario("sideslip_flat", tmp_path_factory.mktemp("sim"), seed=1, overrides={"n_frames": 60})


def test_cached_campaign_runs_print_no_server_tracebacks(sideslip_spec):
    """Four side-slip runs (the simulated run four times over): 21 task runs per command. Before, 3 of 4
    fully cached commands printed 76-159 lines of task_run_recorder tracebacks (rc 0)."""
    import yaml
    spec = yaml.safe_load(sideslip_spec.read_text())
    spec["campaign"] = "four-runs"
    spec["runs"] = [dict(spec["runs"][0], name=f"run{i:02d}") for i in range(1, 5)]
    multi = sideslip_spec.with_name("four-runs.yaml")
    multi.write_text(yaml.safe_dump(spec, sort_keys=False))
    store = sideslip_spec.parent / "store-four-runs"
    n_tasks = 1 + 4 * 5                  # calibrate; ingest, track, estimate, compare, report per run
    runs = []
    for i in range(4):                   # the first computes, the next three are fully cached
        r = subprocess.run([DICVD, "--store", str(store), "campaign", "run", str(multi)], env=offline_env(),
                           cwd=multi.parent, capture_output=True, text=True, timeout=900)
        runs.append(r)
        assert r.returncode == 0, r.stdout + r.stderr
        assert r.stdout.count("Cached") == (n_tasks if i else 0), r.stdout
    bad = {i + 1: [ln for ln in r.stderr.splitlines() if re.search(r"Traceback|ERROR|Error flushing", ln)]
           for i, r in enumerate(runs)}
    assert not any(bad.values()), {i: f"{len(b)} lines: {b[:3]}" for i, b in bad.items() if b}
    for r in runs:     # what the user sees instead: when Prefect's server starts and when it is up
        # the stages' own warnings (a Correvit lag these short runs cannot determine) are the
        # stages' business, printed by the run that computes them; nothing else may be there
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not re.search(" warning: | WARNING: ", ln)]
        assert len(lines) == 2 and "starting Prefect's local server" in lines[0] and "is up on" in lines[1], lines
    assert not list((store / ".prefect").glob("server-*.log")), "a server log with errors was kept"
    # and the server recorded every one of those task runs before it was stopped
    assert _task_runs_in_state(store, "Cached") == 3 * n_tasks
    # and the campaign page, written by each command (tasks/campaign_report.py: never cached)
    assert _task_runs_in_state(store, "Completed") == n_tasks + 4


# --- what a user sees of a side-slip run: flow run names, the report artifact, progress --------------

def test_flow_runs_are_named_and_the_report_artifact_shows_the_sideslip_tables(prefect, sideslip_spec, tmp_path):
    from prefect import get_client
    from prefect.client.schemas.filters import (ArtifactFilter, ArtifactFilterKey, FlowRunFilter,
                                                FlowRunFilterName)
    from tests.helpers import run_cli
    store = tmp_path / "store"
    r = run_cli("campaign", "run", sideslip_spec, store=store)
    assert r.exit_code == 0, r.output
    campaign = "sim-sideslip-flat"
    with get_client(sync_client=True) as client:
        runs = client.read_flow_runs(flow_run_filter=FlowRunFilter(
            name=FlowRunFilterName(any_=[campaign, f"{campaign}/run01"])))
        flows = {fr.name: client.read_flow(fr.flow_id).name for fr in runs}
        arts = client.read_artifacts(artifact_filter=ArtifactFilter(
            key=ArtifactFilterKey(any_=[f"dicvd-{campaign}-run01-report"])))
    assert flows == {campaign: "dicvd-campaign", f"{campaign}/run01": "dicvd-run"}, flows
    md = max(arts, key=lambda a: a.created).data
    html = store.resolve() / "campaigns" / campaign / "runs" / "run01" / "stages" / "report" / "report.html"
    assert f"[HTML report: {html}]({html.as_uri()})" in md, md[:400]
    # each side-slip section holds its tables: a header row naming the columns and rows of numbers
    sections = {s.split("\n", 1)[0]: s for s in md.split("\n## ")[1:]}
    side = {h: s for h, s in sections.items() if h.startswith("Side-slip")}
    assert len(side) == 4, list(sections)
    assert "flat enough for the planar method" in side["Side-slip: ground under the camera"]
    truth = side["Side-slip: error against ground truth"]
    assert "| source | part | n | slip_rms_error_deg |" in truth
    from storage.tables import read_table
    stored = read_table(html.parent.parent / "compare" / "truth_errors.parquet")
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in truth.splitlines()
            if ln.startswith("| planar |") or ln.startswith("| pose |")]
    assert len(rows) == len(stored) == 4, truth      # planar and pose, whole run and held set points
    for row, (_, want) in zip(rows, stored.iterrows()):   # the numbers the run computed
        assert row[:3] == [want["source"], want["part"], str(want["n"])]
        assert float(row[3]) == pytest.approx(want["slip_rms_error_deg"], rel=1e-5)
    table = side["Side-slip: comparison per set point (thesis table 5.1)"]
    assert "| setpoint_deg | correvit RMS |" in table and "| source | reference | lag_s |" in table, table
    setpoints = [float(ln.split("|")[1]) for ln in table.splitlines() if re.match(r"\| -?\d", ln)]
    assert setpoints == [0, 2, 5, 10], table     # the simulated run's slip set points, one row each
    assert "figure(s) in the HTML report" in side["Side-slip: slip angle and vertical velocity PSD (thesis fig 5.14)"]


def _screen_lines(raw: bytes) -> list[str]:
    """What a person sees scroll by on a terminal: every state of every line ('\\r' rewrites a line,
    ANSI control sequences move the cursor and clear)."""
    text = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", raw.decode(errors="replace"))
    return [s.strip() for s in re.split(r"[\r\n]+", text) if s.strip()]


def test_a_terminal_shows_prefect_start_up_and_progress_of_every_sideslip_stage(sideslip_spec, tmp_path):
    import fcntl
    import pty
    import struct
    import termios
    env = {k: v for k, v in offline_env().items() if k != "DICVD_PROGRESS"}
    env.update({"TERM": "xterm", "COLUMNS": "120"})
    pid, fd = pty.fork()
    if pid == 0:   # the child: the dicvd command on a terminal
        try:
            os.chdir(tmp_path)
            os.execve(DICVD, [DICVD, "--store", str(tmp_path / "store"), "campaign", "run", str(sideslip_spec)], env)
        finally:
            os._exit(127)
    fcntl.ioctl(fd, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    raw = b""
    try:
        while True:
            try:
                chunk = os.read(fd, 65536)
            except OSError:      # EIO: the command has ended and closed the terminal
                break
            if not chunk:
                break
            raw += chunk
    finally:
        _, status = os.waitpid(pid, 0)
        os.close(fd)
    lines = _screen_lines(raw)
    assert os.waitstatus_to_exitcode(status) == 0, "\n".join(lines[-30:])
    starting = next(i for i, ln in enumerate(lines) if ln.startswith("starting Prefect's local server"))
    up = next(i for i, ln in enumerate(lines) if ln.startswith("Prefect's local server is up on http://127.0.0.1:"))
    first_stage = next(i for i, ln in enumerate(lines) if "Completed" in ln)
    assert starting < up < first_stage
    n_frames = 60
    # planar and pose track with different sampling settings: one pass (and bar) each
    for stage, unit, total in (("track planar", "frame", n_frames), ("track pose", "frame", n_frames),
                               ("estimate", "method", 2), ("compare", "step", None), ("report", "step", 5)):
        bars = [ln for ln in lines if ln.startswith(f"run01/{stage}:")]   # e.g. "run01/track pose:  27%|.."
        counts = [tuple(map(int, m.groups())) for ln in bars for m in [re.search(r"\| *(\d+)/(\d+) \[", ln)] if m]
        assert counts, f"no progress bar for {stage}: " + "\n".join(lines)
        assert counts[0][0] == 0 and all(b[0] >= a[0] for a, b in zip(counts, counts[1:])), counts
        assert total is None or {t for _, t in counts} == {total}, counts
        assert any(unit in ln for ln in bars), bars
        done_line = next(i for i, ln in enumerate(lines) if re.match(rf"run01 +{stage.split()[0]} +Completed in", ln))
        assert lines.index(bars[0]) < done_line


def test_a_server_that_does_not_come_up_is_one_line_and_leaves_nothing_running(tmp_path):
    spec = multi_run_spec(tmp_path)
    env = {**offline_env(), "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "1"}
    cmd = subprocess.Popen([DICVD, "--store", str(tmp_path / "store"), "campaign", "run", str(spec)], env=env,
                           cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    seen: dict[int, psutil.Process] = {}
    port = None
    try:
        while cmd.poll() is None:
            seen.update({p.pid: p for p in _descendants(cmd.pid)})
            port = port or _server_port(list(seen.values()))
            time.sleep(0.05)
        out, err = cmd.communicate()
        assert cmd.returncode == 2, out + err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 2 and lines[1].startswith("dicvd: error: Prefect's local server did not come up"), err
        log = Path(re.search(r"its log is (\S+)\. ", lines[1]).group(1))
        assert log.is_file() and log.parent == tmp_path / "store" / ".prefect"
        assert "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS (now 1 s)" in lines[1]
        assert port, "the test should have seen the server process start"
        assert not [p.pid for p in seen.values() if _alive(p)]
    finally:
        if cmd.poll() is None:
            cmd.kill()
        for p in seen.values():
            if _alive(p):
                p.kill()
