"""Stage caching through Prefect: Cached on rerun, parameter changes and --force invalidate downstream."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from tests.helpers import REPO
from storage.store import Store
from tests.toy_stages import toy_flow


def finished(store, stage):
    return store.manifest("toy", "run01", stage)["timings"]["finished"]


def test_second_run_is_cached_and_recomputes_nothing(prefect, store_root):
    first = toy_flow(str(store_root))
    assert first == {"toy_a": "Completed", "toy_b": "Completed", "toy_c": "Completed"}
    store = Store(store_root)
    before = {s: finished(store, s) for s in first}
    second = toy_flow(str(store_root))
    assert second == {"toy_a": "Cached", "toy_b": "Cached", "toy_c": "Cached"}
    assert {s: finished(store, s) for s in first} == before  # no stage wrote anything


def test_parameter_change_reruns_that_stage_and_downstream_only(prefect, store_root):
    toy_flow(str(store_root))
    store = Store(store_root)
    a_before = finished(store, "toy_a")
    states = toy_flow(str(store_root), overrides={"toy_b": {"k": 5}})
    assert states == {"toy_a": "Cached", "toy_b": "Completed", "toy_c": "Completed"}
    assert finished(store, "toy_a") == a_before
    assert store.manifest("toy", "run01", "toy_b")["params"] == {"k": 5}
    assert (store.stage_dir("toy", "run01", "toy_c") / "total.txt").read_text() == "c=15"  # 5*(0+1+2)
    # and back: the old parameters are computed again (one version is kept per stage)
    assert toy_flow(str(store_root))["toy_b"] == "Completed"
    assert (store.stage_dir("toy", "run01", "toy_c") / "total.txt").read_text() == "c=6"


def test_force_reruns_stage_and_downstream_not_upstream(prefect, store_root):
    toy_flow(str(store_root))
    states = toy_flow(str(store_root), force=["toy_b"])
    assert states == {"toy_a": "Cached", "toy_b": "Completed", "toy_c": "Completed"}
    states = toy_flow(str(store_root), force=["toy_c"], start_at="toy_c")
    assert states == {"toy_a": "Stored", "toy_b": "Stored", "toy_c": "Completed"}


def test_deleted_artifact_is_recomputed_not_served_from_prefect_cache(prefect, store_root):
    toy_flow(str(store_root))
    store = Store(store_root)
    link = store.stage_dir("toy", "run01", "toy_c")
    os.unlink(link)
    states = toy_flow(str(store_root))
    assert states["toy_c"] == "Completed" and states["toy_b"] == "Cached"
    assert (link / "total.txt").read_text() == "c=6"


def test_sigkill_mid_write_keeps_previous_artifact(prefect, store_root, tmp_path):
    toy_flow(str(store_root), overrides={"toy_a": {"n": 3}})
    store = Store(store_root)
    old = store.manifest("toy", "run01", "toy_a")
    marker = tmp_path / "marker"
    env = {**os.environ, "PREFECT_API_URL": prefect, "TOY_MARKER": str(marker),
           "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, str(REPO / "tests" / "toy_stages.py"), str(store_root),
                             "50", "0.5"], env=env, cwd=REPO)
    try:
        t0 = time.time()
        while not marker.exists():
            assert proc.poll() is None, "the writer exited before it started writing"
            assert time.time() - t0 < 120, "the writer never started writing"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    # the half-written version exists on disk but is not published
    versions = list((store.run_dir("toy", "run01") / "stages" / ".versions").glob("toy_a-*"))
    assert len(versions) == 2
    assert store.manifest("toy", "run01", "toy_a") == old
    assert (store.stage_dir("toy", "run01", "toy_a") / "numbers.txt").read_text().split() == ["0", "1", "2"]
    # the next run completes the stage and sweeps the debris
    states = toy_flow(str(store_root), overrides={"toy_a": {"n": 4}})
    assert states["toy_a"] == "Completed"
    assert (store.stage_dir("toy", "run01", "toy_a") / "numbers.txt").read_text().split() == ["0", "1", "2", "3"]
    assert len(list((store.run_dir("toy", "run01") / "stages" / ".versions").glob("toy_a-*"))) == 1


def test_fully_cached_rerun_sweeps_a_killed_writes_debris(prefect, store_root, tmp_path, capsys):
    """issue 12: the debris of a kill -9 was only swept by the next *write* of that stage."""
    toy_flow(str(store_root))
    store = Store(store_root)
    marker = tmp_path / "marker"
    env = {**os.environ, "PREFECT_API_URL": prefect, "TOY_MARKER": str(marker), "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, str(REPO / "tests" / "toy_stages.py"), str(store_root),
                             "50", "0.5"], env=env, cwd=REPO)
    try:
        t0 = time.time()
        while not marker.exists():
            assert proc.poll() is None, "the writer exited before it started writing"
            assert time.time() - t0 < 120, "the writer never started writing"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    versions = store.run_dir("toy", "run01") / "stages" / ".versions"
    assert len(list(versions.glob("toy_a-*"))) == 2
    capsys.readouterr()
    assert toy_flow(str(store_root)) == {"toy_a": "Cached", "toy_b": "Cached", "toy_c": "Cached"}
    assert len(list(versions.glob("toy_a-*"))) == 1, "a fully cached rerun left the debris"
    assert "run01: removed 1 interrupted write(s) (toy_a)" in capsys.readouterr().err
