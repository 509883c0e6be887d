"""The demo campaign: a calibrated ground-camera rig and a few side-slip runs, simulated.

``dicvd demo`` writes it once and processes it end to end. The runs come from the scenario
writers (:mod:`dicvd.sim.scenarios`); this module only gathers them under one campaign spec.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import yaml

from dicvd.sim.scenarios import write_scenario
from dicvd.sim._threads import single_blas_thread

# (run name in the demo, scenario, overrides): small enough to simulate in well under a minute.
DEMO_RUNS = (
    ("flat", "sideslip_flat", {}),
    ("rough", "sideslip_rough", {}),
)
RIG_SCENARIO = "calibration"


def _rebase(entry, prefix: str):
    """Prefix every relative path of a run entry (values of file/images/video/truth keys)."""
    if isinstance(entry, dict):
        out = {}
        for k, v in entry.items():
            if k in ("file", "images", "video", "truth") and isinstance(v, str):
                out[k] = f"{prefix}/{v}"
            elif k == "images" and isinstance(v, dict):   # rig.calibration.images: {camera: folder}
                out[k] = {cam: f"{prefix}/{folder}" for cam, folder in v.items()}
            else:
                out[k] = _rebase(v, prefix)
        return out
    if isinstance(entry, list):
        return [_rebase(v, prefix) for v in entry]
    return entry


@single_blas_thread
def write_demo_campaign(out_dir, seed: int = 0, progress=None) -> Path:
    """Simulate the demo campaign into ``out_dir``; returns its campaign.yaml.

    Examples
    --------
    >>> spec = write_demo_campaign(tmp / "demo")        # doctest: +SKIP
    """
    out_dir = Path(out_dir)
    tmp = out_dir.with_name(out_dir.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rig_spec = yaml.safe_load(write_scenario(RIG_SCENARIO, tmp / "rig", seed=seed, progress=progress).read_text())
    rig = _rebase(rig_spec["rig"], "rig")
    runs = []
    for i, (name, scenario, overrides) in enumerate(DEMO_RUNS):
        spec = yaml.safe_load(write_scenario(scenario, tmp / name, seed=seed + 1 + i, overrides=overrides,
                                             progress=progress).read_text())
        for run in spec["runs"]:
            run = _rebase(run, name)
            run["name"] = name if len(spec["runs"]) == 1 else f"{name}-{run['name']}"
            run["notes"] = spec.get("description", "")
            runs.append(run)
    campaign = {"campaign": "demo", "description": "dicvd demo: simulated side-slip campaign", "rig": rig,
                "runs": runs}
    (tmp / "campaign.yaml").write_text("# dicvd demo campaign (simulated); paths relative to this file\n"
                                       + yaml.safe_dump(campaign, sort_keys=False))
    if out_dir.exists():
        shutil.rmtree(out_dir)
    tmp.rename(out_dir)
    return out_dir / "campaign.yaml"
