"""deploy/ and `dicvd server`: the README's deployment commands, run as written, offline.

One `dicvd server start` for the module (a Prefect server and a process worker on 127.0.0.1,
stopped by PID at the end): the nightly schedule is off after `prefect deploy`, `dicvd server
schedule campaign on` makes the server's scheduler plan the 02:00 UTC runs, the worker picks one
up and processes the campaign end to end, its state read back from the server's API; the watch
deployment processes the campaign folder; `dicvd server stop` ends both processes. And `stop`
returns only when what it started has ended, SIGKILL after the grace period.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import httpx
import pytest

from storage.store import Store
from tests.helpers import REPO
from tests.recorded import make_run, spec_dict, write_spec

VENV = Path(sys.executable).parent.parent
DICVD = str(VENV / "bin" / "dicvd")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not stat.exists() or stat.read_text().rsplit(") ", 1)[1].split()[0] != "Z"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _readme_deploy_block() -> list[str]:
    text = (REPO / "README.md").read_text()
    block = re.search(r"```sh\n(dicvd --store /data/store server start.*?)```", text, re.S)
    assert block, "README: the deployment commands (a sh block starting with dicvd --store /data/store server start)"
    return [ln for ln in block.group(1).splitlines() if ln.strip()]


def _user_env(extra: dict | None = None) -> dict:
    """The user's shell: no Prefect settings, the venv's commands on PATH."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_") and k != "DO_NOT_TRACK"}
    env.update({"PATH": f"{VENV}/bin:{env.get('PATH', '')}", "PYTHONPATH": str(REPO)})
    env.update(extra or {})
    return env


def _sh(lines: list[str], env: dict, subst: dict, timeout_s: float = 600) -> subprocess.CompletedProcess:
    script = []
    for ln in lines:
        for a, b in subst.items():
            ln = ln.replace(a, b)
        script.append(ln.split("  #")[0])
    r = subprocess.run(["bash", "-euo", "pipefail", "-c", "\n".join(script)], env=env, cwd=REPO,
                       capture_output=True, text=True, timeout=timeout_s)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """The README's `dicvd server start` on a free port, for the whole module; yields what the tests
    need. Its scheduler and the worker poll every second (defaults: 60 s and 10 s)."""
    folder = tmp_path_factory.mktemp("deploy")
    make_run(folder)
    shutil.copytree(folder / "run01", folder / "run02")
    spec_path = write_spec(folder, _spec(folder, ["run01", "run02"]))
    store = folder / "store"
    port = _free_port()
    env = _user_env({"DICVD_PREFECT_PORT": str(port), "PREFECT_SERVER_SERVICES_SCHEDULER_LOOP_SECONDS": "1",
                     "PREFECT_WORKER_QUERY_SECONDS": "1"})
    lines = _readme_deploy_block()
    subst = {"/data/campaign.yaml": str(spec_path), "/data/store": str(store), ".venv/": f"{VENV}/"}
    assert "server start" in lines[0] and "server stop" in lines[-1], lines
    try:
        r = _sh(lines[:1], env, subst)
        from flows.server import files
        f = files(store)
        pids = {"worker": int(f.worker_pid.read_text()), "server": int(f.server_pid.read_text())}
        yield {"store": store, "spec": spec_path, "env": env, "lines": lines, "subst": subst, "pids": pids,
               "api": f"http://127.0.0.1:{port}/api", "files": f, "start_out": r.stdout}
    finally:
        subprocess.run([DICVD, "--store", str(store), "server", "stop"], env=env, capture_output=True, timeout=120)


def _spec(folder: Path, runs: list[str]) -> dict:
    """The tiny campaign with these runs, each in its own folder (a copy of run01's files)."""
    spec = spec_dict(folder)
    one = json.dumps(spec["runs"][0])
    spec["runs"] = [json.loads(one.replace("run01", r)) for r in runs]
    return spec


def _api(served, method, path, body=None):
    r = httpx.request(method, served["api"] + path, json=body, timeout=30)
    r.raise_for_status()
    return r.json() if r.content else None


def _wait_final(served, flow_run_id: str, timeout_s: float = 600) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        fr = _api(served, "GET", f"/flow_runs/{flow_run_id}")
        if fr["state_type"] in ("COMPLETED", "FAILED", "CRASHED", "CANCELLED"):
            return fr
        time.sleep(1)
    raise AssertionError(f"flow run {flow_run_id} not finished after {timeout_s} s: {fr['state_name']}; "
                         + served["files"].worker_log.read_text()[-3000:])


def test_server_start_runs_server_and_worker_on_loopback_with_pids_and_logs_under_the_store(served):
    f, pids = served["files"], served["pids"]
    assert f.dir == served["store"].resolve() / ".prefect" / "dicvd-server" / socket.gethostname()
    assert all(_alive(p) for p in pids.values()), pids
    assert f.server_log.is_file() and f.worker_log.is_file()
    assert _api(served, "GET", "/health") is True
    # the server listens on loopback only; the worker is registered on the pool, polling
    port = int(served["api"].split(":")[2].split("/")[0])
    with socket.socket() as s:
        assert s.connect_ex(("127.0.0.1", port)) == 0
    cmd = Path(f"/proc/{pids['server']}/cmdline").read_bytes().split(b"\0")
    assert cmd[cmd.index(b"--host") + 1] == b"127.0.0.1", cmd
    workers = _api(served, "POST", "/work_pools/dicvd-local/workers/filter", {})
    assert [w["status"] for w in workers] == ["ONLINE"], workers
    assert _api(served, "GET", "/work_pools/dicvd-local")["type"] == "process"
    # a second start is refused, naming the running one
    r = subprocess.run([DICVD, "--store", str(served["store"]), "server", "start"], env=served["env"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and f"already running for store {served['store'].resolve()}" in r.stderr, r.stderr


def test_scheduled_campaign_run_is_picked_up_by_the_worker_and_processed(served):
    """The README's commands as written: server env, prefect deploy, schedule on. The schedule is off
    after the deploy; on, the server's scheduler plans the nightly runs (02:00 UTC); one of them,
    brought forward to now, is run by the worker; its final state is read back from the API."""
    lines = served["lines"]
    deploy = next(i for i, ln in enumerate(lines) if "prefect --no-prompt deploy" in ln)
    on = next(i for i, ln in enumerate(lines) if "server schedule campaign on" in ln)
    r = _sh(lines[1:deploy + 1], served["env"], served["subst"])
    assert "dicvd-campaign-spec/campaign" in r.stdout and "dicvd-watch/watch" in r.stdout, r.stdout
    dep = _api(served, "GET", "/deployments/name/dicvd-campaign-spec/campaign")
    assert [(s["schedule"]["cron"], s["schedule"]["timezone"], s["active"]) for s in dep["schedules"]] == \
        [("0 2 * * *", "UTC", False)]
    assert dep["work_pool_name"] == "dicvd-local"
    assert dep["parameters"] == {"spec_path": str(served["spec"]), "store_root": str(served["store"].resolve())}
    watch = _api(served, "GET", "/deployments/name/dicvd-watch/watch")
    assert [(s["schedule"]["interval"], s["active"]) for s in watch["schedules"]] == [(600, False)]
    planned = {"deployments": {"id": {"any_": [dep["id"]]}}, "flow_runs": {"state": {"type": {"any_": ["SCHEDULED"]}}}}
    assert _api(served, "POST", "/flow_runs/filter", planned) == []      # off: nothing planned

    r = _sh(lines[1:2] + lines[on:on + 1], served["env"], served["subst"])
    assert "dicvd-campaign-spec/campaign: cron '0 2 * * *' UTC ON" in r.stdout, r.stdout
    deadline = time.monotonic() + 300
    runs = []
    while time.monotonic() < deadline and not runs:
        runs = _api(served, "POST", "/flow_runs/filter", {**planned, "sort": "EXPECTED_START_TIME_ASC"})
        time.sleep(1)
    assert runs, "the scheduler planned no run of the nightly deployment"
    starts = [datetime.fromisoformat(fr["expected_start_time"]) for fr in runs]
    assert all((t.hour, t.minute) == (2, 0) and t.tzinfo is not None and t.utcoffset() == timedelta(0)
               for t in starts), starts
    assert starts[0] - datetime.now(timezone.utc) <= timedelta(days=1)
    first = runs[0]
    _api(served, "POST", f"/flow_runs/{first['id']}/set_state", {   # tonight's run, brought forward to now
        "state": {"type": "SCHEDULED", "name": "Scheduled",
                  "state_details": {"scheduled_time": datetime.now(timezone.utc).isoformat()}}, "force": True})
    fr = _wait_final(served, first["id"])
    assert fr["state_name"] == "Completed", fr["state"]
    assert fr["deployment_id"] == dep["id"] and fr["work_pool_name"] == "dicvd-local"
    store = Store(served["store"])
    for run in ("run01", "run02"):
        assert store.manifest("tiny", run, "report")["status"] == "complete"
        state = store.run_state("tiny", run)
        assert state["state"] == "Completed" and state["reason"] is None, state
        sub = _api(served, "GET", f"/flow_runs/{state['flow_run_id']}")   # the campaign flow under the scheduled run
        assert sub["name"] == "tiny" and sub["state_name"] == "Completed"
    worker_log = served["files"].worker_log.read_text()
    assert f"submitting flow run '{first['id']}'" in worker_log
    status = subprocess.run([DICVD, "--store", str(served["store"]), "server", "status"], env=served["env"],
                            capture_output=True, text=True, timeout=60)
    assert status.returncode == 0, status.stdout + status.stderr
    assert "dicvd-campaign-spec/campaign: cron '0 2 * * *' UTC ON" in status.stdout
    assert "dicvd-watch/watch: every 600 s off" in status.stdout and ": polling, pid" in status.stdout


def test_a_watch_pass_after_the_nightly_run_finds_every_run_cached(served):
    """`prefect deployment run dicvd-watch/watch` (after the nightly run of the test above): the
    watcher's first pass looks at every run and finds it all cached. What appeared or changed,
    and what waits, is tested on the watch flow itself (tests/test_unattended.py)."""
    exports = subprocess.run([DICVD, "--store", str(served["store"]), "server", "env"], env=served["env"],
                             capture_output=True, text=True, check=True).stdout
    env = {**served["env"], **dict(ln.removeprefix("export ").split("=", 1) for ln in exports.splitlines())}
    store = Store(served["store"])
    assert store.run_state("tiny", "run01")["state"] == "Completed", "runs after the nightly run's test"
    # a dicvd command on this store, in a shell without the exports, uses the running server
    r = subprocess.run([DICVD, "--store", str(served["store"]), "campaign", "run", str(served["spec"])],
                       env=served["env"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and r.stdout.count("Cached") == 5, r.stdout + r.stderr
    assert f"using this store's Prefect server {served['api'].removesuffix('/api')}" in r.stderr, r.stderr
    assert "starting Prefect's local server" not in r.stderr
    r = subprocess.run([f"{VENV}/bin/prefect", "deployment", "run", "dicvd-watch/watch", "-p", "quiet_s=0.2"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    fr = _wait_final(served, re.search(r"UUID: ([0-9a-f-]{36})", r.stdout).group(1))
    assert fr["state_name"] == "Completed", fr["state"]
    watch = json.loads((store.campaign_dir("tiny") / "watch.json").read_text())
    assert sorted(watch["runs"]) == ["run01", "run02"] and watch["spec_path"] == str(served["spec"].resolve())
    assert {r: store.run_state("tiny", r)["state"] for r in ("run01", "run02")} == {"run01": "Cached", "run02": "Cached"}


def test_server_stop_ends_worker_and_server(served):
    pids = served["pids"]
    stop = served["lines"][-1]
    r = _sh([stop], served["env"], served["subst"], timeout_s=120)
    assert f"worker: pid {pids['worker']} stopped" in r.stdout, r.stdout
    assert not [n for n, pid in pids.items() if _alive(pid)], r.stdout
    assert not served["files"].worker_pid.exists() and not served["files"].server_pid.exists()
    with pytest.raises(httpx.HTTPError):
        httpx.get(served["api"] + "/health", timeout=5)
    st = subprocess.run([DICVD, "--store", str(served["store"]), "server", "status"], env=served["env"],
                        capture_output=True, text=True, timeout=60)
    assert st.returncode == 1 and "not running" in st.stdout, st.stdout


def test_stop_waits_for_a_worker_that_ignores_sigterm_then_kills_it(tmp_path):
    """A worker slow to stop keeps its pid file until it has ended (SIGKILL after the grace period)."""
    from flows.server import files
    f = files(tmp_path / "store")
    f.dir.mkdir(parents=True)
    # stands in for a worker busy with a flow run: it ignores SIGTERM
    stuck = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, "
                              "signal.SIG_IGN); print('ready', flush=True); time.sleep(600)", "flows.server"],
                             stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert stuck.stdout.readline().strip() == "ready"
        f.worker_pid.write_text(f"{stuck.pid}\n")
        env = {**_user_env(), "DICVD_STOP_GRACE_S": "2"}
        r = subprocess.run([DICVD, "--store", str(tmp_path / "store"), "server", "stop"], env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert not _alive(stuck.pid), f"server stop returned while pid {stuck.pid} still runs:\n{r.stdout}"
        assert not f.worker_pid.exists()
        assert "SIGKILL" in r.stdout and f"pid {stuck.pid} stopped" in r.stdout, r.stdout
        assert stuck.wait(timeout=10) == -signal.SIGKILL
    finally:
        if stuck.poll() is None:
            stuck.kill()
        stuck.wait()
