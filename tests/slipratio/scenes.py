"""Short simulated slip-ratio runs through the pure pipeline (track -> classify -> slip), no Prefect."""
from __future__ import annotations

import glob
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import yaml

from dicvd.mount import Mount
from dicvd.slipratio.classify import ClassifyParams, classify_run
from dicvd.slipratio.compare import truth_errors
from dicvd.slipratio.slip import SlipParams, slip_run
from dicvd.slipratio.track import TrackParams, Window, track_run


def simulate(out: Path, seed: int = 0, **overrides) -> Path:
    from dicvd.sim.scenarios import write_scenario
    write_scenario("slip_ratio_brake", out, seed=seed, overrides=overrides)
    return out


def process(out: Path, track: TrackParams = TrackParams(), slip: SlipParams = SlipParams(),
            classify: ClassifyParams = ClassifyParams()):
    """(samples, truth, pairs, truth_errors) of a simulated run, the wheel speed taken from truth."""
    spec = yaml.safe_load((out / "campaign.yaml").read_text())
    rig = yaml.safe_load((out / "rig.yaml").read_text())
    K = np.array(rig["cameras"]["left"]["K"], float)
    dist = np.array(rig["cameras"]["left"]["dist"], float)
    mount = Mount.from_dict(spec["rig"]["mount"])
    m = spec["runs"][0]["measurements"]["slip_ratio"]
    imgs = [cv2.imread(f, cv2.IMREAD_UNCHANGED) for f in sorted(glob.glob(str(out / "run01/cam0/*.png")))]
    truth = pd.read_parquet(out / "run01/truth.parquet")
    import time
    t0 = time.perf_counter()
    pairs, matches = track_run(imgs, truth["t_s"].to_numpy(), K, dist, Window(**m["window"]), track, mount=mount,
                               tyre_radius_mm=m["tyre_radius_mm"])
    pairs.attrs["track_s"] = time.perf_counter() - t0     # the benchmark's fps
    cl, labels = classify_run(pairs, matches, classify)
    om = 0.5 * (np.interp(cl["t0_s"], truth["t_s"], truth["omega_rad_s"])
                + np.interp(cl["t1_s"], truth["t_s"], truth["omega_rad_s"]))
    import dataclasses
    slip = dataclasses.replace(slip, tyre_radius_mm=m["tyre_radius_mm"])
    samples = slip_run(cl, labels, K, dist, mount, om, slip)
    return samples, truth, pairs, truth_errors(samples, truth).iloc[0]
