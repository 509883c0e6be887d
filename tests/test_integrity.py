"""Integrity of what is stored (issue 12): damaged artifacts are found, reported, recomputed (or, for
acquired frames, refused with the frames named), debris of dead writers is swept on every run, and a
full disk is one line -- all through the dicvd command as a user runs it, on a tiny recorded run."""
from __future__ import annotations

import errno
import json
import multiprocessing as mp
import os
import shutil
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest

from storage.fingerprint import tree_digest
from storage.frames import FrameStore
from storage.store import Store
from storage.tables import read_table
from tests.helpers import run_cli
from tests.recorded import make_run, write_spec
from tests.test_store import snapshot


@pytest.fixture
def tiny(tmp_path, store_root, prefect):
    """A tiny recorded campaign processed once: (spec path, store root, Store)."""
    make_run(tmp_path)
    spec = write_spec(tmp_path)
    r = run_cli("campaign", "run", spec, store=store_root)
    assert r.exit_code == 0, r.output
    return spec, store_root, Store(store_root)


def chunk_files(stage_dir: Path, camera="left") -> list[Path]:
    return sorted(p for p in (stage_dir / "frames.zarr" / camera / "c").rglob("*") if p.is_file())


def error_lines(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if ln.startswith("dicvd: error:")]


def refused(store_root, *args) -> str:
    """Run a command that must be refused: one error line, no traceback, the store unchanged."""
    before = snapshot(store_root)
    r = run_cli(*args, store=store_root)
    assert r.exit_code == 2, r.output
    assert len(error_lines(r.output)) == 1 and "Traceback" not in r.output, r.output
    assert snapshot(store_root) == before, "a refused command changed the store"
    return error_lines(r.output)[0]


# ---- 1. damaged artifacts ------------------------------------------------------------------------

def test_deleted_frame_chunk_is_reported_and_the_stage_recomputed(tiny):
    spec, root, store = tiny
    ingest = store.stage_dir("tiny", "run01", "ingest")
    frames = FrameStore(ingest / "frames.zarr").frames("left").copy()
    chunk_files(ingest)[1].unlink()                       # frames 16-23 of 24 (16-frame chunks)
    assert FrameStore(ingest / "frames.zarr").frames("left")[16:].max() == 0  # zarr reads it as zeros

    r = run_cli("ls", "tiny", store=root)
    rows = {tuple(ln.split()[:2]): ln.split() for ln in r.output.splitlines()[1:] if ln[:1].strip()}
    assert rows[("run01", "ingest")][2] == "damaged" and rows[("run01", "ingest")][3] == "-", r.output
    assert "frames.zarr/left/c/1/0/0: missing (camera left, frames 16-23)" in r.output
    assert "recomputed by the next dicvd run tiny run01" in r.output

    r = run_cli("verify", "tiny", "run01", store=root)
    assert r.exit_code == 1 and "DAMAGED" in r.output and "camera left, frames 16-23" in r.output, r.output

    # a run reading ingest as it is (starting downstream of it) refuses, naming the fix
    msg = refused(root, "run", "tiny", "run01", "--stage", "report", "--force")
    assert "stage 'ingest' is damaged" in msg and "frames 16-23" in msg
    assert "dicvd run tiny run01 --stage ingest --force" in msg

    # a plain run says why and recomputes it (and what was computed from it)
    r = run_cli("run", "tiny", "run01", store=root)
    assert r.exit_code == 0, r.output
    assert "run01 ingest: damaged in the store (frames.zarr/left/c/1/0/0: missing" in r.output
    assert "ingest       Completed" in r.output and "report       Completed" in r.output
    assert "calibrate    Cached" in r.output
    assert np.array_equal(FrameStore(store.stage_dir("tiny", "run01", "ingest") / "frames.zarr")
                          .frames("left"), frames)
    r = run_cli("verify", "tiny", store=root)
    assert r.exit_code == 0 and "3 of 3 artifacts intact" in r.output, r.output
    assert "Cached" in run_cli("run", "tiny", "run01", store=root).output
    # a lost manifest is said too, not silently recomputed
    (store.stage_dir("tiny", "run01", "report") / "manifest.json").unlink()
    assert "corrupt" in run_cli("ls", "tiny", store=root).output
    r = run_cli("run", "tiny", "run01", store=root)
    assert "run01 report: damaged in the store (its manifest.json is missing); recomputing" in r.output
    assert "report       Completed" in r.output


def test_truncated_table_is_never_served_from_the_cache(tiny):
    spec, root, store = tiny
    table = store.stage_dir("tiny", "run01", "ingest") / "reference" / "correvit.parquet"
    os.truncate(table, 1000)
    r = run_cli("ls", "tiny", store=root)
    assert "reference/correvit.parquet: 1000 bytes," in r.output and " damaged " in r.output, r.output
    # reading it says which stage to recompute
    with pytest.raises(Exception, match=r"output of stage 'ingest' of tiny/run01: recompute it with "
                                         r"dicvd run tiny run01 --stage ingest --force"):
        read_table(table)
    r = run_cli("campaign", "run", spec, store=root)
    assert r.exit_code == 0, r.output
    assert "ingest: damaged in the store (reference/correvit.parquet: 1000 bytes" in r.output
    assert "ingest       Completed" in r.output
    np.testing.assert_allclose(read_table(table)["speed_m_s"], 10.0)     # 36 km/h, as recorded


def test_rewritten_chunk_of_the_same_size_is_found_by_its_digest(tiny):
    spec, root, store = tiny
    ingest = store.stage_dir("tiny", "run01", "ingest")
    chunk = chunk_files(ingest)[0]
    st = chunk.stat()
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF                              # one flipped byte: a bad block
    chunk.write_bytes(bytes(data))
    # the modification time says it was rewritten: the cheap check digests it
    r = run_cli("ls", "tiny", "run01", store=root)
    assert "content differs from its recorded digest (camera left, frames 0-15)" in r.output, r.output
    # with its time put back, only a full check sees it: dicvd verify, and every stage that computes
    os.utime(chunk, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert " damaged " not in run_cli("ls", "tiny", "run01", store=root).output
    r = run_cli("verify", "tiny", store=root)
    assert r.exit_code == 1 and "frames.zarr/left/c/0/0/0: content differs" in r.output, r.output
    r = run_cli("run", "tiny", "run01", "--set", "report.max_channels=2", store=root)
    assert r.exit_code == 0, r.output
    assert "ingest: damaged in the store (frames.zarr/left/c/0/0/0: content differs" in r.output
    assert "recomputing it before report" in r.output
    assert "ingest       Completed" in r.output and "report       Completed" in r.output
    assert run_cli("verify", "tiny", store=root).exit_code == 0


def _legacy_manifest(store: Store, campaign: str, run: str, stage: str) -> None:
    """Rewrite a manifest as the code before per-file digests wrote it."""
    d = store.stage_dir(campaign, run, stage)
    m = json.loads((d / "manifest.json").read_text())
    m.pop("contents")
    m["outputs"] = {p.name: tree_digest(p) for p in sorted(d.iterdir()) if p.name != "manifest.json"}
    (d / "manifest.json").write_text(json.dumps(m, indent=2))


def test_manifests_of_the_previous_code_are_read_and_checked(tiny):
    spec, root, store = tiny
    _legacy_manifest(store, "tiny", "run01", "ingest")
    r = run_cli("ls", "tiny", store=root)
    assert r.exit_code == 0 and "run01          ingest      complete  fresh" in r.output, r.output
    assert "unverified (written before per-file digests" in r.output and "run01/ingest" in r.output
    r = run_cli("verify", "tiny", store=root)
    assert r.exit_code == 0 and "legacy" in r.output and "3 of 3 artifacts intact" in r.output, r.output
    assert "Cached" in run_cli("run", "tiny", "run01", store=root).output
    # damage in a legacy artifact is found by its whole-output digest, and recomputed
    chunk = chunk_files(store.stage_dir("tiny", "run01", "ingest"))[0]
    st = chunk.stat()
    data = bytearray(chunk.read_bytes())
    data[10] ^= 1
    chunk.write_bytes(bytes(data))
    os.utime(chunk, ns=(st.st_atime_ns, st.st_mtime_ns))
    r = run_cli("verify", "tiny", store=root)
    assert r.exit_code == 1 and "frames.zarr: content differs from its recorded digest" in r.output
    chunk.unlink()
    r = run_cli("run", "tiny", "run01", store=root)
    assert "ingest: damaged in the store (frames.zarr: " in r.output and " files of " in r.output, r.output
    assert "ingest       Completed" in r.output
    assert "contents" in store.manifest("tiny", "run01", "ingest")   # rewritten with digests


def test_damaged_acquired_frames_are_named_and_never_used(prefect, store_root):
    r = run_cli("acquire", "live", "run01", "--camera", "Fake_1", "--frames", "40", "--width", "64",
                "--height", "48", store=store_root)
    assert r.exit_code == 0, r.output
    assert run_cli("run", "live", "run01", store=store_root).exit_code == 0
    store = Store(store_root)
    acq = store.stage_dir("live", "run01", "acquire")
    chunk_files(acq)[1].unlink()                     # frames 16-31; ingest still holds its hard link
    r = run_cli("ls", "live", store=store_root)
    assert "run01 acquire: frames.zarr/left/c/1/0/0: missing (camera left, frames 16-31)" in r.output
    assert "recorded frames cannot be recomputed" in r.output, r.output
    # what was computed before the damage stays usable; the damage is said on every run
    r = run_cli("run", "live", "run01", store=store_root)
    assert r.exit_code == 0, r.output
    assert "acquire: DAMAGED, cannot be recomputed: camera left, frames 16-31" in r.output
    assert "acquire      Damaged" in r.output and "ingest       Cached" in r.output
    # a stage that would read the damaged frames is refused, naming them
    msg = refused(store_root, "run", "live", "run01", "--stage", "ingest", "--force")
    assert "recorded frames (stage 'acquire') are damaged -- camera left, frames 16-31" in msg
    assert "cannot be recomputed" in msg
    assert FrameStore(store.stage_dir("live", "run01", "ingest") / "frames.zarr").n_frames("left") == 40


# ---- 2. debris of killed writes ------------------------------------------------------------------

def _hold_stage(root, campaign, run, stage, started, release):
    """A concurrent writer at work: holds the stage's lock with its unpublished directory."""
    store = Store(root)
    with store.write_stage(campaign, run, stage, {"stage": stage, "version": "1", "fingerprint": "a" * 32,
                                                  "params": {}, "inputs": {}}) as out:
        (out / "work.bin").write_bytes(b"\0" * 100_000)
        started.set()
        release.wait(120)


def test_fully_cached_run_sweeps_dead_writers_debris_and_keeps_live_work(tiny):
    spec, root, store = tiny
    versions = store.run_dir("tiny", "run01") / "stages" / ".versions"
    # a killed ingest: its unpublished directory, 2 MB of frames, nobody holding the lock
    dead = versions / f"ingest-{'0' * 12}-{uuid.uuid4().hex[:8]}"
    (dead / "frames.zarr" / "left" / "c" / "0" / "0").mkdir(parents=True)
    for i in range(2):
        (dead / "frames.zarr" / "left" / "c" / "0" / "0" / str(i)).write_bytes(os.urandom(1_000_000))
    before = snapshot(root)
    r = run_cli("verify", "tiny", store=root)          # reports it, removes and writes nothing
    assert r.exit_code == 0 and f"debris: run01 {dead.name} (2.0 MB): an interrupted write" in r.output, r.output
    assert snapshot(root) == before
    ctx = mp.get_context("spawn")
    started, release = ctx.Event(), ctx.Event()
    writer = ctx.Process(target=_hold_stage, args=(str(root), "tiny", "run01", "report", started, release))
    writer.start()
    try:
        assert started.wait(60)
        live = [d for d in versions.glob("report-aaaaaaaaaaaa-*")]
        assert len(live) == 1
        r = run_cli("run", "tiny", "run01", store=root)
        assert r.exit_code == 0, r.output
        assert r.output.count("Cached") == 3, r.output
        assert "run01: removed 1 interrupted write(s) (ingest), 2.0 MB freed" in r.output
        assert not dead.exists()
        assert live[0].exists(), "a concurrent writer's work in progress was removed"
        assert f"kept {live[0]}" in r.output and "being written by pid" in r.output
    finally:
        release.set()
        writer.join(60)
    assert writer.exitcode == 0
    link = store.run_dir("tiny", "run01") / "stages" / "report"
    assert Path(os.readlink(link)).name == live[0].name     # the other writer finished and published
    r = run_cli("run", "tiny", "run01", store=root)
    assert r.exit_code == 0 and "report       Completed" in r.output, r.output   # not our fingerprint
    assert "interrupted" not in r.output and "kept" not in r.output


# ---- 3. a full disk --------------------------------------------------------------------------------

@pytest.fixture
def small_fs(tmp_path):
    """A 20 MB tmpfs (we are root in CI and here); None where mounting is impossible."""
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        yield None
        return
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=20m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        yield None
        return
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
        if os.path.ismount(mnt):
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def _fill(mnt: Path, leave_bytes: int) -> None:
    """Fill the filesystem until only about ``leave_bytes`` are free."""
    with open(mnt / "filler", "wb") as f:
        while shutil.disk_usage(mnt).free > leave_bytes + (1 << 20):
            f.write(b"\0" * (1 << 20))
            f.flush()
        for _ in range(1 << 12):
            if shutil.disk_usage(mnt).free <= leave_bytes:
                break
            try:
                f.write(b"\0" * 4096)
                f.flush()
            except OSError:
                break


@pytest.mark.parametrize("mode", ["filesystem", "patched"])
def test_full_disk_is_one_line_naming_stage_and_store(prefect, tmp_path, small_fs, mode, monkeypatch):
    if mode == "filesystem" and small_fs is None:
        mode = "patched"          # no mount here: simulate ENOSPC in the write itself
    root = (small_fs if mode == "filesystem" else tmp_path) / "store"
    make_run(tmp_path)
    spec = write_spec(tmp_path)
    assert run_cli("campaign", "run", spec, store=root).exit_code == 0
    store = Store(root)
    before = store.manifest("tiny", "run01", "ingest")
    if mode == "filesystem":
        _fill(small_fs, 30_000)           # less than ingest's ~110 kB of uncompressed frames
    else:
        import pyarrow.parquet as pq
        real = pq.write_table

        def full(table, where, **kw):     # writes part of the file, then the disk is full
            Path(where).write_bytes(b"PAR1" + b"\0" * 100)
            raise OSError(errno.ENOSPC, "No space left on device", str(where))
        monkeypatch.setattr("storage.tables.pq.write_table", full)
    r = run_cli("run", "tiny", "run01", "--set", "ingest.compressor=none", store=root)
    assert r.exit_code == 2, r.output
    assert len(error_lines(r.output)) == 1 and "Traceback" not in r.output, r.output
    msg = error_lines(r.output)[0]
    assert msg.startswith("dicvd: error: tiny/run01: stage 'ingest' could not be written to the store"), msg
    assert str(store.root) in msg, msg
    assert "No space left on device" in msg and "previous version is kept" in msg
    assert store.manifest("tiny", "run01", "ingest") == before            # previous state intact
    versions = store.run_dir("tiny", "run01") / "stages" / ".versions"
    assert len(list(versions.glob("ingest-*"))) == 1, "the partial write was left behind"
    if mode == "filesystem":
        # completely full: storing a changed spec (after processing; the stages are cached) fails -- one line too
        from tests.recorded import spec_dict
        changed = spec_dict(tmp_path)
        changed["description"] = "edited after the first run"
        _fill(small_fs, 0)
        r = run_cli("campaign", "run", write_spec(tmp_path, changed), store=root)
        assert r.exit_code == 2 and len(error_lines(r.output)) == 1, r.output
        assert "Traceback" not in r.output and "No space left on device" in error_lines(r.output)[0]
        assert not list(store.campaign_dir("tiny").glob(".spec.json.tmp-*")), "half-written spec left"
        (small_fs / "filler").unlink()
    else:
        monkeypatch.setattr("storage.tables.pq.write_table", real)
    assert run_cli("verify", "tiny", store=root).exit_code == 0
    r = run_cli("run", "tiny", "run01", "--set", "ingest.compressor=none", store=root)
    assert r.exit_code == 0 and "ingest       Completed" in r.output, r.output
