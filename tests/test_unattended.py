"""Unattended processing: a failed run is listed with its reason and the others finish; the watch
flow processes what appeared or changed; retries only where the cause passes by itself.

* `dicvd ls` lists a run that failed (stage, reason) from its state.json (before: a run refused in
  ingest had no stage, so `ls` showed nothing of it, and nothing said that it failed);
* the watcher leaves a run whose files are still changing for its next pass, and a run that failed
  for a lasting reason until its inputs change;
* a stage whose lock another writer holds is retried; a bug or a bad input runs once; a source file
  that changes while a stage reads it (a copy in progress) is refused and nothing is published.
"""
from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import filelock
import pytest
from prefect import flow

from dicvd.errors import DicvdError
from storage.store import Store
from tests.helpers import run_cli
from tests.recorded import make_run, spec_dict, write_spec


def _campaign(folder: Path, runs: list[str]) -> Path:
    """The tiny campaign, each run in its own folder (copies of run01's files)."""
    if not (folder / "run01").exists():
        make_run(folder)
    for r in runs:
        if not (folder / r).exists():
            shutil.copytree(folder / "run01", folder / r)
    spec = spec_dict(folder)
    one = json.dumps(spec["runs"][0])
    spec["runs"] = [json.loads(one.replace("run01", r)) for r in runs]
    return write_spec(folder, spec)


def _break_daq(folder: Path, run: str) -> None:
    """The run's DAQ log without its trigger channel: ingest refuses it, naming the channel."""
    daq = folder / run / "daq.csv"
    lines = daq.read_text().splitlines()
    daq.write_text("\n".join(ln.replace("trigger_V", "trig_x") if i == 0 else ln for i, ln in enumerate(lines)) + "\n")


# --- a failed run in dicvd ls ----------------------------------------------------------------------

def test_failed_run_is_listed_with_its_reason_and_the_others_finish(prefect, tmp_path):
    spec = _campaign(tmp_path, ["run01", "run02"])
    _break_daq(tmp_path, "run02")
    store = tmp_path / "store"
    r = run_cli("campaign", "run", spec, store=store)
    assert r.exit_code == 2 and "1 of 2 runs failed" in r.output, r.output
    st = Store(store)
    failed = st.run_state("tiny", "run02")
    assert failed["state"] == "Failed" and failed["stage"] == "ingest", failed
    assert "trigger_V" in failed["reason"] and "daq.csv" in failed["reason"], failed["reason"]
    assert st.run_state("tiny", "run01")["state"] == "Completed"     # the other one was processed
    assert st.manifest("tiny", "run01", "report")["status"] == "complete"
    ls = run_cli("ls", "tiny", store=store)
    assert ls.exit_code == 0, ls.output
    rows = {ln.split()[0]: ln for ln in ls.output.split("failed in their last processing")[1].splitlines()
            if ln.startswith("  run")}
    assert list(rows) == ["run02"], ls.output        # run01 was processed: not listed
    assert rows["run02"].split()[1] == "Failed" and rows["run02"].endswith("at ingest"), rows
    assert failed["reason"].splitlines()[0] in ls.output      # the reason, as the campaign run said it
    top = run_cli("ls", store=store)
    assert "tiny" in top.output and "2 runs, 1 failed: run02" in top.output, top.output
    # the flow run the state names is the campaign's, Failed, in Prefect's API
    from prefect import get_client
    with get_client(sync_client=True) as client:
        fr = client.read_flow_run(failed["flow_run_id"])
    assert fr.name == "tiny" and fr.state.is_failed()
    assert st.run_state("tiny", "run01")["flow_run_id"] == failed["flow_run_id"]
    r = run_cli("run", "tiny", "run01", store=store)     # one run alone: its record follows too
    assert r.exit_code == 0, r.output
    one = st.run_state("tiny", "run01")
    with get_client(sync_client=True) as client:
        assert one["state"] == "Cached" and client.read_flow_run(one["flow_run_id"]).name == "tiny/run01"


def test_a_failed_calibration_marks_every_run_failed_at_calibrate(prefect, tmp_path):
    """Every run needs the calibration: when it fails, no run keeps last night's Completed in `dicvd ls`."""
    spec_path = _campaign(tmp_path, ["run01"])
    spec = json.loads(json.dumps(__import__("yaml").safe_load(spec_path.read_text())))
    (tmp_path / "cal.json").write_text('{"nothing": 1}')
    spec["rig"] = {"calibration": {"file": "cal.json"}}
    write_spec(tmp_path, spec)
    store = tmp_path / "store"
    Store(store).write_run_state("tiny", "run01", "Completed")      # as a night before left it
    r = run_cli("campaign", "run", spec_path, store=store)
    assert r.exit_code == 2 and "camera_matrix" in r.output, r.output
    state = Store(store).run_state("tiny", "run01")
    assert state["state"] == "Failed" and state["stage"] == "calibrate" and "cal.json" in state["reason"], state


# --- the watch flow --------------------------------------------------------------------------------

def _watch(spec: Path, store: Path, quiet_s: float = 0.05):
    from flows.watch import watch_campaign
    return watch_campaign(str(spec), str(store), quiet_s=quiet_s, return_state=True)


def test_watch_defers_a_run_whose_files_are_still_being_copied(prefect, tmp_path, monkeypatch):
    spec = _campaign(tmp_path, ["run01", "run02"])
    store = tmp_path / "store"
    import flows.watch
    real_sleep = flows.watch._sleep
    grow = tmp_path / "run02" / "cam0" / "000023.png"

    def copy_goes_on(s):            # while the watcher waits, the copy of run02's frames goes on
        with open(grow, "ab") as f:
            f.write(b"\0" * 100)
        real_sleep(s)

    monkeypatch.setattr(flows.watch, "_sleep", copy_goes_on)
    state = _watch(spec, store)
    out = state.result()
    assert out["processed"] == ["run01"], out
    assert "still changing" in out["waiting"]["run02"], out
    assert Store(store).run_state("tiny", "run02") is None        # not processed over a half-copied file
    monkeypatch.setattr(flows.watch, "_sleep", real_sleep)
    shutil.copy(tmp_path / "run01" / "cam0" / "000023.png", grow)   # the copy has finished
    out = _watch(spec, store).result()
    assert out["processed"] == ["run02"] and out["unchanged"] == ["run01"], out
    assert Store(store).run_state("tiny", "run02")["state"] == "Completed"


def test_watch_retries_a_failed_run_only_once_its_inputs_change(prefect, tmp_path):
    spec = _campaign(tmp_path, ["run01", "run02"])
    _break_daq(tmp_path, "run02")
    store = tmp_path / "store"
    state = _watch(spec, store)
    assert state.is_failed()
    with pytest.raises(DicvdError, match=r"watch tiny: 1 of 2 changed run\(s\) failed .*\n  run02: .*trigger_V"):
        state.result()
    st = Store(store)
    assert st.run_state("tiny", "run01")["state"] == "Completed"
    assert st.run_state("tiny", "run02")["state"] == "Failed"
    out = _watch(spec, store).result()           # nothing changed: a bad file fails the same way
    assert out["processed"] == [] and out["failed"] == {} and out["unchanged"] == ["run01", "run02"], out
    shutil.copy(tmp_path / "run01" / "daq.csv", tmp_path / "run02" / "daq.csv")   # fixed
    out = _watch(spec, store).result()
    assert out["processed"] == ["run02"], out
    assert st.run_state("tiny", "run02")["state"] == "Completed"
    watch = json.loads((st.campaign_dir("tiny") / "watch.json").read_text())
    assert {r: w["state"] for r, w in watch["runs"].items()} == {"run01": "done", "run02": "done"}


# --- retries ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _P:
    mode: str = "ok"          # ok | bug | bad-input | grow (append to the source while reading it)


def _register(name: str, calls: Path, source: Path | None = None):
    from tasks.stage import stage

    def fn(ctx):
        calls.write_text(str(int(calls.read_text() or 0) + 1) if calls.exists() else "1")
        if ctx.params.mode == "bug":
            raise ZeroDivisionError("a bug")
        if ctx.params.mode == "bad-input":
            raise DicvdError("bad input: x.csv has no channel 'y'")
        if ctx.params.mode == "grow":
            with open(source, "ab") as f:
                f.write(b"more frames")
        (ctx.out / "out.txt").write_text("done")
        return {}

    fn.__name__ = name
    stage(name, version="1", params=_P, sources=(lambda spec: [source]) if source else None)(fn)


@flow(name="toy-retry")
def _one_stage(store_root: str, name: str, mode: str) -> dict:
    from tasks.stage import StageRunner
    r = StageRunner(Store(store_root), "toy", "run01", {}, {name: {"mode": mode}})
    r(name)
    return r.states


def test_a_busy_stage_lock_is_retried_and_a_bug_or_a_bad_input_is_not(prefect, tmp_path, monkeypatch):
    monkeypatch.setenv("DICVD_LOCK_TIMEOUT_S", "0.2")
    monkeypatch.setenv("DICVD_LOCK_RETRIES", "2")
    monkeypatch.setenv("DICVD_LOCK_RETRY_DELAY_S", "0")
    calls = tmp_path / "calls"
    _register("toy_retry", calls)
    store = Store(tmp_path / "store")
    locks = store.run_dir("toy", "run01") / "stages" / ".locks"
    locks.mkdir(parents=True)
    held = filelock.FileLock(str(locks / "toy_retry.lock"))   # another writer of the same stage
    held.acquire()
    said = []
    import tasks.stage

    def console(msg):              # the retry is said on the console; the other writer finishes then
        said.append(msg)
        held.release()

    monkeypatch.setattr(tasks.stage, "console", console)
    states = _one_stage(str(store.root), "toy_retry", "ok")
    assert states == {"toy_retry": "Completed"}
    assert len(said) == 1 and "is being written by" in said[0] and "retrying in 0 s (attempt 2 of 3)" in said[0], said
    assert calls.read_text() == "1"            # the first attempt never got the lock
    for mode, exc in (("bug", ZeroDivisionError), ("bad-input", DicvdError)):
        calls.unlink()
        with pytest.raises(exc):
            _one_stage(str(store.root), "toy_retry", mode)
        assert calls.read_text() == "1", mode    # once: a retry would hide it
    assert len(said) == 1


def test_a_source_file_growing_while_read_is_refused_and_nothing_published(prefect, tmp_path):
    from storage.fingerprint import SourcesChanged
    calls, source = tmp_path / "calls", tmp_path / "frames.bin"
    source.write_bytes(b"frames")
    _register("toy_source", calls, source)
    store = Store(tmp_path / "store")
    with pytest.raises(SourcesChanged, match=r"toy/run01: toy_source: source files changed while the stage "
                                             r"read them \(still being copied\?\): frames.bin \(6 -> 17 bytes\)"):
        _one_stage(str(store.root), "toy_source", "grow")
    assert calls.read_text() == "1"
    assert store.manifest("toy", "run01", "toy_source", missing_ok=True) is None    # nothing published
    assert _one_stage(str(store.root), "toy_source", "ok") == {"toy_source": "Completed"}
