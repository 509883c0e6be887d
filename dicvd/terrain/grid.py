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
    lookup_xy_mm : (H, W, 2) the cloud's x, y with invalid points replaced by the plane, so the
        refinement always has a point to step from.
    bounds_mm : (x_min, y_min, x_max, y_max) of the valid points.
    window : (Ri, Rj) half-sizes of the index window for a radius of 1 mm (scaled by R).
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


def _boundary(valid: np.ndarray) -> np.ndarray:
    """Valid points with an invalid or outside 4-neighbour (OpenCV's erosion: ~10x scipy's here)."""
    import cv2
    v8 = np.zeros((valid.shape[0] + 2, valid.shape[1] + 2), np.uint8)   # outside the image: invalid
    v8[1:-1, 1:-1] = valid
    inner = cv2.erode(v8, cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)))[1:-1, 1:-1].astype(bool)
    return valid & ~inner


def _to_world(xyz: np.ndarray, T: np.ndarray) -> np.ndarray:
    # per component: ~5x faster than a batched (H, W, 3) @ (3, 3) matmul
    out = np.empty(xyz.shape, dtype=np.float64)
    x, y, z = xyz[..., 0], xyz[..., 1], xyz[..., 2]
    for r in range(3):
        out[..., r] = T[r, 0] * x + T[r, 1] * y + T[r, 2] * z + T[r, 3]
    return out


def cloud_bounds(xyz_mm: np.ndarray, T_world_cloud: np.ndarray) -> tuple | None:
    """(x_min, y_min, x_max, y_max) of the cloud's valid points in the world; None without any."""
    T = np.asarray(T_world_cloud, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return None
    w = _to_world(np.asarray(xyz_mm), T)
    ok = np.isfinite(w[..., 0]) & np.isfinite(w[..., 1]) & np.isfinite(w[..., 2])
    if not ok.any():
        return None
    x, y = w[..., 0][ok], w[..., 1][ok]
    return float(x.min()), float(y.min()), float(x.max()), float(y.max())


def organised_cloud(xyz_mm: np.ndarray, T_world_cloud: np.ndarray | None = None, sample: int = -1) -> Cloud:
    """An organised cloud (H, W, 3) (its own frame, NaN where invalid) placed in the world by the
    4 x 4 ``T_world_cloud`` (mm), with the index model of eqs 7.8-7.9.

    Raises DicvdError when fewer than 3 valid points span the rows and columns (no index model).
    """
    xyz = np.asarray(xyz_mm)
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise DicvdError(f"organised_cloud: expected an (H, W, 3) array, got shape {xyz.shape}")
    if T_world_cloud is not None:
        T = np.asarray(T_world_cloud, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DicvdError(f"organised_cloud: sample {sample}: T_world_cloud must be a finite 4 x 4 matrix")
        xyz = _to_world(xyz, T)
    else:
        xyz = np.array(xyz, dtype=np.float64)
    valid = np.isfinite(xyz[..., 0]) & np.isfinite(xyz[..., 1]) & np.isfinite(xyz[..., 2])
    H, W = valid.shape
    n_valid = int(valid.sum())
    rows, cols = valid.any(axis=1), valid.any(axis=0)
    if n_valid < 3 or rows.sum() < 2 or cols.sum() < 2:
        raise DicvdError(f"organised_cloud: sample {sample}: {n_valid} valid points, too few for the "
                         "row/column model of eqs 7.8-7.9")
    xyz[~valid] = np.nan
    # eqs 7.8-7.9: x, y as planes in (i, j), least squares over the valid points of a sub-grid
    # (~20k points: the plane's 6 numbers do not need more)
    k = max(1, int(np.sqrt(n_valid / 20000)))
    sv = valid[::k, ::k]
    if sv.sum() < 3 or not (sv.any(axis=1).sum() >= 2 and sv.any(axis=0).sum() >= 2):
        k, sv = 1, valid
    ii, jj = np.nonzero(sv)
    ii, jj = ii * k, jj * k
    A = np.column_stack([np.ones(ii.size), ii, jj]).astype(np.float64)
    coef, *_ = np.linalg.lstsq(A, xyz[ii, jj, :2], rcond=None)
    origin = coef[0]
    steps = coef[1:].T                      # [[x_i, x_j], [y_i, y_j]]
    det = float(np.linalg.det(steps))
    scale = float(np.abs(steps).max())
    if not (scale > 0 and abs(det) > 1e-9 * scale ** 2):
        raise DicvdError(f"organised_cloud: sample {sample}: the cloud's rows and columns do not span the "
                         "ground plane (degenerate index steps)")
    inv = np.linalg.inv(steps)
    ia, ja = np.arange(H, dtype=np.float64)[:, None], np.arange(W, dtype=np.float64)[None, :]
    lookup = np.empty((H, W, 2))
    lookup[..., 0] = origin[0] + steps[0, 0] * ia + steps[0, 1] * ja
    lookup[..., 1] = origin[1] + steps[1, 0] * ia + steps[1, 1] * ja
    # invalid points: the plane plus the residual (point - plane) of the nearest valid point, which
    # follows the perspective and relief the plane leaves out (a hole then costs no index error)
    resid = np.where(valid[..., None], xyz[..., :2] - lookup, 0.0)
    if n_valid < H * W:
        from scipy import ndimage
        ni, nj = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
        resid = resid[ni, nj]
    lookup += resid
    # The window (eqs 7.12-7.13 with the offset set to R): index extent of a circle of radius R is
    # R * |row of the inverse step matrix|. Local steps (perspective, relief) differ from the fitted
    # ones, so the largest local inverse over the cloud is used (forward differences; NaN next to
    # invalid points: left out).
    with np.errstate(invalid="ignore", divide="ignore"):
        x, y = xyz[..., 0], xyz[..., 1]
        dxi, dxj = x[1:, :-1] - x[:-1, :-1], x[:-1, 1:] - x[:-1, :-1]
        dyi, dyj = y[1:, :-1] - y[:-1, :-1], y[:-1, 1:] - y[:-1, :-1]
        detl = np.abs(dxi * dyj - dxj * dyi)
        ri = np.hypot(dyj, dxj) / detl       # rows of the local inverse [[dyj, -dxj], [-dyi, dxi]] / det
        rj = np.hypot(dyi, dxi) / detl
    boundary = _boundary(valid)
    g_ri, g_rj = float(np.hypot(*inv[0])), float(np.hypot(*inv[1]))
    ok = np.isfinite(ri) & np.isfinite(rj)
    # a few wild points (stereo outliers) must not blow the window up: at most 4x the fitted one
    w_ri = min(float(np.max(ri[ok])) if ok.any() else g_ri, 4 * g_ri)
    w_rj = min(float(np.max(rj[ok])) if ok.any() else g_rj, 4 * g_rj)
    w_ri, w_rj = max(w_ri, g_ri), max(w_rj, g_rj)
    vx, vy = xyz[..., 0][valid], xyz[..., 1][valid]
    return Cloud(xyz, origin, steps, inv, lookup,
                 (float(vx.min()), float(vy.min()), float(vx.max()), float(vy.max())),
                 (w_ri, w_rj), xyz[boundary], n_valid, int(sample))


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
                    w = d2 ** (-half_p)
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
