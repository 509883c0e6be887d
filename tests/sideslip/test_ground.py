"""Planar over rough ground is told, and the method dicvd recommends there meets the goal (issue 17).

Belgian paving at 3.5 km/h (a 250 fps camera 0.30 m up, the ride x5: ~3.5 deg/s roll/pitch
rates): planar's slip is 0.15-0.41 deg RMS off there (seeds 0-1), pose 0.07-0.16 deg and stereo
0.005-0.007 deg. The verdict comes from planar's own residual (dicvd.sideslip.ground): 5.4-6.5 mm
of relief on paving, 0.65-0.93 mm on flat asphalt and concrete.
"""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import scenes  # noqa: E402
from test_accuracy import run_all  # noqa: E402

from dicvd.sideslip import assess_ground  # noqa: E402


@pytest.fixture(scope="module")
def paving():
    return scenes.clip(3.5, 5.0, 80, fps=250.0, rough=True, stereo=True, ride_gain=5.0, seed=0)


def test_rough_ground_is_told_and_the_recommended_method_meets_the_goal(paving):
    res = run_all(paving)
    err = {m: scenes.errors(paving, df)["slip_rms_deg"] for m, df in res.items()}
    # a mono rig: planar and pose ran; pose is recommended and within 0.2 deg
    mono = assess_ground({m: res[m] for m in ("planar", "pose")}, paving.mount.height_mm)
    assert mono["rough"] and mono["recommended"] == "pose", mono
    assert "rough ground" in mono["message"] and "read pose" in mono["message"]
    assert 4.0 < mono["relief_mm"] < 9.0, mono
    assert err["pose"] <= 0.2 < err["planar"], err
    # a stereo rig: stereo is recommended, and it is far better still
    both = assess_ground(res, paving.mount.height_mm)
    assert both["recommended"] == "stereo" and err["stereo"] <= 0.05, (both, err)
    # planar alone: the advice is to run pose, not silence
    alone = assess_ground({"planar": res["planar"]}, paving.mount.height_mm)
    assert alone["rough"] and alone["recommended"] is None and "add pose" in alone["message"]


@pytest.mark.parametrize("texture", ["asphalt", "concrete"])
def test_flat_ground_is_not_called_rough(texture):
    c = scenes.clip(3.5, 5.0, 40, fps=250.0, texture=texture)
    res = run_all(c)
    g = assess_ground(res, c.mount.height_mm)
    assert not g["rough"] and g["message"] == "" and g["relief_mm"] < 1.5, g
    assert g["rough_share"] < 0.05, g
