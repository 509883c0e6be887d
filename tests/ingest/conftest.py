"""Fixtures of the ingest tests: Aravis' fake GigE Vision camera on 127.0.0.1 as a subprocess, and
busy processes that load every core (the loaded machine live acquisitions must cope with)."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

FAKE_GV = "arv-fake-gv-camera-0.8"


def _aravis_or_skip():
    try:
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as e:
        pytest.skip(f"Aravis not available: {e}")
    return Aravis


@pytest.fixture
def aravis():
    return _aravis_or_skip()


@pytest.fixture
def fake_gv():
    """Start ``arv-fake-gv-camera-0.8 -i 127.0.0.1`` (optionally with packet loss); stop it by PID.

    Yields ``start(serial, lost_per_thousand=None) -> address``; the camera is ready (answers
    discovery) when ``start`` returns.
    """
    Aravis = _aravis_or_skip()
    if shutil.which(FAKE_GV) is None:
        pytest.skip(f"{FAKE_GV} not installed (Debian package aravis-tools)")
    procs: list[subprocess.Popen] = []

    def start(serial: str = "DICVD-T", lost_per_thousand: int | None = None) -> str:
        cmd = [FAKE_GV, "-i", "127.0.0.1", "-s", serial]
        if lost_per_thousand:
            cmd += ["-r", str(int(lost_per_thousand))]  # the fake camera drops GVSP packets
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        procs.append(p)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            if p.poll() is not None:
                pytest.fail(f"{FAKE_GV} exited with {p.returncode} (port 3956 on 127.0.0.1 in use?)")
            Aravis.update_device_list()
            found = {Aravis.get_device_serial_nbr(i): Aravis.get_device_address(i)
                     for i in range(Aravis.get_n_devices())}
            if found.get(serial) == "127.0.0.1":
                return "127.0.0.1"
            time.sleep(0.2)
        pytest.fail(f"{FAKE_GV} -s {serial} did not answer discovery on 127.0.0.1 within 15 s")

    yield start
    for p in procs:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGTERM)
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()


@pytest.fixture
def busy_cpus():
    """Load every core with a busy process for the test's duration; stopped by PID afterwards.

    Yields the number of busy processes.
    """
    n = os.cpu_count() or 2
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    yield n
    for p in procs:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
