"""`dicvd server` figures: start-up, a deployment run picked up and processed, a watch pass with
nothing new, stop. One server on a free port of 127.0.0.1, stopped by PID at the end.

    .venv/bin/python bench/bench_server.py

Baseline for the flow run: the same campaign in-process on that server (`dicvd campaign run` with
PREFECT_API_URL set), so the figure is what a deployment run adds (worker poll, process start,
pull step), not what the stages cost.
"""
from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
VENV = Path(sys.executable).parent.parent
DICVD = str(VENV / "bin" / "dicvd")
PREFECT = str(VENV / "bin" / "prefect")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_final(api: str, fr_id: str, timeout_s: float = 900) -> tuple[dict, float]:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout_s:
        fr = httpx.get(f"{api}/flow_runs/{fr_id}", timeout=30).json()
        if fr["state_type"] in ("COMPLETED", "FAILED", "CRASHED", "CANCELLED"):
            return fr, time.perf_counter() - t0
        time.sleep(0.2)
    raise SystemExit(f"flow run {fr_id} did not finish in {timeout_s} s")


def main() -> None:
    from tests.recorded import make_run, write_spec
    tmp = Path(tempfile.mkdtemp(prefix="bench-server-"))
    make_run(tmp)
    spec = write_spec(tmp)
    store = tmp / "store"
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_") and k != "DO_NOT_TRACK"}
    env.update({"PYTHONPATH": str(REPO), "PATH": f"{VENV}/bin:{env.get('PATH', '')}",
                "DICVD_PREFECT_PORT": str(port), "PREFECT_WORKER_QUERY_SECONDS": "1"})
    t0 = time.perf_counter()
    subprocess.run([DICVD, "--store", str(store), "server", "start"], env=env, check=True, capture_output=True)
    t_start = time.perf_counter() - t0
    try:
        exports = subprocess.run([DICVD, "--store", str(store), "server", "env"], env=env, check=True,
                                 capture_output=True, text=True).stdout
        env.update(dict(ln.removeprefix("export ").split("=", 1) for ln in exports.splitlines()))
        api = env["PREFECT_API_URL"]
        t0 = time.perf_counter()
        subprocess.run([PREFECT, "--no-prompt", "deploy", "--all", "--prefect-file", "deploy/prefect.yaml"],
                       env={**env, "DICVD_SPEC": str(spec)}, cwd=REPO, check=True, capture_output=True)
        t_deploy = time.perf_counter() - t0
        t0 = time.perf_counter()
        subprocess.run([DICVD, "campaign", "run", str(spec)], env=env, check=True, capture_output=True)
        t_inproc = time.perf_counter() - t0          # computes (first time): the baseline below is cached
        t0 = time.perf_counter()
        subprocess.run([DICVD, "campaign", "run", str(spec)], env=env, check=True, capture_output=True)
        t_inproc_cached = time.perf_counter() - t0

        def deployment_run(name: str, *params: str) -> tuple[float, float, str]:
            t0 = time.perf_counter()
            out = subprocess.run([PREFECT, "deployment", "run", name, *params], env=env, check=True,
                                 capture_output=True, text=True).stdout
            fr_id = re.search(r"UUID: ([0-9a-f-]{36})", out).group(1)
            fr, _ = _wait_final(api, fr_id)
            assert fr["state_name"] == "Completed", fr["state"]
            started = httpx.get(f"{api}/flow_runs/{fr_id}", timeout=30).json()["start_time"]
            return time.perf_counter() - t0, fr["total_run_time"], started

        t_camp, run_camp, _ = deployment_run("dicvd-campaign-spec/campaign")
        t_watch1, run_watch1, _ = deployment_run("dicvd-watch/watch", "-p", "quiet_s=0")
        t_watch2, run_watch2, _ = deployment_run("dicvd-watch/watch", "-p", "quiet_s=0")
    finally:
        t0 = time.perf_counter()
        subprocess.run([DICVD, "--store", str(store), "server", "stop"], env=env, capture_output=True)
        t_stop = time.perf_counter() - t0
    print(f"dicvd server start (server up and worker polling)   {t_start:6.1f} s")
    print(f"prefect deploy --all (3 deployments)                {t_deploy:6.1f} s")
    print(f"dicvd campaign run on that server, computing        {t_inproc:6.1f} s")
    print(f"dicvd campaign run on that server, all cached       {t_inproc_cached:6.1f} s  (baseline)")
    print(f"campaign deployment run, cached: request -> final   {t_camp:6.1f} s  ({t_camp / t_inproc_cached:.1f}x the "
          f"baseline; flow run time {run_camp:.1f} s)")
    print(f"watch pass, first (looks at every run, all cached)  {t_watch1:6.1f} s  (flow run time {run_watch1:.1f} s)")
    print(f"watch pass, nothing changed                         {t_watch2:6.1f} s  (flow run time {run_watch2:.1f} s)")
    print(f"dicvd server stop (both processes ended)            {t_stop:6.1f} s")


if __name__ == "__main__":
    main()
