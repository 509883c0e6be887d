"""deploy/: the README's deployment commands (worker.sh, prefect.yaml) run offline on a process
worker, and worker.sh stop returns only when what it started has ended."""
from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from storage.store import Store
from tests.helpers import REPO
from tests.recorded import make_run, write_spec


WORKER_SH = REPO / "deploy" / "worker.sh"
VENV = Path(sys.executable).parent.parent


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
    block = re.search(r"```sh\n(deploy/worker.sh start.*?)```", text, re.S)
    assert block, "README: the deployment commands (a sh block starting with deploy/worker.sh start)"
    return [ln for ln in block.group(1).splitlines() if ln.strip()]


def test_stop_waits_for_a_worker_that_ignores_sigterm_then_kills_it(tmp_path):
    """A worker slow to stop keeps its pid file until it has ended (SIGKILL after the grace period)."""
    home = tmp_path / ".prefect"
    home.mkdir()
    # stands in for a `prefect worker start` busy with a flow run: it ignores SIGTERM
    stuck = subprocess.Popen([sys.executable, "-c", "import signal, time; signal.signal(signal.SIGTERM, "
                              "signal.SIG_IGN); print('ready', flush=True); time.sleep(600)", "prefect-worker"],
                             stdout=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert stuck.stdout.readline().strip() == "ready"
        (home / "dicvd-worker.pid").write_text(f"{stuck.pid}\n")
        env = {**os.environ, "PREFECT_HOME": str(home), "DICVD_STOP_GRACE_S": "2"}
        r = subprocess.run(["bash", str(WORKER_SH), "stop"], env=env, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        assert not _alive(stuck.pid), f"worker.sh stop returned while pid {stuck.pid} still runs:\n{r.stdout}"
        assert not (home / "dicvd-worker.pid").exists()
        assert "SIGKILL" in r.stdout and f"pid {stuck.pid} stopped" in r.stdout, r.stdout
        assert stuck.wait(timeout=10) == -signal.SIGKILL
    finally:
        if stuck.poll() is None:
            stuck.kill()
        stuck.wait()


def test_readme_deployment_commands_run_offline_and_stop_cleanly(tmp_path):
    """The README's commands, as written: worker.sh start, eval env, prefect deploy, deployment run,
    worker.sh stop. The prefect CLI talks to that server with telemetry off; stop ends both processes."""
    make_run(tmp_path)
    spec = write_spec(tmp_path)
    store = tmp_path / "store"
    lines = _readme_deploy_block()
    assert [ln.split()[0] for ln in lines][:2] == ["deploy/worker.sh", "eval"] and "stop" in lines[-1]
    subst = {"/data/campaign.yaml": str(spec), "/data/store": str(store), ".venv/": f"{VENV}/"}
    script = []
    for ln in lines[:-1]:
        for a, b in subst.items():
            ln = ln.replace(a, b)
        script.append(ln)
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_") and k != "DO_NOT_TRACK"}
    env.update({"DICVD_STORE": str(store), "DICVD_PREFECT_PORT": str(port), "VENV": str(VENV),
                "PYTHONPATH": str(REPO)})
    probe = (f'{VENV}/bin/python -c "import os; from prefect._internal.analytics import is_telemetry_enabled; '
             f'from prefect.settings import PREFECT_API_URL, PREFECT_SERVER_ANALYTICS_ENABLED as A; '
             f"print('probe', PREFECT_API_URL.value(), is_telemetry_enabled(), A.value())\"")
    home = store / ".prefect"
    try:
        r = subprocess.run(["bash", "-euo", "pipefail", "-c", "\n".join(script[:2] + [probe] + script[2:])],
                           env=env, cwd=REPO, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stdout + r.stderr
        assert f"probe http://127.0.0.1:{port}/api False False" in r.stdout, r.stdout
        assert "dicvd-campaign-spec/campaign" in r.stdout and "dicvd-run-stored/run" in r.stdout
        pids = {n: int((home / f"dicvd-{n}.pid").read_text()) for n in ("server", "worker")}
        deadline = time.monotonic() + 400    # the worker picks the run up and processes it
        report = store / "campaigns" / "tiny" / "runs" / "run01" / "stages" / "report" / "manifest.json"
        while time.monotonic() < deadline and not report.exists():
            time.sleep(1)
        assert report.exists(), (home / "worker.log").read_text()[-3000:]
    finally:
        stop = subprocess.run(["bash", "-c", lines[-1].split("#")[0]], env=env, cwd=REPO, capture_output=True,
                              text=True, timeout=120)
    assert stop.returncode == 0, stop.stdout + stop.stderr
    assert not [n for n, pid in pids.items() if _alive(pid)], stop.stdout
    assert not list(home.glob("dicvd-*.pid"))
    assert Store(store).manifest("tiny", "run01", "report")["status"] == "complete"
