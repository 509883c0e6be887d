"""Sub-sampling: every registered organised cloud onto one regular height grid (thesis 7.3.3).

Inverse distance to a power (eqs 7.6-7.7): a node's height is the weighted mean of the heights of
every point of every cloud within ``radius_mm`` of it (horizontal distance), weight ``d**-P``.
The neighbours are found through each cloud's row/column structure, as the thesis derives
(eqs 7.8-7.13), not by a search over points:

1. per cloud: its bounds ``[x_min, y_min, x_max, y_max]`` and the index steps
   ``[x_step_i, x_step_j, y_step_i, y_step_j]`` of the plane ``x(i, j), y(i, j)`` (eqs 7.8-7.9,
   here a least-squares fit over the valid points);
2. per node inside the bounds: the indices (i, j) from eqs 7.10-7.11 (the 2 x 2 inverse of that
   plane), refined ``iterations`` times by eqs 7.12-7.13 (the index step of the remaining offset
   between the node and the cloud point at the current indices);
3. the search window in indices: eqs 7.12-7.13 with the offset set to the radius R (the index
   extent of a circle of radius R under the cloud's local steps), plus ``index_margin``; the
   window's points within R (the thesis' rectangle, cut to the circle so the result is the
   IDW of eq 7.6 exactly) enter the weighted sums of every cloud.

Nodes no point reaches are extrapolated as the thesis does: the clouds are ranked by the
distance from the node to their start point (x_0,0, y_0,0); the nearest point of the closest
cloud's boundary is kept, then the next cloud's, until a cloud's nearest boundary point is no
closer than the one kept. Such nodes are flagged ``extrapolated``; beyond
``max_extrapolation_mm`` from every cloud a node is NaN (nothing there).

:func:`kdtree_idw` is the same IDW with the neighbours from a scipy KD-tree, the reference the
structured grid is tested and benchmarked against.

All coordinates are in the world frame of the registration (x forward along the track, y to the
left, z up, mm). The grid is computed for any range of its x rows, so a long run is processed
chunk by chunk (:func:`idw_block`) with only the clouds that reach the chunk in memory.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from numba import njit

from dicvd.errors import DicvdError

__all__ = ["IdwParams", "GridSpec", "Cloud", "GridBlock", "organised_cloud", "cloud_bounds", "grid_covering", "idw_block",
           "structured_idw", "kdtree_idw", "poses_from_trajectory", "MIN_DISTANCE_MM"]

#: distances below this count as this (a point on a node would get an infinite weight): the node
#: then takes that point's height to 1e-12 relative, in both the structured and the KD-tree grid
MIN_DISTANCE_MM = 1e-6


@dataclass(frozen=True)
class IdwParams:
    """Inverse distance to a power on a regular grid.

    step_mm : grid resolution (thesis: 1 mm).
    power : P of eq 7.7.
    radius_mm : the search radius R: points farther from a node do not enter it.
    iterations : refinements of each node's (i, j) by eqs 7.12-7.13 (thesis: 2-3).
    index_margin : rows/columns added to each side of the index window, for the non-linearity of
        the clouds' (x, y)(i, j) (perspective, relief) beyond the local steps.
    max_extrapolation_mm : nodes farther than this from every cloud are NaN, not extrapolated.
    """

    step_mm: float = 1.0
    power: float = 2.0
    radius_mm: float = 1.0
    iterations: int = 3
    index_margin: int = 1
    max_extrapolation_mm: float = 50.0

    def __post_init__(self) -> None:
        for name in ("step_mm", "power", "radius_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise DicvdError(f"IdwParams.{name}: must be a finite number > 0, got {v!r}")
        if not (isinstance(self.iterations, int) and 0 <= self.iterations <= 10):
            raise DicvdError(f"IdwParams.iterations: must be an integer in [0, 10], got {self.iterations!r}")
        if not (isinstance(self.index_margin, int) and 0 <= self.index_margin <= 10):
            raise DicvdError(f"IdwParams.index_margin: must be an integer in [0, 10], got {self.index_margin!r}")
        v = self.max_extrapolation_mm
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise DicvdError(f"IdwParams.max_extrapolation_mm: must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class GridSpec:
    """Node (ix, iy) is at ``x0_mm + ix * step_mm, y0_mm + iy * step_mm``."""

    x0_mm: float
    y0_mm: float
    step_mm: float
    nx: int
    ny: int

    def x_mm(self, ix0: int = 0, ix1: int | None = None) -> np.ndarray:
        ix1 = self.nx if ix1 is None else ix1
        return self.x0_mm + self.step_mm * np.arange(ix0, ix1)

    def y_mm(self) -> np.ndarray:
        return self.y0_mm + self.step_mm * np.arange(self.ny)


@dataclass(frozen=True, eq=False)
class Cloud:
    """One organised cloud in the world frame with its index model (eqs 7.8-7.9).

    xyz_mm : (H, W, 3) world points, NaN where invalid.
    origin_mm : (x_0,0, y_0,0) of the fitted plane; steps : [[x_step_i, x_step_j], [y_step_i, y_step_j]].
    inv_steps : its inverse (eqs 7.10-7.13 are this 2 x 2 system solved for the indices).
    lookup_xy_mm : (H, W, 2) the cloud's x, y; an invalid point takes the plane plus the residual
        (point - plane) of the nearest valid point in its row, so the refinement always has a point
        to step from and holes cost no index error.
    bounds_mm : (x_min, y_min, x_max, y_max) of the valid points.
    window_per_mm : index half-widths (rows, columns) of the window per mm of radius: the largest
        local inverse step over the cloud (at most 4x the fitted one).
    boundary_xyz_mm : (B, 3) valid points with an invalid (or outside) 4-neighbour.
    """

    xyz_mm: np.ndarray
    origin_mm: np.ndarray
    steps: np.ndarray
    inv_steps: np.ndarray
    lookup_xy_mm: np.ndarray
    bounds_mm: tuple
    window_per_mm: tuple
    boundary_xyz_mm: np.ndarray
    n_valid: int
    sample: int = -1


@dataclass
class GridBlock:
    """The grid's rows [ix0, ix1): height (IDW or extrapolated), point count, spread, flag."""

    ix0: int
    height_mm: np.ndarray
    count: np.ndarray
    spread_mm: np.ndarray
    extrapolated: np.ndarray


def cloud_bounds(xyz_mm: np.ndarray, T_world_cloud: np.ndarray) -> tuple | None:
    """(x_min, y_min, x_max, y_max) of the cloud's valid points in the world; None without any."""
    T = np.asarray(T_world_cloud, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return None
    xyz = np.ascontiguousarray(xyz_mm, dtype=np.float64)    # one compiled specialisation
    *_, bounds, n = _world_and_sums(xyz, T, xyz.shape[0] * xyz.shape[1] + 1)
    return tuple(float(v) for v in bounds) if n else None


# Hand-written (numba): the per-cloud model in two passes over the pixels instead of ~20 numpy
# passes and a 2D distance transform (~10x faster on a 640 x 480 cloud, which is done per sample).
@njit(cache=True)
def _world_and_sums(xyz, T, k):  # pragma: no cover - compiled
    H, W = xyz.shape[0], xyz.shape[1]
    out = np.empty((H, W, 3))
    valid = np.zeros((H, W), np.bool_)
    S = np.zeros((3, 3))        # normal equations of [1, i, j] over the valid points of the k-grid
    bx = np.zeros(3)
    by = np.zeros(3)
    bounds = np.array([np.inf, np.inf, -np.inf, -np.inf])
    n = 0
    for i in range(H):
        for j in range(W):
            x0, y0, z0 = float(xyz[i, j, 0]), float(xyz[i, j, 1]), float(xyz[i, j, 2])
            x = T[0, 0] * x0 + T[0, 1] * y0 + T[0, 2] * z0 + T[0, 3]
            y = T[1, 0] * x0 + T[1, 1] * y0 + T[1, 2] * z0 + T[1, 3]
            z = T[2, 0] * x0 + T[2, 1] * y0 + T[2, 2] * z0 + T[2, 3]
            if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
                out[i, j, 0] = np.nan
                out[i, j, 1] = np.nan
                out[i, j, 2] = np.nan
                continue
            out[i, j, 0] = x
            out[i, j, 1] = y
            out[i, j, 2] = z
            valid[i, j] = True
            n += 1
            bounds[0] = min(bounds[0], x)
            bounds[1] = min(bounds[1], y)
            bounds[2] = max(bounds[2], x)
            bounds[3] = max(bounds[3], y)
            if i % k == 0 and j % k == 0:
                a = (1.0, float(i), float(j))
                for r in range(3):
                    bx[r] += a[r] * x
                    by[r] += a[r] * y
                    for c in range(3):
                        S[r, c] += a[r] * a[c]
    return out, valid, S, bx, by, bounds, n


@njit(cache=True)
def _lookup_window_boundary(xyz, valid, ox, oy, sxi, sxj, syi, syj):  # pragma: no cover - compiled
    H, W = valid.shape
    lookup = np.empty((H, W, 2))
    # residual (point - plane) of the valid points; invalid ones take the residual of the nearest
    # valid point along their row (the residual is smooth: perspective and relief)
    nxt = np.empty(W, np.int64)
    for i in range(H):
        for j in range(W):
            lookup[i, j, 0] = ox + sxi * i + sxj * j
            lookup[i, j, 1] = oy + syi * i + syj * j
        n_next = W                      # next valid column at or after j (W: none)
        for j in range(W - 1, -1, -1):
            if valid[i, j]:
                n_next = j
            nxt[j] = n_next
        prev = -1
        for j in range(W):
            if valid[i, j]:
                prev = j
                lookup[i, j, 0] = xyz[i, j, 0]
                lookup[i, j, 1] = xyz[i, j, 1]
                continue
            src = prev
            if src < 0 or (nxt[j] < W and nxt[j] - j < j - prev):
                src = nxt[j]
            if src < 0 or src >= W:
                continue                # no valid point in the row: the plane
            lookup[i, j, 0] += xyz[i, src, 0] - (ox + sxi * i + sxj * src)
            lookup[i, j, 1] += xyz[i, src, 1] - (oy + syi * i + syj * src)
    # the largest local inverse step (forward differences where three neighbours are valid)
    wi = 0.0
    wj = 0.0
    for i in range(H - 1):
        for j in range(W - 1):
            if not (valid[i, j] and valid[i + 1, j] and valid[i, j + 1]):
                continue
            dxi = xyz[i + 1, j, 0] - xyz[i, j, 0]
            dyi = xyz[i + 1, j, 1] - xyz[i, j, 1]
            dxj = xyz[i, j + 1, 0] - xyz[i, j, 0]
            dyj = xyz[i, j + 1, 1] - xyz[i, j, 1]
            det = abs(dxi * dyj - dxj * dyi)
            if det > 0:
                wi = max(wi, np.sqrt(dyj * dyj + dxj * dxj) / det)
                wj = max(wj, np.sqrt(dyi * dyi + dxi * dxi) / det)
    # boundary: valid points with an invalid or outside 4-neighbour
    nb = 0
    edge = np.zeros((H, W), np.bool_)
    for i in range(H):
        for j in range(W):
            if valid[i, j] and (i == 0 or j == 0 or i == H - 1 or j == W - 1 or not valid[i - 1, j]
                                or not valid[i + 1, j] or not valid[i, j - 1] or not valid[i, j + 1]):
                edge[i, j] = True
                nb += 1
    pts = np.empty((nb, 3))
    m = 0
    for i in range(H):
        for j in range(W):
            if edge[i, j]:
                pts[m, 0] = xyz[i, j, 0]
                pts[m, 1] = xyz[i, j, 1]
                pts[m, 2] = xyz[i, j, 2]
                m += 1
    return lookup, wi, wj, pts


_IDENTITY = np.eye(4)


def organised_cloud(xyz_mm: np.ndarray, T_world_cloud: np.ndarray | None = None, sample: int = -1) -> Cloud:
    """An organised cloud (H, W, 3) (its own frame, NaN where invalid) placed in the world by the
    4 x 4 ``T_world_cloud`` (mm), with the index model of eqs 7.8-7.9.

    Raises DicvdError when fewer than 3 valid points span the rows and columns (no index model).
    """
    xyz = np.asarray(xyz_mm)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise DicvdError(f"organised_cloud: expected an (H, W, 3) array, got shape {xyz.shape}")
    T = _IDENTITY
    if T_world_cloud is not None:
        T = np.asarray(T_world_cloud, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DicvdError(f"organised_cloud: sample {sample}: T_world_cloud must be a finite 4 x 4 matrix")
    H, W = xyz.shape[:2]
    xyz = np.ascontiguousarray(xyz, dtype=np.float64)         # one compiled specialisation
    # eqs 7.8-7.9: x, y as planes in (i, j), least squares over the valid points of a sub-grid
    # of every k-th row and column (~20k points: the plane's 6 numbers do not need more)
    k = max(1, int(np.sqrt(H * W / 20000)))
    world, valid, S, bx, by, bounds, n_valid = _world_and_sums(xyz, T, k)
    rows, cols = valid.any(axis=1), valid.any(axis=0)
    if n_valid < 3 or rows.sum() < 2 or cols.sum() < 2:
        raise DicvdError(f"organised_cloud: sample {sample}: {n_valid} valid points, too few for the "
                         "row/column model of eqs 7.8-7.9")
    if S[0, 0] < 3 or abs(np.linalg.det(S)) < 1e-9 * max(float(np.abs(S).max()), 1.0) ** 3:
        # the k-grid missed the valid points (a sparse cloud): every valid point
        world, valid, S, bx, by, bounds, n_valid = _world_and_sums(xyz, T, 1)
    try:
        cx, cy = np.linalg.solve(S, bx), np.linalg.solve(S, by)
    except np.linalg.LinAlgError:
        cx = cy = np.full(3, np.nan)
    origin = np.array([cx[0], cy[0]])
    steps = np.array([[cx[1], cx[2]], [cy[1], cy[2]]])      # [[x_i, x_j], [y_i, y_j]]
    scale = float(np.abs(steps).max()) if np.all(np.isfinite(steps)) else 0.0
    if not (scale > 0 and abs(float(np.linalg.det(steps))) > 1e-9 * scale ** 2):
        raise DicvdError(f"organised_cloud: sample {sample}: the cloud's rows and columns do not span the "
                         "ground plane (degenerate index steps)")
    inv = np.linalg.inv(steps)
    # The window (eqs 7.12-7.13 with the offset set to R): index extent of a circle of radius R is
    # R * |row of the inverse step matrix|. Local steps (perspective, relief) differ from the fitted
    # ones, so the largest local inverse over the cloud is used, but at most 4x the fitted one (a
    # few wild stereo points must not blow the window up).
    lookup, wi, wj, boundary = _lookup_window_boundary(world, valid, origin[0], origin[1], steps[0, 0], steps[0, 1],
                                                       steps[1, 0], steps[1, 1])
    g_ri, g_rj = float(np.hypot(*inv[0])), float(np.hypot(*inv[1]))
    w_ri, w_rj = min(max(wi, g_ri), 4 * g_ri), min(max(wj, g_rj), 4 * g_rj)
    return Cloud(world, origin, steps, inv, lookup, tuple(float(v) for v in bounds), (w_ri, w_rj), boundary,
                 int(n_valid), int(sample))


def grid_covering(clouds: Sequence[Cloud] | Sequence[tuple], step_mm: float) -> GridSpec:
    """The grid (nodes on multiples of ``step_mm``) covering the bounds of every cloud (Clouds or
    (x_min, y_min, x_max, y_max) tuples)."""
    bounds = np.array([c.bounds_mm if isinstance(c, Cloud) else c for c in clouds], dtype=float)
    if bounds.size == 0:
        raise DicvdError("grid_covering: no clouds")
    x0 = math.floor(bounds[:, 0].min() / step_mm) * step_mm
    y0 = math.floor(bounds[:, 1].min() / step_mm) * step_mm
    nx = int(math.floor((bounds[:, 2].max() - x0) / step_mm)) + 1
    ny = int(math.floor((bounds[:, 3].max() - y0) / step_mm)) + 1
    return GridSpec(float(x0), float(y0), float(step_mm), nx, ny)


# Hand-written (numba): the thesis' neighbour finding through the clouds' row/column structure is
# the algorithm itself; no library offers it. Sequential per node: deterministic sums.
@njit(cache=True)
def _accumulate_cloud(xyz, lookup, ox, oy, inv, ri, rj, iters, gx0, gy0, step, ix_lo, ix_hi, iy_lo, iy_hi,
                      block_ix0, r2, half_p, min_d2, sw, swz, cnt, sz, szz):  # pragma: no cover - compiled
    H, W = xyz.shape[0], xyz.shape[1]
    a00, a01, a10, a11 = inv[0, 0], inv[0, 1], inv[1, 0], inv[1, 1]
    for ix in range(ix_lo, ix_hi):
        x = gx0 + ix * step
        for iy in range(iy_lo, iy_hi):
            y = gy0 + iy * step
            # eqs 7.10-7.11: indices from the plane of eqs 7.8-7.9
            fi = a00 * (x - ox) + a01 * (y - oy)
            fj = a10 * (x - ox) + a11 * (y - oy)
            # eqs 7.12-7.13: step from the point at the current indices, iters times
            for _ in range(iters):
                ci = min(max(int(round(fi)), 0), H - 1)
                cj = min(max(int(round(fj)), 0), W - 1)
                dx = x - lookup[ci, cj, 0]
                dy = y - lookup[ci, cj, 1]
                fi = ci + a00 * dx + a01 * dy
                fj = cj + a10 * dx + a11 * dy
            ci = int(round(fi))
            cj = int(round(fj))
            i0, i1 = max(ci - ri, 0), min(ci + ri, H - 1)
            j0, j1 = max(cj - rj, 0), min(cj + rj, W - 1)
            b = ix - block_ix0
            for i in range(i0, i1 + 1):
                for j in range(j0, j1 + 1):
                    px = xyz[i, j, 0]
                    if px != px:
                        continue
                    ddx = px - x
                    ddy = xyz[i, j, 1] - y
                    d2 = ddx * ddx + ddy * ddy
                    if d2 > r2:
                        continue
                    if d2 < min_d2:
                        d2 = min_d2
                    z = xyz[i, j, 2]
                    w = 1.0 / d2 if half_p == 1.0 else d2 ** (-half_p)
                    sw[b, iy] += w
                    swz[b, iy] += w * z
                    cnt[b, iy] += 1
                    sz[b, iy] += z
                    szz[b, iy] += z * z


def _node_range(lo: float, hi: float, g0: float, step: float, n: int, r: float) -> tuple[int, int]:
    a = max(int(math.ceil((lo - r - g0) / step)), 0)
    b = min(int(math.floor((hi + r - g0) / step)) + 1, n)
    return a, max(a, b)


def _reaching(clouds: Sequence[Cloud], spec: GridSpec, ix0: int, ix1: int, reach_mm: float) -> list[Cloud]:
    x_lo, x_hi = spec.x0_mm + ix0 * spec.step_mm - reach_mm, spec.x0_mm + (ix1 - 1) * spec.step_mm + reach_mm
    return [c for c in clouds if c.bounds_mm[2] >= x_lo and c.bounds_mm[0] <= x_hi]


def _finish(ix0: int, sw, swz, cnt, sz, szz) -> GridBlock:
    with np.errstate(invalid="ignore", divide="ignore"):
        h = swz / sw
        mean = sz / cnt
        var = np.maximum(szz / cnt - mean * mean, 0.0)
    has = cnt > 0
    h[~has] = np.nan
    spread = np.where(has, np.sqrt(var), np.nan)
    return GridBlock(ix0, h, np.minimum(cnt, np.iinfo(np.uint16).max).astype(np.uint16), spread,
                     np.zeros(h.shape, dtype=bool))


def idw_block(clouds: Sequence[Cloud], spec: GridSpec, params: IdwParams = IdwParams(), ix0: int = 0,
              ix1: int | None = None, extrapolate: bool = True) -> GridBlock:
    """Structured IDW of the grid rows [ix0, ix1) from the clouds that reach them (eqs 7.6-7.13),
    then the thesis' nearest-neighbour extrapolation of the nodes no point reaches."""
    ix1 = spec.nx if ix1 is None else ix1
    n = ix1 - ix0
    shape = (n, spec.ny)
    sw, swz, sz, szz = (np.zeros(shape) for _ in range(4))
    cnt = np.zeros(shape, dtype=np.int64)
    R = float(params.radius_mm)
    for c in _reaching(clouds, spec, ix0, ix1, R):
        a, b = _node_range(c.bounds_mm[0], c.bounds_mm[2], spec.x0_mm, spec.step_mm, spec.nx, R)
        a, b = max(a, ix0), min(b, ix1)
        ya, yb = _node_range(c.bounds_mm[1], c.bounds_mm[3], spec.y0_mm, spec.step_mm, spec.ny, R)
        if a >= b or ya >= yb:
            continue
        ri = int(math.ceil(R * c.window_per_mm[0])) + params.index_margin
        rj = int(math.ceil(R * c.window_per_mm[1])) + params.index_margin
        _accumulate_cloud(c.xyz_mm, c.lookup_xy_mm, float(c.origin_mm[0]), float(c.origin_mm[1]), c.inv_steps,
                          ri, rj, int(params.iterations), spec.x0_mm, spec.y0_mm, spec.step_mm, a, b, ya, yb,
                          ix0, R * R, 0.5 * float(params.power), MIN_DISTANCE_MM ** 2, sw, swz, cnt, sz, szz)
    block = _finish(ix0, sw, swz, cnt, sz, szz)
    if extrapolate:
        _extrapolate(block, clouds, spec, params)
    return block


def structured_idw(clouds: Sequence[Cloud], spec: GridSpec | None = None, params: IdwParams = IdwParams(),
                   extrapolate: bool = True) -> GridBlock:
    """The whole grid in memory (small grids, tests); :func:`idw_block` is the chunked form."""
    spec = grid_covering(clouds, params.step_mm) if spec is None else spec
    return idw_block(clouds, spec, params, 0, spec.nx, extrapolate)


def _extrapolate(block: GridBlock, clouds: Sequence[Cloud], spec: GridSpec, params: IdwParams) -> None:
    """The thesis' nearest-neighbour extrapolation (end of 7.3.3) of the nodes without a height.

    Clouds are ranked per node by the distance to their start (x_0,0, y_0,0); the boundary of the
    closest is searched for its nearest point (a scipy KD-tree over the boundary points stands for
    the boundary search), then the next cloud's, until a cloud's nearest point is no closer than
    the one kept (the thesis' halting rule; clouds with nothing within max_extrapolation_mm are
    passed over).
    """
    from scipy.spatial import cKDTree
    empty = ~np.isfinite(block.height_mm)
    if not empty.any() or params.max_extrapolation_mm <= 0:
        return
    ix1 = block.ix0 + block.height_mm.shape[0]
    near = [c for c in _reaching(clouds, spec, block.ix0, ix1, params.max_extrapolation_mm)
            if c.boundary_xyz_mm.shape[0]]
    if not near:
        return
    bx, by = np.nonzero(empty)
    q = np.column_stack([spec.x0_mm + (bx + block.ix0) * spec.step_mm, spec.y0_mm + by * spec.step_mm])
    starts = np.array([c.origin_mm for c in near])
    order = np.argsort(np.hypot(q[:, None, 0] - starts[None, :, 0], q[:, None, 1] - starts[None, :, 1]), axis=1)
    best_d = np.full(q.shape[0], np.inf)
    best_z = np.full(q.shape[0], np.nan)
    active = np.ones(q.shape[0], dtype=bool)
    trees: dict[int, cKDTree] = {}
    for k in range(len(near)):
        for ci in np.unique(order[active, k]):
            sel = np.flatnonzero(active & (order[:, k] == ci))
            tree = trees.get(ci)
            if tree is None:
                tree = trees[ci] = cKDTree(near[ci].boundary_xyz_mm[:, :2])
            d, idx = tree.query(q[sel], distance_upper_bound=params.max_extrapolation_mm)
            closer = d < best_d[sel]
            # halting: this cloud's nearest point is no closer than the one kept -> stop. A cloud with no
            # point within max_extrapolation_mm is passed over (not a halt): it cannot hold the nearest
            # point, and so the result does not depend on which clouds a chunk of the grid loaded.
            active[sel[~closer & np.isfinite(best_d[sel]) & np.isfinite(d)]] = False
            upd = sel[closer]
            best_d[upd] = d[closer]
            best_z[upd] = near[ci].boundary_xyz_mm[idx[closer], 2]
        if not active.any():
            break
    got = np.isfinite(best_d)
    block.height_mm[bx[got], by[got]] = best_z[got]
    block.extrapolated[bx[got], by[got]] = True


def kdtree_idw(clouds: Sequence[Cloud], spec: GridSpec, params: IdwParams = IdwParams(), ix0: int = 0,
               ix1: int | None = None, k: int = 64) -> GridBlock:
    """The reference: the same IDW (eqs 7.6-7.7, radius R, horizontal distance) with every node's
    neighbours from a scipy KD-tree over all points of the clouds that reach the rows [ix0, ix1)
    (no extrapolation). ``k`` neighbours are asked per node and doubled until no node has k within R.
    """
    from scipy.spatial import cKDTree
    ix1 = spec.nx if ix1 is None else ix1
    R = float(params.radius_mm)
    reach = _reaching(clouds, spec, ix0, ix1, R)
    n = ix1 - ix0
    shape = (n, spec.ny)
    sw, swz, sz, szz = (np.zeros(shape) for _ in range(4))
    cnt = np.zeros(shape, dtype=np.int64)
    if reach:
        pts = np.concatenate([c.xyz_mm[np.all(np.isfinite(c.xyz_mm), axis=2)] for c in reach])
        tree = cKDTree(pts[:, :2])
        gx, gy = np.meshgrid(spec.x_mm(ix0, ix1), spec.y_mm(), indexing="ij")
        q = np.column_stack([gx.ravel(), gy.ravel()])
        while True:
            d, idx = tree.query(q, k=min(k, pts.shape[0]), distance_upper_bound=R)
            d, idx = d.reshape(q.shape[0], -1), idx.reshape(q.shape[0], -1)
            if k >= pts.shape[0] or not np.isfinite(d[:, -1]).any():
                break
            k *= 2
        hit = np.isfinite(d)
        z = np.where(hit, pts[np.minimum(idx, pts.shape[0] - 1), 2], 0.0)
        w = np.where(hit, np.maximum(d, MIN_DISTANCE_MM) ** -float(params.power), 0.0)
        sw[:] = w.sum(axis=1).reshape(shape)
        swz[:] = (w * z).sum(axis=1).reshape(shape)
        cnt[:] = hit.sum(axis=1).reshape(shape)
        sz[:] = z.sum(axis=1).reshape(shape)
        szz[:] = (z * z).sum(axis=1).reshape(shape)
    return _finish(ix0, sw, swz, cnt, sz, szz)


def poses_from_trajectory(x_mm, y_mm, z_mm, roll_deg, pitch_deg, yaw_deg, mount,
                          R_rect_cam: np.ndarray | None = None) -> np.ndarray:
    """``T_world_cloud`` (n, 4, 4, mm) of the (rectified) left camera from the vehicle's trajectory
    (simulator truth: position of the vehicle origin, attitude ``Rz(yaw) Ry(pitch) Rx(roll)``) and
    the camera mount, in the first sample's ground frame (origin on the nominal ground below the
    first sample's vehicle origin, x along its heading, z up) -- the frame of the register stage.

    ``R_rect_cam`` (the stereo rectification's R1: X_rect = R1 X_cam) turns the camera frame into the
    rectified frame the stereo clouds are in.
    """
    from dicvd.mount import as_mount, rotation_rpy_deg
    m = as_mount(mount)
    x, y, z, r, p, yw = (np.asarray(v, dtype=float) for v in (x_mm, y_mm, z_mm, roll_deg, pitch_deg, yaw_deg))
    Rbc = m.R_body_cam
    tbc = m.t_body_cam_mm
    Rr = np.eye(3) if R_rect_cam is None else np.asarray(R_rect_cam, dtype=float)
    R0 = rotation_rpy_deg(0.0, 0.0, float(yw[0]))
    t0 = np.array([x[0], y[0], 0.0])
    out = np.zeros((x.size, 4, 4))
    for k in range(x.size):
        Rwb = rotation_rpy_deg(r[k], p[k], yw[k])
        R = R0.T @ Rwb @ Rbc @ Rr.T
        t = R0.T @ (np.array([x[k], y[k], z[k]]) + Rwb @ tbc - t0)
        out[k, :3, :3], out[k, :3, 3], out[k, 3, 3] = R, t, 1.0
    return out
