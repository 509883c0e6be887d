"""Prefect settings for offline local use, applied before Prefect is imported.

Without a user's PREFECT_API_URL, Prefect runs in its local (ephemeral) mode with its home under the
store, analytics off and quiet logs; a user who sets PREFECT_API_URL gets their own server and
their own settings for everything they set themselves.
"""
from __future__ import annotations

import os
from pathlib import Path

DEFAULTS = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "1",
    "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
    "PREFECT_LOGGING_LEVEL": "WARNING",
    "PREFECT_LOGGING_LOG_PRINTS": "false",
    "PREFECT_UI_ENABLED": "false",
    "PREFECT_CLI_PROMPT": "false",
    "PREFECT_RESULTS_PERSIST_BY_DEFAULT": "true",
}


def configure_prefect(store_root: Path) -> dict[str, str]:
    """Set Prefect's environment for a dicvd process; returns what was set.

    Must run before ``import prefect``: Prefect reads some settings (logging) at import.
    Settings the user already exported are kept.
    """
    applied = {}
    wanted = dict(DEFAULTS)
    wanted["PREFECT_HOME"] = str(Path(store_root).resolve() / ".prefect")
    if os.environ.get("PREFECT_API_URL"):
        wanted.pop("PREFECT_UI_ENABLED")
    for k, v in wanted.items():
        if k not in os.environ:
            os.environ[k] = v
            applied[k] = v
    Path(os.environ["PREFECT_HOME"]).mkdir(parents=True, exist_ok=True)
    return applied


def spec_flow_run_name() -> str:
    """Flow run name of the spec-file deployment: the campaign the spec names (its file name if the
    spec cannot be read; the flow itself then refuses it with the reason)."""
    from prefect.runtime import flow_run
    spec_path = Path(str(flow_run.parameters.get("spec_path", "campaign")))
    try:
        import yaml
        name = yaml.safe_load(spec_path.read_text()).get("campaign")
    except Exception:   # noqa: BLE001 - naming must not fail a run; validation reports the problem
        name = None
    return f"{name}" if isinstance(name, str) and name else spec_path.name


# --- the local (temporary) Prefect server of a dicvd command ---------------------------------------
#
# Prefect's local mode starts `uvicorn prefect.server.api.server:create_app` as a child process
# (prefect.server.api.server.SubprocessASGIServer) and stops it from an atexit hook. That leaves two
# defects this module mends, keeping Prefect's own start-up (port choice, health polling, timeout):
#
# * a command killed with SIGKILL (or dying without atexit) never stops the child: the server ran on
#   as an orphan for minutes. Our child watches its parent and ends when the parent is gone.
# * atexit stopped the server right after the client had flushed its last task-run events, while the
#   server's task_run_recorder was still writing them: the shutdown cancelled those writes and printed
#   "task_run_recorder - Error flushing 1 events" tracebacks on the console (76-152 lines a command).
#   Our stop waits until the server has recorded the final state of every task run of this command,
#   then stops it (SIGTERM, SIGKILL after a grace period). Its output goes to a log file under
#   PREFECT_HOME, not the user's console; a command whose server logged errors says so in one line.

def serve_watching_parent(parent_pid: int, uvicorn_args: list[str]) -> None:
    """The server process: uvicorn as Prefect starts it, ended when ``parent_pid`` is gone.

    A thread polls getppid(): unlike PR_SET_PDEATHSIG, which fires when the parent's forking *thread*
    ends, it follows the parent process whichever thread started the server, on any POSIX system.
    """
    import signal
    import sys
    import threading
    import time

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.2)
        os.kill(os.getpid(), signal.SIGTERM)   # uvicorn's graceful shutdown ...
        time.sleep(STOP_GRACE_S)
        os._exit(1)                            # ... or none

    threading.Thread(target=watch, daemon=True, name="dicvd-parent-watch").start()
    if os.getppid() != parent_pid:             # the parent died before the thread started
        os._exit(1)
    from uvicorn.main import main
    sys.argv = ["uvicorn", *uvicorn_args]
    main()


STOP_GRACE_S = 10.0          # SIGTERM -> SIGKILL
RECORD_TIMEOUT_S = 60.0      # waiting for the server to record this command's task runs

_task_runs: dict[str, tuple[str, str]] = {}    # task run id -> (state type, state name) as the client saw it


def note_task_run(state) -> None:
    """Remember a finished task run so the local server is stopped only after it has recorded it."""
    tid = getattr(getattr(state, "state_details", None), "task_run_id", None)
    if tid is not None and state.is_final():
        _task_runs[str(tid)] = (state.type.value, state.name)


_server_class = None


def local_server_class():
    """The SubprocessASGIServer subclass for a dicvd command (imports Prefect's server module)."""
    global _server_class
    if _server_class is not None:
        return _server_class
    from prefect.server.api.server import SubprocessASGIServer

    class LocalServer(SubprocessASGIServer):
        log_path: Path | None = None
        # a command's temporary server: ephemeral (no scheduler, no UI), on loopback, its log kept only
        # when it has errors. `dicvd server` (flows/server.py) sets these for a lasting one.
        host = "127.0.0.1"
        ephemeral = True
        log_file: Path | None = None      # fixed log path, always kept (else server-<pid>.log)

        def _run_uvicorn_command(self):
            import subprocess
            import sys
            from prefect.settings import get_current_settings
            import prefect
            home = Path(os.environ.get("PREFECT_HOME", "."))
            home.mkdir(parents=True, exist_ok=True)
            self.log_path = self.log_file or home / f"server-{os.getpid()}.log"
            log = open(self.log_path, "ab")
            mode = ({"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1"} if self.ephemeral else {})
            try:
                return subprocess.Popen(
                    [sys.executable, "-m", "tasks.prefect_env", "serve", str(os.getpid()),
                     "--app-dir", str(prefect.__module_path__.parent), "--factory",
                     "prefect.server.api.server:create_app", "--host", self.host, "--port", str(self.port),
                     "--log-level", "error" if self.ephemeral else "warning", "--lifespan", "on"],
                    env={**os.environ, **mode, "PREFECT__SERVER_FINAL": "1",
                         **get_current_settings().to_environment_variables(exclude_unset=True)},
                    stdin=subprocess.DEVNULL, stdout=log, stderr=log,
                    start_new_session=True)   # Ctrl-C reaches the command, which then stops the server in order
            finally:
                log.close()

        def stop(self) -> None:
            proc = self.server_process
            if proc is not None and proc.poll() is None:
                try:
                    _drain_clients()
                    missing = _wait_recorded(self.api_url, dict(_task_runs), RECORD_TIMEOUT_S,
                                             alive=lambda: proc.poll() is None)
                    if missing:
                        _say(f"Prefect's local server had not recorded {missing} task run(s) after "
                             f"{RECORD_TIMEOUT_S:.0f} s; stopping it (the store is complete, Prefect's "
                             "history is not)")
                except KeyboardInterrupt:   # a second Ctrl-C: stop now
                    pass
                _end(proc, STOP_GRACE_S)
            self.server_process = None
            type(self)._instances.pop(getattr(self, "_instance_key", None), None)
            self.running = False
            if self.log_file is None:
                _report_log(self.log_path)

    _server_class = LocalServer
    return LocalServer


def start_local_server(timeout_s: float | None = None):
    """Start this command's local Prefect server unless Prefect already has an API to talk to.

    Call from the main thread before the first flow, after :func:`configure_prefect`. Returns the
    server (whose ``api_url`` the flows use) or None when the user's (or a test harness') server is set.
    """
    from prefect.server.api.server import SubprocessASGIServer
    from prefect.settings import PREFECT_API_URL
    if PREFECT_API_URL.value():
        return None
    LocalServer = local_server_class()
    existing = SubprocessASGIServer._instances.get(None)
    if existing is not None and existing.running:
        return existing if isinstance(existing, LocalServer) else None   # not ours: leave it be
    SubprocessASGIServer._instances.pop(None, None)
    server = LocalServer()          # registered under Prefect's default key: Prefect's clients use it
    try:
        server.start(timeout=timeout_s)
    except Exception as e:   # noqa: BLE001 - Prefect raises RuntimeError, httpx errors...
        from dicvd.errors import DicvdError
        proc, server.server_process = server.server_process, None
        log_path, server.log_path = server.log_path, None    # kept for the user (stop() would remove it)
        if proc is not None and proc.poll() is None:
            _end(proc, STOP_GRACE_S)
        SubprocessASGIServer._instances.pop(None, None)
        reason = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
        raise DicvdError(f"Prefect's local server did not come up ({reason}); its log is {log_path}. "
                         "Raise PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS (now "
                         f"{os.environ.get('PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS', '120')} s) or "
                         "export PREFECT_API_URL of a running server") from None
    return server


def _say(msg: str) -> None:
    import sys
    print(msg, file=sys.stderr, flush=True)


def _drain_clients(timeout_s: float = 30.0) -> None:
    """Send what Prefect's client-side event and log workers still hold (no-op when already drained)."""
    try:
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker
    except ImportError:
        return
    for worker in (EventsWorker, APILogWorker):
        try:
            worker.drain_all(timeout=timeout_s)
        except Exception:   # noqa: BLE001 - shutting down: the wait below tells what reached the server
            pass


def _wait_recorded(api_url: str, expected: dict, timeout_s: float, alive=lambda: True) -> int:
    """Wait until the server shows every task run in ``expected`` in its final state; returns how many
    it still did not after ``timeout_s``."""
    import time
    import httpx
    pending = dict(expected)
    t_end = time.monotonic() + timeout_s
    with httpx.Client(base_url=api_url, timeout=10.0) as client:
        while pending and time.monotonic() < t_end and alive():
            ids = list(pending)
            for i in range(0, len(ids), 200):
                try:
                    r = client.post("/task_runs/filter", json={
                        "task_runs": {"id": {"any_": ids[i:i + 200]}}, "limit": 200})
                    r.raise_for_status()
                except httpx.HTTPError:
                    continue
                for tr in r.json():
                    want = pending.get(tr["id"])
                    if want and tr.get("state_type") == want[0] and tr.get("state_name") == want[1]:
                        pending.pop(tr["id"])
            if pending:
                time.sleep(0.1)
    return len(pending)


def _end(proc, grace_s: float) -> None:
    """SIGTERM, then SIGKILL after ``grace_s``; returns when the process has ended."""
    import subprocess
    proc.terminate()
    try:
        proc.wait(timeout=grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _report_log(log_path: Path | None) -> None:
    """One line if the server logged errors (the log is kept); else the log is removed."""
    if log_path is None or not log_path.exists():
        return
    text = log_path.read_text(errors="replace")
    errors = sum(1 for ln in text.splitlines() if "| ERROR" in ln or ln.startswith("Traceback"))
    if errors:
        _say(f"Prefect's local server logged {errors} error(s); see {log_path}")
    else:
        log_path.unlink(missing_ok=True)


if __name__ == "__main__":   # python -m tasks.prefect_env serve PARENT_PID UVICORN_ARGS...
    import sys
    if len(sys.argv) < 3 or sys.argv[1] != "serve":
        sys.exit("usage: python -m tasks.prefect_env serve PARENT_PID UVICORN_ARGS...")
    serve_watching_parent(int(sys.argv[2]), sys.argv[3:])
