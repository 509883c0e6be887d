"""Is the ground under the camera flat enough for the planar method? (and which method to trust)

The planar method (thesis 5.2) assumes a flat ground moving parallel to the image plane: every
tracked point then moves by the same similarity. Over relief (Belgian paving, setts and joints)
a point at height ``h`` above the mean plane sits at depth ``H - h`` and its flow is larger by
``H / (H - h)``, so the similarity fit leaves a residual of about ``flow * rms(h) / H``. Its
relative residual times the camera height is therefore a measure of the ground's relief within
the view, in mm, from the planar samples alone:

    relief_mm ~= height_mm * residual_px / flow_px

Measured on dicvd's scenes (0.30 m camera, 1.5-20 km/h): 0.65-0.93 mm on flat asphalt and
concrete (the tracking noise), 5.4-6.5 mm on Belgian paving, where planar's slip was 0.08-0.6 deg
RMS off against 0.003-0.009 deg for stereo and 0.02-0.2 deg for pose.

Examples
--------
>>> import pandas as pd
>>> planar = pd.DataFrame({"quality_ok": [True] * 5, "residual": [0.3] * 5, "flow_px": [15.0] * 5})
>>> g = assess_ground({"planar": planar, "pose": planar}, height_mm=300.0)
>>> g["rough"], g["recommended"], round(g["relief_mm"], 1)
(True, 'pose', 6.0)
"""
from __future__ import annotations

import numpy as np
import pandas as pd

#: Relief above which planar's slip is not trusted: 3 mm is 3-4x the tracking-noise floor on
#: flat ground and half of what Belgian paving reads.
MAX_RELIEF_MM = 3.0
#: A run is called rough when at least this share of its planar samples reads above the limit
#: (a run that crosses a patch of paving is rough over that patch).
ROUGH_SHARE = 0.2

# Which method to trust over rough ground, best first (the accuracies in the module docstring).
_PREFERENCE = ("stereo", "pose")


def relief_mm(planar: pd.DataFrame, height_mm: float) -> np.ndarray:
    """Relief estimate (mm) of each good planar sample: ``height_mm * residual / flow_px``."""
    g = planar[planar["quality_ok"].astype(bool)]
    flow = g["flow_px"].to_numpy(float)
    res = g["residual"].to_numpy(float)
    ok = np.isfinite(flow) & np.isfinite(res) & (flow > 0)
    return float(height_mm) * res[ok] / flow[ok]


def assess_ground(samples: dict[str, pd.DataFrame], height_mm: float, max_relief_mm: float = MAX_RELIEF_MM,
                  rough_share: float = ROUGH_SHARE) -> dict:
    """The verdict on the ground under the camera from the planar samples, and the method to trust.

    Parameters
    ----------
    samples : {method: samples} of one run; the verdict needs the planar ones.
    height_mm : the camera's nominal height over the ground (the mount).
    max_relief_mm : relief above which a planar sample is over rough ground.
    rough_share : share of rough planar samples that makes the run rough.

    Returns
    -------
    dict with ``relief_mm`` (median), ``relief_p90_mm``, ``rough_share`` (of the planar samples),
    ``rough`` (bool), ``recommended`` (the method to read on this run: ``stereo`` or ``pose``
    when the ground is rough and they ran, else ``None``) and ``message`` (what to tell the user,
    empty when the ground is flat or planar did not run).
    """
    r = relief_mm(samples["planar"], height_mm) if "planar" in samples else np.zeros(0)
    if r.size == 0:   # planar did not run, or has no good sample: nothing to say about the ground
        return {"relief_mm": None, "relief_p90_mm": None, "rough_share": None, "rough": False,
                "recommended": None, "message": ""}
    share = float(np.mean(r > max_relief_mm))
    rough = share >= rough_share
    out = {"relief_mm": float(np.median(r)), "relief_p90_mm": float(np.percentile(r, 90)),
           "rough_share": share, "rough": bool(rough), "recommended": None, "message": ""}
    if not rough:
        return out
    ran = [m for m in _PREFERENCE if m in samples and samples[m]["quality_ok"].astype(bool).any()]
    out["recommended"] = ran[0] if ran else None
    advice = (f"read {ran[0]} on this run" if ran else
              "add pose to measurements.sideslip.methods (it needs no other camera), or stereo with a second camera")
    out["message"] = (f"rough ground under the camera: relief ~{out['relief_mm']:.1f} mm RMS "
                      f"({100 * share:.0f} % of the planar samples above {max_relief_mm:g} mm); planar assumes flat "
                      f"ground and its slip is not trusted here (0.1-0.6 deg off on Belgian paving); {advice}")
    return out
