"""Ingest throughput at 640x480: image folders, video and live cameras into frames.zarr.

Prints MB/s of each path against the goal (>= 300 MB/s: a stereo rig, 2 x 640x480 at 500 fps)
and as a ratio against baselines measured in the same run on the same data:

* decode:  raw ``cv2.imread`` of the folder (1 thread and 2 threads), ``VideoCapture.read``;
* store:   raw zarr writes of already-decoded frames through ``FrameWriter`` (lz4 and none);
* camera:  a bare Aravis pop/copy/push loop on the same camera, storing nothing.

The slowest baseline a path depends on is what bounds it; the script says which. No timing is
asserted. Run: ``.venv/bin/python bench/bench_ingest.py [--frames 400] [--seconds 3]``.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dicvd.ingest.images import ingest_images, ingest_video  # noqa: E402
from storage.frames import FrameStoreConfig, FrameWriter  # noqa: E402

H, W = 480, 640
GOAL_MB_S = 2 * H * W * 500 / 1e6  # 307 MB/s


def ground_frames(n, seed=0):
    """Road-like texture (blurred noise + grain), moving 3 px per frame: compresses like real footage."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.normal(128, 40, (H, W + 3 * n)).astype(np.float32), (0, 0), 2.0)
    frames = np.empty((n, H, W), np.uint8)
    for i in range(n):
        frames[i] = np.clip(base[:, 3 * i:3 * i + W] + rng.normal(0, 6, (H, W)), 0, 255)
    return frames


def mb(n_frames, seconds, itemsize=1):
    return n_frames * H * W * itemsize / 1e6 / seconds


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def line(name, rate, base=None, base_name=""):
    ratio = f"  = {rate / base:5.2f} x {base_name}" if base else ""
    print(f"  {name:<44s} {rate:8.1f} MB/s  ({rate / GOAL_MB_S:4.2f} of goal){ratio}")


def bench_folders(tmp: Path, n: int):
    frames = ground_frames(n)
    print(f"\nRecorded runs: {n} frames of {W}x{H} uint8 ({n * H * W / 1e6:.0f} MB)")
    # store baselines: decoded frames straight into zarr
    store = {}
    for comp in ("lz4", "none"):
        def write():
            w = FrameWriter(tmp / f"raw_{comp}.zarr", "left", (H, W), "uint8", FrameStoreConfig(compressor=comp))
            for f in frames:
                w.append(f)
            w.close()
        store[comp] = mb(n, timed(write)[0])
        line(f"baseline zarr write ({comp}, 16-frame chunks)", store[comp])
    for ext, params in ((".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]), (".bmp", [])):
        folder = tmp / f"cam_{ext[1:]}"
        folder.mkdir()
        files = [folder / f"f{i:05d}{ext}" for i in range(n)]
        for f, img in zip(files, frames):
            cv2.imwrite(str(f), img, params)
        size = sum(f.stat().st_size for f in files) / 1e6
        print(f" {ext[1:].upper()} folder ({size:.0f} MB on disk)")
        dec1 = mb(n, timed(lambda: [cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files])[0])
        with ThreadPoolExecutor(2) as pool:
            dec2 = mb(n, timed(lambda: list(pool.map(lambda f: cv2.imread(str(f), cv2.IMREAD_UNCHANGED),
                                                     files)))[0])
        line("baseline cv2.imread, 1 thread", dec1)
        line("baseline cv2.imread, 2 threads", dec2)
        for comp in ("lz4", "none"):
            out = tmp / f"ing_{ext[1:]}_{comp}.zarr"
            dt, s = timed(lambda: ingest_images(folder, out, config=FrameStoreConfig(compressor=comp),
                                                workers=2))
            bound = min(dec2, store[comp])
            which = "decode" if dec2 < store[comp] else "zarr write"
            line(f"ingest_images {ext} -> zarr {comp}", s.mb_per_s, bound,
                 f"min(decode x2, store) [{which}]")
            line(f"  same, wall time incl. header pass {s.probe_s * 1e3:.0f} ms", mb(n, dt))
    # lossless video: .avi (counted from its index) and .mkv (counted by a decode pass)
    for ext in (".avi", ".mkv"):
        vpath = tmp / f"cam{ext}"
        vw = cv2.VideoWriter(str(vpath), cv2.VideoWriter_fourcc(*"FFV1"), 200.0, (W, H), isColor=False)
        for f in frames:
            vw.write(f)
        vw.release()

        def read_all():
            cap = cv2.VideoCapture(str(vpath))
            k = 0
            while cap.read()[0]:
                k += 1
            return k
        print(f" FFV1 {ext} video ({vpath.stat().st_size / 1e6:.0f} MB on disk)")
        vdec = mb(n, timed(read_all)[0])
        line("baseline VideoCapture.read", vdec)
        dt, s = timed(lambda: ingest_video(vpath, tmp / f"vid{ext}.zarr"))
        line("ingest_video (decode + lz4)", s.mb_per_s, vdec, "decode")
        what = "frames counted from the AVI index" if ext == ".avi" else "a decode pass to count frames"
        line(f"  same, wall time incl. {what}", mb(n, dt), vdec, "decode")
    return store


def _raw_loop(Aravis, device, seconds, fps, n_buffers=64):
    """Aravis pop/copy/push for ``seconds``; nothing stored: the camera path's ceiling."""
    cam = Aravis.Camera.new(device)
    cam.set_region(0, 0, W, H)
    cam.set_pixel_format_from_string("Mono8")
    cam.set_frame_rate(fps)
    stream = cam.create_stream(None, None)
    if isinstance(stream, Aravis.GvStream):
        stream.set_property("socket-buffer", Aravis.GvStreamSocketBuffer.FIXED)
        stream.set_property("socket-buffer-size", 8 << 20)
    for _ in range(n_buffers):
        stream.push_buffer(Aravis.Buffer.new_allocate(cam.get_payload()))
    cam.start_acquisition()
    n = ok = 0
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        b = stream.timeout_pop_buffer(100_000)
        if b is None:
            continue
        n += 1
        ok += b.get_status() == Aravis.BufferStatus.SUCCESS
        b.get_data()
        stream.push_buffer(b)
    dt = time.perf_counter() - t0
    cam.stop_acquisition()
    del stream, cam
    return mb(n, dt), n, ok


def bench_cameras(tmp: Path, seconds: float, store):
    try:
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as e:
        print(f"\nLive cameras: skipped (Aravis unavailable: {e})")
        return
    from dicvd.ingest.aravis import CameraConfig, acquire
    Aravis.enable_interface("Fake")
    print(f"\nLive cameras: {W}x{H} Mono8, {seconds:.0f} s each")
    targets = [("Fake_1 (built-in fake interface)", "Fake_1", 1000.0, None)]
    proc = None
    if shutil.which("arv-fake-gv-camera-0.8"):
        proc = subprocess.Popen(["arv-fake-gv-camera-0.8", "-i", "127.0.0.1", "-s", "DICVD-BENCH"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(1.5)
        targets.append(("fake GigE camera on 127.0.0.1", "127.0.0.1", 1000.0, proc))
    try:
        for k, (name, dev, fps, _) in enumerate(targets):
            print(f" {name}, asking {fps:.0f} fps")
            raw, n, ok = _raw_loop(Aravis, dev, seconds, fps)
            line(f"baseline pop/copy/push only ({n} frames, {ok} ok)", raw)
            time.sleep(3.5 if dev != "Fake_1" else 0)  # let the GigE controller heartbeat lapse
            s = acquire(dev, tmp / f"acq{k}.zarr", seconds=seconds,
                        config=CameraConfig(width_px=W, height_px=H, frame_rate_hz=fps))
            c = s.cameras["left"]
            line(f"acquire -> zarr lz4 ({c.frames_received} frames)", s.mb_per_s, raw, "camera loop")
            print(f"    dropped {len(c.dropped_frame_ids)}, incomplete {len(c.incomplete_frame_ids)}, "
                  f"underruns {c.n_underruns}, queue overruns {c.n_queue_overruns}")
            bound = "the camera source" if raw < store["lz4"] else "the zarr write"
            print(f"    bound by {bound}: raw camera loop {raw:.0f} MB/s vs zarr lz4 {store['lz4']:.0f} MB/s")
            time.sleep(3.5 if dev != "Fake_1" else 0)
    finally:
        if proc is not None:
            os.kill(proc.pid, signal.SIGTERM)
            proc.wait(timeout=5)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--seconds", type=float, default=3.0)
    args = ap.parse_args(argv)
    print(f"goal: {GOAL_MB_S:.0f} MB/s sustained (2 x {W}x{H} at 500 fps); cores: {os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    tmp = Path(tempfile.mkdtemp(prefix="dicvd-bench-ingest-"))
    try:
        store = bench_folders(tmp, args.frames)
        bench_cameras(tmp, args.seconds, store)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
