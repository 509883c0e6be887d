"""Seeded road height fields z = h(x, y) in mm, and displacement PSD / ISO 8608 classification.

Roads: flat, sinusoid (thesis section 7.4: 60 mm amplitude, 1800 mm wavelength), Belgian
paving on a low-frequency profile, ISO 8608 random roads of class A-H, and a measured road
surface read from an OpenCRG file (``crg_surface``: the real Belgian block of the ASAM samples). All are functions of
world (x, y) in mm evaluable at arbitrary float coordinates (``height_mm``), plus a fast
``raster`` on a regular grid that the renderers interpolate.

ISO 8608 (1995): Gd(n) = Gd(n0) (n / n0)^-w with n0 = 0.1 cycles/m and w = 2; class means of
Gd(n0) are 16, 64, 256, ... 262144 x 1e-6 m^3 for classes A ... H, with class limits at the
geometric midpoints (32, 128, ... x 1e-6 m^3).

Random roads are sums of cosines with random phases (the usual synthesis, e.g. Cebon 1999):
each component has amplitude sqrt(2 Gd(n_i) dn_i), so every line y = const has exactly the
target PSD; each component also gets a small random lateral wavenumber so the road varies
across its width like a real one.

Examples
--------
>>> road = iso8608_road("C", seed=3)
>>> x = np.arange(0.0, 200_000.0, 20.0)
>>> n, g = displacement_psd(road.height_mm(x, np.zeros_like(x)), spacing_mm=20.0)
>>> iso8608_class(n, g)[0]
'C'
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from dicvd.errors import DicvdError
from dicvd.sim._threads import one_blas_thread
from dicvd.sim.textures import PavingLayout, brick_random
# the PSD and the ISO 8608 classing are the measurement's (dicvd.terrain.profile): the simulator's
# checks use the very functions the profile stage reports with
from dicvd.terrain.profile import ISO8608_GD0_M3, ISO8608_N0_CYC_M, displacement_psd, iso8608_class

__all__ = [
    "HeightField",
    "Flat",
    "Sinusoid",
    "CosineSum",
    "BelgianPaving",
    "CrgSurface",
    "flat",
    "sinusoid",
    "iso8608_road",
    "belgian_paving",
    "crg_surface",
    "displacement_psd",
    "iso8608_class",
    "ISO8608_GD0_M3",
    "ISO8608_N0_CYC_M",
]



class HeightField:
    """Base class: ``height_mm(x_mm, y_mm)`` and a ``raster`` for renderers.

    Subclasses set ``bounds_mm`` (global min, max height) and ``max_slope`` (an upper bound of
    |grad h|), which the ray marcher uses to bracket intersections and choose its step.
    """

    bounds_mm: tuple[float, float] = (0.0, 0.0)
    max_slope: float = 0.0
    #: horizontal march step (mm): smaller than any protrusion a ray could skip through
    feature_mm: float = 1.0
    #: raster step (mm) the renderer interpolates bilinearly
    raster_mm: float = 1.0

    def height_mm(self, x_mm, y_mm) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def raster(self, x0_mm: float, y0_mm: float, step_mm: float, nx: int, ny: int) -> np.ndarray:
        """Heights (ny, nx) float32 at x0 + i * step, y0 + j * step (row j, column i)."""
        x = x0_mm + step_mm * np.arange(nx)
        y = y0_mm + step_mm * np.arange(ny)
        xx, yy = np.meshgrid(x, y)
        return np.asarray(self.height_mm(xx, yy), dtype=np.float32)

    def profile_mm(self, length_mm: float, spacing_mm: float, y_mm: float = 0.0, x0_mm: float = 0.0):
        """(x, h) along a line y = const: handy for PSDs."""
        x = x0_mm + np.arange(0.0, length_mm, spacing_mm)
        return x, np.asarray(self.height_mm(x, np.full_like(x, y_mm)), dtype=float)


@dataclass(frozen=True)
class Flat(HeightField):
    """Plane z = ``z_mm``."""

    z_mm: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "bounds_mm", (float(self.z_mm), float(self.z_mm)))

    def height_mm(self, x_mm, y_mm) -> np.ndarray:
        return np.full(np.broadcast(np.asarray(x_mm), np.asarray(y_mm)).shape, float(self.z_mm))


@dataclass(frozen=True)
class Sinusoid(HeightField):
    """h = amplitude sin(2 pi s / wavelength + phase), s the distance along ``direction_deg`` from x."""

    amplitude_mm: float = 60.0
    wavelength_mm: float = 1800.0
    direction_deg: float = 0.0
    phase_deg: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.amplitude_mm) and self.amplitude_mm >= 0):
            raise DicvdError(f"Sinusoid: amplitude_mm must be >= 0, got {self.amplitude_mm!r}")
        if not (np.isfinite(self.wavelength_mm) and self.wavelength_mm > 0):
            raise DicvdError(f"Sinusoid: wavelength_mm must be positive, got {self.wavelength_mm!r}")
        a = abs(float(self.amplitude_mm))
        object.__setattr__(self, "bounds_mm", (-a, a))
        object.__setattr__(self, "max_slope", 2 * np.pi * a / self.wavelength_mm)
        object.__setattr__(self, "feature_mm", self.wavelength_mm / 20.0)
        object.__setattr__(self, "raster_mm", self.wavelength_mm / 200.0)

    def height_mm(self, x_mm, y_mm) -> np.ndarray:
        d = np.radians(self.direction_deg)
        s = np.asarray(x_mm, float) * np.cos(d) + np.asarray(y_mm, float) * np.sin(d)
        return self.amplitude_mm * np.sin(2 * np.pi * s / self.wavelength_mm + np.radians(self.phase_deg))


@dataclass(frozen=True, eq=False)
class CosineSum(HeightField):
    """h = sum_i a_i cos(2 pi (n_i x + m_i y) + phi_i); n, m in cycles/mm, a in mm."""

    amplitude_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    n_cyc_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    m_cyc_mm: np.ndarray = field(default_factory=lambda: np.zeros(0))
    phase_rad: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        a = np.abs(np.asarray(self.amplitude_mm, float))
        bound = float(a.sum())
        # The sum of |a| is a hard bound but very loose for many random phases; 6 sigma of the
        # Gaussian-like sum is plenty and keeps the ray-marching bracket tight.
        sigma = float(np.sqrt(0.5 * np.sum(a ** 2)))
        b = min(bound, 6.0 * sigma)
        object.__setattr__(self, "bounds_mm", (-b, b))
        k = 2 * np.pi * np.hypot(self.n_cyc_mm, self.m_cyc_mm)
        object.__setattr__(self, "max_slope", float(min(np.sum(a * k), 6.0 * np.sqrt(0.5 * np.sum((a * k) ** 2)))))
        nmax = float(np.max(np.hypot(self.n_cyc_mm, self.m_cyc_mm))) if a.size else 0.0
        object.__setattr__(self, "feature_mm", 0.25 / nmax if nmax > 0 else 100.0)
        object.__setattr__(self, "raster_mm", 0.05 / nmax if nmax > 0 else 100.0)

    def height_mm(self, x_mm, y_mm) -> np.ndarray:
        x = np.asarray(x_mm, float)
        y = np.asarray(y_mm, float)
        shape = np.broadcast(x, y).shape
        xf = np.broadcast_to(x, shape).ravel()
        yf = np.broadcast_to(y, shape).ravel()
        out = np.zeros(xf.size)
        chunk = max(1, 2_000_000 // max(len(self.amplitude_mm), 1))
        for s in range(0, xf.size, chunk):
            ph = (2 * np.pi * (np.outer(xf[s:s + chunk], self.n_cyc_mm) + np.outer(yf[s:s + chunk], self.m_cyc_mm))
                  + self.phase_rad)
            out[s:s + chunk] = np.cos(ph) @ self.amplitude_mm
        return out.reshape(shape)

    #: height error (mm) allowed when a smooth sum is evaluated on a coarser grid and interpolated
    RASTER_TOL_MM = 2e-4

    def coarse_factor(self, step_mm: float, tol_mm: float = RASTER_TOL_MM, max_factor: int = 16) -> int:
        """Largest c <= ``max_factor`` for which bilinear interpolation from a grid c x ``step_mm``
        apart stays within ``tol_mm`` of the exact sum.

        The bound is rigorous: bilinear interpolation errs by at most h^2 / 8 (|h_xx| + |h_yy|),
        and |h_xx| + |h_yy| <= sum_i |a_i| (2 pi)^2 (n_i^2 + m_i^2). Why: a low-frequency base
        profile (Belgian paving's ISO 8608 undulation below 1 cycle/m) rasterised at the setts'
        0.5 mm would otherwise cost more than the paving itself.
        """
        curv = (2 * np.pi) ** 2 * float(np.sum(np.abs(self.amplitude_mm) * (self.n_cyc_mm ** 2 + self.m_cyc_mm ** 2)))
        if curv <= 0:
            return max_factor
        c = int(np.floor(np.sqrt(8.0 * tol_mm / curv) / step_mm))
        return int(np.clip(c, 1, max_factor))

    def raster(self, x0_mm: float, y0_mm: float, step_mm: float, nx: int, ny: int) -> np.ndarray:
        c = self.coarse_factor(step_mm)
        if c == 1:
            return self._raster_exact(x0_mm, y0_mm, step_mm, nx, ny).astype(np.float32)
        # exact on every c-th node, separable linear interpolation in between (two small matrix products)
        ncx, ncy = (nx - 1) // c + 2, (ny - 1) // c + 2
        g = self._raster_exact(x0_mm, y0_mm, c * step_mm, ncx, ncy)
        return (_lerp_matrix(ny, c, ncy) @ g @ _lerp_matrix(nx, c, ncx).T).astype(np.float32)

    def _raster_exact(self, x0_mm: float, y0_mm: float, step_mm: float, nx: int, ny: int) -> np.ndarray:
        # cos(a + b) = cos a cos b - sin a sin b turns the grid into two matrix products:
        # O((nx + ny) K) cosines instead of O(nx ny K).
        x = x0_mm + step_mm * np.arange(nx)
        y = y0_mm + step_mm * np.arange(ny)
        ax = 2 * np.pi * np.outer(x, self.n_cyc_mm) + self.phase_rad
        by = 2 * np.pi * np.outer(y, self.m_cyc_mm)
        amp = self.amplitude_mm
        with one_blas_thread():
            return np.cos(by) @ (np.cos(ax) * amp).T - np.sin(by) @ (np.sin(ax) * amp).T



def _lerp_matrix(n: int, c: int, n_coarse: int) -> np.ndarray:
    """(n, n_coarse) weights of linear interpolation from nodes every c samples onto every sample."""
    i = np.arange(n)
    k, frac = i // c, (i % c) / c
    w = np.zeros((n, n_coarse))
    w[i, k] = 1.0 - frac
    w[i, k + 1] = frac
    return w


def flat(z_mm: float = 0.0) -> Flat:
    """A flat road at height ``z_mm``."""
    return Flat(float(z_mm))


def sinusoid(amplitude_mm: float = 60.0, wavelength_mm: float = 1800.0, *, direction_deg: float = 0.0,
             phase_deg: float = 0.0) -> Sinusoid:
    """The thesis' artificial sinusoidal terrain (60 mm amplitude, 1800 mm wavelength) by default.

    Examples
    --------
    >>> float(sinusoid().height_mm(450.0, 0.0))
    60.0
    """
    return Sinusoid(float(amplitude_mm), float(wavelength_mm), float(direction_deg), float(phase_deg))


def _cosine_sum_from_psd(gd_fn, seed: int, n_min_cyc_m: float, n_max_cyc_m: float, n_components: int,
                         lateral: float, stream: int) -> CosineSum:
    rng = np.random.default_rng([int(seed), stream])
    # log-spaced bins with one jittered line per bin: constant resolution per octave and no exact
    # periodicity of the profile
    edges = np.geomspace(n_min_cyc_m, n_max_cyc_m, n_components + 1)
    dn = np.diff(edges)
    n = edges[:-1] + dn * rng.uniform(0.0, 1.0, n_components)
    amp_m = np.sqrt(2.0 * gd_fn(n) * dn)
    phase = rng.uniform(0.0, 2 * np.pi, n_components)
    m = n * lateral * rng.uniform(-1.0, 1.0, n_components)
    return CosineSum(amp_m * 1000.0, n / 1000.0, m / 1000.0, phase)


def iso8608_road(road_class: str = "B", seed: int = 0, *, gd0_m3: float | None = None,
                 n_min_cyc_m: float = 0.01, n_max_cyc_m: float = 20.0, n_components: int = 1200,
                 waviness: float = 2.0, lateral: float = 0.3) -> CosineSum:
    """ISO 8608 random road of class A-H (Gd(n0) at the class mean unless ``gd0_m3`` is given).

    Parameters
    ----------
    road_class : str
        'A' ... 'H'.
    seed : int
        Seed of the random phases (same seed -> same road).
    gd0_m3 : float, optional
        Displacement PSD at n0 = 0.1 cycles/m in m^3; overrides the class mean.
    n_min_cyc_m, n_max_cyc_m : float
        Spatial-frequency band synthesised (ISO 8608 classifies 0.011 - 2.83 cycles/m).
    n_components : int
        Number of cosines.
    waviness : float
        Exponent w of Gd(n) = Gd(n0) (n / n0)^-w (ISO 8608: 2).
    lateral : float
        Ratio of the lateral to the longitudinal wavenumber bound: 0 gives a road that is
        constant across its width.
    """
    key = str(road_class).upper()
    if key not in ISO8608_GD0_M3:
        raise DicvdError(f"iso8608_road: road_class must be one of A-H, got {road_class!r}")
    gd0 = ISO8608_GD0_M3[key] if gd0_m3 is None else float(gd0_m3)
    if not gd0 > 0:
        raise DicvdError(f"iso8608_road: gd0_m3 must be positive, got {gd0_m3!r}")
    if not 0 < n_min_cyc_m < n_max_cyc_m:
        raise DicvdError(f"iso8608_road: need 0 < n_min_cyc_m < n_max_cyc_m, got {n_min_cyc_m!r}, {n_max_cyc_m!r}")
    if int(n_components) < 1:
        raise DicvdError(f"iso8608_road: n_components must be >= 1, got {n_components!r}")
    return _cosine_sum_from_psd(lambda n: gd0 * (n / ISO8608_N0_CYC_M) ** (-waviness), seed, n_min_cyc_m,
                                n_max_cyc_m, int(n_components), float(lateral), stream=11)


@dataclass(frozen=True, eq=False)
class BelgianPaving(HeightField):
    """Crowned granite setts with recessed joints (running bond) on a low-frequency profile.

    Each brick: a random seat height (``seat_jitter_mm``, per-brick hash), a random tilt, and a
    crown of ``crown_mm`` (a flattened dome); joints ``joint_depth_mm`` deep with rounded
    edges. The layout is shared with :func:`dicvd.sim.textures.belgian_paving`.
    """

    layout: PavingLayout = PavingLayout()
    seed: int = 0
    crown_mm: float = 8.0
    joint_depth_mm: float = 10.0
    seat_jitter_mm: float = 4.0
    tilt_deg: float = 1.5
    base: HeightField | None = None

    def __post_init__(self) -> None:
        for name in ("crown_mm", "joint_depth_mm", "seat_jitter_mm", "tilt_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise DicvdError(f"BelgianPaving: {name} must be >= 0, got {v!r}")
        lo, hi = (0.0, 0.0) if self.base is None else self.base.bounds_mm
        t = np.tan(np.radians(self.tilt_deg)) * max(self.layout.pitch_x_mm, self.layout.pitch_y_mm)
        object.__setattr__(self, "bounds_mm", (lo - self.joint_depth_mm - self.seat_jitter_mm - t - 1.0,
                                               hi + self.crown_mm + self.seat_jitter_mm + t + 1.0))
        # joint walls: depth over about 2 mm of rounding
        object.__setattr__(self, "max_slope", self.joint_depth_mm / 2.0 + (0 if self.base is None else self.base.max_slope))
        object.__setattr__(self, "feature_mm", 4.0)  # crowns and joints are > 10 mm wide
        object.__setattr__(self, "raster_mm", 0.5)

    def bricks_mm(self, x_mm, y_mm) -> np.ndarray:
        """The paving relief alone (without the low-frequency base)."""
        lay = self.layout
        row, col, ax, ay = lay.brick_coords(x_mm, y_mm)
        half_j = lay.joint_mm / 2
        # local coordinates in [-1, 1] across the brick's top face
        bx = (ax - lay.pitch_x_mm / 2) / (lay.pitch_x_mm / 2 - half_j)
        by = (ay - lay.pitch_y_mm / 2) / (lay.pitch_y_mm / 2 - half_j)
        r = brick_random(row, col, self.seed, stream=2)
        tx = brick_random(row, col, self.seed, stream=3) - 0.5
        ty = brick_random(row, col, self.seed, stream=4) - 0.5
        seat = self.seat_jitter_mm * (r - 0.5) * 2
        tilt = np.tan(np.radians(self.tilt_deg)) * 2 * (tx * (ax - lay.pitch_x_mm / 2) + ty * (ay - lay.pitch_y_mm / 2))
        # crown: flattened dome, 1 - |b|^4 per axis (setts are flat-topped with worn edges)
        crown = self.crown_mm * (1 - np.clip(np.abs(bx), 0, 1) ** 4) * (1 - np.clip(np.abs(by), 0, 1) ** 4)
        top = seat + tilt + crown
        # joint: distance (mm) into the joint past the brick edge; smooth step over 2 mm
        dx = np.minimum(ax, lay.pitch_x_mm - ax)
        dy = np.minimum(ay, lay.pitch_y_mm - ay)
        into = np.clip((half_j + 1.0 - np.minimum(dx, dy)) / 2.0, 0.0, 1.0)
        w = into * into * (3 - 2 * into)
        return top * (1 - w) - self.joint_depth_mm * w

    def height_mm(self, x_mm, y_mm) -> np.ndarray:
        h = self.bricks_mm(x_mm, y_mm)
        if self.base is not None:
            h = h + self.base.height_mm(x_mm, y_mm)
        return h

    def raster(self, x0_mm: float, y0_mm: float, step_mm: float, nx: int, ny: int) -> np.ndarray:
        # bricks_mm on the grid, compiled (one pass instead of numpy's thirty; the same float32 heights)
        from dicvd.sim import _kernels

        lay = self.layout
        terms = np.array([(int(self.seed) * 83492791 + s * 2654435761) & 0x7FFFFFFF for s in (2, 3, 4)], np.int64)
        h64 = np.empty((int(ny), int(nx)))
        _kernels.paving_bricks(float(x0_mm), float(y0_mm), float(step_mm), float(lay.pitch_x_mm), float(lay.pitch_y_mm),
                               float(lay.stagger), float(lay.joint_mm), terms, float(self.crown_mm),
                               float(self.joint_depth_mm), float(self.seat_jitter_mm),
                               float(np.tan(np.radians(self.tilt_deg)) * 2), h64)
        h = h64.astype(np.float32)
        if self.base is not None:
            h += self.base.raster(x0_mm, y0_mm, step_mm, nx, ny)
        return h


def belgian_paving(seed: int = 0, *, layout: PavingLayout = PavingLayout(), crown_mm: float = 8.0,
                   joint_depth_mm: float = 10.0, seat_jitter_mm: float = 4.0,
                   base_class: str | None = "B", base_n_max_cyc_m: float = 1.0) -> BelgianPaving:
    """Belgian paving on a low-frequency profile (ISO 8608 ``base_class`` below ``base_n_max_cyc_m``).

    Examples
    --------
    >>> road = belgian_paving(0)
    >>> x, h = road.profile_mm(20_000.0, 2.0, y_mm=30.0)
    >>> n, g = displacement_psd(h, 2.0, segment_m=5.0)
    >>> band = (n > 5) & (n < 30)
    >>> peaks = n[band][np.argsort(g[band])[-1]]
    >>> bool(abs(peaks - 7.32) < 0.3 or abs(peaks - 14.65) < 0.3)
    True
    """
    base = None
    if base_class is not None:
        base = iso8608_road(base_class, seed=seed, n_min_cyc_m=0.01, n_max_cyc_m=base_n_max_cyc_m, n_components=300)
    return BelgianPaving(layout, int(seed), float(crown_mm), float(joint_depth_mm), float(seat_jitter_mm), 1.5, base)


@dataclass(frozen=True, eq=False)
class CrgSurface(HeightField):
    """A measured road surface from an OpenCRG file, laid straight along x.

    World (x, y) maps to the road's (u, v) as u = u_start + x, v = y: the surface the file's
    reference line carries, with the line's plan-view curvature dropped (the belgian_block
    sample bends 0.35 rad over its 10 m) -- what a profiler driving along it would measure.
    Heights are OpenCRG's: the elevations at the nodes as the ASAM C API evaluates them, bilinear
    in between (OpenCRG's own interpolation); outside the grid the border value holds (OpenCRG's
    default border mode).

    Attributes
    ----------
    z_mm : (nu, nv) heights at the nodes, mm.
    x0_mm, y0_mm : world position of node (0, 0), mm.
    step_mm : node spacing (equal along and across), mm.
    path : the CRG file.
    """

    z_mm: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    x0_mm: float = 0.0
    y0_mm: float = 0.0
    step_mm: float = 10.0
    path: str = ""

    def __post_init__(self) -> None:
        z = np.asarray(self.z_mm, float)
        if z.ndim != 2 or min(z.shape) < 2 or not np.all(np.isfinite(z)):
            raise DicvdError(f"CRG surface {self.path}: the simulator needs a full grid of finite heights "
                             f"(shape {z.shape}, {int((~np.isfinite(z)).sum())} NaN)")
        object.__setattr__(self, "z_mm", z)
        object.__setattr__(self, "bounds_mm", (float(z.min()), float(z.max())))
        gx, gy = np.gradient(z, float(self.step_mm))
        object.__setattr__(self, "max_slope", float(np.max(np.hypot(gx, gy))) * 1.5)
        # the grid's cells are the features: marching finer than a cell sees every bilinear patch
        object.__setattr__(self, "feature_mm", float(self.step_mm) / 2.0)
        object.__setattr__(self, "raster_mm", 1.0)

    @property
    def extent_mm(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the nodes in the world."""
        nu, nv = self.z_mm.shape
        return (self.x0_mm, self.x0_mm + (nu - 1) * self.step_mm, self.y0_mm, self.y0_mm + (nv - 1) * self.step_mm)

    def height_mm(self, x_mm, y_mm) -> np.ndarray:
        x = np.asarray(x_mm, float)
        y = np.asarray(y_mm, float)
        shape = np.broadcast(x, y).shape
        nu, nv = self.z_mm.shape
        # bilinear on the node grid, clamped at the borders: a handful of numpy operations, the
        # same as scipy's RegularGridInterpolator, without its per-call set-up in the ray marcher
        fu = np.clip((np.broadcast_to(x, shape) - self.x0_mm) / self.step_mm, 0.0, nu - 1.0)
        fv = np.clip((np.broadcast_to(y, shape) - self.y0_mm) / self.step_mm, 0.0, nv - 1.0)
        i = np.minimum(fu.astype(np.int64), nu - 2)
        j = np.minimum(fv.astype(np.int64), nv - 2)
        a, b = fu - i, fv - j
        z = self.z_mm
        return ((1 - a) * (1 - b) * z[i, j] + a * (1 - b) * z[i + 1, j]
                + (1 - a) * b * z[i, j + 1] + a * b * z[i + 1, j + 1])


def crg_surface(path, *, u_start_m: float | None = None, lead_in_m: float = 0.5) -> CrgSurface:
    """The road of an OpenCRG file as a height field, world x = 0 at u = ``u_start_m``.

    ``u_start_m`` defaults to the start of the road plus ``lead_in_m`` (so the cameras' view
    behind the first frame is still on the road). The heights are mm relative to the road's
    mean elevation, so a rig mounted at ``height_mm`` above z = 0 stands that high above it.
    """
    from dicvd.terrain.crg import read_crg, road_to_grid

    road = read_crg(path)
    g = road_to_grid(road)
    if not np.all(np.isfinite(g["height_mm"])):
        raise DicvdError(f"CRG surface {path}: {int((~np.isfinite(g['height_mm'])).sum())} nodes have no "
                         "elevation; the simulator needs a full grid")
    u0 = float(road.u_m[0]) + float(lead_in_m) if u_start_m is None else float(u_start_m)
    z = g["height_mm"].astype(float)
    return CrgSurface(z - float(np.mean(z)), x0_mm=g["x0_mm"] - u0 * 1000.0, y0_mm=g["y0_mm"],
                      step_mm=g["step_mm"], path=str(path))
