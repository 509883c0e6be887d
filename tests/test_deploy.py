"""deploy/prefect.yaml: deployments register, and a process worker runs the campaign deployment."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from storage.store import Store
from tests.helpers import REPO
from tests.recorded import make_run, write_spec

PREFECT = str(Path(sys.executable).with_name("prefect"))


def prefect_cli(*args, env, timeout=300):
    r = subprocess.run([PREFECT, *args], env=env, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"prefect {' '.join(args)}:\n{r.stdout}\n{r.stderr}"
    return r.stdout


def test_campaign_deployment_runs_on_a_process_worker(prefect, tmp_path):
    make_run(tmp_path)
    spec = write_spec(tmp_path)
    store = tmp_path / "store"
    env = {**os.environ, "PREFECT_API_URL": prefect, "DICVD_REPO": str(REPO), "DICVD_STORE": str(store),
           "DICVD_SPEC": str(spec), "PYTHONPATH": str(REPO)}
    prefect_cli("work-pool", "create", "dicvd-local", "--type", "process", "--overwrite", env=env)
    out = prefect_cli("--no-prompt", "deploy", "--all", "--prefect-file", "deploy/prefect.yaml", env=env)
    assert "dicvd-campaign-spec/campaign" in out and "dicvd-run-stored/run" in out
    prefect_cli("deployment", "run", "dicvd-campaign-spec/campaign", env=env)
    prefect_cli("worker", "start", "--pool", "dicvd-local", "--run-once", env=env)  # runs it, then exits
    st = Store(store)
    assert [s.stage for s in st.stages("tiny", "run01")] == ["ingest", "report"]
    assert all(s.status == "complete" for s in st.stages("tiny", "run01"))
