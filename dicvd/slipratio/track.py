"""Tracking at the contact patch: key points in a window around the tyre-road contact line,
matched into the next frame (thesis section 6.2, figure 6.1).

Two trackers, the same output:

* ``lk`` (default): Shi-Tomasi corners in the window, pyramidal Lucas-Kanade seeded with the
  predicted motion of the road (the previous pair's road homography) and of the tread (a
  homography fitted to the previous pair's tread matches); each point keeps the hypothesis
  that converged with the smaller LK error. Plain LK failed in the thesis on the large tread
  motion; seeding removes that motion before LK's small-motion assumption applies. A pair
  without a prediction (the first one, or after a pair that lost the road) starts with SIFT.
* ``sift``: the thesis' tracker: SIFT key points in the window matched into a band of the next
  frame (brute force, Lowe's ratio test, cross-checked).

Per pair the tracker also fits the road homography from a road-only region below the window
(RANSAC) and finds the visible tyre-road boundary: frame k+1 warped back onto frame k by the road
homography matches frame k on the road and nowhere else, so the residual's lowest row above the
road is the contact line (``edge_row_px``). The window follows that row (smoothed), so an equal
share of tyre and road stays in it as the rolling radius changes (eq. 6.8).

Examples
--------
>>> pairs, matches = track_run(frames, t_s, K, dist, Window(contact_row_px=274))   # doctest: +SKIP
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import warnings

import cv2
import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.params import coerce_fields, param
from dicvd.slipratio.geometry import distort_px, predict_tread, road_points_mm, tread_rotation, undistort_px

__all__ = ["Window", "TrackParams", "track_run", "track_pair", "edge_row"]

METHODS = ("lk", "sift")


@dataclass(frozen=True)
class Window:
    """Where the contact line is in the image (the spec's ``measurements.slip_ratio.window``).

    ``column_px``: the image column the contact row is measured in (NaN: the principal point's);
    ``contact_row_px``: the first frame's contact row (required: the tracker follows it from there);
    the tracking window spans ``above_px`` / ``below_px`` rows around the contact row and
    ``half_width_px`` columns either side (the tread part, above the contact row, may span other
    columns: ``tyre_x0_px`` to ``tyre_x1_px``, where the tread is seen); the road-only region (for the road homography) spans
    ``road_rows_px`` from ``road_gap_px`` below the contact row, ``road_half_width_px`` wide.
    """

    column_px: float = param(float("nan"), ge=0, le=65535, nan="the principal point's column")
    contact_row_px: float = param(float("nan"), ge=0, le=65535, nan="not given: the track stage refuses")
    half_width_px: int = param(60, ge=8, le=4096)
    above_px: int = param(160, ge=4, le=4096)
    below_px: int = param(40, ge=4, le=4096)
    road_gap_px: int = param(30, ge=0, le=4096)
    road_rows_px: int = param(80, ge=8, le=4096)
    road_half_width_px: int = param(150, ge=8, le=4096)
    tyre_x0_px: float = param(float("nan"), ge=0, le=65535, nan="column_px - half_width_px")
    tyre_x1_px: float = param(float("nan"), ge=0, le=65535, nan="column_px + half_width_px")

    def __post_init__(self):
        coerce_fields(self)


@dataclass(frozen=True)
class TrackParams:
    """Tracker settings (``--set 'track_contact.method=sift'``)."""

    method: str = param("lk", choices=METHODS)
    max_points: int = param(150, ge=8, le=5000)          # corners on the tyre, above the contact row
    max_road_points: int = param(120, ge=8, le=5000)      # corners in the road region
    min_distance_px: float = param(4.0, gt=0, le=100)
    lk_win_px: int = param(15, ge=5, le=101, odd=True)
    lk_levels: int = param(1, ge=0, le=8)                # after the predicted warp only a small motion is left
    lk_max_error: float = param(20.0, gt=0, le=255)      # mean absolute patch difference after LK
    seed_tol_px: float = param(12.0, gt=0, le=500)       # LK may move a point this far from its prediction
    sift_ratio: float = param(0.8, gt=0, lt=1)
    max_motion_px: float = param(200.0, gt=0, le=5000)   # search band of SIFT in the next frame
    max_off_px: float = param(40.0, gt=0, le=5000)       # reject matches this far off the road/tread motion
    homography_px: float = param(1.0, gt=0, le=50)       # road homography RANSAC threshold
    edge_band_px: int = param(20, ge=0, le=200)           # columns either side of column_px for the edge row
    edge_search_px: int = param(20, ge=2, le=1000)       # the edge is searched this far above the window's row
    edge_factor: float = param(3.0, gt=1, le=100)        # residual above road level x this is off the road
    edge_min_level: float = param(6.0, gt=0, le=255)     # ... and at least this (grey levels)
    follow: float = param(0.5, gt=0, le=1)               # window update rate c of eq. 6.8
    min_motion_px: float = param(25.0, ge=0, le=5000)    # a pair spans frames until the road moves this much
    max_brightness_change: float = param(0.25, gt=0, le=10)   # road this much brighter/darker has changed
    max_changed_share: float = param(0.1, gt=0, le=1)    # more of the road changed: the pair is flagged
    min_contrast: float = param(4.0, ge=0, le=255)       # grey-level deviation around the contact line, at least
    max_step: int = param(8, ge=1, le=1000)              # ... at most this many frames

    def __post_init__(self):
        coerce_fields(self)


def _gray(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:   # 16-bit frames: the top 8 bits carry the texture
        img = (img.astype(np.float32) * (255.0 / max(float(img.max()), 1.0))).astype(np.uint8)
    return img


def _box(img, r0, r1, c0, c1):
    h, w = img.shape[:2]
    r0, r1 = int(max(0, np.floor(r0))), int(min(h, np.ceil(r1)))
    c0, c1 = int(max(0, np.floor(c0))), int(min(w, np.ceil(c1)))
    return r0, r1, c0, c1


def _patch_mean(img, pts, size: int = 5):
    """Mean grey level of a ``size`` x ``size`` patch at each point (bilinear)."""
    r0, r1 = int(max(0, np.floor(pts[:, 1].min()) - size)), int(min(img.shape[0], np.ceil(pts[:, 1].max()) + size + 1))
    c0, c1 = int(max(0, np.floor(pts[:, 0].min()) - size)), int(min(img.shape[1], np.ceil(pts[:, 0].max()) + size + 1))
    sub = cv2.blur(img[r0:r1, c0:c1].astype(np.float32), (size, size))
    m = (pts - [c0, r0]).astype(np.float32).reshape(-1, 1, 2)
    return cv2.remap(sub, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).ravel()


def _corners(img, box, n, min_distance_px):
    """Shi-Tomasi corners in a box (computed on the box alone: on the whole frame with a mask the
    detector still scores every pixel)."""
    r0, r1, c0, c1 = box
    if r1 - r0 < 8 or c1 - c0 < 8:
        return np.zeros((0, 2))
    pts = cv2.goodFeaturesToTrack(np.ascontiguousarray(img[r0:r1, c0:c1]), n, 0.01, min_distance_px, blockSize=5)
    return np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(float) + [c0, r0]


def _union(a, b):
    return (min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3]))


def _mask(shape, boxes):
    m = np.zeros(shape, np.uint8)
    for r0, r1, c0, c1 in boxes:
        if r1 > r0 and c1 > c0:
            m[r0:r1, c0:c1] = 255
    return m


def _apply_h(H, pts):
    if len(pts) == 0:
        return pts.reshape(0, 2)
    return cv2.perspectiveTransform(pts.reshape(-1, 1, 2).astype(np.float64), H).reshape(-1, 2)


_SIFT = None


def _sift():
    global _SIFT
    if _SIFT is None:
        _SIFT = cv2.SIFT_create()
    return _SIFT


def _sift_matches(a, b, mask_a, mask_b, ratio):
    s = _sift()
    ka, da = s.detectAndCompute(a, mask_a)
    kb, db = s.detectAndCompute(b, mask_b)
    if da is None or db is None or len(ka) < 2 or len(kb) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(da, db, k=2)
    back = {m[0].queryIdx: m[0].trainIdx for m in bf.knnMatch(db, da, k=1) if m}
    p0, p1 = [], []
    for m in fwd:
        if len(m) == 2 and m[0].distance < ratio * m[1].distance and back.get(m[0].trainIdx) == m[0].queryIdx:
            p0.append(ka[m[0].queryIdx].pt)
            p1.append(kb[m[0].trainIdx].pt)
    return np.array(p0, float).reshape(-1, 2), np.array(p1, float).reshape(-1, 2)


def edge_row(a, b, H, column_px, r0, r1, band_px, factor, min_level, mapping=None, step_rows=6) -> float:
    """The visible tyre-road boundary row in column ``column_px`` between rows ``r0`` and ``r1``.

    Frame ``b`` warped back by the road homography ``H`` (a -> b; or ``mapping``, raw pixels of a
    -> raw pixels of b, for a homography of undistorted points) agrees with ``a`` on the road
    only; the boundary is the strongest step of the residual's row profile from the tyre above to
    the road below, to the pixel boundary between the two rows. NaN when
    the residual never rises (textureless tread, no tyre in the window) or the window's bottom is
    not road.
    """
    h, w = a.shape
    r0, r1 = int(max(0, np.floor(r0))), int(min(h - 1, np.ceil(r1)))
    c0, c1 = int(max(0, round(column_px) - band_px)), int(min(w - 1, round(column_px) + band_px))
    if r1 - r0 < 6 or c1 < c0:
        return float("nan")
    vv, uu = np.mgrid[r0:r1 + 1, c0:c1 + 1].astype(np.float32)
    pts = np.dstack([uu, vv]).reshape(-1, 2).astype(np.float64)

    def residual(f):
        q = f(pts).reshape(uu.shape + (2,))
        q = np.where(np.isfinite(q), q, -1.0)
        warped = cv2.remap(b, q[..., 0].astype(np.float32), q[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        inside = (q[..., 0] >= 0) & (q[..., 0] <= w - 1) & (q[..., 1] >= 0) & (q[..., 1] <= h - 1)
        r = np.abs(a[r0:r1 + 1, c0:c1 + 1].astype(np.float32) - warped.astype(np.float32))
        return np.where(inside, r, np.nan)

    res = residual(mapping if mapping is not None else (lambda u: _apply_h(H, u)))
    n_road = max(3, (r1 - r0) // 5)
    if not np.isfinite(res[-n_road:]).any():
        return float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # rows wholly outside frame b are NaN
        prof = np.nanmean(res, axis=1)        # one value per row
        base = np.nanmedian(prof[-n_road:])
    if not np.isfinite(base):
        return float("nan")
    # the boundary is the strongest step from tyre (residual high over the rows above) to road
    # (low below): medians over ``step_rows`` rows either side are robust to the tread's
    # low-contrast rows (grooves) and to a road row's noise; it must exceed the road's level x
    # ``factor`` (and ``min_level``), else no tyre is seen above the road (textureless tread)
    L = step_rows
    n = len(prof) - n_road + 1 - L          # candidate first-road rows L .. len - n_road
    if n <= 0:
        return float("nan")
    win = np.lib.stride_tricks.sliding_window_view(prof, L)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(win, axis=1)      # med[i]: rows i .. i+L-1
    score = med[:n] - med[L:L + n]            # above rows bb-L..bb-1 minus below bb..bb+L-1, bb = i + L
    score = np.where(np.isfinite(score), score, -np.inf)
    i = int(np.argmax(score))
    best, b_best = float(score[i]), i + L
    if b_best < 0 or not best > max((factor - 1.0) * base, min_level):
        return float("nan")
    return float(r0 + b_best - 0.5)     # between the last tyre row and the first road row


@dataclass
class _State:
    row_px: float                       # smoothed contact row: where the window sits
    H_road: np.ndarray | None = None    # previous pair's road homography (raw pixels)
    R_mm: float = float("nan")          # tread radius and wheel turn of the previous pair (tread prediction)
    dtheta_rad: float = float("nan")
    span: int = 1                       # frames between the paired frames the predictions are for


@dataclass(frozen=True)
class _Geometry:
    """What the tread prediction needs: the calibration and the contact camera's mount."""

    K: np.ndarray
    dist: np.ndarray | None
    mount: object = None
    tyre_radius_mm: float = float("nan")


def _tread_guess(p0_raw, geo: _Geometry, R_mm, dtheta):
    g = predict_tread(undistort_px(p0_raw, geo.K, geo.dist), geo.K, geo.mount, R_mm, dtheta)
    ok = np.isfinite(g).all(axis=1)
    out = np.full_like(p0_raw, np.nan)
    if ok.any():
        out[ok] = distort_px(g[ok], geo.K, geo.dist)
    return out


def _warped_lk(a, b, p0, mapping, box, p: TrackParams, grid_px: int = 8):
    """LK between frame ``a`` and frame ``b`` warped into ``a``'s geometry by the predicted motion.

    ``mapping`` (raw px of a -> raw px of b) is evaluated on a ``grid_px`` grid over ``box`` and
    interpolated (it is smooth); ``b`` resampled through it looks like ``a`` up to the
    prediction's error, scale and foreshortening included, so LK only finds the small residual
    (translation-only LK fails on the tread's large rotation and change of scale between frames).
    Returns (p1 = mapping(p0 + residual), ok, err).
    """
    r0, r1, c0, c1 = box
    pad = p.lk_win_px
    r0, r1, c0, c1 = max(0, r0 - pad), min(a.shape[0], r1 + pad), max(0, c0 - pad), min(a.shape[1], c1 + pad)
    ys = np.arange(r0, r1 + grid_px, grid_px, dtype=float)
    xs = np.arange(c0, c1 + grid_px, grid_px, dtype=float)
    gx, gy = np.meshgrid(xs, ys)
    m = mapping(np.column_stack([gx.ravel(), gy.ravel()])).reshape(gy.shape + (2,))
    m = np.where(np.isfinite(m), m, -1e4).astype(np.float32)
    vv, uu = np.mgrid[r0:r1, c0:c1].astype(np.float32)
    fx, fy = (uu - c0) / grid_px, (vv - r0) / grid_px
    mx = cv2.remap(m[..., 0], fx, fy, cv2.INTER_LINEAR)
    my = cv2.remap(m[..., 1], fx, fy, cv2.INTER_LINEAR)
    warped = cv2.remap(b, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 0.01)
    off = np.array([c0, r0], float)    # LK on the box only: its pyramids cost a fraction of the frame's
    q, st, err = cv2.calcOpticalFlowPyrLK(np.ascontiguousarray(a[r0:r1, c0:c1]), warped,
                                         (p0 - off).astype(np.float32).reshape(-1, 1, 2), None,
                                         winSize=(p.lk_win_px, p.lk_win_px), maxLevel=p.lk_levels, criteria=crit)
    q = q.reshape(-1, 2).astype(float) + off
    p1 = mapping(q)
    ok = (st.ravel() == 1) & (err.ravel() < p.lk_max_error) & (np.linalg.norm(q - p0, axis=1) < p.seed_tol_px)
    ok &= np.isfinite(p1).all(axis=1)
    return p1, ok, np.where(ok, err.ravel(), np.inf)


def _road_map(Hu, geo: _Geometry):
    """Raw pixels of frame k -> raw pixels of frame k+1 through the road homography ``Hu`` of
    undistorted points (a homography of raw pixels cannot follow the lens distortion)."""
    def f(u):
        q = _apply_h(Hu, undistort_px(u, geo.K, geo.dist))
        return distort_px(q, geo.K, geo.dist)
    return f


def _road_turn(p0, p1, geo: _Geometry, R_mm: float) -> float:
    """The wheel turn that rolls the tread as far as the road moved (no slip): the first prediction."""
    P0 = road_points_mm(undistort_px(p0, geo.K, geo.dist), geo.K, None, geo.mount)
    P1 = road_points_mm(undistort_px(p1, geo.K, geo.dist), geo.K, None, geo.mount)
    d = np.nanmedian(P1 - P0, axis=0)
    return float(-d[0] / R_mm) if np.all(np.isfinite(d)) else float("nan")


def track_pair(a, b, state: _State, col: float, window: Window, p: TrackParams, geo: _Geometry):
    """Matches of one frame pair (raw pixels) with their region, the road homography and the edge row."""
    rc = state.row_px
    win = _box(a, rc - window.above_px, rc + window.below_px, col - window.half_width_px, col + window.half_width_px)
    road = _box(a, rc + window.road_gap_px, rc + window.road_gap_px + window.road_rows_px,
                col - window.road_half_width_px, col + window.road_half_width_px)
    out = {"reason": "", "tread_fit": None}
    # corners above and below the contact row on their own budgets: the road's texture is
    # stronger than the tread's and would take them all
    tx0 = window.tyre_x0_px if np.isfinite(window.tyre_x0_px) else col - window.half_width_px
    tx1 = window.tyre_x1_px if np.isfinite(window.tyre_x1_px) else col + window.half_width_px
    up = _box(a, rc - window.above_px, rc, tx0, tx1)
    down = (int(min(win[1], np.ceil(rc))), win[1], win[2], win[3])
    pw_up = _corners(a, up, p.max_points, p.min_distance_px)
    pw = np.vstack([pw_up, _corners(a, down, max(8, p.max_points // 4), p.min_distance_px)])
    n_up = len(pw_up)
    pr = _corners(a, road, p.max_road_points, p.min_distance_px)
    lk = p.method == "lk"
    if lk and state.H_road is not None:
        # the road's prediction for the contact band and the road region; the tread's (below) for
        # the corners above the line
        p0 = np.vstack([pw, pr])
        region = np.r_[np.zeros(len(pw), int), np.ones(len(pr), int)]
        p1, ok, err = p0.copy(), np.zeros(len(p0), bool), np.full(len(p0), np.inf)
        if len(p0) > n_up:
            p1[n_up:], ok[n_up:], err[n_up:] = _warped_lk(a, b, p0[n_up:], _road_map(state.H_road, geo),
                                                          _union(down, road), p)
    else:
        # no road prediction yet (first pair, a lost road), or the thesis' tracker: SIFT
        band = _box(b, rc - window.above_px - p.max_motion_px, rc + window.road_gap_px + window.road_rows_px
                    + p.max_motion_px, col - window.road_half_width_px - p.max_motion_px,
                    col + window.road_half_width_px + p.max_motion_px)
        p0, p1 = _sift_matches(a, b, _mask(a.shape, [win, road, up]), _mask(b.shape, [band]), p.sift_ratio)
        r0, r1, c0, c1 = road
        region = ((p0[:, 1] >= r0) & (p0[:, 1] < r1) & (p0[:, 0] >= c0) & (p0[:, 0] < c1)).astype(int)
        in_win = np.zeros(len(p0), bool)
        for bx in (win, up):
            in_win |= (p0[:, 1] >= bx[0]) & (p0[:, 1] < bx[1]) & (p0[:, 0] >= bx[2]) & (p0[:, 0] < bx[3])
        keep = in_win | (region == 1)
        p0, p1, region = p0[keep], p1[keep], region[keep]
        ok = np.ones(len(p0), bool)
        err = np.zeros(len(p0))
    # road homography from the road-only region
    H = None
    rm = (region == 1) & ok
    if rm.sum() >= 8:
        H, inl = cv2.findHomography(undistort_px(p0[rm], geo.K, geo.dist), undistort_px(p1[rm], geo.K, geo.dist),
                                    cv2.RANSAC, p.homography_px, maxIters=500)
        if H is not None and inl.sum() < 8:
            H = None
    if H is None:
        out["reason"] = f"no road homography ({int(rm.sum())} road matches)"
        state.H_road = None
        state.dtheta_rad = float("nan")
        return p0[ok], p1[ok], region[ok], None, float("nan"), out
    # the tread: LK seeded with the wheel's turn predicted on the tread cylinder (the previous
    # pair's, or the road's motion rolled without slip at the first pair)
    if lk and geo.mount is not None:
        R = state.R_mm if np.isfinite(state.R_mm) else geo.tyre_radius_mm
        dth = state.dtheta_rad
        if not np.isfinite(dth) and np.isfinite(R):
            dth = _road_turn(p0[rm], p1[rm], geo, R)
        if np.isfinite(R) and np.isfinite(dth) and len(pw):
            if len(p0) and (region == 0).sum() != len(pw):   # the SIFT start: track the window's corners too
                p0, p1, region = np.vstack([p0, pw]), np.vstack([p1, pw]), np.r_[region, np.zeros(len(pw), int)]
                ok, err = np.r_[ok, np.zeros(len(pw), bool)], np.r_[err, np.full(len(pw), np.inf)]
            iw = np.nonzero(region == 0)[0][-len(pw):][:n_up]     # the corners above the line
            g = _tread_guess(p0[iw], geo, R, dth)
            fin = np.isfinite(g).all(axis=1)
            if fin.any():
                q, okt, et = _warped_lk(a, b, p0[iw][fin], lambda u: _tread_guess(u, geo, R, dth), up, p)
                j = iw[fin]
                better = et < err[j]
                p1[j[better]] = q[better]
                err[j[better]] = et[better]
                ok[j[better]] = True
                tread = j[better]
                if len(tread) >= 6:
                    tread = tread[np.linspace(0, len(tread) - 1, min(len(tread), 40)).astype(int)]  # a prediction only
                    fit = tread_rotation(undistort_px(p0[tread], geo.K, geo.dist),
                                         undistort_px(p1[tread], geo.K, geo.dist), geo.K, geo.mount, R, dth)
                    if fit is not None and fit[2].sum() >= 6:
                        state.R_mm, state.dtheta_rad = fit[0], fit[1]
                        out["tread_fit"] = fit
    p0, p1, region = p0[ok], p1[ok], region[ok]
    # the thesis' first outlier test, for any camera: a match far off the road's motion and the
    # tread's predicted one is a mismatch (the thesis' camera saw horizontal motion, so it
    # rejected large vertical motion)
    fwd = _road_map(H, geo)
    off = np.linalg.norm(fwd(p0) - p1, axis=1)
    if geo.mount is not None and np.isfinite(state.R_mm) and np.isfinite(state.dtheta_rad) and len(p0):
        g = _tread_guess(p0, geo, state.R_mm, state.dtheta_rad)
        off = np.fmin(off, np.linalg.norm(g - p1, axis=1))
    keep = off < p.max_off_px
    p0, p1, region = p0[keep], p1[keep], region[keep]
    # a brightness change between the frames (a passing shadow, an illumination step) breaks the
    # constant-brightness assumption of the trackers and of the contact line's residual: the
    # pair is flagged when many matches changed brightness (5 x 5 means, so texture does not count)
    # a contact line hidden in either frame (spray, mud, a flap across it) leaves no texture there
    for img, which in ((a, "k"), (b, "k+1")):
        r0_, r1_, c0_, c1_ = _box(img, rc - 6, rc + 7, col - max(p.edge_band_px, 8), col + max(p.edge_band_px, 8) + 1)
        if r1_ > r0_ and c1_ > c0_ and float(np.std(img[r0_:r1_, c0_:c1_])) < p.min_contrast:
            out["reason"] = (f"no contact line visible in frame {which}: no texture around row {rc:.0f} "
                             f"(grey-level deviation {float(np.std(img[r0_:r1_, c0_:c1_])):.1f} < {p.min_contrast:g}; "
                             "hidden by spray, mud or a flap?)")
    if not out["reason"]:
        # on a grid over the road region, each point against where the road homography takes it
        # (the tracked matches alone would not do: LK drops the points whose brightness changed)
        gy, gx = np.mgrid[road[0]:road[1]:8, road[2]:road[3]:8]
        g0 = np.column_stack([gx.ravel(), gy.ravel()]).astype(float)
        g1 = fwd(g0)
        inside = (g1[:, 0] >= 3) & (g1[:, 0] < a.shape[1] - 3) & (g1[:, 1] >= 3) & (g1[:, 1] < a.shape[0] - 3)
        if inside.sum() >= 10:
            ia, ib = _patch_mean(a, g0[inside]), _patch_mean(b, g1[inside])
            changed = np.abs(np.log((ib + 4.0) / (ia + 4.0))) > np.log1p(p.max_brightness_change)
            if changed.mean() > p.max_changed_share:
                out["reason"] = (f"brightness changed between the frames over {100 * changed.mean():.0f} % of the "
                                 f"road region (a passing shadow or an illumination step?)")
    # the boundary where the road is seen in both frames right up to the tyre: in frame k+1 where
    # the road moves up the image, under the tyre (camera ahead of it), in frame k where it comes
    # out from under it (camera behind); in the other frame the road just below the tyre is
    # hidden in its partner, and the boundary found would lie lower by the road's motion
    args = (col, rc - p.edge_search_px, rc + window.below_px, p.edge_band_px, p.edge_factor, p.edge_min_level)
    moved = fwd(np.array([[col, rc]]))[0] - np.array([col, rc])
    out["road_motion_px"] = float(np.hypot(*moved))
    dy = float(moved[1])
    edge = (edge_row(b, a, None, *args, mapping=_road_map(np.linalg.inv(H), geo)) if dy < 0 else
            edge_row(a, b, None, *args, mapping=fwd))
    state.H_road = H
    if out["reason"]:
        edge = float("nan")        # a shadow's edge is no contact line; the window stays
    elif np.isfinite(edge) and abs(edge - rc) <= p.edge_search_px:
        state.row_px = state.row_px + p.follow * (edge - state.row_px)
    else:
        edge = float("nan")
        out["reason"] = "no contact line visible (the road homography's residual shows no tyre above the road)"
    return p0, p1, region, H, edge, out


def track_run(frames: Iterable[np.ndarray], t_s: np.ndarray, K: np.ndarray, dist, window: Window,
              params: TrackParams = TrackParams(), progress=None, mount=None,
              tyre_radius_mm: float = float("nan")) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Track every consecutive frame pair.

    Parameters
    ----------
    frames : iterable of (H, W) arrays, or of (n, H, W) chunks
    t_s : (N,) frame times (DAQ clock)
    K, dist : the camera's calibration (tracking runs on raw frames; points are undistorted after)
    window : Window
    params : TrackParams
    mount, tyre_radius_mm : the contact camera's mount (relative to the contact point below the
        axle) and the tyre's nominal radius: with both, the ``lk`` tracker seeds the tread with
        its predicted turn (without them the tread is tracked only by ``sift``)

    Returns
    -------
    pairs : one row per pair: ``pair, frame0, frame1, t0_s, t1_s, t_s, window_row_px`` (where the
        window sat), ``edge_row_px`` (the boundary found, NaN if none), ``column_px``,
        ``n_matches, n_road_matches, method`` (what tracked it: lk or sift), ``h_road`` (9 values,
        raw pixels), ``quality_ok, reason``.
    matches : ``pair, x0_px, y0_px, x1_px, y1_px`` (raw), ``ux0_px ... uy1_px`` (undistorted),
        ``road_region`` (True: from the road-only region).
    """
    t_s = np.asarray(t_s, float)
    col = float(K[0, 2]) if not np.isfinite(window.column_px) else float(window.column_px)
    pairs, parts = [], []
    geo = _Geometry(np.asarray(K, float), None if dist is None else np.asarray(dist, float), mount,
                    float(tyre_radius_mm))
    state = None
    k = -1
    buf: dict = {}          # the last max_step frames: a pair spans `step` frames
    step = 1
    n_pair = 0
    for item in frames:
        arr = np.asarray(item)
        for img in (arr if arr.ndim == 3 else arr[None]):
            k += 1
            buf[k] = _gray(img)
            buf.pop(k - params.max_step - 1, None)
            if k == 0:
                continue
            if state is None:
                row0 = window.contact_row_px
                if not np.isfinite(row0):
                    raise DicvdError("slip_ratio: measurements.slip_ratio.window.contact_row_px is missing: give the "
                                     "image row of the tyre-road contact line in the first frame (the tracker "
                                     "follows it from there)")
                state = _State(float(row0))
            j = k - step if k - step in buf else k - 1
            if k - j != state.span:      # the predictions were for another span: the road's by SIFT again
                state.H_road = None
                state.dtheta_rad = state.dtheta_rad * (k - j) / state.span
                state.span = k - j
            used = "lk" if (params.method == "lk" and state.H_road is not None) else "sift"
            wrow = state.row_px
            p0, p1, region, H, edge, info = track_pair(buf[j], buf[k], state, col, window, params, geo)
            u0, u1 = undistort_px(p0, K, dist), undistort_px(p1, K, dist)
            parts.append(pd.DataFrame({"pair": n_pair, "x0_px": p0[:, 0], "y0_px": p0[:, 1], "x1_px": p1[:, 0],
                                       "y1_px": p1[:, 1], "ux0_px": u0[:, 0], "uy0_px": u0[:, 1],
                                       "ux1_px": u1[:, 0], "uy1_px": u1[:, 1], "road_region": region == 1}))
            m = info.get("road_motion_px", np.nan)
            if not info["reason"] and np.isfinite(m) and m < 0.5 * params.min_motion_px:
                info["reason"] = (f"too little motion: the road moved {m:.1f} px at the contact line between the "
                                  f"frames (< half of min_motion_px {params.min_motion_px:g}); the span grows to "
                                  f"{params.max_step} frames at most")
            pairs.append({"pair": n_pair, "frame0": j, "frame1": k, "t0_s": t_s[j], "t1_s": t_s[k],
                          "t_s": 0.5 * (t_s[j] + t_s[k]), "window_row_px": wrow, "edge_row_px": edge,
                          "column_px": col, "n_matches": len(p0), "n_road_matches": int((region == 1).sum()),
                          "method": used, "road_motion_px": info.get("road_motion_px", np.nan),
                          "tread_radius_mm": info["tread_fit"][0] if info["tread_fit"] else np.nan,
                          "tread_turn_rad": info["tread_fit"][1] if info["tread_fit"] else np.nan,
                          "h_road": (H.ravel() if H is not None else np.full(9, np.nan)).tolist(),
                          "quality_ok": not info["reason"] or info["reason"].startswith("no contact line"),
                          "reason": info["reason"]})
            n_pair += 1
            # the next pair's span: the road must move at least min_motion_px at the contact line
            # between its frames (a small motion measures the speeds no better than the tracking's
            # precision allows), up to max_step frames (the thesis' variable-frequency sampling)
            m = info.get("road_motion_px", np.nan)
            span = k - j
            if np.isfinite(m) and m > 0:
                # with a margin either way, so the span does not flip between two values
                if m < params.min_motion_px:
                    new = int(np.ceil(span * 1.25 * params.min_motion_px / m))
                elif m > 3 * params.min_motion_px and span > 1:
                    new = int(np.floor(span * 1.5 * params.min_motion_px / m))
                else:
                    new = span
                new = int(np.clip(new, 1, params.max_step))
                step = new
            if progress:
                progress(k + 1)
    if k + 1 != len(t_s):
        raise DicvdError(f"slip_ratio: {k + 1} frames but {len(t_s)} frame times")
    if not pairs:
        raise DicvdError("slip_ratio: a run needs at least two frames")
    matches = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    return pd.DataFrame(pairs), matches
