"""Vehicle motion for the simulator: exact, self-consistent trajectories sampled at any rate.

A :class:`Motion` is a continuous-time definition of the vehicle body's motion built from small
profile objects (functions of time that also know their derivative). Sampling it at any set of
times gives a :class:`Trajectory`, the ground truth every accuracy test compares against.

Conventions (DESIGN.md, and :mod:`dicvd.sim.camera`)
----------------------------------------------------
* World: x forward (initial direction of travel), y left, z up; lengths in mm. The road is
  ``z = h(x, y)``; the vehicle origin sits on the nominal ground (z = 0 at static ride on a flat
  road), so a camera mounted ``height_mm`` above the origin is ``height_mm`` above a flat road.
* Vehicle (body) frame: x forward, y left, z up. Attitude ``R_world_body = Rz(yaw) Ry(pitch)
  Rx(roll)`` (:func:`dicvd.sim.camera.rotation_from_euler_deg`); positive pitch is nose down.
* The motion is *defined in the body frame*: ``vx = V cos(beta)``, ``vy = V sin(beta)`` with the
  speed ``V(t)`` and slip angle ``beta(t)`` profiles, so ``slip_angle_deg = atan2(vy, vx)`` holds
  the set points exactly, on rough roads too. ``vz`` is solved so that the world height of the
  origin follows the heave profile exactly; x/y world positions are the integrals of
  ``R_world_body @ v_body`` by 8-point Gauss-Legendre quadrature on <= 1 ms pieces split at
  every profile breakpoint (error ~1e-9 mm over a run).
* ``roll/pitch/yaw_rate_deg_s`` are the body-frame angular velocity (what a gyro, or the
  relative rotation between two camera frames, measures), not the Euler-angle derivatives.
* Wheel slip ratio (thesis eq. 6.9): ``s = -(V_road - V_tyre) / V_road``; braking gives s < 0.

Example
-------
>>> m = straight_run(speed_ramp(5.0, 40.0, 0.0, 2.0), setpoints([0.0, 5.0], hold_s=1.0, transition_s=0.2))
>>> tr = m.sample(np.arange(0.0, 2.0, 0.005))
>>> bool(np.allclose(tr.slip_angle_deg[tr.time_s < 0.9], 0.0))
True
>>> round(float(tr.slip_angle_deg[-1]), 9)
5.0
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np
import pandas as pd
from scipy import signal
from scipy.interpolate import CubicSpline

from dicvd.errors import DicvdError
from dicvd.mount import Mount
from dicvd.sim.camera import Pose, rotation_from_euler_deg

__all__ = [
    "Profile",
    "Constant",
    "Steps",
    "Sine",
    "Sum",
    "Scaled",
    "Integral",
    "Sampled",
    "cumulative_integral",
    "constant_speed",
    "speed_ramp",
    "braking",
    "setpoints",
    "Motion",
    "Trajectory",
    "straight_run",
    "steady_circle",
    "sine_steer",
    "slide",
    "Suspension",
    "body_response",
    "Mount",
    "camera_poses",
    "camera_height_above_ground",
    "WheelParams",
    "WheelStates",
    "brake_slip_profile",
    "rolling_radius_profile",
    "wheel_states",
    "WheelModel",
    "braked_wheel",
    "KMH_PER_M_S",
]

KMH_PER_M_S = 3.6
_GL_X, _GL_W = np.polynomial.legendre.leggauss(8)


# ---------------------------------------------------------------------------------------------
# Exact integration
# ---------------------------------------------------------------------------------------------
def cumulative_integral(fn: Callable[[np.ndarray], np.ndarray], t_s, *, t0_s: float = 0.0,
                        breakpoints_s: Sequence[float] = (), max_step_s: float = 1e-3) -> np.ndarray:
    """Integral of ``fn`` from ``t0_s`` to each of ``t_s``, by Gauss-Legendre quadrature.

    The pieces run between all query times, ``t0_s`` and the breakpoints (where ``fn`` or its
    derivatives jump), each split to at most ``max_step_s``; an 8-point rule is exact for
    polynomials of degree 15, so smooth profiles integrate to round-off.

    Parameters
    ----------
    fn : callable
        Vectorised ``fn(t) -> (n,)`` or ``(n, k)``.
    t_s : array_like
        Query times (any order, any shape for scalar ``fn``; 1-D for vector ``fn``).

    Returns
    -------
    ndarray
        Integrals, shape ``t_s.shape`` (scalar fn) or ``(len(t_s), k)``.

    Examples
    --------
    >>> round(float(cumulative_integral(np.cos, [np.pi / 2])[0]), 12)
    1.0
    """
    t = np.asarray(t_s, dtype=float)
    flat = t.ravel()
    if not np.all(np.isfinite(flat)):
        raise DicvdError("cumulative_integral: time_s must be finite")
    lo, hi = min(flat.min(initial=t0_s), t0_s), max(flat.max(initial=t0_s), t0_s)
    bp = np.asarray([b for b in breakpoints_s if lo < b < hi], dtype=float)
    nodes = np.unique(np.concatenate([flat, [t0_s], bp]))
    if nodes.size == 1:
        probe = np.asarray(fn(nodes))
        shape = t.shape if probe.ndim == 1 else (flat.size,) + probe.shape[1:]
        return np.zeros(shape)
    a, b = nodes[:-1], nodes[1:]
    n_sub = np.maximum(1, np.ceil((b - a) / max_step_s - 1e-9).astype(int))
    # Sub-pieces of every interval, built without a Python loop.
    owner = np.repeat(np.arange(a.size), n_sub)
    k = np.arange(owner.size) - np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
    width = (b - a)[owner] / n_sub[owner]
    sa = a[owner] + k * width
    sb = np.where(k == n_sub[owner] - 1, b[owner], sa + width)
    half = 0.5 * (sb - sa)
    x = (0.5 * (sa + sb))[:, None] + half[:, None] * _GL_X[None, :]
    vals = np.asarray(fn(x.ravel()), dtype=float)
    if vals.ndim == 1:
        piece = half * (vals.reshape(x.shape) @ _GL_W)
    else:
        piece = half[:, None] * np.einsum("ijk,j->ik", vals.reshape(x.shape + vals.shape[1:]), _GL_W)
    per_interval = np.zeros((a.size,) + piece.shape[1:])
    np.add.at(per_interval, owner, piece)
    cum = np.concatenate([np.zeros((1,) + piece.shape[1:]), np.cumsum(per_interval, axis=0)])
    cum = cum - cum[np.searchsorted(nodes, t0_s)]
    out = cum[np.searchsorted(nodes, flat)]
    return out.reshape(t.shape) if out.ndim == 1 else out


# ---------------------------------------------------------------------------------------------
# Profiles: scalar functions of time with their exact first derivative
# ---------------------------------------------------------------------------------------------
def _smoothstep(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quintic smoothstep and its derivative: zero velocity *and* acceleration at both ends."""
    u = np.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u), 30.0 * u * u * (1.0 - u) ** 2


class Profile:
    """A scalar function of time with its derivative (``value``, ``rate``) and breakpoints.

    Breakpoints are the times where the profile or one of its derivatives is not smooth; the
    integrator splits there so integrals stay exact.
    """

    breakpoints_s: tuple = ()

    def value(self, t_s) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def rate(self, t_s) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def __call__(self, t_s) -> np.ndarray:
        return self.value(t_s)

    def __add__(self, other: "Profile") -> "Profile":
        return Sum((self, other))

    def __neg__(self) -> "Profile":
        return Scaled(self, -1.0)

    def __sub__(self, other: "Profile") -> "Profile":
        return Sum((self, Scaled(other, -1.0)))


@dataclass(frozen=True)
class Constant(Profile):
    """``value(t) = c``.

    Examples
    --------
    >>> Constant(2.0).value([0.0, 1.0])
    array([2., 2.])
    """

    c: float = 0.0

    def value(self, t_s):
        return np.full(np.shape(t_s), float(self.c))

    def rate(self, t_s):
        return np.zeros(np.shape(t_s))


@dataclass(frozen=True)
class Steps(Profile):
    """Piecewise profile through ``(knots_s[i], values[i])``, held before the first and after the last knot.

    Between knots the value moves by a quintic smoothstep (``shape="smooth"``, zero velocity and
    acceleration at every knot) or linearly (``shape="linear"``, e.g. constant deceleration).
    Two equal consecutive values make a hold, so set points are exact over their holds.

    Examples
    --------
    >>> p = Steps((0.0, 1.0, 2.0), (0.0, 0.0, 10.0))
    >>> p.value([0.5, 1.5, 3.0])
    array([ 0.,  5., 10.])
    """

    knots_s: tuple = (0.0,)
    values: tuple = (0.0,)
    shape: str = "smooth"

    def __post_init__(self) -> None:
        k = np.asarray(self.knots_s, dtype=float)
        v = np.asarray(self.values, dtype=float)
        if k.ndim != 1 or k.size < 1 or k.shape != v.shape:
            raise DicvdError(f"Steps: knots_s and values must be equal-length 1-D sequences, got {k.shape}, {v.shape}")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(v))):
            raise DicvdError("Steps: knots_s and values must be finite")
        if np.any(np.diff(k) <= 0):
            raise DicvdError(f"Steps: knots_s must be strictly increasing, got {list(k)}")
        if self.shape not in ("smooth", "linear"):
            raise DicvdError(f"Steps: shape must be 'smooth' or 'linear', got {self.shape!r}")
        object.__setattr__(self, "knots_s", tuple(float(x) for x in k))
        object.__setattr__(self, "values", tuple(float(x) for x in v))

    @property
    def breakpoints_s(self) -> tuple:  # type: ignore[override]
        return self.knots_s

    def _eval(self, t_s):
        t = np.asarray(t_s, dtype=float)
        k = np.asarray(self.knots_s)
        v = np.asarray(self.values)
        if k.size == 1:
            return np.full(t.shape, v[0]), np.zeros(t.shape)
        i = np.clip(np.searchsorted(k, t, side="right") - 1, 0, k.size - 2)
        dt = k[i + 1] - k[i]
        u = (t - k[i]) / dt
        if self.shape == "smooth":
            s, ds = _smoothstep(u)
        else:
            s, ds = np.clip(u, 0.0, 1.0), ((u >= 0.0) & (u < 1.0)).astype(float)
        dv = v[i + 1] - v[i]
        val = v[i] + dv * s
        rate = dv * ds / dt
        val = np.where(t < k[0], v[0], np.where(t >= k[-1], v[-1], val))
        rate = np.where((t < k[0]) | (t >= k[-1]), 0.0, rate)
        return val, rate

    def value(self, t_s):
        return self._eval(t_s)[0]

    def rate(self, t_s):
        return self._eval(t_s)[1]


@dataclass(frozen=True)
class Sine(Profile):
    """``offset + amplitude * env(t) * sin(2 pi f (t - start_s) + phase)``, ``env`` fading in over ``fade_s``.

    Examples
    --------
    >>> round(float(Sine(2.0, 1.0).value(0.25)), 12)
    2.0
    """

    amplitude: float = 1.0
    frequency_hz: float = 1.0
    phase_deg: float = 0.0
    offset: float = 0.0
    start_s: float = 0.0
    fade_s: float = 0.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.frequency_hz) or self.frequency_hz < 0:
            raise DicvdError(f"Sine: frequency_hz must be >= 0, got {self.frequency_hz!r}")
        if self.fade_s < 0:
            raise DicvdError(f"Sine: fade_s must be >= 0, got {self.fade_s!r}")

    @property
    def breakpoints_s(self) -> tuple:  # type: ignore[override]
        return (self.start_s, self.start_s + self.fade_s)

    def _env(self, t):
        if self.fade_s > 0:
            e, de = _smoothstep((t - self.start_s) / self.fade_s)
            return e, de / self.fade_s
        on = (t >= self.start_s).astype(float)
        return on, np.zeros_like(t)

    def value(self, t_s):
        t = np.asarray(t_s, dtype=float)
        e, _ = self._env(t)
        w = 2.0 * np.pi * self.frequency_hz
        return self.offset + self.amplitude * e * np.sin(w * (t - self.start_s) + np.radians(self.phase_deg))

    def rate(self, t_s):
        t = np.asarray(t_s, dtype=float)
        e, de = self._env(t)
        w = 2.0 * np.pi * self.frequency_hz
        ph = w * (t - self.start_s) + np.radians(self.phase_deg)
        return self.amplitude * (de * np.sin(ph) + e * w * np.cos(ph))


@dataclass(frozen=True)
class Sum(Profile):
    """Sum of profiles."""

    terms: tuple = ()

    @property
    def breakpoints_s(self) -> tuple:  # type: ignore[override]
        return tuple(sorted({b for p in self.terms for b in p.breakpoints_s}))

    def value(self, t_s):
        return sum((p.value(t_s) for p in self.terms), np.zeros(np.shape(t_s)))

    def rate(self, t_s):
        return sum((p.rate(t_s) for p in self.terms), np.zeros(np.shape(t_s)))


@dataclass(frozen=True)
class Scaled(Profile):
    """``k * profile``."""

    profile: Profile = field(default_factory=Constant)
    k: float = 1.0

    @property
    def breakpoints_s(self) -> tuple:  # type: ignore[override]
        return tuple(self.profile.breakpoints_s)

    def value(self, t_s):
        return self.k * self.profile.value(t_s)

    def rate(self, t_s):
        return self.k * self.profile.rate(t_s)


@dataclass(frozen=True)
class Integral(Profile):
    """``initial + integral of profile from t0_s`` (exact quadrature); its rate is the profile.

    Examples
    --------
    >>> round(float(Integral(Constant(2.0)).value(3.0)), 12)
    6.0
    """

    profile: Profile = field(default_factory=Constant)
    t0_s: float = 0.0
    initial: float = 0.0

    @property
    def breakpoints_s(self) -> tuple:  # type: ignore[override]
        return tuple(self.profile.breakpoints_s)

    def value(self, t_s):
        return self.initial + cumulative_integral(self.profile.value, t_s, t0_s=self.t0_s,
                                                  breakpoints_s=self.profile.breakpoints_s)

    def rate(self, t_s):
        return self.profile.value(t_s)


@dataclass(frozen=True, eq=False)
class Sampled(Profile):
    """Clamped cubic spline through samples; held constant outside them.

    The rate is the spline's own derivative, so value and rate are exactly consistent.
    """

    t_s: np.ndarray = field(default_factory=lambda: np.array([0.0, 1.0]))
    values: np.ndarray = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=float)
        v = np.asarray(self.values, dtype=float)
        if t.ndim != 1 or t.size < 2 or t.shape != v.shape or np.any(np.diff(t) <= 0):
            raise DicvdError("Sampled: t_s must be strictly increasing and match values (>= 2 samples)")
        sp = CubicSpline(t, v, bc_type="clamped")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "_spline", sp)
        object.__setattr__(self, "_dspline", sp.derivative())

    @property
    def breakpoints_s(self) -> tuple:  # type: ignore[override]
        return tuple(self.t_s)

    def value(self, t_s):
        t = np.asarray(t_s, dtype=float)
        return self._spline(np.clip(t, self.t_s[0], self.t_s[-1]))

    def rate(self, t_s):
        t = np.asarray(t_s, dtype=float)
        inside = (t >= self.t_s[0]) & (t <= self.t_s[-1])
        return np.where(inside, self._dspline(np.clip(t, self.t_s[0], self.t_s[-1])), 0.0)


# ---------------------------------------------------------------------------------------------
# Speed and set-point builders
# ---------------------------------------------------------------------------------------------
def _check_speed_km_h(name: str, v: float) -> float:
    v = float(v)
    if not np.isfinite(v) or v < 0:
        raise DicvdError(f"{name} must be a speed >= 0 km/h, got {v!r}")
    return v


def constant_speed(speed_km_h: float) -> Constant:
    """Constant speed profile (m/s) from km/h.

    Examples
    --------
    >>> round(float(constant_speed(36.0).value(0.0)), 12)
    10.0
    """
    return Constant(_check_speed_km_h("speed_km_h", speed_km_h) / KMH_PER_M_S)


def speed_ramp(v0_km_h: float, v1_km_h: float, t0_s: float, t1_s: float, shape: str = "linear") -> Steps:
    """Speed going from ``v0_km_h`` at ``t0_s`` to ``v1_km_h`` at ``t1_s`` (m/s profile).

    Examples
    --------
    >>> round(float(speed_ramp(0.0, 36.0, 0.0, 2.0).value(1.0)), 12)
    5.0
    """
    v0 = _check_speed_km_h("v0_km_h", v0_km_h)
    v1 = _check_speed_km_h("v1_km_h", v1_km_h)
    if not t1_s > t0_s:
        raise DicvdError(f"speed_ramp: t1_s must be after t0_s, got t0_s={t0_s}, t1_s={t1_s}")
    return Steps((t0_s, t1_s), (v0 / KMH_PER_M_S, v1 / KMH_PER_M_S), shape=shape)


def braking(v0_km_h: float, v1_km_h: float, t_brake_s: float, decel_m_s2: float) -> Steps:
    """Constant-deceleration braking from ``v0_km_h`` to ``v1_km_h`` starting at ``t_brake_s``.

    Examples
    --------
    >>> p = braking(36.0, 0.0, 1.0, 5.0)
    >>> p.value([0.0, 2.0, 5.0])
    array([10.,  5.,  0.])
    """
    v0 = _check_speed_km_h("v0_km_h", v0_km_h) / KMH_PER_M_S
    v1 = _check_speed_km_h("v1_km_h", v1_km_h) / KMH_PER_M_S
    if not np.isfinite(decel_m_s2) or decel_m_s2 <= 0:
        raise DicvdError(f"braking: decel_m_s2 must be > 0, got {decel_m_s2!r}")
    if v1 > v0:
        raise DicvdError(f"braking: v1_km_h ({v1_km_h}) must not exceed v0_km_h ({v0_km_h})")
    duration = max((v0 - v1) / decel_m_s2, 1e-6)
    return Steps((t_brake_s, t_brake_s + duration), (v0, v1), shape="linear")


def setpoints(levels: Sequence[float], hold_s: float, transition_s: float, t0_s: float = 0.0) -> Steps:
    """Set points held for ``hold_s`` each, joined by smooth ``transition_s`` moves.

    Level ``i`` is held over ``[t0 + i (hold + transition), t0 + i (hold + transition) + hold]``.

    Examples
    --------
    >>> p = setpoints([0.0, 2.0, 5.0], hold_s=1.0, transition_s=0.5)
    >>> p.value([0.5, 2.0, 3.5])
    array([0., 2., 5.])
    """
    levels = [float(x) for x in levels]
    if not levels:
        raise DicvdError("setpoints: levels must not be empty")
    if not hold_s > 0:
        raise DicvdError(f"setpoints: hold_s must be > 0, got {hold_s!r}")
    if not transition_s > 0:
        raise DicvdError(f"setpoints: transition_s must be > 0, got {transition_s!r}")
    knots, values = [], []
    t = float(t0_s)
    for lv in levels:
        knots += [t, t + hold_s]
        values += [lv, lv]
        t += hold_s + transition_s
    return Steps(tuple(knots), tuple(values))


def setpoint_windows(levels: Sequence[float], hold_s: float, transition_s: float,
                     t0_s: float = 0.0) -> list[tuple[float, float, float]]:
    """``(level, t_start_s, t_end_s)`` of each hold of :func:`setpoints` (for tests and reports)."""
    step = hold_s + transition_s
    return [(float(lv), t0_s + i * step, t0_s + i * step + hold_s) for i, lv in enumerate(levels)]


__all__.append("setpoint_windows")


# ---------------------------------------------------------------------------------------------
# Motion and trajectories
# ---------------------------------------------------------------------------------------------
_TRAJ_COLUMNS = ("time_s", "x_mm", "y_mm", "z_mm", "roll_deg", "pitch_deg", "yaw_deg", "vx_m_s", "vy_m_s",
                 "vz_m_s", "roll_rate_deg_s", "pitch_rate_deg_s", "yaw_rate_deg_s", "slip_angle_deg", "speed_m_s")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Vehicle-body motion sampled at ``time_s`` (all arrays of the same length).

    Attributes
    ----------
    time_s : ndarray
    x_mm, y_mm, z_mm : ndarray
        World position of the vehicle origin (on the nominal ground at static ride).
    roll_deg, pitch_deg, yaw_deg : ndarray
        Attitude, ``R_world_body = Rz(yaw) Ry(pitch) Rx(roll)``.
    vx_m_s, vy_m_s, vz_m_s : ndarray
        Velocity of the origin in the body frame.
    roll_rate_deg_s, pitch_rate_deg_s, yaw_rate_deg_s : ndarray
        Body-frame angular velocity (p, q, r).
    slip_angle_deg : ndarray
        ``degrees(atan2(vy, vx))``, in (-180, 180].
    speed_m_s : ndarray
        ``hypot(vx, vy)``: the ground speed an optical sensor or camera sees.
    motion : Motion or None
        The definition it was sampled from (to resample at another rate).
    """

    time_s: np.ndarray
    x_mm: np.ndarray
    y_mm: np.ndarray
    z_mm: np.ndarray
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    yaw_deg: np.ndarray
    vx_m_s: np.ndarray
    vy_m_s: np.ndarray
    vz_m_s: np.ndarray
    roll_rate_deg_s: np.ndarray
    pitch_rate_deg_s: np.ndarray
    yaw_rate_deg_s: np.ndarray
    slip_angle_deg: np.ndarray
    speed_m_s: np.ndarray
    motion: "Motion | None" = None

    def __len__(self) -> int:
        return int(self.time_s.size)

    @property
    def position_mm(self) -> np.ndarray:
        """(N, 3) world positions."""
        return np.column_stack([self.x_mm, self.y_mm, self.z_mm])

    @property
    def velocity_body_m_s(self) -> np.ndarray:
        """(N, 3) body-frame velocities."""
        return np.column_stack([self.vx_m_s, self.vy_m_s, self.vz_m_s])

    def rotations(self) -> np.ndarray:
        """(N, 3, 3) ``R_world_body`` per sample."""
        return _rotations(np.radians(self.roll_deg), np.radians(self.pitch_deg), np.radians(self.yaw_deg))

    def velocity_world_m_s(self) -> np.ndarray:
        """(N, 3) world-frame velocities ``R_world_body @ v_body``."""
        return np.einsum("nij,nj->ni", self.rotations(), self.velocity_body_m_s)

    def resample(self, time_s) -> "Trajectory":
        """The same motion sampled at other times (needs ``motion``)."""
        if self.motion is None:
            raise DicvdError("Trajectory.resample: this trajectory has no Motion to resample from")
        return self.motion.sample(time_s)

    def to_frame(self) -> pd.DataFrame:
        """All columns as a DataFrame."""
        return pd.DataFrame({c: getattr(self, c) for c in _TRAJ_COLUMNS})


def _rotations(r: np.ndarray, p: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Vectorised Rz(y) Ry(p) Rx(r), identical to :func:`rotation_from_euler_deg`."""
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    R = np.empty(np.shape(r) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


@dataclass(frozen=True)
class Motion:
    """Continuous-time vehicle-body motion; :meth:`sample` gives a :class:`Trajectory`.

    Parameters
    ----------
    speed_m_s : Profile
        Ground speed ``V = hypot(vx, vy)`` in the body frame (>= 0).
    slip_deg : Profile
        Slip angle ``beta``; ``vx = V cos(beta)``, ``vy = V sin(beta)``.
    yaw_deg, roll_deg, pitch_deg : Profile
        Attitude.
    heave_mm : Profile
        World height of the vehicle origin (0 = static ride on a flat road at z = 0).
    x0_mm, y0_mm : float
        World position of the origin at ``t0_s``.

    Examples
    --------
    >>> m = Motion(constant_speed(36.0))
    >>> tr = m.sample([0.0, 1.0])
    >>> tr.x_mm
    array([    0., 10000.])
    """

    speed_m_s: Profile
    slip_deg: Profile = field(default_factory=Constant)
    yaw_deg: Profile = field(default_factory=Constant)
    heave_mm: Profile = field(default_factory=Constant)
    roll_deg: Profile = field(default_factory=Constant)
    pitch_deg: Profile = field(default_factory=Constant)
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    t0_s: float = 0.0

    @property
    def breakpoints_s(self) -> tuple:
        bps = set()
        for p in (self.speed_m_s, self.slip_deg, self.yaw_deg, self.heave_mm, self.roll_deg, self.pitch_deg):
            bps.update(p.breakpoints_s)
        return tuple(sorted(bps))

    def _body_state(self, t: np.ndarray):
        V = self.speed_m_s.value(t)
        if np.any(V < 0) or not np.all(np.isfinite(V)):
            bad = float(np.nanmin(V)) if np.any(np.isfinite(V)) else float("nan")
            raise DicvdError(f"Motion: speed_m_s must be finite and >= 0 at every sample, got {bad!r}")
        beta = np.radians(self.slip_deg.value(t))
        r, p, y = (np.radians(q.value(t)) for q in (self.roll_deg, self.pitch_deg, self.yaw_deg))
        R = _rotations(r, p, y)
        vx, vy = V * np.cos(beta), V * np.sin(beta)
        zdot = self.heave_mm.rate(t) / 1000.0
        if np.any(np.abs(R[..., 2, 2]) < 1e-6):
            raise DicvdError("Motion: roll/pitch reach 90 deg; the body's z axis lies in the ground plane")
        # vz chosen so that (R v_body)_z is exactly the heave rate: the origin's height follows heave_mm.
        vz = (zdot - R[..., 2, 0] * vx - R[..., 2, 1] * vy) / R[..., 2, 2]
        return V, vx, vy, vz, R, (r, p, y)

    def velocity_world_m_s(self, t_s) -> np.ndarray:
        """(N, 3) world velocity of the origin at ``t_s``."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        _, vx, vy, vz, R, _ = self._body_state(t)
        return np.einsum("nij,nj->ni", R, np.column_stack([vx, vy, vz]))

    def sample(self, time_s) -> Trajectory:
        """Sample at ``time_s`` (1-D, any order; positions integrate from ``t0_s``).

        Examples
        --------
        >>> len(Motion(constant_speed(10.0)).sample(np.linspace(0, 1, 11)))
        11
        """
        t = np.atleast_1d(np.asarray(time_s, dtype=float))
        if t.ndim != 1:
            raise DicvdError(f"Motion.sample: time_s must be 1-D, got shape {t.shape}")
        V, vx, vy, vz, R, (r, p, y) = self._body_state(t)
        xy = cumulative_integral(lambda tt: self.velocity_world_m_s(tt)[:, :2] * 1000.0, t, t0_s=self.t0_s,
                                 breakpoints_s=self.breakpoints_s)
        rd, pd_, yd = (np.radians(q.rate(t)) for q in (self.roll_deg, self.pitch_deg, self.yaw_deg))
        # Body angular velocity from ZYX Euler angle rates.
        wx = rd - yd * np.sin(p)
        wy = pd_ * np.cos(r) + yd * np.sin(r) * np.cos(p)
        wz = -pd_ * np.sin(r) + yd * np.cos(r) * np.cos(p)
        return Trajectory(
            time_s=t,
            x_mm=self.x0_mm + xy[:, 0],
            y_mm=self.y0_mm + xy[:, 1],
            z_mm=self.heave_mm.value(t),
            roll_deg=np.degrees(r),
            pitch_deg=np.degrees(p),
            yaw_deg=np.degrees(y),
            vx_m_s=vx,
            vy_m_s=vy,
            vz_m_s=vz,
            roll_rate_deg_s=np.degrees(wx),
            pitch_rate_deg_s=np.degrees(wy),
            yaw_rate_deg_s=np.degrees(wz),
            slip_angle_deg=np.degrees(np.arctan2(vy, vx)),
            speed_m_s=np.hypot(vx, vy),
            motion=self,
        )

    def with_body(self, heave_mm: Profile, roll_deg: Profile, pitch_deg: Profile) -> "Motion":
        """The same planar motion with body heave/roll/pitch (e.g. from :func:`body_response`)."""
        return replace(self, heave_mm=heave_mm, roll_deg=roll_deg, pitch_deg=pitch_deg)


# ---------------------------------------------------------------------------------------------
# Manoeuvres
# ---------------------------------------------------------------------------------------------
def _as_profile(x, name: str) -> Profile:
    if isinstance(x, Profile):
        return x
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise DicvdError(f"{name} must be a number or a Profile, got {x!r}") from None
    if not np.isfinite(v):
        raise DicvdError(f"{name} must be finite, got {x!r}")
    return Constant(v)


def straight_run(speed_m_s: Profile | float, slip_deg: Profile | float = 0.0, course_deg: float = 0.0,
                 **kw) -> Motion:
    """Straight path at ``course_deg``; the body turns so that course = yaw + slip (thesis gimbal test).

    The path stays a straight line while the slip angle follows its set points, as when the
    thesis' sensors were turned on a gimbal under a vehicle driving straight (section 5.5).
    A float speed is in m/s.

    Examples
    --------
    >>> tr = straight_run(10.0, 5.0).sample([1.0])
    >>> float(tr.yaw_deg[0]), round(float(tr.y_mm[0]), 9)
    (-5.0, 0.0)
    """
    speed = _as_profile(speed_m_s, "speed_m_s")
    slip = _as_profile(slip_deg, "slip_deg")
    return Motion(speed, slip, Constant(float(course_deg)) - slip, **kw)


def steady_circle(speed_m_s: Profile | float, radius_m: float, slip_deg: Profile | float = 0.0,
                  left: bool = True, **kw) -> Motion:
    """Circle of ``radius_m`` (course rate V/R); yaw = course - slip.

    Examples
    --------
    >>> m = steady_circle(10.0, 20.0, 3.0)
    >>> round(float(m.sample([1.0]).yaw_rate_deg_s[0]), 6)
    28.64789
    """
    if not np.isfinite(radius_m) or radius_m <= 0:
        raise DicvdError(f"steady_circle: radius_m must be > 0, got {radius_m!r}")
    speed = _as_profile(speed_m_s, "speed_m_s")
    slip = _as_profile(slip_deg, "slip_deg")
    sign = 1.0 if left else -1.0
    course = Integral(Scaled(speed, sign * np.degrees(1.0) / radius_m))
    return Motion(speed, slip, course - slip, **kw)


def sine_steer(speed_m_s: Profile | float, yaw_rate_amplitude_deg_s: float, frequency_hz: float,
               slip_amplitude_deg: float, slip_phase_deg: float = -30.0, start_s: float = 0.0,
               fade_s: float = 0.5, **kw) -> Motion:
    """Sinusoidal steering: yaw rate and slip angle oscillate at ``frequency_hz`` (slip lagging).

    Examples
    --------
    >>> m = sine_steer(15.0, 20.0, 0.5, 3.0)
    >>> bool(m.sample(np.linspace(0, 4, 9)).slip_angle_deg.max() <= 3.0 + 1e-9)
    True
    """
    speed = _as_profile(speed_m_s, "speed_m_s")
    yaw_rate = Sine(yaw_rate_amplitude_deg_s, frequency_hz, 0.0, 0.0, start_s, fade_s)
    slip = Sine(slip_amplitude_deg, frequency_hz, slip_phase_deg, 0.0, start_s, fade_s)
    return Motion(speed, slip, Integral(yaw_rate, t0_s=start_s), **kw)


def slide(speed_m_s: Profile | float, slip_deg: float, t_start_s: float, ramp_s: float,
          course_deg: float = 0.0, **kw) -> Motion:
    """Large sliding angle (e.g. 60 or -120 deg) reached smoothly while the path stays straight.

    Examples
    --------
    >>> tr = slide(3.0, -120.0, 0.5, 1.0).sample([2.0])
    >>> round(float(tr.slip_angle_deg[0]), 9)
    -120.0
    """
    if not -180.0 < slip_deg <= 180.0:
        raise DicvdError(f"slide: slip_deg must be in (-180, 180], got {slip_deg!r}")
    if not ramp_s > 0:
        raise DicvdError(f"slide: ramp_s must be > 0, got {ramp_s!r}")
    return straight_run(speed_m_s, Steps((t_start_s, t_start_s + ramp_s), (0.0, float(slip_deg))), course_deg, **kw)


# ---------------------------------------------------------------------------------------------
# Body response to a rough road
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Suspension:
    """Decoupled modal ride model: heave, pitch and roll each a base-excited damped oscillator.

    Each mode responds to its road input (mean of the four wheel heights, front-rear and
    left-right differences, each averaged over a tyre contact length to model envelopment) as
    ``H(s) = (2 zeta w s + w^2) / (s^2 + 2 zeta w s + w^2)`` -- the classic quarter-car body
    transfer function with the wheel hop mode dropped (well above the camera-relevant band).
    Defaults: a passenger car / light utility vehicle (body modes 1.2-1.8 Hz, 30 % damping).
    """

    wheelbase_mm: float = 2800.0
    track_mm: float = 1600.0
    heave_hz: float = 1.3
    pitch_hz: float = 1.6
    roll_hz: float = 1.8
    damping_ratio: float = 0.3
    patch_length_mm: float = 150.0
    sample_hz: float = 1000.0

    def __post_init__(self) -> None:
        for name in ("wheelbase_mm", "track_mm", "heave_hz", "pitch_hz", "roll_hz", "damping_ratio", "sample_hz"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise DicvdError(f"Suspension: {name} must be > 0, got {v!r}")
        if self.patch_length_mm < 0:
            raise DicvdError(f"Suspension: patch_length_mm must be >= 0, got {self.patch_length_mm!r}")


def _mode_response(u: np.ndarray, t: np.ndarray, f_hz: float, zeta: float) -> np.ndarray:
    w = 2.0 * np.pi * f_hz
    # Start in equilibrium with the initial road input: no start-up transient.
    _, y, _ = signal.lsim(([2.0 * zeta * w, w * w], [1.0, 2.0 * zeta * w, w * w]), u - u[0], t - t[0])
    return np.asarray(y) + u[0]


def body_response(motion: Motion, height_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], t_end_s: float,
                  suspension: Suspension = Suspension(), t_start_s: float | None = None) -> Motion:
    """``motion`` with heave/roll/pitch from driving over ``height_fn(x_mm, y_mm) -> z_mm``.

    The wheel paths are those of the planar motion (attitude from the road changes the path by
    ~1e-4 of the distance, which the ride model need not see); the response is sampled at
    ``suspension.sample_hz`` and held constant outside ``[t_start_s, t_end_s]``.

    Examples
    --------
    >>> road = lambda x, y: 5.0 * np.sin(2 * np.pi * x / 2000.0)
    >>> m = body_response(straight_run(5.0), road, 2.0)
    >>> tr = m.sample(np.linspace(0, 2, 201))
    >>> bool(np.ptp(tr.z_mm) > 1.0)
    True
    """
    t0 = motion.t0_s if t_start_s is None else float(t_start_s)
    if not t_end_s > t0:
        raise DicvdError(f"body_response: t_end_s must be after the start ({t0}), got {t_end_s!r}")
    s = suspension
    n = int(np.ceil((t_end_s - t0) * s.sample_hz)) + 1
    t = t0 + np.arange(n) / s.sample_hz
    planar = replace(motion, heave_mm=Constant(0.0), roll_deg=Constant(0.0), pitch_deg=Constant(0.0))
    tr = planar.sample(t)
    yaw = np.radians(tr.yaw_deg)
    c, sn = np.cos(yaw), np.sin(yaw)
    n_patch = 5 if s.patch_length_mm > 0 else 1
    offs = np.linspace(-0.5, 0.5, n_patch) * s.patch_length_mm

    def wheel(dx_mm: float, dy_mm: float) -> np.ndarray:
        xs = dx_mm + offs[None, :]
        wx = tr.x_mm[:, None] + c[:, None] * xs - sn[:, None] * dy_mm
        wy = tr.y_mm[:, None] + sn[:, None] * xs + c[:, None] * dy_mm
        return np.asarray(height_fn(wx.ravel(), wy.ravel()), dtype=float).reshape(wx.shape).mean(axis=1)

    a, b = s.wheelbase_mm / 2.0, s.track_mm / 2.0
    fl, fr, rl, rr = wheel(a, b), wheel(a, -b), wheel(-a, b), wheel(-a, -b)
    heave_in = 0.25 * (fl + fr + rl + rr)
    pitch_in = -np.degrees(np.arctan2(0.5 * (fl + fr) - 0.5 * (rl + rr), s.wheelbase_mm))  # nose up -> negative
    roll_in = np.degrees(np.arctan2(0.5 * (fl + rl) - 0.5 * (fr + rr), s.track_mm))  # left up -> positive
    z = _mode_response(heave_in, t, s.heave_hz, s.damping_ratio)
    p = _mode_response(pitch_in, t, s.pitch_hz, s.damping_ratio)
    r = _mode_response(roll_in, t, s.roll_hz, s.damping_ratio)
    return motion.with_body(Sampled(t, z), Sampled(t, r), Sampled(t, p))


# ---------------------------------------------------------------------------------------------
# Cameras on the vehicle
# ---------------------------------------------------------------------------------------------
def camera_poses(traj: Trajectory, mount: Mount = Mount()) -> list[Pose]:
    """Camera-to-world :class:`~dicvd.sim.camera.Pose` of a body-mounted camera at every sample.

    Examples
    --------
    >>> tr = Motion(constant_speed(36.0)).sample([0.0, 0.1])
    >>> [np.round(p.t_world_mm, 6).tolist() for p in camera_poses(tr)]
    [[0.0, 0.0, 300.0], [1000.0, 0.0, 300.0]]
    """
    Rwb = traj.rotations()
    Rbc = mount.R_body_cam
    tbc = mount.t_body_cam_mm
    pos = traj.position_mm
    return [Pose(Rwb[i] @ Rbc, pos[i] + Rwb[i] @ tbc) for i in range(len(traj))]


def camera_height_above_ground(traj: Trajectory, mount: Mount,
                               height_fn: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """Height (mm) of the optical centre above the road point directly below it, per sample."""
    Rwb = traj.rotations()
    c = traj.position_mm + np.einsum("nij,j->ni", Rwb, mount.t_body_cam_mm)
    g = np.zeros(len(traj)) if height_fn is None else np.asarray(height_fn(c[:, 0], c[:, 1]), dtype=float)
    return c[:, 2] - g


# ---------------------------------------------------------------------------------------------
# Wheel and slip ratio
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WheelParams:
    """Rolling-radius model of a braked wheel on a tyre test rig (thesis section 6.3).

    The effective rolling radius grows by ``load_radius_mm`` with the brake level (load
    transfer) and bounces by ``bounce_mm`` at ``bounce_hz`` (the rig bouncing).
    """

    rolling_radius_mm: float = 320.0
    load_radius_mm: float = 2.0
    bounce_mm: float = 0.8
    bounce_hz: float = 2.5

    def __post_init__(self) -> None:
        if not np.isfinite(self.rolling_radius_mm) or self.rolling_radius_mm <= 0:
            raise DicvdError(f"WheelParams: rolling_radius_mm must be > 0, got {self.rolling_radius_mm!r}")
        if self.bounce_mm < 0 or self.bounce_hz < 0:
            raise DicvdError("WheelParams: bounce_mm and bounce_hz must be >= 0")
        if abs(self.load_radius_mm) + self.bounce_mm >= self.rolling_radius_mm:
            raise DicvdError("WheelParams: load_radius_mm + bounce_mm must be smaller than rolling_radius_mm")


def brake_slip_profile(slip_max: float, t_start_s: float, t_ramp_s: float, osc_amplitude: float = 0.0,
                       osc_hz: float = 8.0) -> tuple[Profile, Profile]:
    """Gradually increasing braking (thesis fig. 6.8): slip-ratio profile and brake level 0..1.

    ``slip_max`` < 0 for braking (thesis sign convention); ``osc_amplitude`` adds the brake-
    misalignment oscillation, scaled by the brake level.

    Returns
    -------
    slip_ratio, brake_level : Profile

    Examples
    --------
    >>> s, lvl = brake_slip_profile(-0.2, 1.0, 2.0)
    >>> float(s.value(5.0)), float(lvl.value(5.0))
    (-0.2, 1.0)
    """
    if not -1.0 < slip_max <= 1.0:
        raise DicvdError(f"brake_slip_profile: slip_max must be in (-1, 1], got {slip_max!r}")
    if not t_ramp_s > 0:
        raise DicvdError(f"brake_slip_profile: t_ramp_s must be > 0, got {t_ramp_s!r}")
    level = Steps((t_start_s, t_start_s + t_ramp_s), (0.0, 1.0))
    slip: Profile = Scaled(level, float(slip_max))
    if osc_amplitude:
        slip = Sum((slip, _Product(level, Sine(float(osc_amplitude), osc_hz, 0.0, 0.0, t_start_s))))
    return slip, level


@dataclass(frozen=True)
class _Product(Profile):
    a: Profile = field(default_factory=Constant)
    b: Profile = field(default_factory=Constant)

    @property
    def breakpoints_s(self) -> tuple:  # type: ignore[override]
        return tuple(sorted(set(self.a.breakpoints_s) | set(self.b.breakpoints_s)))

    def value(self, t_s):
        return self.a.value(t_s) * self.b.value(t_s)

    def rate(self, t_s):
        return self.a.rate(t_s) * self.b.value(t_s) + self.a.value(t_s) * self.b.rate(t_s)


def rolling_radius_profile(params: WheelParams, brake_level: Profile) -> Profile:
    """Effective rolling radius (mm): nominal + load-transfer growth + rig bounce."""
    return Sum((Constant(params.rolling_radius_mm), Scaled(brake_level, params.load_radius_mm),
                Sine(params.bounce_mm, params.bounce_hz)))


@dataclass(frozen=True, eq=False)
class WheelStates:
    """Wheel kinematics per sample.

    ``v_tyre_m_s = omega_rad_s * rolling_radius_mm / 1000`` (thesis eq. 6.2) and
    ``slip_ratio = -(v_road_m_s - v_tyre_m_s) / v_road_m_s`` (eq. 6.9) hold exactly;
    ``angle_rad`` is the exact integral of ``omega_rad_s``.
    """

    time_s: np.ndarray
    v_road_m_s: np.ndarray
    v_tyre_m_s: np.ndarray
    slip_ratio: np.ndarray
    omega_rad_s: np.ndarray
    angle_rad: np.ndarray
    rolling_radius_mm: np.ndarray

    def to_frame(self) -> pd.DataFrame:
        return pd.DataFrame({k: getattr(self, k) for k in ("time_s", "v_road_m_s", "v_tyre_m_s", "slip_ratio",
                                                           "omega_rad_s", "angle_rad", "rolling_radius_mm")})


def wheel_states(time_s, v_road_m_s: Profile | float, slip_ratio: Profile | float,
                 rolling_radius_mm: Profile | float, t0_s: float = 0.0) -> WheelStates:
    """Wheel angular speed, angle and tyre speed from road speed, slip ratio and rolling radius.

    ``V_tyre = V_road (1 + s)``, ``omega = V_tyre / R_e``, angle = integral of omega from ``t0_s``.

    Examples
    --------
    >>> w = wheel_states([0.0, 1.0], 10.0, -0.1, 300.0)
    >>> float(w.v_tyre_m_s[1]), round(float(w.omega_rad_s[1]), 6), round(float(w.slip_ratio[1]), 12)
    (9.0, 30.0, -0.1)
    """
    t = np.atleast_1d(np.asarray(time_s, dtype=float))
    vr_p = _as_profile(v_road_m_s, "v_road_m_s")
    s_p = _as_profile(slip_ratio, "slip_ratio")
    r_p = _as_profile(rolling_radius_mm, "rolling_radius_mm")

    def omega(tt):
        return vr_p.value(tt) * (1.0 + s_p.value(tt)) / (r_p.value(tt) / 1000.0)

    vr = vr_p.value(t)
    if np.any(vr <= 0):
        raise DicvdError("wheel_states: v_road_m_s must be > 0 (the slip ratio divides by it)")
    re = r_p.value(t)
    if np.any(re <= 0):
        raise DicvdError("wheel_states: rolling_radius_mm must be > 0")
    w = omega(t)
    vt = w * re / 1000.0
    bps = tuple(sorted(set(vr_p.breakpoints_s) | set(s_p.breakpoints_s) | set(r_p.breakpoints_s)))
    angle = cumulative_integral(omega, t, t0_s=t0_s, breakpoints_s=bps)
    return WheelStates(t, vr, vt, -(vr - vt) / vr, w, angle, re)


@dataclass(frozen=True)
class WheelModel:
    """A wheel in continuous time: road speed, slip ratio, rolling radius and brake level profiles.

    Sensors sample it on their own clocks through :meth:`states`.

    Examples
    --------
    >>> wm = braked_wheel(constant_speed(20.0), slip_max=-0.1, t_start_s=0.5, t_ramp_s=1.0)
    >>> round(float(wm.states([3.0]).slip_ratio[0]), 12)
    -0.1
    """

    v_road_m_s: Profile
    slip_ratio: Profile = field(default_factory=Constant)
    rolling_radius_mm: Profile = field(default_factory=lambda: Constant(320.0))
    brake_level: Profile = field(default_factory=Constant)
    t0_s: float = 0.0

    def states(self, time_s) -> WheelStates:
        """:func:`wheel_states` at ``time_s`` (angle integrated from ``t0_s``)."""
        return wheel_states(time_s, self.v_road_m_s, self.slip_ratio, self.rolling_radius_mm, t0_s=self.t0_s)


def braked_wheel(v_road_m_s: Profile | float, params: WheelParams = WheelParams(), slip_max: float = -0.15,
                 t_start_s: float = 0.5, t_ramp_s: float = 2.0, osc_amplitude: float = 0.0,
                 osc_hz: float = 8.0) -> WheelModel:
    """Tyre test rig wheel under gradually increasing braking (thesis section 6.3).

    ``osc_amplitude`` (slip-ratio units) is the brake-misalignment oscillation at ``osc_hz``.
    """
    slip, level = brake_slip_profile(slip_max, t_start_s, t_ramp_s, osc_amplitude, osc_hz)
    return WheelModel(_as_profile(v_road_m_s, "v_road_m_s"), slip, rolling_radius_profile(params, level), level)
