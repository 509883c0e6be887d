"""Live side-slip: the planar and pose pipelines fed frame by frame from a camera.

The camera's grabber thread must never wait, so frames are *offered* to a small queue and
dropped (and counted) when the estimators fall behind; the variable-frequency sampling works
on frame times, so a skipped frame only lengthens an interval. The recording itself is
unaffected: every frame still goes to the store.

Examples
--------
>>> live = LiveSideslip(K, dist, {"height_mm": 300, "rpy_deg": [180, 0, -90]})  # doctest: +SKIP
>>> live.offer(image, t_s)                                                     # doctest: +SKIP
"""
from __future__ import annotations

import queue
import threading
from typing import Callable

import numpy as np

from dicvd.sideslip.planar import PlanarOdometry
from dicvd.sideslip.pose import PoseOdometry
from dicvd.sideslip.vehicle import as_mount

PIPELINES = {"planar": PlanarOdometry, "pose": PoseOdometry}


class LiveSideslip:
    """Planar and pose estimators on frames as they arrive.

    Parameters
    ----------
    K, dist : intrinsics of the camera.
    mount : camera-to-vehicle mount (dict with height_mm, rpy_deg or a Mount).
    methods : which pipelines to run (``planar``, ``pose``).
    max_queue : frames waiting for the estimators before new ones are skipped.
    """

    def __init__(self, K, dist, mount, methods=("planar", "pose"), max_queue: int = 8):
        mount = as_mount(mount)
        self.pipelines = {m: PIPELINES[m](np.asarray(K, float), np.asarray(dist, float), mount) for m in methods}
        self.queue: queue.Queue = queue.Queue(maxsize=max_queue)
        self.n_offered = self.n_skipped = 0
        self.last: dict[str, dict] = {}

    def offer(self, image: np.ndarray, t_s: float) -> bool:
        """Queue a frame if there is room (never blocks); False when it was skipped."""
        self.n_offered += 1
        try:
            self.queue.put_nowait((image.copy(), float(t_s)))
            return True
        except queue.Full:
            self.n_skipped += 1
            return False

    def run(self, stop: threading.Event, on_sample: Callable[[str, dict], None]) -> None:
        """Consume frames until ``stop`` is set and the queue is empty; call ``on_sample(method, row)``."""
        while not (stop.is_set() and self.queue.empty()):
            try:
                image, t_s = self.queue.get(timeout=0.05)
            except queue.Empty:
                continue
            for method, odo in self.pipelines.items():
                row = odo.register_frame(image, t_s)
                if row is not None:
                    self.last[method] = row
                    on_sample(method, row)


def format_sample(method: str, row: dict) -> str:
    """One console line: slip angle and speed, or the reason a sample is flagged."""
    if not row.get("quality_ok"):
        return f"{row.get('t_s', float('nan')):9.3f} s  {method:<6}  flagged: {row.get('reason', '')}"
    return (f"{row['t_s']:9.3f} s  {method:<6}  slip {row['slip_angle_deg']:+7.2f} deg  "
            f"speed {row['speed_m_s'] * 3.6:6.2f} km/h  ({row.get('n_inliers', 0)} inliers)")
