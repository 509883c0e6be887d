"""Seeded models of the reference sensors the thesis compares against, each on its own clock.

Every model samples a continuous :class:`~dicvd.sim.motion.Motion` (or
:class:`~dicvd.sim.motion.WheelModel`) at its own rate on its own clock and returns a
:class:`SensorRecord`: a DataFrame with a time column in *sensor* time, the column units and the
clock offset. Clock convention (campaign spec): ``t_daq = t_sensor + clock_offset_s``. A reading
stamped ``t_sensor`` describes the vehicle at ``t_daq - lag_s`` (processing delay / latency).

Models
------
* :func:`correvit` -- Kistler Correvit S-HR optical speed/angle sensor, 250 Hz (thesis 5.1, 5.5):
  angle noise band widening below ~15 km/h (table 5.1, fig. 5.10), angle blanked (NaN) below
  its minimum speed and outside its +-20 deg range, and sensitivity to vertical motion: the
  speed scales with the working distance and the angle picks up the vertical velocity
  (fig. 5.14: slip-angle oscillation with the same spectrum as the vertical velocity).
* :func:`ins` -- INS/GNSS, 100 Hz: roll/pitch/yaw and body rates with noise and bias;
  position with drift (random walk) and GPS jumps that decay back.
* :func:`wheel_speed` -- rim angle encoder of a wheel force transducer (thesis 6.3): once-per-
  revolution error, the reference-arm vibration at the brake oscillation frequency, encoder
  quantisation; the speed is the derivative of the angle, so all of these are amplified.
* :func:`gps_speed` -- differential GPS speed with latency and a satellite-loss dropout (fig. 6.8).
* :func:`wft` -- wheel force transducer Fx from a Pacejka magic formula driven by the slip
  ratio, with a relaxation-length lag.

Example
-------
>>> from dicvd.sim.motion import straight_run, constant_speed
>>> rec = correvit(straight_run(constant_speed(40.0), 5.0), 0.0, 1.0, seed=1)
>>> rec.data.columns.tolist()
['t', 'v', 'angle', 'vl', 'vq']
>>> abs(float(rec.data["angle"].mean()) - 5.0) < 0.2
True
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import pandas as pd
from scipy import signal

from dicvd.errors import DicvdError
from dicvd.sim.motion import KMH_PER_M_S, Motion, WheelModel, _rotations

__all__ = [
    "SensorRecord",
    "sensor_clock",
    "CorrevitParams",
    "correvit",
    "correvit_angle_noise_deg",
    "InsParams",
    "ins",
    "WheelSpeedParams",
    "wheel_speed",
    "GpsParams",
    "gps_speed",
    "MagicFormula",
    "magic_formula_fx",
    "WftParams",
    "wft",
]

HeightFn = Callable[[np.ndarray, np.ndarray], np.ndarray]

# Separate random streams per sensor, so adding a sensor to a scenario changes no other one.
_STREAM = {"correvit": 1, "ins": 2, "wheel": 3, "gps": 4, "wft": 5}


def _rng(seed: int, sensor: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), _STREAM[sensor]])


@dataclass(frozen=True, eq=False)
class SensorRecord:
    """One reference sensor's log.

    Attributes
    ----------
    name : str
    data : DataFrame
        Samples; ``time_column`` holds the sensor's own clock (s).
    time_column : str
    clock_offset_s : float
        Add to the sensor time to get DAQ time.
    units : dict
        Unit of each column.
    rate_hz : float
    """

    name: str
    data: pd.DataFrame
    time_column: str
    clock_offset_s: float
    units: dict
    rate_hz: float

    @property
    def daq_time_s(self) -> np.ndarray:
        """The sample times on the DAQ time base."""
        return self.data[self.time_column].to_numpy() + self.clock_offset_s


def _check_common(name: str, rate_hz: float, lag_s: float, clock_offset_s: float) -> None:
    if not np.isfinite(rate_hz) or rate_hz <= 0:
        raise DicvdError(f"{name}: rate_hz must be > 0, got {rate_hz!r}")
    if not np.isfinite(lag_s) or lag_s < 0:
        raise DicvdError(f"{name}: lag_s must be >= 0, got {lag_s!r}")
    if not np.isfinite(clock_offset_s):
        raise DicvdError(f"{name}: clock_offset_s must be finite, got {clock_offset_s!r}")


def sensor_clock(t_start_s: float, t_end_s: float, rate_hz: float, clock_offset_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Sensor ticks ``k / rate_hz`` whose DAQ times fall in ``[t_start_s, t_end_s]``.

    Returns
    -------
    t_sensor_s, t_daq_s : ndarray

    Examples
    --------
    >>> ts, td = sensor_clock(0.0, 0.02, 100.0, 0.5)
    >>> ts.tolist(), np.round(td, 12).tolist()
    ([-0.5, -0.49, -0.48], [0.0, 0.01, 0.02])
    """
    if not t_end_s > t_start_s:
        raise DicvdError(f"sensor_clock: t_end_s ({t_end_s}) must be after t_start_s ({t_start_s})")
    k0 = int(np.ceil((t_start_s - clock_offset_s) * rate_hz - 1e-9))
    k1 = int(np.floor((t_end_s - clock_offset_s) * rate_hz + 1e-9))
    if k1 < k0:
        raise DicvdError(f"sensor_clock: no sample at {rate_hz} Hz between {t_start_s} and {t_end_s} s")
    t_sensor = np.arange(k0, k1 + 1) / rate_hz
    return t_sensor, t_sensor + clock_offset_s


def _coloured(rng: np.random.Generator, n: int, dt_s: float, corr_s: float) -> np.ndarray:
    """Unit-variance first-order Gauss-Markov noise (correlation time ``corr_s``)."""
    e = rng.standard_normal(n)
    if corr_s <= 0:
        return e
    a = np.exp(-dt_s / corr_s)
    # Stationary start: the first sample already has unit variance.
    x = signal.lfilter([np.sqrt(1.0 - a * a)], [1.0, -a], e, zi=[a * e[0]])[0]
    x[0] = e[0]
    return x


def _sensor_point_kinematics(motion: Motion, t: np.ndarray, r_body_mm, height_fn: HeightFn | None,
                             dt_s: float = 1e-3):
    """Body-frame velocity (m/s) of a body-fixed point, its world position and height above the road."""
    tr = motion.sample(t)
    r = np.asarray(r_body_mm, dtype=float) / 1000.0
    w = np.radians(np.column_stack([tr.roll_rate_deg_s, tr.pitch_rate_deg_s, tr.yaw_rate_deg_s]))
    v = tr.velocity_body_m_s + np.cross(w, r)

    def height(tt):
        trr = motion.sample(tt)
        Rwb = _rotations(np.radians(trr.roll_deg), np.radians(trr.pitch_deg), np.radians(trr.yaw_deg))
        p = trr.position_mm + np.einsum("nij,j->ni", Rwb, np.asarray(r_body_mm, dtype=float))
        g = 0.0 if height_fn is None else np.asarray(height_fn(p[:, 0], p[:, 1]), dtype=float)
        return p[:, 2] - g

    h = height(t)
    # Rate of change of the working distance (the approach speed the optical sensor sees).
    hdot = (height(t + dt_s) - height(t - dt_s)) / (2.0 * dt_s) / 1000.0
    return tr, v, h, hdot


# ---------------------------------------------------------------------------------------------
# Correvit
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CorrevitParams:
    """Kistler/Corrsys-Datron Correvit S-HR model.

    Noise band (1 sigma) of the angle: ``angle_noise_deg + (angle_noise_low_deg - angle_noise_deg)
    / (1 + (v / knee_km_h)^4)`` -- flat above ~20 km/h, widening below 15 km/h towards
    ``angle_noise_low_deg`` (table 5.1: Correvit STD 1.3-2.5 deg over the thesis' speed sweeps
    against 0.5-1 deg for the cameras; fig. 5.10: "at worst almost an order of magnitude higher"
    at low speed). The speed noise has the same shape. Noise is Gauss-Markov with correlation
    ``noise_corr_s`` (a noise *band*, as in the figures, rather than white noise).

    Vertical motion: the speed reads ``(1 + height_sensitivity * (h - h0) / h0)`` times the true
    ground speed (working distance ``h``) and the angle gains
    ``vz_sensitivity * degrees(atan2(dh/dt, V))``.
    """

    rate_hz: float = 250.0
    clock_offset_s: float = 0.0
    lag_s: float = 0.004
    angle_noise_deg: float = 0.35
    angle_noise_low_deg: float = 3.0
    speed_noise_frac: float = 0.002
    speed_noise_low_km_h: float = 0.3
    knee_km_h: float = 12.0
    noise_corr_s: float = 0.02
    min_speed_km_h: float = 2.0
    angle_range_deg: float = 20.0
    position_mm: tuple = (0.0, 0.0, 350.0)
    height_sensitivity: float = 0.5
    vz_sensitivity: float = 0.3
    angle_offset_deg: float = 0.0

    def __post_init__(self) -> None:
        _check_common("CorrevitParams", self.rate_hz, self.lag_s, self.clock_offset_s)
        for name in ("angle_noise_deg", "angle_noise_low_deg", "speed_noise_frac", "speed_noise_low_km_h",
                     "noise_corr_s", "min_speed_km_h"):
            if not np.isfinite(getattr(self, name)) or getattr(self, name) < 0:
                raise DicvdError(f"CorrevitParams: {name} must be >= 0, got {getattr(self, name)!r}")
        if not self.knee_km_h > 0:
            raise DicvdError(f"CorrevitParams: knee_km_h must be > 0, got {self.knee_km_h!r}")
        if not self.angle_range_deg > 0:
            raise DicvdError(f"CorrevitParams: angle_range_deg must be > 0, got {self.angle_range_deg!r}")
        if len(self.position_mm) != 3 or not self.position_mm[2] > 0:
            raise DicvdError(f"CorrevitParams: position_mm must be (x, y, height > 0), got {self.position_mm!r}")


def correvit_angle_noise_deg(speed_km_h, params: CorrevitParams = CorrevitParams()) -> np.ndarray:
    """1-sigma angle noise band of the Correvit model at ``speed_km_h``.

    Examples
    --------
    >>> [round(float(x), 2) for x in correvit_angle_noise_deg([5.0, 15.0, 40.0])]
    [2.92, 1.12, 0.37]
    """
    v = np.asarray(speed_km_h, dtype=float)
    return params.angle_noise_deg + (params.angle_noise_low_deg - params.angle_noise_deg) / (
        1.0 + (v / params.knee_km_h) ** 4)


def correvit(motion: Motion, t_start_s: float, t_end_s: float, params: CorrevitParams = CorrevitParams(),
             seed: int = 0, height_fn: HeightFn | None = None, noise: bool = True) -> SensorRecord:
    """Correvit readings between DAQ times ``t_start_s`` and ``t_end_s``.

    Columns: ``t`` (sensor clock, s), ``v`` (km/h), ``angle`` (deg, NaN below
    ``min_speed_km_h`` or outside the range), ``vl`` / ``vq`` (longitudinal / transverse km/h).
    ``noise=False`` gives the deterministic part only (lag, offsets, vertical-motion effects).

    Examples
    --------
    >>> from dicvd.sim.motion import straight_run, constant_speed
    >>> rec = correvit(straight_run(constant_speed(1.0)), 0.0, 0.1)
    >>> bool(rec.data["angle"].isna().all())
    True
    """
    p = params
    ts, td = sensor_clock(t_start_s, t_end_s, p.rate_hz, p.clock_offset_s)
    tq = td - p.lag_s
    tr, v, h, hdot = _sensor_point_kinematics(motion, tq, p.position_mm, height_fn)
    V = np.hypot(v[:, 0], v[:, 1])
    h0 = float(p.position_mm[2])
    scale = 1.0 + p.height_sensitivity * (h - h0) / h0
    speed = V * KMH_PER_M_S * scale
    angle = np.degrees(np.arctan2(v[:, 1], v[:, 0])) + p.angle_offset_deg
    angle = angle + p.vz_sensitivity * np.degrees(np.arctan2(hdot, np.maximum(V, 1e-3)))
    if noise:
        rng = _rng(seed, "correvit")
        n, dt = ts.size, 1.0 / p.rate_hz
        v_kmh = V * KMH_PER_M_S
        sig_a = correvit_angle_noise_deg(v_kmh, p)
        shape = 1.0 / (1.0 + (v_kmh / p.knee_km_h) ** 4)
        sig_v = p.speed_noise_frac * v_kmh + p.speed_noise_low_km_h * shape
        angle = angle + sig_a * _coloured(rng, n, dt, p.noise_corr_s)
        speed = speed + sig_v * _coloured(rng, n, dt, p.noise_corr_s)
    speed = np.abs(speed)
    angle = (angle + 180.0) % 360.0 - 180.0
    blank = (V * KMH_PER_M_S < p.min_speed_km_h) | (np.abs(angle) > p.angle_range_deg)
    angle = np.where(blank, np.nan, angle)
    rad = np.radians(angle)
    data = pd.DataFrame({"t": ts, "v": speed, "angle": angle, "vl": speed * np.cos(rad), "vq": speed * np.sin(rad)})
    return SensorRecord("correvit", data, "t", p.clock_offset_s,
                        {"t": "s", "v": "km/h", "angle": "deg", "vl": "km/h", "vq": "km/h"}, p.rate_hz)


# ---------------------------------------------------------------------------------------------
# INS / GNSS
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class InsParams:
    """INS/GNSS (e.g. an OxTS RT or a tactical-grade MEMS INS with RTK), 100 Hz.

    Angles: white noise + constant bias; rates: white noise + constant bias; position: white
    noise + random-walk drift (``drift_mm_per_sqrt_s``) + GPS jumps: at ``jump_times_s`` (on the
    DAQ time base; ``n_random_jumps`` more at seeded times) the position steps by ``jump_mm`` in
    a seeded horizontal direction and decays back with ``jump_recovery_s``.
    """

    rate_hz: float = 100.0
    clock_offset_s: float = 0.0
    lag_s: float = 0.0
    angle_noise_deg: float = 0.02
    yaw_noise_deg: float = 0.05
    angle_bias_deg: tuple = (0.03, -0.02, 0.1)
    rate_noise_deg_s: float = 0.05
    rate_bias_deg_s: tuple = (0.01, -0.01, 0.02)
    velocity_noise_m_s: float = 0.02
    position_noise_mm: float = 15.0
    drift_mm_per_sqrt_s: float = 10.0
    jump_times_s: tuple = ()
    n_random_jumps: int = 1
    jump_mm: float = 400.0
    jump_recovery_s: float = 1.0

    def __post_init__(self) -> None:
        _check_common("InsParams", self.rate_hz, self.lag_s, self.clock_offset_s)
        if self.n_random_jumps < 0:
            raise DicvdError(f"InsParams: n_random_jumps must be >= 0, got {self.n_random_jumps!r}")
        if not self.jump_recovery_s > 0:
            raise DicvdError(f"InsParams: jump_recovery_s must be > 0, got {self.jump_recovery_s!r}")


def ins(motion: Motion, t_start_s: float, t_end_s: float, params: InsParams = InsParams(), seed: int = 0,
        noise: bool = True) -> SensorRecord:
    """INS/GNSS log: ``t``, ``roll``/``pitch``/``yaw`` (deg), ``roll_rate``/``pitch_rate``/``yaw_rate``
    (deg/s, body frame), ``vx``/``vy``/``vz`` (m/s, body frame), ``x``/``y``/``z`` (m, world).

    Examples
    --------
    >>> from dicvd.sim.motion import straight_run
    >>> rec = ins(straight_run(10.0), 0.0, 1.0, noise=False)
    >>> round(float(rec.data["x"].iloc[-1]), 9)
    10.0
    """
    p = params
    ts, td = sensor_clock(t_start_s, t_end_s, p.rate_hz, p.clock_offset_s)
    tr = motion.sample(td - p.lag_s)
    n = ts.size
    ang = np.column_stack([tr.roll_deg, tr.pitch_deg, tr.yaw_deg])
    rates = np.column_stack([tr.roll_rate_deg_s, tr.pitch_rate_deg_s, tr.yaw_rate_deg_s])
    vel = tr.velocity_body_m_s.copy()
    pos = tr.position_mm.copy()
    if noise:
        rng = _rng(seed, "ins")
        ang = ang + np.asarray(p.angle_bias_deg) + rng.standard_normal((n, 3)) * [
            p.angle_noise_deg, p.angle_noise_deg, p.yaw_noise_deg]
        rates = rates + np.asarray(p.rate_bias_deg_s) + rng.standard_normal((n, 3)) * p.rate_noise_deg_s
        vel = vel + rng.standard_normal((n, 3)) * p.velocity_noise_m_s
        dt = 1.0 / p.rate_hz
        drift = np.cumsum(rng.standard_normal((n, 3)) * p.drift_mm_per_sqrt_s * np.sqrt(dt), axis=0)
        drift[:, 2] *= 2.0  # GNSS height is ~twice as poor as the horizontal position
        pos = pos + drift + rng.standard_normal((n, 3)) * p.position_noise_mm
        jumps = list(p.jump_times_s) + list(rng.uniform(t_start_s, t_end_s, p.n_random_jumps))
        for tj in jumps:
            direction = rng.uniform(0.0, 2.0 * np.pi)
            after = td >= tj
            decay = np.where(after, np.exp(-np.clip(td - tj, 0.0, None) / p.jump_recovery_s), 0.0)
            pos[:, 0] += p.jump_mm * np.cos(direction) * decay
            pos[:, 1] += p.jump_mm * np.sin(direction) * decay
    ang[:, 2] = (ang[:, 2] + 180.0) % 360.0 - 180.0
    data = pd.DataFrame({"t": ts, "roll": ang[:, 0], "pitch": ang[:, 1], "yaw": ang[:, 2],
                         "roll_rate": rates[:, 0], "pitch_rate": rates[:, 1], "yaw_rate": rates[:, 2],
                         "vx": vel[:, 0], "vy": vel[:, 1], "vz": vel[:, 2],
                         "x": pos[:, 0] / 1000.0, "y": pos[:, 1] / 1000.0, "z": pos[:, 2] / 1000.0})
    units = {"t": "s", "roll": "deg", "pitch": "deg", "yaw": "deg", "roll_rate": "deg/s", "pitch_rate": "deg/s",
             "yaw_rate": "deg/s", "vx": "m/s", "vy": "m/s", "vz": "m/s", "x": "m", "y": "m", "z": "m"}
    return SensorRecord("ins", data, "t", p.clock_offset_s, units, p.rate_hz)


# ---------------------------------------------------------------------------------------------
# Wheel speed from the rim angle
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WheelSpeedParams:
    """Rim angle encoder of a wheel force transducer (thesis section 6.3).

    Measured angle = true angle + ``once_per_rev_deg * sin(angle + phase)`` (eccentricity /
    encoder disc run-out) + ``arm_vibration_deg * brake_level * sin(2 pi arm_hz t)`` (the
    reference arm vibrating with the brake oscillation) + noise, quantised to
    ``counts_per_rev``. The speed is its central-difference derivative, which amplifies all of
    them (thesis: "after differentiating to obtain the wheel rotational speed is amplified").
    ``radius_noise_mm`` is the noise of the laser measuring the rolling radius.
    """

    rate_hz: float = 1000.0
    clock_offset_s: float = 0.0
    lag_s: float = 0.0
    counts_per_rev: int = 2048
    once_per_rev_deg: float = 0.3
    once_per_rev_phase_deg: float = 30.0
    arm_vibration_deg: float = 0.15
    arm_hz: float = 8.0
    angle_noise_deg: float = 0.005
    radius_noise_mm: float = 0.3

    def __post_init__(self) -> None:
        _check_common("WheelSpeedParams", self.rate_hz, self.lag_s, self.clock_offset_s)
        if int(self.counts_per_rev) != self.counts_per_rev or self.counts_per_rev < 1:
            raise DicvdError(f"WheelSpeedParams: counts_per_rev must be a positive integer, got {self.counts_per_rev!r}")


def wheel_speed(wheel: WheelModel, t_start_s: float, t_end_s: float, params: WheelSpeedParams = WheelSpeedParams(),
                seed: int = 0, noise: bool = True) -> SensorRecord:
    """Wheel log: ``t``, ``counts`` (encoder), ``angle`` (deg, unwrapped), ``wheel_rpm``,
    ``omega`` (rad/s), ``radius`` (mm, rolling-radius laser).

    Examples
    --------
    >>> from dicvd.sim.motion import WheelModel, Constant
    >>> rec = wheel_speed(WheelModel(Constant(10.0)), 0.0, 1.0, WheelSpeedParams(once_per_rev_deg=0.0,
    ...                   counts_per_rev=1_000_000), noise=False)
    >>> round(float(rec.data["omega"].median()), 2)
    31.25
    """
    p = params
    ts, td = sensor_clock(t_start_s, t_end_s, p.rate_hz, p.clock_offset_s)
    tq = td - p.lag_s
    st = wheel.states(tq)
    level = wheel.brake_level.value(tq)
    theta = st.angle_rad + np.radians(p.once_per_rev_deg) * np.sin(st.angle_rad + np.radians(p.once_per_rev_phase_deg))
    theta = theta + np.radians(p.arm_vibration_deg) * level * np.sin(2.0 * np.pi * p.arm_hz * tq)
    radius = st.rolling_radius_mm.copy()
    if noise:
        rng = _rng(seed, "wheel")
        theta = theta + np.radians(p.angle_noise_deg) * rng.standard_normal(ts.size)
        radius = radius + p.radius_noise_mm * rng.standard_normal(ts.size)
    counts = np.floor(theta / (2.0 * np.pi) * p.counts_per_rev).astype(np.int64)
    angle_q = counts * (2.0 * np.pi / p.counts_per_rev)
    omega = np.gradient(angle_q, ts) if ts.size > 1 else np.zeros(1)
    data = pd.DataFrame({"t": ts, "counts": counts, "angle": np.degrees(angle_q), "wheel_rpm": omega * 60.0 / (2 * np.pi),
                         "omega": omega, "radius": radius})
    units = {"t": "s", "counts": "1", "angle": "deg", "wheel_rpm": "rpm", "omega": "rad/s", "radius": "mm"}
    return SensorRecord("wheel", data, "t", p.clock_offset_s, units, p.rate_hz)


# ---------------------------------------------------------------------------------------------
# GPS speed
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GpsParams:
    """Differential GPS speed (thesis 6.1: 50-100 Hz needs DGPS; latency up to 150 ms).

    During ``[dropout_start_s, dropout_start_s + dropout_s]`` (DAQ time) a satellite is lost:
    ``dropout_kind="dip"`` makes the speed dip by up to ``dropout_dip_frac`` (fig. 6.8, 20-22 s),
    ``"gap"`` gives NaN. ``n_sats`` drops by one meanwhile.
    """

    rate_hz: float = 20.0
    clock_offset_s: float = 0.0
    latency_s: float = 0.05
    speed_noise_m_s: float = 0.03
    dropout_start_s: float | None = None
    dropout_s: float = 1.0
    dropout_dip_frac: float = 0.15
    dropout_kind: str = "dip"
    n_sats: int = 9

    def __post_init__(self) -> None:
        _check_common("GpsParams", self.rate_hz, self.latency_s, self.clock_offset_s)
        if self.dropout_kind not in ("dip", "gap"):
            raise DicvdError(f"GpsParams: dropout_kind must be 'dip' or 'gap', got {self.dropout_kind!r}")
        if not self.dropout_s > 0:
            raise DicvdError(f"GpsParams: dropout_s must be > 0, got {self.dropout_s!r}")


def gps_speed(motion: Motion, t_start_s: float, t_end_s: float, params: GpsParams = GpsParams(), seed: int = 0,
              noise: bool = True) -> SensorRecord:
    """GPS log: ``t``, ``speed`` (km/h, horizontal), ``n_sats``.

    Examples
    --------
    >>> from dicvd.sim.motion import straight_run
    >>> rec = gps_speed(straight_run(10.0), 0.0, 1.0, GpsParams(dropout_start_s=0.4, dropout_kind="gap"))
    >>> bool(rec.data["speed"].isna().any()), int(rec.data["n_sats"].min())
    (True, 8)
    """
    p = params
    ts, td = sensor_clock(t_start_s, t_end_s, p.rate_hz, p.clock_offset_s)
    vw = motion.velocity_world_m_s(td - p.latency_s)
    speed = np.hypot(vw[:, 0], vw[:, 1])
    if noise:
        speed = speed + p.speed_noise_m_s * _rng(seed, "gps").standard_normal(ts.size)
    sats = np.full(ts.size, int(p.n_sats))
    if p.dropout_start_s is not None:
        u = (td - p.dropout_start_s) / p.dropout_s
        inside = (u >= 0) & (u <= 1)
        sats[inside] -= 1
        if p.dropout_kind == "dip":
            speed = speed * (1.0 - p.dropout_dip_frac * np.where(inside, np.sin(np.pi * np.clip(u, 0, 1)) ** 2, 0.0))
        else:
            speed = np.where(inside, np.nan, speed)
    data = pd.DataFrame({"t": ts, "speed": np.abs(speed) * KMH_PER_M_S, "n_sats": sats})
    return SensorRecord("gps", data, "t", p.clock_offset_s, {"t": "s", "speed": "km/h", "n_sats": "1"}, p.rate_hz)


# ---------------------------------------------------------------------------------------------
# Wheel force transducer
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MagicFormula:
    """Pacejka magic formula ``Fx = D Fz sin(C atan(B s - E (B s - atan(B s))))``.

    ``D`` is the peak friction coefficient (so the peak force scales with the load). Defaults:
    a passenger-car tyre on dry asphalt (B 10, C 1.9, D 1.0, E 0.97; Pacejka, *Tyre and Vehicle
    Dynamics*, typical longitudinal values).
    """

    B: float = 10.0
    C: float = 1.9
    D: float = 1.0
    E: float = 0.97


def magic_formula_fx(slip_ratio, fz_n, mf: MagicFormula = MagicFormula()) -> np.ndarray:
    """Longitudinal force (N); negative for braking (s < 0).

    Examples
    --------
    >>> round(float(magic_formula_fx(-0.1, 4000.0)), 1)
    -3823.4
    """
    s = np.asarray(slip_ratio, dtype=float)
    bs = mf.B * s
    return mf.D * np.asarray(fz_n, dtype=float) * np.sin(mf.C * np.arctan(bs - mf.E * (bs - np.arctan(bs))))


@dataclass(frozen=True)
class WftParams:
    """Wheel force transducer: Fx from the magic formula with a first-order lag of time constant
    ``relaxation_length_m / V`` (tyre relaxation), load ``fz_n`` plus bounce, white noise.
    ``my`` is the brake torque ``Fx * R_e``."""

    rate_hz: float = 500.0
    clock_offset_s: float = 0.0
    lag_s: float = 0.0
    fz_n: float = 4000.0
    fz_bounce_n: float = 150.0
    bounce_hz: float = 2.5
    relaxation_length_m: float = 0.15
    force_noise_n: float = 20.0
    tyre: MagicFormula = field(default_factory=MagicFormula)

    def __post_init__(self) -> None:
        _check_common("WftParams", self.rate_hz, self.lag_s, self.clock_offset_s)
        if not self.fz_n > 0:
            raise DicvdError(f"WftParams: fz_n must be > 0, got {self.fz_n!r}")
        if self.relaxation_length_m < 0:
            raise DicvdError(f"WftParams: relaxation_length_m must be >= 0, got {self.relaxation_length_m!r}")


def wft_forces(wheel: WheelModel, t_s, params: WftParams = WftParams()) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free (Fx, Fz) in N at uniformly spaced ``t_s`` (the lag filter needs a steady rate)."""
    t = np.asarray(t_s, dtype=float)
    st = wheel.states(t)
    fz = params.fz_n + params.fz_bounce_n * np.sin(2.0 * np.pi * params.bounce_hz * t)
    fx_ss = magic_formula_fx(st.slip_ratio, fz, params.tyre)
    if params.relaxation_length_m > 0 and t.size > 1:
        tau = params.relaxation_length_m / max(float(np.mean(st.v_road_m_s)), 0.1)
        a = np.exp(-(t[1] - t[0]) / tau)
        fx = signal.lfilter([1.0 - a], [1.0, -a], fx_ss, zi=[a * fx_ss[0]])[0]
    else:
        fx = fx_ss
    return fx, fz


__all__.append("wft_forces")


def wft(wheel: WheelModel, t_start_s: float, t_end_s: float, params: WftParams = WftParams(), seed: int = 0,
        noise: bool = True) -> SensorRecord:
    """WFT log: ``t``, ``fx``, ``fz`` (N), ``my`` (N m).

    Examples
    --------
    >>> from dicvd.sim.motion import braked_wheel
    >>> rec = wft(braked_wheel(10.0, slip_max=-0.1, t_start_s=0.0, t_ramp_s=0.5), 0.0, 2.0, noise=False)
    >>> bool(rec.data["fx"].iloc[-1] < -3000)
    True
    """
    p = params
    ts, td = sensor_clock(t_start_s, t_end_s, p.rate_hz, p.clock_offset_s)
    tq = td - p.lag_s
    fx, fz = wft_forces(wheel, tq, p)
    if noise:
        rng = _rng(seed, "wft")
        fx = fx + p.force_noise_n * rng.standard_normal(ts.size)
        fz = fz + p.force_noise_n * rng.standard_normal(ts.size)
    my = fx * wheel.rolling_radius_mm.value(tq) / 1000.0
    data = pd.DataFrame({"t": ts, "fx": fx, "fz": fz, "my": my})
    return SensorRecord("wft", data, "t", p.clock_offset_s, {"t": "s", "fx": "N", "fz": "N", "my": "N m"}, p.rate_hz)
