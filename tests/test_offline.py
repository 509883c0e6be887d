"""The dicvd command in a fresh process with no Prefect settings: local mode under the store."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from tests.recorded import make_run, write_spec


def test_cli_runs_offline_with_prefect_home_under_the_store(tmp_path):
    make_run(tmp_path)
    spec = write_spec(tmp_path)
    store = tmp_path / "store"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_") and k != "DO_NOT_TRACK"}
    dicvd = str(Path(sys.executable).with_name("dicvd"))
    r = subprocess.run([dicvd, "--store", str(store), "campaign", "run", str(spec)], env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (store / ".prefect").is_dir() and list((store / ".prefect").glob("*.db")), \
        "Prefect's database should live under the store"
    assert "ingest       Completed" in r.stdout
    noisy = [ln for ln in (r.stdout + r.stderr).splitlines() if "| INFO" in ln or "telemetry" in ln.lower()]
    assert not noisy, noisy
