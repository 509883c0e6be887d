"""Numba kernels of the simulator: ray / height-raster intersection in one pass per ray.

Hand-written: no library intersects millions of rays with a height *raster* (a bilinear
surface sampled on a grid) -- ray tracers want triangle meshes or analytic surfaces, and a
mesh of the raster (two triangles per cell) would not be the surface the texture, shading and
truth are computed on. The kernel keeps the exact surface of the numpy paths: h(x, y) as
``cv2.remap(grid, u, v, INTER_LINEAR, BORDER_REPLICATE)`` computes it -- coordinates rounded to
1/32 of a cell, float32 bilinear weights from the same table, the same sum order -- so the
numba, fixed-point and march intersections agree to their tolerances and the truth depth is
the depth of the rendered samples.

Per ray, f(t) = c_z + t d_z - h(c + t d) (here in depth units: g = f / -d_z = T(t) - t):

1. skip whole blocks of ``B`` x ``B`` cells, then single cells, while the ray leaves them above
   their dilated maximum height (a remapped height is a convex combination of the 2 x 2 grid
   values around the rounded coordinate, so it never exceeds that maximum): certified empty;
2. inside a cell that may hold the hit, step by the slope bound of the cell's bilinear patch
   (the directional derivative along the ray is bilinear in the cell, so the corner edge
   differences bound it) less the 1/32-cell rounding margin: certified no crossing before the
   next point. Near the surface (residual below that margin) a fixed-point step is taken;
3. once g changes sign, refine the bracket with fixed-point steps (exact inside one 1/32-cell
   tile of the remapped surface, where h is constant) safeguarded by secant and bisection, to
   ``tol`` (1e-3 mm of depth).

Rays that leave the raster or need too many steps are reported (``ok`` False) for the numpy
march. Everything is sequential per ray (no parallel reductions): results are deterministic.
Nothing is compiled at import; the first call compiles (``cache=True`` keeps the machine code
on disk for later processes).
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["intersect_raster", "raster_bounds", "remap_linear", "compile_kernels"]

_TAB = 32  # cv2 INTER_TAB_SIZE


def _weight_table() -> np.ndarray:
    """cv2's float bilinear weight table (initInterTab2D, INTER_LINEAR): (32 * 32, 4) float32."""
    x = (np.arange(_TAB, dtype=np.float32) * np.float32(1.0 / _TAB)).astype(np.float32)
    vx = np.stack([np.float32(1.0) - x, x], axis=1).astype(np.float32)  # (32, 2)
    tab = np.empty((_TAB, _TAB, 4), np.float32)
    for i in range(_TAB):        # fy index
        for j in range(_TAB):    # fx index
            for k1 in range(2):
                for k2 in range(2):
                    tab[i, j, k1 * 2 + k2] = np.float32(vx[i, k1] * vx[j, k2])
    return tab.reshape(_TAB * _TAB, 4)


WTAB = _weight_table()


@njit(cache=True, nogil=True, fastmath=False)
def _h(grid, wtab, mu, mv):
    """Height at float32 map coordinates, as cv2.remap INTER_LINEAR / BORDER_REPLICATE."""
    ny, nx = grid.shape
    X = np.int64(np.rint(mu * np.float32(32.0)))
    Y = np.int64(np.rint(mv * np.float32(32.0)))
    sx = X >> 5
    sy = Y >> 5
    k = (Y & 31) * 32 + (X & 31)
    x0 = min(max(sx, 0), nx - 1)
    x1 = min(max(sx + 1, 0), nx - 1)
    y0 = min(max(sy, 0), ny - 1)
    y1 = min(max(sy + 1, 0), ny - 1)
    return (grid[y0, x0] * wtab[k, 0] + grid[y0, x1] * wtab[k, 1] + grid[y1, x0] * wtab[k, 2]
            + grid[y1, x1] * wtab[k, 3])


@njit(cache=True, nogil=True, fastmath=False)
def _g(grid, wtab, t, dxs, dys, ou, ov, cz, inv):
    """Residual T(t) - t = (c_z - h(t)) / -d_z - t, h looked up exactly as the numpy paths do."""
    t32 = np.float32(t)
    mu = t32 * dxs + ou
    mv = t32 * dys + ov
    h = _h(grid, wtab, mu, mv)
    return (np.float64(cz) - np.float64(h)) * np.float64(inv) - t


@njit(cache=True, nogil=True, fastmath=False)
def remap_linear(grid, wtab, mu, mv):
    """cv2.remap(grid, mu, mv, INTER_LINEAR, BORDER_REPLICATE) for 1-D float32 maps (tests)."""
    out = np.empty(mu.shape[0], np.float32)
    for i in range(mu.shape[0]):
        out[i] = _h(grid, wtab, mu[i], mv[i])
    return out


@njit(cache=True, nogil=True, fastmath=False)
def raster_bounds(grid, B):
    """(cell max, block max): per cell the max of the 4 x 4 grid values around it (the cell's
    corners and its neighbours', so coordinates rounded into a neighbouring cell are covered);
    per block of B x B cells the max of its cells'."""
    ny, nx = grid.shape
    cm = np.empty((ny, nx), np.float32)
    for j in range(ny):
        for i in range(nx):
            m = grid[j, i]
            for jj in range(max(j - 1, 0), min(j + 3, ny)):
                for ii in range(max(i - 1, 0), min(i + 3, nx)):
                    if grid[jj, ii] > m:
                        m = grid[jj, ii]
            cm[j, i] = m
    nby = (ny + B - 1) // B
    nbx = (nx + B - 1) // B
    bm = np.full((nby, nbx), -np.inf, np.float32)
    for j in range(ny):
        for i in range(nx):
            if cm[j, i] > bm[j // B, i // B]:
                bm[j // B, i // B] = cm[j, i]
    return cm, bm


@njit(cache=True, nogil=True, fastmath=False)
def _exit(u, du, lo, hi):
    """Ray parameter (from the current point) where u + s du leaves [lo, hi)."""
    if du > 0:
        return (hi - u) / du
    if du < 0:
        return (lo - u) / du
    return np.inf


@njit(cache=True, nogil=True, fastmath=False)
def intersect_raster(grid, wtab, cmax, bmax, B, dxs, dys, inv, t_a, t_b, ou, ov, cz, tol, max_steps, t_out,
                     status):
    """First crossing of every ray (2-D float32 arrays of one shape); fills t_out (float32) and
    status (uint8: 0 ok, 1 left the raster, 2 too many steps). Returns (rays not ok, total steps).

    The rays advance in waves -- one step of every unfinished ray per pass -- rather than one ray
    to its end after the other: a ray's steps depend on each other (a lookup needs the previous
    step's result), rays do not, so interleaving them keeps the processor busy instead of
    waiting on each lookup. The result of a ray does not depend on the order.
    """
    H, W = dxs.shape
    n = H * W
    ny, nx = grid.shape
    nby, nbx = bmax.shape
    fdx = dxs.ravel()
    fdy = dys.ravel()
    finv = inv.ravel()
    ftb = t_b.ravel()
    fta = t_a.ravel()
    tt = np.empty(n, np.float64)      # current point (march) / upper end of the bracket (refine)
    glo = np.empty(n, np.float64)     # g at the point known to be above (-1: certified by a skip)
    hi = np.empty(n, np.float64)
    ghi = np.empty(n, np.float64)
    phase = np.zeros(n, np.uint8)     # 0 march, 1 refine
    kref = np.zeros(n, np.int32)
    lo = np.empty(n, np.float64)
    active = np.empty(n, np.int64)
    for k in range(n):
        tt[k] = fta[k]
        lo[k] = fta[k]
        glo[k] = -1.0
        active[k] = k
    out = t_out.ravel()
    st = status.ravel()
    zc = np.float64(cz)
    u0 = np.float64(ou)
    v0 = np.float64(ov)
    step_tol = 0.5 * tol
    n_active = n
    steps = 0
    bad = 0
    for _pass in range(max_steps + 64):
        if n_active == 0:
            break
        m = 0
        for a in range(n_active):
            k = active[a]
            dx32 = fdx[k]
            dy32 = fdy[k]
            iv = np.float64(finv[k])
            keep = True
            if phase[k] == 1:
                # ---- refine the bracket [lo, hi]: fixed point, secant, bisection
                l = lo[k]
                h_ = hi[k]
                gl = glo[k]
                gh = ghi[k]
                kk = kref[k]
                if h_ - l <= tol or kk >= 60:
                    out[k] = np.float32(min(l + gl, h_))
                    st[k] = 0
                    keep = False
                else:
                    if kk % 4 == 3:
                        tn = 0.5 * (l + h_)
                    else:
                        tn = l + gl
                        if not (l < tn < h_):
                            den = gl - gh
                            tn = l + gl * (h_ - l) / den if den > 0 else 0.5 * (l + h_)
                            if not (l < tn < h_):
                                tn = 0.5 * (l + h_)
                    gn = _g(grid, wtab, tn, dx32, dy32, ou, ov, cz, finv[k])
                    kref[k] = kk + 1
                    if gn > 0:
                        lo[k] = tn
                        glo[k] = gn
                        if gn <= 1e-7:
                            out[k] = np.float32(tn)
                            st[k] = 0
                            keep = False
                    elif gn < 0:
                        hi[k] = tn
                        ghi[k] = gn
                    else:
                        out[k] = np.float32(tn)
                        st[k] = 0
                        keep = False
            else:
                # ---- march: skip empty blocks / cells, or one slope-bounded step
                steps += 1
                du = np.float64(dx32)
                dv = np.float64(dy32)
                tb = np.float64(ftb[k])
                t = tt[k]
                if t >= tb:
                    t = tb
                u = u0 + t * du
                v = v0 + t * dv
                fi = np.floor(u)
                fj = np.floor(v)
                if fi < 0 or fj < 0 or fi > nx - 2 or fj > ny - 2 or _pass >= max_steps:
                    out[k] = np.float32(t)
                    st[k] = 1 if _pass < max_steps else 2
                    bad += 1
                    keep = False
                else:
                    ci = np.int64(fi)
                    cj = np.int64(fj)
                    bi = ci // B
                    bj = cj // B
                    s = min(_exit(u, du, bi * B, bi * B + B), _exit(v, dv, bj * B, bj * B + B))
                    if (zc - bmax[bj, bi]) * iv > t + s and t + s < tb:
                        tt[k] = t + s + 1e-6
                        glo[k] = -1.0
                    else:
                        s = min(_exit(u, du, fi, fi + 1.0), _exit(v, dv, fj, fj + 1.0))
                        t_exit = t + s
                        if (zc - cmax[cj, ci]) * iv > t_exit and t_exit < tb:
                            tt[k] = t_exit + 1e-6
                            glo[k] = -1.0
                        else:
                            g = _g(grid, wtab, t, dx32, dy32, ou, ov, cz, finv[k])
                            if g <= 0:
                                if glo[k] < 0:       # right at the end of a certified skip: the hit is here
                                    out[k] = np.float32(t)
                                    st[k] = 0
                                    keep = False
                                else:
                                    hi[k] = t
                                    ghi[k] = g
                                    phase[k] = 1
                            elif g <= 1e-7:
                                out[k] = np.float32(t)
                                st[k] = 0
                                keep = False
                            else:
                                lo[k] = t
                                glo[k] = g
                                g00 = np.float64(grid[cj, ci])
                                g01 = np.float64(grid[cj, ci + 1])
                                g10 = np.float64(grid[cj + 1, ci])
                                g11 = np.float64(grid[cj + 1, ci + 1])
                                ex0 = g01 - g00
                                ex1 = g11 - g10
                                ey0 = g10 - g00
                                ey1 = g11 - g01
                                # slope bound of the cell's patch along the ray (height per unit t)
                                rise = max(ex0 * du, ex1 * du) + max(ey0 * dv, ey1 * dv)
                                # rounding to 1/32 cell moves a lookup by up to 1/64 cell per axis (both
                                # ends: 1/32), with headroom for float32 coordinates and the neighbours
                                qm = (max(abs(ex0), abs(ex1)) + max(abs(ey0), abs(ey1))) * (iv / 24.0)
                                rate = 1.0 + iv * rise
                                d = (g - qm) / rate if rate > 1e-9 else np.inf
                                # inside the rounding margin: a fixed-point step, at most the margin
                                d = max(d, min(g, 0.5 * qm + step_tol), 1e-3 * tol)
                                tt[k] = t_exit + 1e-6 if d >= s else t + d
            if keep:
                active[m] = k
                m += 1
        n_active = m
    return bad, steps


def compile_kernels() -> float:
    """Compile (or load from the on-disk cache) the kernels now; returns the seconds it took."""
    import time

    t0 = time.perf_counter()
    g = np.zeros((8, 8), np.float32)
    cm, bm = raster_bounds(g, 4)
    one = np.ones((1, 1), np.float32)
    t = np.zeros((1, 1), np.float32)
    st = np.zeros((1, 1), np.uint8)
    intersect_raster(g, WTAB, cm, bm, 4, one * 0, one * 0, one, one * 1, one * 2, np.float32(4), np.float32(4),
                     np.float32(1.5), 1e-3, 100, t, st)
    remap_linear(g, WTAB, np.zeros(1, np.float32), np.zeros(1, np.float32))
    return time.perf_counter() - t0
