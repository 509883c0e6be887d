"""Store and orchestration benchmark (issue 2): prints figures, asserts nothing.

    .venv/bin/python bench/bench_store.py [--frames 512] [--out DIR]

Each figure is printed beside a baseline measured in the same run on the same disk:
  * zarr frame writes/reads (640x480 uint8, lz4 and uncompressed) vs raw numpy tofile/fromfile;
  * Parquet write/read vs np.save/np.load of the same columns;
  * Prefect overhead per stage: a flow of trivial cached-mechanism stages vs calling them plainly;
  * the wall time of a fully cached rerun once Prefect is warm (a stage chain and a real campaign).
Targets (issue 2): >= 300 MB/s sustained frame writes; fully cached rerun <= 3 s once warm.
"""
from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402


def ground_like_frames(n, h=480, w=640, seed=0):
    """Asphalt-like frames (blurred noise at two scales, shifted per frame): compress like real ones."""
    import cv2
    rng = np.random.default_rng(seed)
    big = rng.normal(0, 1, (h + n * 4 + 8, w + 8)).astype(np.float32)
    tex = cv2.GaussianBlur(big, (0, 0), 2.0) * 60 + cv2.GaussianBlur(big, (0, 0), 0.7) * 25 + 120
    tex = np.clip(tex, 0, 255).astype(np.uint8)
    out = np.empty((n, h, w), np.uint8)
    for i in range(n):
        out[i] = tex[i * 4:i * 4 + h, 4:4 + w]
        out[i] = np.clip(out[i].astype(np.int16) + rng.integers(-3, 4, (h, w)), 0, 255)
    return out


def mbps(nbytes, seconds):
    return nbytes / 1e6 / seconds


def bench_frames(frames, work: Path):
    from storage.frames import FrameStore, FrameStoreConfig, FrameWriter
    nbytes = frames.nbytes
    raw = work / "raw.bin"
    t = time.perf_counter()
    frames.tofile(raw)
    base_w = mbps(nbytes, time.perf_counter() - t)
    t = time.perf_counter()
    np.fromfile(raw, np.uint8)
    base_r = mbps(nbytes, time.perf_counter() - t)
    raw.unlink()
    print(f"frames: {len(frames)} x 640x480 uint8 = {nbytes / 1e6:.0f} MB")
    print(f"  baseline numpy tofile  write {base_w:7.0f} MB/s   fromfile read {base_r:7.0f} MB/s")
    rows = {}
    for comp in ("lz4", "none", "zstd"):
        path = work / f"frames-{comp}.zarr"
        t = time.perf_counter()
        with FrameWriter(path, "left", frames.shape[1:], config=FrameStoreConfig(16, comp)) as w:
            for i in range(0, len(frames), 16):  # a camera hands over frames as they come: buffer 16
                w.append(frames[i:i + 16])
        wr = mbps(nbytes, time.perf_counter() - t)
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        fs = FrameStore(path)
        t = time.perf_counter()
        for _, chunk in fs.iter_chunks("left"):
            pass
        rd = mbps(nbytes, time.perf_counter() - t)
        rows[comp] = wr
        print(f"  zarr {comp:<5} write {wr:7.0f} MB/s ({wr / base_w:4.2f}x baseline)   read {rd:7.0f} MB/s "
              f"({rd / base_r:4.2f}x)   ratio {nbytes / size:4.2f}:1")
        shutil.rmtree(path)
    best = max(rows, key=rows.get)
    print(f"  target >= 300 MB/s sustained writes: best {best} {rows[best]:.0f} MB/s -> "
          f"{'met' if rows[best] >= 300 else 'NOT met'}")


def bench_parquet(work: Path, n=1_000_000):
    import pandas as pd
    from storage.tables import read_table, write_table
    rng = np.random.default_rng(0)
    df = pd.DataFrame({f"c{i}_m_s": rng.normal(size=n) for i in range(10)})
    df.insert(0, "t_s", np.arange(n) * 1e-3)
    nbytes = df.memory_usage(index=False).sum()
    t = time.perf_counter()
    np.save(work / "b.npy", df.to_numpy())
    bw = mbps(nbytes, time.perf_counter() - t)
    t = time.perf_counter()
    np.load(work / "b.npy")
    br = mbps(nbytes, time.perf_counter() - t)
    t = time.perf_counter()
    write_table(df, work / "t.parquet", {c: ("s" if c == "t_s" else "m/s") for c in df.columns})
    pw = mbps(nbytes, time.perf_counter() - t)
    t = time.perf_counter()
    read_table(work / "t.parquet")
    pr = mbps(nbytes, time.perf_counter() - t)
    print(f"parquet: {n} rows x 11 float64 = {nbytes / 1e6:.0f} MB")
    print(f"  write {pw:6.0f} MB/s ({pw / bw:4.2f}x np.save {bw:.0f})   read {pr:6.0f} MB/s ({pr / br:4.2f}x np.load {br:.0f})")


def bench_prefect(work: Path, n_stages=10, repeats=3):
    from tasks.prefect_env import configure_prefect
    configure_prefect(work / "store")
    from dataclasses import dataclass

    from prefect import flow

    from storage.store import Store
    from tasks.stage import StageRunner, stage

    @dataclass(frozen=True)
    class P:
        i: int = 0

    names = [f"bench_{i}" for i in range(n_stages)]
    for i, name in enumerate(names):
        stage(name, "1", P, upstream=(names[i - 1],) if i else ())(
            lambda ctx: (ctx.out / "x").write_text("1") and {})

    @flow(name="bench")
    def chain(root: str, force: list | None = None):
        r = StageRunner(Store(root), "bench", "r", {}, {}, force or ())
        ref = None
        for name in names:
            ref = r(name, *([ref] if ref else []))
        return r.states

    root = str(work / "store")
    t = time.perf_counter()
    chain(root)
    first = time.perf_counter() - t
    computed, cached = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        chain(root, force=[names[0]])
        computed.append(time.perf_counter() - t)
        t = time.perf_counter()
        states = chain(root)
        cached.append(time.perf_counter() - t)
    assert set(states.values()) == {"Cached"}
    # the same stage writes without Prefect: the store's own cost
    store = Store(root)
    t = time.perf_counter()
    for name in names:
        with store.write_stage("bench", "plain", name, {"stage": name, "version": "1", "fingerprint": "0" * 32,
                                                        "params": {}, "inputs": {}}) as out:
            (out / "x").write_text("1")
    plain = time.perf_counter() - t
    c, k = min(computed), min(cached)
    print(f"prefect: chain of {n_stages} stages (first flow run incl. server start {first:.1f} s)")
    print(f"  computed flow {c:.2f} s, store writes alone {plain:.2f} s -> Prefect overhead "
          f"{(c - plain) / n_stages * 1e3:.0f} ms per computed stage")
    print(f"  fully cached rerun {k:.2f} s ({k / n_stages * 1e3:.0f} ms per cached stage); target <= 3 s once warm"
          f" -> {'met' if k <= 3 else 'NOT met'}")


def bench_campaign(work: Path):
    """A real (small) simulated campaign through every stage that exists, then fully cached."""
    from dicvd.sim.scenarios import write_scenario
    from dicvd.spec import load_spec
    from flows.campaign import campaign_flow
    from storage.store import Store
    spec = load_spec(write_scenario("calibration", work / "sim", seed=1, overrides={"n_frames": 60}))
    store = Store(work / "campaign-store")
    store.save_spec(spec)
    t = time.perf_counter()
    campaign_flow(str(store.root), spec)
    computed = time.perf_counter() - t
    times = []
    for _ in range(3):
        t = time.perf_counter()
        states = campaign_flow(str(store.root), spec)
        times.append(time.perf_counter() - t)
    flat = [s for run in states.values() for s in run.values()]
    assert set(flat) == {"Cached"}, states
    k = min(times)
    print(f"campaign: simulated calibration rig + 60-frame run, {len(flat)} stages")
    print(f"  computed {computed:.2f} s; fully cached rerun {k:.2f} s ({k / computed:.2f}x computed); "
          f"target <= 3 s once warm -> {'met' if k <= 3 else 'NOT met'}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=512)
    ap.add_argument("--out", type=Path, default=None, help="work folder (default: a temp dir on /tmp's disk)")
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="dicvd-bench-", dir=args.out))
    try:
        bench_frames(ground_like_frames(args.frames), work)
        bench_parquet(work)
        bench_prefect(work)
        bench_campaign(work)
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
