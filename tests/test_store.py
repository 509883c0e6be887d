"""The artifact store: layout, names, atomic publish, locks, manifests, tables and frames."""
from __future__ import annotations

import multiprocessing as mp
import os
import time

import numpy as np
import pandas as pd
import pytest

from dicvd.errors import DicvdError
from storage.frames import FrameStore, FrameStoreConfig, FrameWriter
from storage.store import Store
from storage.tables import read_table, write_table

MANIFEST = {"stage": "s", "version": "1", "fingerprint": "f" * 32, "params": {}, "inputs": {}}


def snapshot(root):
    """Every path under root with its size: 'changes nothing' is asserted against this."""
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for name in dirs + files:
            p = os.path.join(dirpath, name)
            out[os.path.relpath(p, root)] = os.path.getsize(p) if os.path.isfile(p) else -1
    return out


def publish(store, text="v1", fp="f" * 32, stage="s"):
    with store.write_stage("c", "r", stage, {**MANIFEST, "stage": stage, "fingerprint": fp}) as out:
        (out / "data.txt").write_text(text)


def test_store_path_that_is_a_file_is_refused(tmp_path):
    f = tmp_path / "store"
    f.write_text("not a dir")
    with pytest.raises(DicvdError, match=r"store path .*store is a file"):
        Store(f)


@pytest.mark.parametrize("name", ["a/b", "..", "../x", ".hidden", "", "a b", "x" * 200])
def test_bad_campaign_and_run_names_are_refused(tmp_path, name):
    store = Store(tmp_path / "st")
    before = snapshot(store.root)
    with pytest.raises(DicvdError, match="name .* is not allowed"):
        store.run_dir(name, "r")
    with pytest.raises(DicvdError, match="name .* is not allowed"):
        store.run_dir("c", name)
    assert snapshot(store.root) == before


def test_publish_writes_manifest_with_outputs_timings_and_replaces_atomically(tmp_path):
    store = Store(tmp_path / "st")
    publish(store, "v1")
    m = store.manifest("c", "r", "s")
    assert m["status"] == "complete" and m["outputs"]["data.txt"]["bytes"] == 2
    assert m["timings"]["duration_s"] >= 0
    publish(store, "v22", fp="e" * 32)
    assert (store.stage_dir("c", "r", "s") / "data.txt").read_text() == "v22"
    assert store.is_current("c", "r", "s", "e" * 32) and not store.is_current("c", "r", "s", "f" * 32)
    # only the published version remains on disk
    assert len(list((store.run_dir("c", "r") / "stages" / ".versions").iterdir())) == 1


def test_failed_write_keeps_previous_version(tmp_path):
    store = Store(tmp_path / "st")
    publish(store, "good")
    with pytest.raises(RuntimeError):
        with store.write_stage("c", "r", "s", {**MANIFEST, "fingerprint": "d" * 32}) as out:
            (out / "data.txt").write_text("half")
            raise RuntimeError("crash mid-write")
    assert (store.stage_dir("c", "r", "s") / "data.txt").read_text() == "good"
    assert store.manifest("c", "r", "s")["fingerprint"] == "f" * 32


def test_corrupted_manifest_is_named(tmp_path):
    store = Store(tmp_path / "st")
    publish(store)
    path = store.stage_dir("c", "r", "s") / "manifest.json"
    path.write_text("{ not json")
    with pytest.raises(DicvdError, match=r"manifest.json: corrupted manifest"):
        store.manifest("c", "r", "s")
    assert not store.is_current("c", "r", "s", "f" * 32)  # a corrupt stage is recomputed
    assert [s.status for s in store.stages("c", "r")] == ["corrupt"]


def test_missing_upstream_artifact_is_named(tmp_path):
    store = Store(tmp_path / "st")
    with pytest.raises(DicvdError, match=r"c/r: stage 'ingest' has no artifact"):
        store.manifest("c", "r", "ingest")


def _hold_lock(root, started, release):
    store = Store(root)
    with store.write_stage("c", "r", "s", MANIFEST) as out:
        (out / "data.txt").write_text("from the first writer")
        started.set()
        release.wait(30)


def test_second_writer_of_a_stage_waits_then_fails_clearly(tmp_path):
    root = tmp_path / "st"
    Store(root)
    ctx = mp.get_context("spawn")
    started, release = ctx.Event(), ctx.Event()
    p = ctx.Process(target=_hold_lock, args=(root, started, release))
    p.start()
    try:
        assert started.wait(60)
        store = Store(root)
        t0 = time.time()
        with pytest.raises(DicvdError, match=r"stage 's' is being written by pid \d+ .*waited 1 s"):
            with store.write_stage("c", "r", "s", MANIFEST, lock_timeout_s=1.0) as out:
                (out / "data.txt").write_text("second")
        assert time.time() - t0 >= 0.9
    finally:
        release.set()
        p.join(30)
    assert p.exitcode == 0
    assert (Store(root).stage_dir("c", "r", "s") / "data.txt").read_text() == "from the first writer"
    # once the first writer is done, the second gets in
    publish(Store(root), "second")
    assert (Store(root).stage_dir("c", "r", "s") / "data.txt").read_text() == "second"


def test_catalog_lists_campaigns_runs_stages(tmp_path):
    store = Store(tmp_path / "st")
    publish(store, stage="report")
    publish(store, stage="ingest")
    assert store.campaigns() == ["c"] and store.runs("c") == ["r"]
    infos = store.stages("c", "r")
    assert [i.stage for i in infos] == ["ingest", "report"]  # design-card order
    assert all(i.status == "complete" and i.bytes > 0 and i.duration_s is not None for i in infos)
    with pytest.raises(DicvdError, match="no campaign 'zz'"):
        store.runs("zz")


def test_tables_keep_units_and_schema_version(tmp_path):
    df = pd.DataFrame({"t_s": np.arange(5) * 0.01, "speed_m_s": np.linspace(1, 2, 5)})
    p = write_table(df, tmp_path / "t.parquet", {"t_s": "s", "speed_m_s": "m/s"}, meta={"run": "r"})
    back = read_table(p)
    pd.testing.assert_frame_equal(back, df)
    assert back.attrs["units"] == {"t_s": "s", "speed_m_s": "m/s"}
    assert back.attrs["schema_version"] == 1 and back.attrs["meta"] == {"run": "r"}
    with pytest.raises(ValueError, match="not in the table"):
        write_table(df, tmp_path / "u.parquet", {"nope": "s"})


@pytest.mark.parametrize("compressor", ["lz4", "none", "zstd"])
def test_frames_roundtrip_in_whole_chunks(tmp_path, compressor):
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 255, (37, 48, 64), dtype=np.uint8)
    path = tmp_path / "frames.zarr"
    with FrameWriter(path, "left", (48, 64), config=FrameStoreConfig(16, compressor)) as w:
        for i in range(0, 37, 5):  # ragged appends are buffered into 16-frame chunks
            w.append(frames[i:i + 5], frame_id=np.arange(i, min(i + 5, 37)) + 100,
                     t_device_ns=np.arange(i, min(i + 5, 37)) * 10**6)
    fs = FrameStore(path)
    assert fs.cameras == ["left"] and fs.n_frames("left") == 37
    assert np.array_equal(fs.frames("left"), frames)
    assert fs.array("left").chunks == (16, 48, 64)
    meta = fs.meta("left")
    assert np.array_equal(meta["frame_id"], np.arange(37) + 100)
    assert np.isnan(meta["t_daq_s"]).all() and (meta["status"] == 0).all()
    assert [i for i, _ in fs.iter_chunks("left")] == [0, 16, 32]


def test_frames_of_wrong_size_or_type_are_refused(tmp_path):
    w = FrameWriter(tmp_path / "f.zarr", "left", (4, 4))
    with pytest.raises(DicvdError, match=r"camera 'left': frame of size 5x4"):
        w.append(np.zeros((4, 5), np.uint8))
    with pytest.raises(DicvdError, match="pixel type float32"):
        FrameWriter(tmp_path / "g.zarr", "left", (4, 4), dtype="float32")
    with pytest.raises(DicvdError, match="compressor 'gzip' unknown"):
        FrameWriter(tmp_path / "h.zarr", "left", (4, 4), config=FrameStoreConfig(16, "gzip"))


# ---- integrity (issue 12) ----------------------------------------------------------------------

def _frames_stage(store, n=40):
    rng = np.random.default_rng(3)
    frames = rng.integers(0, 255, (n, 8, 12), dtype=np.uint8)
    with store.write_stage("c", "r", "ingest", {**MANIFEST, "stage": "ingest"}) as out:
        with FrameWriter(out / "frames.zarr", "left", (8, 12), config=FrameStoreConfig(16, "lz4")) as w:
            w.append(frames, frame_id=np.arange(n))
        write_table(pd.DataFrame({"t_s": np.arange(5.0)}), out / "daq.parquet", {"t_s": "s"})
    return store.stage_dir("c", "r", "ingest")


def test_manifest_records_every_file_with_size_time_and_crc32c(tmp_path):
    import google_crc32c
    store = Store(tmp_path / "st")
    d = _frames_stage(store)
    m = store.manifest("c", "r", "ingest")
    files = m["contents"]["files"]
    assert m["contents"]["algorithm"] == "crc32c" and "manifest.json" not in files
    on_disk = {p.relative_to(d).as_posix() for p in d.rglob("*") if p.is_file()} - {"manifest.json"}
    assert set(files) == on_disk
    assert {"frames.zarr/left/c/0/0/0", "frames.zarr/left/c/2/0/0", "daq.parquet"} <= set(files)
    size, mtime_ns, crc = files["daq.parquet"]
    assert size == (d / "daq.parquet").stat().st_size and mtime_ns == (d / "daq.parquet").stat().st_mtime_ns
    assert crc == google_crc32c.Checksum((d / "daq.parquet").read_bytes()).hexdigest().decode()
    assert m["outputs"]["frames.zarr"]["files"] == sum(f.startswith("frames.zarr/") for f in files)
    assert store.check_stage("c", "r", "ingest", full=True).ok


def _eio_for(suffix):
    import errno
    from storage.integrity import file_crc32c as real

    def crc(path):
        if str(path).endswith(suffix):
            raise OSError(errno.EIO, os.strerror(errno.EIO), str(path))
        return real(path)
    return crc


def test_check_names_missing_resized_rewritten_and_extra_files_with_their_frames(tmp_path, monkeypatch):
    store = Store(tmp_path / "st")
    d = _frames_stage(store)     # 40 frames in 16-frame chunks: 0-15, 16-31, 32-39
    (d / "frames.zarr/left/c/2/0/0").unlink()
    os.truncate(d / "daq.parquet", 100)
    meta = d / "frames.zarr/left_meta/frame_id/c/0"
    st = meta.stat()
    data = bytearray(meta.read_bytes())
    data[-1] ^= 0x55
    meta.write_bytes(bytes(data))
    os.utime(meta, ns=(st.st_atime_ns, st.st_mtime_ns))       # same size, same time
    (d / "frames.zarr/left/c/5").mkdir()
    (d / "frames.zarr/left/c/5/0").write_bytes(b"x")
    cheap = {x.path: x for x in store.check_stage("c", "r", "ingest").damage}
    assert cheap["frames.zarr/left/c/2/0/0"].problem == "missing"
    assert cheap["frames.zarr/left/c/2/0/0"].frames == "camera left, frames 32-39"
    assert cheap["daq.parquet"].problem.startswith("100 bytes,") and cheap["daq.parquet"].frames is None
    assert "unexpected file" in cheap["frames.zarr/left/c/5/0"].problem
    assert "frames.zarr/left_meta/frame_id/c/0" not in cheap     # only a full check reads it
    # a bad block: the read fails with EIO
    monkeypatch.setattr("storage.integrity.file_crc32c", _eio_for("left/c/1/0/0"))
    full = {x.path: x for x in store.check_stage("c", "r", "ingest", full=True).damage}
    assert full["frames.zarr/left/c/1/0/0"].problem == "unreadable (Input/output error)"
    assert full["frames.zarr/left/c/1/0/0"].frames == "camera left, frames 16-31"
    assert full["frames.zarr/left_meta/frame_id/c/0"].problem == "content differs from its recorded digest"
    assert full["frames.zarr/left_meta/frame_id/c/0"].frames == "frame metadata frame_id of camera left, frames 0-39"


def test_a_full_disk_in_a_stage_write_is_a_dicvd_error_and_leaves_nothing(tmp_path, monkeypatch):
    import errno
    import storage.store as st_mod
    store = Store(tmp_path / "st")
    publish(store, "good")
    before = snapshot(store.root)
    real = st_mod._atomic_write_text

    def full(path, text):
        if path.name == "manifest.json":
            path.with_name(".manifest.json.tmp-x").write_text(text[:10])
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        real(path, text)
    monkeypatch.setattr(st_mod, "_atomic_write_text", full)
    with pytest.raises(DicvdError, match=r"c/r: stage 's' could not be written to the store .*"
                                         r"No space left on device.*previous version is kept"):
        publish(store, "new", fp="e" * 32)
    assert snapshot(store.root) == before
    assert (store.stage_dir("c", "r", "s") / "data.txt").read_text() == "good"


def test_any_damage_to_any_stored_file_is_found_and_named(tmp_path_factory):
    """Property: flipping bits of one byte of any file (time kept), truncating it or deleting it is
    found -- by the full check always, by the cheap one for size changes -- naming that file only."""
    from hypothesis import HealthCheck, given, settings, strategies as hs

    store = Store(tmp_path_factory.mktemp("prop") / "st")
    d = _frames_stage(store)
    files = sorted(store.manifest("c", "r", "ingest")["contents"]["files"])
    pristine = {f: (d / f).read_bytes() for f in files}

    @settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(f=hs.sampled_from(files), where=hs.floats(0, 1, exclude_max=True), mask=hs.integers(1, 255),
           kind=hs.sampled_from(["flip", "truncate", "delete"]))
    def damage(f, where, mask, kind):
        p = d / f
        st = p.stat()
        data = bytearray(pristine[f])
        try:
            if kind == "flip":
                data[int(where * len(data))] ^= mask
                p.write_bytes(bytes(data))
                os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
            elif kind == "truncate":
                os.truncate(p, int(where * len(data)))
            else:
                p.unlink()
            full = store.check_stage("c", "r", "ingest", full=True)
            assert [x.path for x in full.damage] == [f]
            if kind != "flip":
                assert [x.path for x in store.check_stage("c", "r", "ingest").damage] == [f]
        finally:
            p.write_bytes(pristine[f])
            os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
        assert store.check_stage("c", "r", "ingest", full=True).ok

    damage()
