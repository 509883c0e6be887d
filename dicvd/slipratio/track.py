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
from dicvd.slipratio.geometry import undistort_px

__all__ = ["Window", "TrackParams", "track_run", "track_pair", "edge_row"]

METHODS = ("lk", "sift")


@dataclass(frozen=True)
class Window:
    """Where the contact line is in the image (the spec's ``measurements.slip_ratio.window``).

    ``column_px``: the image column the contact row is measured in (NaN: the principal point's);
    ``contact_row_px``: the first frame's contact row (NaN: searched over the image's lower half);
    the tracking window spans ``above_px`` / ``below_px`` rows around the contact row and
    ``half_width_px`` columns either side; the road-only region (for the road homography) spans
    ``road_rows_px`` from ``road_gap_px`` below the contact row, ``road_half_width_px`` wide.
    """

    column_px: float = param(float("nan"), ge=0, le=65535, nan="the principal point's column")
    contact_row_px: float = param(float("nan"), ge=0, le=65535, nan="searched in the first frame pair")
    half_width_px: int = param(60, ge=8, le=4096)
    above_px: int = param(40, ge=4, le=4096)
    below_px: int = param(40, ge=4, le=4096)
    road_gap_px: int = param(30, ge=0, le=4096)
    road_rows_px: int = param(80, ge=8, le=4096)
    road_half_width_px: int = param(150, ge=8, le=4096)

    def __post_init__(self):
        coerce_fields(self)


@dataclass(frozen=True)
class TrackParams:
    """Tracker settings (``--set 'track_contact.method=sift'``)."""

    method: str = param("lk", choices=METHODS)
    max_points: int = param(200, ge=8, le=5000)          # corners in the window
    max_road_points: int = param(120, ge=8, le=5000)     # corners in the road region
    min_distance_px: float = param(4.0, gt=0, le=100)
    lk_win_px: int = param(21, ge=5, le=101, odd=True)
    lk_levels: int = param(3, ge=0, le=8)
    lk_max_error: float = param(20.0, gt=0, le=255)      # mean absolute patch difference after LK
    seed_tol_px: float = param(12.0, gt=0, le=500)       # LK may move a point this far from its prediction
    sift_ratio: float = param(0.8, gt=0, lt=1)
    max_motion_px: float = param(200.0, gt=0, le=5000)   # search band of SIFT in the next frame
    max_off_px: float = param(40.0, gt=0, le=5000)       # reject matches this far off the road/tread motion
    homography_px: float = param(1.0, gt=0, le=50)       # road homography RANSAC threshold
    edge_band_px: int = param(6, ge=0, le=200)           # columns either side of column_px for the edge row
    edge_factor: float = param(3.0, gt=1, le=100)        # residual above road level x this is off the road
    edge_min_level: float = param(6.0, gt=0, le=255)     # ... and at least this (grey levels)
    follow: float = param(0.5, gt=0, le=1)               # window update rate c of eq. 6.8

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


def _lk(a, b, p0, guess, p: TrackParams):
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    p1, st, err = cv2.calcOpticalFlowPyrLK(a, b, p0.astype(np.float32).reshape(-1, 1, 2),
                                           guess.astype(np.float32).reshape(-1, 1, 2).copy(),
                                           winSize=(p.lk_win_px, p.lk_win_px), maxLevel=p.lk_levels,
                                           criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    p1 = p1.reshape(-1, 2).astype(float)
    ok = (st.ravel() == 1) & (err.ravel() < p.lk_max_error) & (np.linalg.norm(p1 - guess, axis=1) < p.seed_tol_px)
    return p1, ok, err.ravel()


def edge_row(a, b, H, column_px, r0, r1, band_px, factor, min_level) -> float:
    """The visible tyre-road boundary row in column ``column_px`` between rows ``r0`` and ``r1``.

    Frame ``b`` warped back by the road homography ``H`` (a -> b) agrees with ``a`` on the road
    only; scanning up from the window's bottom, the boundary is where the residual first rises
    above ``factor`` x the road's level (and ``min_level``), interpolated between rows. NaN when
    the residual never rises (textureless tread, no tyre in the window) or the window's bottom is
    not road.
    """
    h, w = a.shape
    r0, r1 = int(max(0, np.floor(r0))), int(min(h - 1, np.ceil(r1)))
    c0, c1 = int(max(0, round(column_px) - band_px)), int(min(w - 1, round(column_px) + band_px))
    if r1 - r0 < 6 or c1 < c0:
        return float("nan")
    vv, uu = np.mgrid[r0:r1 + 1, c0:c1 + 1].astype(np.float32)
    q = cv2.perspectiveTransform(np.dstack([uu, vv]).reshape(-1, 1, 2).astype(np.float64), H).reshape(uu.shape + (2,))
    warped = cv2.remap(b, q[..., 0].astype(np.float32), q[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    inside = (q[..., 0] >= 0) & (q[..., 0] <= w - 1) & (q[..., 1] >= 0) & (q[..., 1] <= h - 1)
    res = np.abs(a[r0:r1 + 1, c0:c1 + 1].astype(np.float32) - warped.astype(np.float32))
    res = np.where(inside, res, np.nan)
    n_road = max(3, (r1 - r0) // 5)
    if not np.isfinite(res[-n_road:]).any():
        return float("nan")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # rows wholly outside frame b are NaN
        prof = np.nanmean(res, axis=1)        # one value per row
        base = np.nanmedian(prof[-n_road:])
    if not np.isfinite(base):
        return float("nan")
    thr = max(factor * base, base + min_level)
    above = np.nonzero(~(prof[:-n_road] <= thr))[0]     # NaN (outside b) counts as not road
    if len(above) == 0:
        return float("nan")
    i = above[-1]                      # lowest off-road row above the road run
    if i + 1 >= len(prof) or not np.isfinite(prof[i]) or not np.isfinite(prof[i + 1]):
        return float(r0 + i + 0.5)
    # the boundary is where the residual crosses the threshold between row i (off) and i+1 (road)
    lo, hi = prof[i + 1], prof[i]
    frac = (hi - thr) / (hi - lo) if hi > lo else 0.5
    return float(r0 + i + np.clip(frac, 0.0, 1.0))


@dataclass
class _State:
    row_px: float                       # smoothed contact row: where the window sits
    H_road: np.ndarray | None = None    # previous pair's road homography (raw pixels)
    H_tyre: np.ndarray | None = None    # previous pair's tread homography


def _search_row(a, b, col, window: Window, p: TrackParams) -> float:
    """First pair without a contact row: SIFT over the lower two thirds, road homography from the
    bottom band, the edge searched over the whole column."""
    h, w = a.shape
    c0, c1 = max(0, col - window.road_half_width_px), min(w, col + window.road_half_width_px)
    road = _mask(a.shape, [(int(h * 0.75), h, int(c0), int(c1))])
    p0, p1 = _sift_matches(a, b, road, _mask(b.shape, [(h // 3, h, 0, w)]), p.sift_ratio)
    if len(p0) < 8:
        return float("nan")
    H, inl = cv2.findHomography(p0, p1, cv2.RANSAC, p.homography_px)
    if H is None:
        return float("nan")
    return edge_row(a, b, H, col, h // 3, h - 1, p.edge_band_px, p.edge_factor, p.edge_min_level)


def track_pair(a, b, state: _State, col: float, window: Window, p: TrackParams):
    """Matches of one frame pair (raw pixels) with their region, the road homography and the edge row."""
    h, w = a.shape
    rc = state.row_px
    win = _box(a, rc - window.above_px, rc + window.below_px, col - window.half_width_px, col + window.half_width_px)
    road = _box(a, rc + window.road_gap_px, rc + window.road_gap_px + window.road_rows_px,
                col - window.road_half_width_px, col + window.road_half_width_px)
    out = {"reason": ""}
    pw = cv2.goodFeaturesToTrack(a, p.max_points, 0.01, p.min_distance_px, mask=_mask(a.shape, [win]), blockSize=5)
    pr = cv2.goodFeaturesToTrack(a, p.max_road_points, 0.01, p.min_distance_px, mask=_mask(a.shape, [road]),
                                 blockSize=5)
    pw = np.zeros((0, 2)) if pw is None else pw.reshape(-1, 2).astype(float)
    pr = np.zeros((0, 2)) if pr is None else pr.reshape(-1, 2).astype(float)
    use_lk = p.method == "lk" and state.H_road is not None
    if use_lk:
        p0 = np.vstack([pw, pr])
        region = np.r_[np.zeros(len(pw), int), np.ones(len(pr), int)]
        g_road = _apply_h(state.H_road, p0)
        q_road, ok_road, e_road = _lk(a, b, p0, g_road, p)
        q, ok, err = q_road, ok_road, np.where(ok_road, e_road, np.inf)
        if state.H_tyre is not None and len(pw):
            g_t = _apply_h(state.H_tyre, pw)
            q_t, ok_t, e_t = _lk(a, b, pw, g_t, p)
            e_t = np.where(ok_t, e_t, np.inf)
            better = e_t < err[:len(pw)]
            q[:len(pw)][better] = q_t[better]
            err[:len(pw)][better] = e_t[better]
            ok[:len(pw)] |= ok_t
        p1, keep = q, ok
        p0, p1, region = p0[keep], p1[keep], region[keep]
    else:
        band = _box(b, rc - window.above_px - p.max_motion_px, rc + window.road_gap_px + window.road_rows_px
                    + p.max_motion_px, col - window.road_half_width_px - p.max_motion_px,
                    col + window.road_half_width_px + p.max_motion_px)
        p0, p1 = _sift_matches(a, b, _mask(a.shape, [win, road]), _mask(b.shape, [band]), p.sift_ratio)
        r0, r1, c0, c1 = road
        region = ((p0[:, 1] >= r0) & (p0[:, 1] < r1) & (p0[:, 0] >= c0) & (p0[:, 0] < c1)).astype(int)
        in_win = (p0[:, 1] >= win[0]) & (p0[:, 1] < win[1]) & (p0[:, 0] >= win[2]) & (p0[:, 0] < win[3])
        keep = in_win | (region == 1)
        p0, p1, region = p0[keep], p1[keep], region[keep]
    # road homography from the road-only region
    H = None
    rm = region == 1
    if rm.sum() >= 8:
        H, inl = cv2.findHomography(p0[rm], p1[rm], cv2.RANSAC, p.homography_px, maxIters=500)
        if H is not None and inl.sum() < 8:
            H = None
    if H is None:
        out["reason"] = f"no road homography ({int(rm.sum())} road matches)"
        state.H_road = state.H_tyre = None
        return p0, p1, region, None, float("nan"), out
    # the thesis' first outlier test, for any camera: a match far off both the road's and the
    # tread's predicted motion is a mismatch (the thesis' camera saw horizontal motion, so it
    # rejected large vertical motion)
    off_road = np.linalg.norm(_apply_h(H, p0) - p1, axis=1)
    off = off_road
    if state.H_tyre is not None:
        off = np.minimum(off, np.linalg.norm(_apply_h(state.H_tyre, p0) - p1, axis=1))
    keep = (off < p.max_off_px) | ~np.isfinite(off)
    p0, p1, region, off_road = p0[keep], p1[keep], region[keep], off_road[keep]
    # road seen in both frames right up to the tyre: in frame k where the road comes out from under
    # the tyre (camera behind it), in frame k+1 where it goes under (camera ahead); the other
    # side's boundary lies lower by the road's motion (that road is hidden in the other frame)
    args = (col, rc - window.above_px, rc + window.below_px, p.edge_band_px, p.edge_factor, p.edge_min_level)
    edges = [edge_row(a, b, H, *args), edge_row(b, a, np.linalg.inv(H), *args)]
    edge = float(np.nanmin(edges)) if np.any(np.isfinite(edges)) else float("nan")
    # predictions for the next pair
    tread = (region == 0) & (off_road > 3 * p.homography_px) & (p0[:, 1] < rc + 2)
    Ht = None
    if tread.sum() >= 8:
        Ht, inl = cv2.findHomography(p0[tread], p1[tread], cv2.RANSAC, 3.0, maxIters=300)
        if Ht is not None and inl.sum() < 6:
            Ht = None
    state.H_road, state.H_tyre = H, Ht if Ht is not None else state.H_tyre
    if np.isfinite(edge):
        state.row_px = state.row_px + p.follow * (edge - state.row_px)
    else:
        out["reason"] = "no contact line visible (the road homography's residual shows no tyre above the road)"
    return p0, p1, region, H, edge, out


def track_run(frames: Iterable[np.ndarray], t_s: np.ndarray, K: np.ndarray, dist, window: Window,
              params: TrackParams = TrackParams(), progress=None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Track every consecutive frame pair.

    Parameters
    ----------
    frames : iterable of (H, W) arrays, or of (n, H, W) chunks
    t_s : (N,) frame times (DAQ clock)
    K, dist : the camera's calibration (tracking runs on raw frames; points are undistorted after)
    window : Window
    params : TrackParams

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
    prev = None
    state = None
    k = -1
    for item in frames:
        arr = np.asarray(item)
        for img in (arr if arr.ndim == 3 else arr[None]):
            k += 1
            img = _gray(img)
            if prev is None:
                prev = img
                continue
            if state is None:
                row0 = window.contact_row_px if np.isfinite(window.contact_row_px) else _search_row(
                    prev, img, int(round(col)), window, params)
                if not np.isfinite(row0):
                    raise DicvdError("slip_ratio: no contact line found in the first frame pair; give "
                                     "measurements.slip_ratio.window.contact_row_px (the image row of the "
                                     "tyre-road contact line)")
                state = _State(float(row0))
            j = k - 1
            used = "lk" if (params.method == "lk" and state.H_road is not None) else "sift"
            wrow = state.row_px
            p0, p1, region, H, edge, info = track_pair(prev, img, state, col, window, params)
            u0, u1 = undistort_px(p0, K, dist), undistort_px(p1, K, dist)
            parts.append(pd.DataFrame({"pair": j, "x0_px": p0[:, 0], "y0_px": p0[:, 1], "x1_px": p1[:, 0],
                                       "y1_px": p1[:, 1], "ux0_px": u0[:, 0], "uy0_px": u0[:, 1],
                                       "ux1_px": u1[:, 0], "uy1_px": u1[:, 1], "road_region": region == 1}))
            pairs.append({"pair": j, "frame0": j, "frame1": k, "t0_s": t_s[j], "t1_s": t_s[k],
                          "t_s": 0.5 * (t_s[j] + t_s[k]), "window_row_px": wrow, "edge_row_px": edge,
                          "column_px": col, "n_matches": len(p0), "n_road_matches": int((region == 1).sum()),
                          "method": used, "h_road": (H.ravel() if H is not None else np.full(9, np.nan)).tolist(),
                          "quality_ok": not info["reason"] or info["reason"].startswith("no contact line"),
                          "reason": info["reason"]})
            prev = img
            if progress:
                progress(k + 1)
    if k + 1 != len(t_s):
        raise DicvdError(f"slip_ratio: {k + 1} frames but {len(t_s)} frame times")
    if not pairs:
        raise DicvdError("slip_ratio: a run needs at least two frames")
    matches = pd.concat(parts, ignore_index=True) if parts else pd.DataFrame()
    return pd.DataFrame(pairs), matches
