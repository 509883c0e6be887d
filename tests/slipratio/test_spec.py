"""measurements.slip_ratio keys: validated with the key named, like the rest of the spec."""
from __future__ import annotations

import pytest

from dicvd.errors import DicvdError
from dicvd.spec import validate_spec


def _spec(tmp_path, slip: dict) -> dict:
    (tmp_path / "cam").mkdir(exist_ok=True)
    (tmp_path / "daq.csv").write_text("t,trig\n0,0\n")
    (tmp_path / "wheel.csv").write_text("t,rpm\n0,0\n")
    return {"campaign": "c", "runs": [{
        "name": "r1", "frames": {"left": {"images": "cam"}},
        "daq": {"file": "daq.csv", "time": {"channel": "t", "unit": "s"},
                "channels": {"wheel_speed": {"channel": "rpm", "unit": "rpm"}, "fx": {"channel": "f", "unit": "N"}}},
        "reference": {"wheel": {"file": "wheel.csv", "time": {"channel": "t", "unit": "s"},
                                "channels": {"rolling_radius": {"channel": "r", "unit": "mm"}}}},
        "measurements": {"slip_ratio": slip}}]}


def test_good_slip_ratio_keys_pass(tmp_path):
    slip = {"mount": {"height_mm": 85, "rpy_deg": [-99, 0, 70], "xyz_mm": [420, -200, 85]},
            "window": {"contact_row_px": 274, "column_px": 320, "above_px": 40, "half_width_px": 60},
            "wheel_speed": "daq.wheel_speed", "force": "daq.fx", "rolling_radius": "wheel.rolling_radius"}
    out = validate_spec(_spec(tmp_path, slip), tmp_path)["runs"][0]["measurements"]["slip_ratio"]
    assert out["window"]["above_px"] == 40 and out["mount"]["xyz_mm"] == [420.0, -200.0, 85.0]


@pytest.mark.parametrize("slip, key, words", [
    ({"windw": {}}, "measurements.slip_ratio.windw", "did you mean 'window'"),
    ({"window": {"above_px": 2}}, "measurements.slip_ratio.window.above_px", ">= 4"),
    ({"window": {"above_px": 10.5}}, "measurements.slip_ratio.window.above_px", "integer"),
    ({"window": {"contact_row": 3}}, "measurements.slip_ratio.window.contact_row", "did you mean"),
    ({"mount": {"rpy_deg": [0, 0, 0]}}, "measurements.slip_ratio.mount.height_mm", "missing"),
    ({"mount": {"height_mm": 80, "xyz_mm": [1, 2]}}, "measurements.slip_ratio.mount.xyz_mm", "3 numbers"),
    ({"wheel_speed": "wheel_speed"}, "measurements.slip_ratio.wheel_speed", "SOURCE.CHANNEL"),
    ({"wheel_speed": "can.wheel_speed"}, "measurements.slip_ratio.wheel_speed", "source 'can' unknown"),
    ({"wheel_speed": "daq.wheel_rpm"}, "measurements.slip_ratio.wheel_speed", "no channel 'wheel_rpm'"),
    ({"road_speed": "gps.speed"}, "measurements.slip_ratio.road_speed", "has no 'gps'"),
    ({"wheel_speed": "daq.fx"}, "measurements.slip_ratio.wheel_speed", "needs a channel of dimension angular_rate"),
])
def test_bad_slip_ratio_keys_are_named(tmp_path, slip, key, words):
    with pytest.raises(DicvdError) as e:
        validate_spec(_spec(tmp_path, slip), tmp_path)
    assert f"runs[0].{key}" in str(e.value) and words in str(e.value), str(e.value)
