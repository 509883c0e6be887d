"""Unit conversion for DAQ and reference-sensor channels.

Every channel dicvd reads is converted to one canonical unit per quantity, and its column name
carries that unit as a suffix, so a table never holds a number whose unit is a guess:

==============  ==========  ========  ==============================================
quantity        canonical   suffix    accepted units (factor to canonical)
==============  ==========  ========  ==============================================
time            s           ``_s``    s, ms, us, ns, min, h
speed           m/s         ``_m_s``  m/s, km/h, mph, mm/s, kn
angle           deg         ``_deg``  deg, rad
angular_rate    deg/s       ``_deg_s`` deg/s, rad/s, rpm, rev/s
length          m           ``_m``    m, mm, cm, km
voltage         V           ``_V``    V, mV
force           N           ``_N``    N, kN
acceleration    m/s^2       ``_m_s2`` m/s^2, g
frequency       Hz          ``_Hz``   Hz, kHz
pressure        Pa          ``_Pa``   Pa, kPa, bar, MPa
torque          N m         ``_N_m``  N m, kN m
dimensionless   1           (none)    1, %
count           count       (none)    count
==============  ==========  ========  ==============================================

Angles stay in degrees and angular rates (wheel speed included: ``rpm`` -> ``deg/s``) in degrees per
second because DESIGN.md keeps angles in degrees at the edges (files, tables) and radians only
inside algorithms. The table agrees with ``dicvd.spec.UNITS`` (which validates the campaign spec)
and extends it; unit strings are matched exactly, case-sensitive (``ms`` is milliseconds).

Examples
--------
>>> to_canonical([3000.0], "rpm")
(array([18000.]), 'deg/s')
>>> canonical_name("wheel_speed", "rpm")
'wheel_speed_deg_s'
>>> canonical_name("speed_m_s", "km/h")
'speed_m_s'
"""
from __future__ import annotations

import math

import numpy as np

from dicvd.errors import DicvdError

# unit -> factor to the canonical unit of its quantity
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "min": 60.0, "h": 3600.0},
    "speed": {"m/s": 1.0, "km/h": 1 / 3.6, "mph": 0.44704, "mm/s": 1e-3, "kn": 1852.0 / 3600.0},
    "angle": {"deg": 1.0, "rad": 180.0 / math.pi},
    "angular_rate": {"deg/s": 1.0, "rad/s": 180.0 / math.pi, "rpm": 6.0, "rev/s": 360.0},
    "length": {"m": 1.0, "mm": 1e-3, "cm": 1e-2, "km": 1e3},
    "voltage": {"V": 1.0, "mV": 1e-3},
    "force": {"N": 1.0, "kN": 1e3},
    "acceleration": {"m/s^2": 1.0, "g": 9.80665},
    "frequency": {"Hz": 1.0, "kHz": 1e3},
    "pressure": {"Pa": 1.0, "kPa": 1e3, "bar": 1e5, "MPa": 1e6},
    "torque": {"N m": 1.0, "kN m": 1e3},
    "dimensionless": {"1": 1.0, "%": 0.01},
    "count": {"count": 1.0},
}
CANONICAL = {"time": "s", "speed": "m/s", "angle": "deg", "angular_rate": "deg/s", "length": "m",
             "voltage": "V", "force": "N", "acceleration": "m/s^2", "frequency": "Hz",
             "pressure": "Pa", "torque": "N m", "dimensionless": "1", "count": "count"}
SUFFIX = {"s": "s", "m/s": "m_s", "deg": "deg", "deg/s": "deg_s", "m": "m", "V": "V", "N": "N",
          "m/s^2": "m_s2", "Hz": "Hz", "Pa": "Pa", "N m": "N_m", "1": "", "count": ""}
QUANTITY = {u: q for q, us in UNITS.items() for u in us}


def quantity(unit: str, what: str = "channel") -> str:
    """The quantity (``'speed'``, ``'angle'``...) a unit measures; DicvdError naming ``what`` if unknown.

    Examples
    --------
    >>> quantity("km/h")
    'speed'
    """
    try:
        return QUANTITY[unit]
    except (KeyError, TypeError):
        raise DicvdError(f"{what}: unit {unit!r} unknown; use one of {sorted(QUANTITY)}") from None


def to_canonical(values, unit: str, what: str = "channel") -> tuple[np.ndarray, str]:
    """Convert values in ``unit`` to the canonical unit of its quantity.

    Returns
    -------
    (float64 array, canonical unit string)

    Examples
    --------
    >>> to_canonical([36.0], "km/h")
    (array([10.]), 'm/s')
    """
    q = quantity(unit, what)
    return np.asarray(values, dtype=np.float64) * UNITS[q][unit], CANONICAL[q]


def convert(values, from_unit: str, to_unit: str, what: str = "channel") -> np.ndarray:
    """Convert between two units of the same quantity.

    Examples
    --------
    >>> convert([1.0], "m/s", "km/h")
    array([3.6])
    """
    qa, qb = quantity(from_unit, what), quantity(to_unit, what)
    if qa != qb:
        raise DicvdError(f"{what}: cannot convert {from_unit!r} ({qa}) to {to_unit!r} ({qb})")
    return np.asarray(values, dtype=np.float64) * (UNITS[qa][from_unit] / UNITS[qb][to_unit])


def canonical_name(name: str, unit: str, what: str | None = None) -> str:
    """Column name for channel ``name`` given in ``unit``: the name plus its canonical unit suffix.

    A name that already ends in the suffix keeps it once (``speed_m_s`` stays ``speed_m_s``).

    Examples
    --------
    >>> canonical_name("slip_angle", "rad")
    'slip_angle_deg'
    >>> canonical_name("trigger", "mV")
    'trigger_V'
    """
    suffix = SUFFIX[CANONICAL[quantity(unit, what or name)]]
    if not suffix or name.endswith("_" + suffix):
        return name
    return f"{name}_{suffix}"
