"""Test set-up: Prefect offline inside the work tree, one Prefect server for the session.

The Prefect server (the test harness, a subprocess on 127.0.0.1) is started once per session by
the ``prefect`` fixture and stopped by it; subprocess tests get its URL through PREFECT_API_URL
so they don't each start an ephemeral server.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
_HOME = REPO / ".prefect-test"
os.environ.setdefault("PREFECT_HOME", str(_HOME))
for k, v in {"PREFECT_SERVER_ANALYTICS_ENABLED": "false", "DO_NOT_TRACK": "1",
             "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": "120",
             "PREFECT_LOGGING_LEVEL": "WARNING", "PREFECT_API_URL": "",
             "PREFECT_SERVER_API_HOST": "127.0.0.1"}.items():
    if k == "PREFECT_API_URL":
        os.environ.pop(k, None)  # tests never talk to a user's server
    else:
        os.environ.setdefault(k, v)
os.environ.pop("DICVD_STORE", None)
sys.path.insert(0, str(REPO))


@pytest.fixture(scope="session")
def prefect():
    """A Prefect server for the whole session; yields its API URL."""
    from prefect.settings import PREFECT_API_URL
    from prefect.testing.utilities import prefect_test_harness
    with prefect_test_harness(server_startup_timeout=120):
        yield PREFECT_API_URL.value()


@pytest.fixture
def store_root(tmp_path) -> Path:
    return tmp_path / "store"
