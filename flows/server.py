"""`dicvd server start|stop|status|env`: a Prefect server and a process worker for one machine.

    dicvd server start ── spawns the worker process (its own session, log worker.log), which
        │                 starts the server as its child (tasks.prefect_env's server, not
        │                 ephemeral: scheduler and UI on), then polls the work pool
        │                 ``dicvd-local`` and runs the deployments' flow runs
    dicvd server stop ─── SIGTERM to the worker: it stops polling, stops its server and exits;
                          SIGKILL after the grace period; returns when both have ended

Its files are under the store's Prefect home, one folder per machine
(``<store>/.prefect/dicvd-server/<host>/``): ``worker.pid``, ``server.pid``, ``worker.log``,
``server.log``, ``server.json`` (API URL, pool, host); Prefect's database is ``<store>/.prefect/prefect.db``. The server watches the worker (tasks.prefect_env.serve_watching_parent):
a worker killed with SIGKILL takes its server with it, nothing is left running.

With ``--api URL`` only a worker is started, polling another machine's server (several machines
sharing one store path and one server).
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from dicvd.errors import DicvdError

POOL = "dicvd-local"
DEFAULT_PORT = 4200
START_TIMEOUT_S = 300.0       # server start-up (8-25 s, more on a loaded machine) and the worker's first poll
STOP_GRACE_S = 20.0           # SIGTERM -> SIGKILL
REPO = Path(__file__).resolve().parents[1]   # what the deployments' pull step sets as working directory


@dataclass(frozen=True)
class ServerFiles:
    """Where `dicvd server` keeps its PIDs, logs and settings: ``<store>/.prefect/dicvd-server/<host>/``
    (one folder per machine: several machines' workers may share one store)."""

    home: Path      # the store's Prefect home (Prefect's database, results)
    dir: Path

    @property
    def worker_pid(self) -> Path:
        return self.dir / "worker.pid"

    @property
    def server_pid(self) -> Path:
        return self.dir / "server.pid"

    @property
    def worker_log(self) -> Path:
        return self.dir / "worker.log"

    @property
    def server_log(self) -> Path:
        return self.dir / "server.log"

    @property
    def info(self) -> Path:
        return self.dir / "server.json"


def files(store_root: Path) -> ServerFiles:
    home = Path(store_root).resolve() / ".prefect"
    return ServerFiles(home, home / "dicvd-server" / socket.gethostname())


def prefect_env(store_root: Path, api_url: str) -> dict[str, str]:
    """What a shell (and the worker's flow runs) need to use that server offline."""
    return {"PREFECT_API_URL": api_url, "PREFECT_HOME": str(files(store_root).home),
            "PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1",
            "DICVD_REPO": str(REPO), "DICVD_STORE": str(Path(store_root).resolve())}


# --- processes ------------------------------------------------------------------------------------

def _alive(pid: int | None) -> bool:
    """The process exists and is not a zombie."""
    if not pid:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(") ", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def _ours(pid: int) -> bool:
    """The PID is still a process we started (not a reused PID): its command line names Prefect or us."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return True     # no /proc: trust the pid file
    return any(w in cmd for w in ("prefect", "flows.server", "uvicorn"))


def _read_pid(path: Path) -> int | None:
    try:
        return int(path.read_text().strip())
    except (OSError, ValueError):
        return None


def running_pid(path: Path) -> int | None:
    pid = _read_pid(path)
    return pid if pid and _alive(pid) and _ours(pid) else None


def _wait_gone(pid: int, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not _alive(pid):
            return True
        time.sleep(0.1)
    return not _alive(pid)


def _signal(pid: int, sig: int, group: bool) -> None:
    try:
        os.killpg(pid, sig) if group else os.kill(pid, sig)
    except (ProcessLookupError, PermissionError):
        if group:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass


def _stop_one(name: str, pidfile: Path, grace_s: float, say, group: bool) -> bool:
    """SIGTERM, SIGKILL after ``grace_s``; True when the process has ended (its pid file removed)."""
    pid = _read_pid(pidfile)
    if pid is None:
        say(f"{name}: not running (no {pidfile})")
        return True
    if not _alive(pid) or not _ours(pid):
        say(f"{name}: pid {pid} had already ended")
        pidfile.unlink(missing_ok=True)
        return True
    _signal(pid, signal.SIGTERM, group=False)   # the worker stops polling, stops its server, exits
    if not _wait_gone(pid, grace_s):
        say(f"{name}: pid {pid} still running {grace_s:g} s after SIGTERM; sending SIGKILL")
        _signal(pid, signal.SIGKILL, group=group)
        if not _wait_gone(pid, 10):
            say(f"{name}: pid {pid} did not end; {pidfile} kept")
            return False
    pidfile.unlink(missing_ok=True)
    say(f"{name}: pid {pid} stopped")
    return True


def _port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _tail(path: Path, n: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return f"(no {path})"


def _api(api_url: str, method: str, path: str, body: dict | None = None, timeout_s: float = 10.0):
    """One call to the Prefect REST API; None when the server does not answer."""
    import httpx
    try:
        r = httpx.request(method, f"{api_url}{path}", json=body, timeout=timeout_s)
        r.raise_for_status()
        return r.json() if r.content else {}
    except (httpx.HTTPError, ValueError):
        return None


def _worker_online(api_url: str, pool: str, name: str) -> bool:
    workers = _api(api_url, "POST", f"/work_pools/{pool}/workers/filter", {}) or []
    return any(w.get("name") == name and w.get("status") == "ONLINE" for w in workers)


# --- the commands -----------------------------------------------------------------------------------

def start(store_root: Path, host: str = "127.0.0.1", port: int = DEFAULT_PORT, api: str | None = None,
          pool: str = POOL, limit: int | None = None, say=print) -> dict:
    """Start the worker (and, without ``api``, its server); returns server.json once the worker polls."""
    f = files(store_root)
    f.dir.mkdir(parents=True, exist_ok=True)
    for pidfile in (f.worker_pid, f.server_pid):
        pid = running_pid(pidfile)
        if pid:
            raise DicvdError(f"dicvd server is already running for store {Path(store_root).resolve()} "
                             f"(pid {pid} in {pidfile}); `dicvd server status`, or `dicvd server stop` first")
    if api is None and not _port_free(host, port):
        raise DicvdError(f"port {port} on {host} is in use (another Prefect server?); choose another with "
                         f"--port or DICVD_PREFECT_PORT")
    api_url = api or f"http://127.0.0.1:{port}/api"
    name = f"dicvd-{socket.gethostname()}-{os.getpid()}"
    info = {"api_url": api_url, "host": None if api else host, "port": None if api else port, "pool": pool,
            "worker": name, "store": str(Path(store_root).resolve()), "own_server": api is None,
            "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    f.info.write_text(json.dumps(info, indent=2))
    cmd = [sys.executable, "-m", "flows.server", "worker", "--store", str(store_root), "--pool", pool,
           "--name", name, "--api", api_url]
    if api is None:
        cmd += ["--serve", host, str(port)]
    if limit:
        cmd += ["--limit", str(limit)]
    env = {**os.environ, **prefect_env(store_root, api_url), "PREFECT_UI_ENABLED": "true",
           "PREFECT_LOGGING_LEVEL": os.environ.get("DICVD_WORKER_LOG_LEVEL", "INFO"),   # worker.log: what ran
           "PYTHONPATH": os.pathsep.join([str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    with open(f.worker_log, "ab") as log:
        proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                                start_new_session=True)
    f.worker_pid.write_text(f"{proc.pid}\n")
    t0 = time.monotonic()
    while not _worker_online(api_url, pool, name):
        if proc.poll() is not None:
            f.worker_pid.unlink(missing_ok=True)
            raise DicvdError(f"the dicvd worker ended (exit code {proc.returncode}) before it polled {api_url}; "
                             f"the end of {f.worker_log}:\n{_tail(f.worker_log)}")
        if time.monotonic() - t0 > START_TIMEOUT_S:
            say(f"no worker polling after {START_TIMEOUT_S:g} s; stopping it")
            stop(store_root, say=say)
            raise DicvdError(f"the dicvd worker did not come up within {START_TIMEOUT_S:g} s; see {f.worker_log} "
                             f"and {f.server_log}")
        time.sleep(0.5)
    server_pid = _read_pid(f.server_pid)
    say(f"Prefect server {api_url.removesuffix('/api')}"
        + (f" (listening on {host}:{port}, pid {server_pid}, log {f.server_log})" if api is None else " (not ours)"))
    say(f"worker {name} on pool {pool!r} (pid {proc.pid}, log {f.worker_log}), up in {time.monotonic() - t0:.1f} s")
    say(f'next: eval "$(dicvd --store {Path(store_root).resolve()} server env)"   # this shell uses that server')
    return info


def stop(store_root: Path, grace_s: float | None = None, say=print) -> bool:
    """Stop the worker (it stops its server), then make sure the server has ended too."""
    f = files(store_root)
    grace_s = float(os.environ.get("DICVD_STOP_GRACE_S", STOP_GRACE_S)) if grace_s is None else grace_s
    ok = _stop_one("worker", f.worker_pid, grace_s, say, group=True)
    ok = _stop_one("server", f.server_pid, grace_s, say, group=True) and ok
    return ok


def status(store_root: Path, say=print) -> bool:
    """Print the server, the worker, the deployments (schedules on or off) and the last flow runs;
    True when the worker (and its server, if it has one) is running."""
    f = files(store_root)
    try:
        info = json.loads(f.info.read_text())
    except (OSError, json.JSONDecodeError):
        info = {}
    wpid, spid = running_pid(f.worker_pid), running_pid(f.server_pid)
    api_url = info.get("api_url") or f"http://127.0.0.1:{DEFAULT_PORT}/api"
    healthy = _api(api_url, "GET", "/health") is not None
    own = info.get("own_server", True)
    say(f"server  {api_url.removesuffix('/api')}: {'up' if healthy else 'not answering'}"
        + (f", pid {spid}" if spid else ", no server process of ours" if own else " (another machine's)")
        + (f", log {f.server_log}" if own else ""))
    online = healthy and wpid and _worker_online(api_url, info.get("pool", POOL), info.get("worker", ""))
    say(f"worker  {info.get('worker', '-')} on pool {info.get('pool', POOL)!r}: "
        + (f"polling, pid {wpid}" if online else f"pid {wpid}, not polling" if wpid else "not running")
        + f", log {f.worker_log}")
    if healthy:
        for d in _api(api_url, "POST", "/deployments/filter", {"limit": 50}) or []:
            flow = _api(api_url, "GET", f"/flows/{d['flow_id']}") or {}
            sched = ", ".join(f"{_describe(s['schedule'])} {'ON' if s.get('active') else 'off'}"
                              for s in d.get("schedules") or []) or "no schedule"
            say(f"deployment  {flow.get('name', '?')}/{d['name']}: {sched}")
        runs = _api(api_url, "POST", "/flow_runs/filter", {"limit": 8, "sort": "START_TIME_DESC",
                                                            "flow_runs": {"state": {"type": {"not_any_": ["SCHEDULED"]}}}})
        for r in runs or []:
            say(f"flow run  {r['name']:<32} {r.get('state_name') or '-':<10} {r.get('start_time') or '-'}")
    return bool(wpid and online and (spid or not own))


#: the deployments of deploy/prefect.yaml by their short names
DEPLOYMENTS = {"campaign": "dicvd-campaign-spec/campaign", "watch": "dicvd-watch/watch",
               "run": "dicvd-run-stored/run"}


def api_url_of(store_root: Path) -> str:
    """The API URL `dicvd server start` recorded for this store (else the default port's)."""
    try:
        return json.loads(files(store_root).info.read_text())["api_url"]
    except (OSError, ValueError, KeyError):
        return f"http://127.0.0.1:{os.environ.get('DICVD_PREFECT_PORT', DEFAULT_PORT)}/api"


def running_api_url(store_root: Path) -> str | None:
    """The API URL of this store's `dicvd server` when its worker runs and the server answers, else None."""
    f = files(store_root)
    if not f.info.exists() or running_pid(f.worker_pid) is None:
        return None
    api_url = api_url_of(store_root)
    return api_url if _api(api_url, "GET", "/health", timeout_s=5.0) is not None else None


def set_schedule(store_root: Path, deployment: str, active: bool, say=print) -> dict:
    """Switch the schedules of a deployment (``campaign``, ``watch`` or FLOW/NAME) on or off;
    returns the deployment as the server has it afterwards."""
    api_url = api_url_of(store_root)
    full = DEPLOYMENTS.get(deployment, deployment)
    if _api(api_url, "GET", "/health") is None:
        raise DicvdError(f"no Prefect server answers on {api_url}; start it: dicvd server start")
    d = _api(api_url, "GET", f"/deployments/name/{full}")
    if not d:
        raise DicvdError(f"no deployment {full!r} on {api_url} (deployments: {sorted(DEPLOYMENTS)}); register "
                         f"them first: eval \"$(dicvd server env)\"; DICVD_SPEC=SPEC.yaml prefect --no-prompt deploy "
                         f"--all --prefect-file deploy/prefect.yaml")
    if not d.get("schedules"):
        raise DicvdError(f"deployment {full!r} has no schedule")
    for sch in d["schedules"]:
        if _api(api_url, "PATCH", f"/deployments/{d['id']}/schedules/{sch['id']}", {"active": active}) is None:
            raise DicvdError(f"{api_url} refused to switch the schedule {sch['id']} of {full!r}")
        say(f"{full}: {_describe(sch['schedule'])} {'ON' if active else 'off'}")
    return _api(api_url, "GET", f"/deployments/{d['id']}") or d


def _describe(schedule: dict) -> str:
    if schedule.get("cron"):
        return f"cron {schedule['cron']!r} {schedule.get('timezone') or 'UTC'}"
    if schedule.get("interval"):
        return f"every {schedule['interval']:g} s"
    return "rrule" if schedule.get("rrule") else "schedule"


# --- the worker process -------------------------------------------------------------------------------

def run_worker(store_root: str, pool: str, name: str, serve: tuple[str, int] | None, limit: int | None) -> int:
    """The worker process: its server (if ``serve``) as a child watching it, then Prefect's process
    worker polling ``pool`` until SIGTERM/SIGINT; then the server is stopped in order."""
    import asyncio
    f = files(Path(store_root))
    server = None
    try:
        if serve is not None:
            from tasks.prefect_env import local_server_class
            host, port = serve

            class LastingServer(local_server_class()):   # scheduler and UI on, log kept
                ephemeral = False
                log_file = f.server_log

            LastingServer.host = host
            server = LastingServer(port)
            server.start(timeout=START_TIMEOUT_S)
            if server.port != port:     # Prefect moves to a random port when uvicorn cannot bind
                print(f"the server could not bind {host}:{port} (it took {server.port}); stopping", flush=True)
                return 1
            f.server_pid.write_text(f"{server.server_process.pid}\n")
            print(f"server up on {host}:{port} (pid {server.server_process.pid})", flush=True)
        from prefect.utilities.processutils import setup_signal_handlers_worker
        from prefect.workers.process import ProcessWorker
        setup_signal_handlers_worker(os.getpid(), "the dicvd worker", lambda m, **_: print(m, flush=True))
        worker = ProcessWorker(name=name, work_pool_name=pool, limit=limit)
        try:
            asyncio.run(worker.start(printer=lambda *a, **_: print(*a, flush=True)))
        except (KeyboardInterrupt, asyncio.CancelledError):
            print(f"worker {name} stopped", flush=True)
        return 0
    finally:
        if server is not None:
            server.stop()
            f.server_pid.unlink(missing_ok=True)
            print("server stopped", flush=True)


if __name__ == "__main__":   # python -m flows.server worker --store S --pool P --name N --api URL [--serve H P]
    import argparse
    ap = argparse.ArgumentParser(prog="python -m flows.server")
    ap.add_argument("what", choices=["worker"])
    ap.add_argument("--store", required=True)
    ap.add_argument("--pool", default=POOL)
    ap.add_argument("--name", required=True)
    ap.add_argument("--api", required=True)
    ap.add_argument("--serve", nargs=2, metavar=("HOST", "PORT"))
    ap.add_argument("--limit", type=int)
    a = ap.parse_args()
    sys.exit(run_worker(a.store, a.pool, a.name, (a.serve[0], int(a.serve[1])) if a.serve else None, a.limit))
