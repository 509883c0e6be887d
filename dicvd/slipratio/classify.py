"""Classification of the contact-patch matches into tyre / road / outliers (thesis section 6.2).

Per frame pair:

1. the road homography by RANSAC from the road-only region below the contact line (eqs 6.4-6.7,
   OpenCV's ``findHomography``), on undistorted points;
2. each match described by (speed, vertical image coordinate, homography error), each component
   z-scored over the pair (zero mean, unit deviation);
3. the seeded clustering: the road cluster seeded with the matches the homography fits within
   ``road_seed_px``, the tyre cluster with the window's matches above the contact line that it
   does not fit (error over ``tyre_seed_px``); then, repeatedly, the remaining match nearest
   (eq. 6.3, Euclidean) to either cluster's centroid joins it and that centroid moves, until the
   nearest distance exceeds ``threshold``; what is left are outliers (figure 6.2);
4. the contact row: the tracker's boundary (road-homography residual, to a fraction of a pixel),
   or, where it found none, halfway between the two clusters' mean rows (the thesis'; the pair
   is flagged, the line not being seen), smoothed by eq. 6.8, ``R <- R + c (R_new - R)``, applied
   to the ``row_quantile`` of the last ``median_pairs`` boundaries.

Deviation from the thesis, said here: the tyre seed is taken from the homography error in each
pair rather than carried over from the previous frame's tyre points, because the tracker
re-detects its key points in every pair (a carried point has left the window after one pair at
the rig's speeds).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from dicvd.params import coerce_fields, param

__all__ = ["ClassifyParams", "classify_run", "seeded_clusters", "ROAD", "TYRE", "OUTLIER"]

ROAD, TYRE, OUTLIER = 0, 1, -1


@dataclass(frozen=True)
class ClassifyParams:
    """Clustering settings (``--set classify.threshold=0.8``)."""

    threshold: float = param(0.6, gt=0, le=100)      # growth stops when the nearest match is farther (z units)
    homography_px: float = param(1.0, gt=0, le=50)   # road homography RANSAC threshold
    road_seed_px: float = param(0.5, gt=0, le=50)    # road seed: homography error below this
    tyre_seed_px: float = param(4.0, gt=0, le=500)   # tyre seed: homography error above this, above the line
    seed_margin_px: float = param(2.0, ge=0, le=500)  # tyre seed at least this far above the contact row
    min_road: int = param(8, ge=3, le=10000)         # fewer road matches: the pair is flagged
    min_tyre: int = param(6, ge=2, le=10000)         # fewer tyre matches: the pair is flagged
    smoothing: float = param(0.5, gt=0, le=1)        # c of eq. 6.8
    median_pairs: int = param(7, ge=1, le=1000)      # eq. 6.8 smooths a quantile of this many boundaries
    row_quantile: float = param(0.75, ge=0, le=1)    # ... this one (0.5: their median)

    def __post_init__(self):
        coerce_fields(self)


def seeded_clusters(X: np.ndarray, seed_road: np.ndarray, seed_tyre: np.ndarray, threshold: float) -> np.ndarray:
    """The thesis' seeded growth (figure 6.2) on z-scored features ``X`` (n, d).

    Returns labels: ROAD, TYRE or OUTLIER. Written out because the stopping rule (grow two seeded
    clusters until the nearest distance exceeds a threshold, leaving outliers) is neither k-means
    nor agglomerative clustering, which the thesis rejects for that reason.

    Examples
    --------
    >>> X = np.array([[0, 0], [0.1, 0], [5, 5], [5.1, 5], [0.2, 0.1], [20, 20.0]])
    >>> seeded_clusters(X, np.array([1, 0, 0, 0, 0, 0], bool), np.array([0, 0, 1, 0, 0, 0], bool), 1.0).tolist()
    [0, 0, 1, 1, 0, -1]
    """
    n = len(X)
    labels = np.full(n, OUTLIER, int)
    labels[seed_road] = ROAD
    labels[seed_tyre & ~seed_road] = TYRE
    sums = {c: X[labels == c].sum(axis=0) for c in (ROAD, TYRE)}
    counts = {c: int((labels == c).sum()) for c in (ROAD, TYRE)}
    free = labels == OUTLIER
    while free.any():
        best = None
        for c in (ROAD, TYRE):
            if counts[c] == 0:
                continue
            d = np.linalg.norm(X - sums[c] / counts[c], axis=1)
            d[~free] = np.inf
            i = int(np.argmin(d))
            if best is None or d[i] < best[0]:
                best = (d[i], i, c)
        if best is None or not best[0] <= threshold:
            break
        _, i, c = best
        labels[i] = c
        free[i] = False
        sums[c] = sums[c] + X[i]
        counts[c] += 1
    return labels


def _zscore(a: np.ndarray) -> np.ndarray:
    sd = a.std(axis=0)
    return (a - a.mean(axis=0)) / np.where(sd > 0, sd, 1.0)


def classify_run(pairs: pd.DataFrame, matches: pd.DataFrame, params: ClassifyParams = ClassifyParams()
                 ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Classify every pair's matches.

    Returns
    -------
    pairs_out : one row per pair: ``pair, t_s, t0_s, t1_s, contact_row_raw_px`` (this pair's
        estimate), ``contact_row_px`` (smoothed, eq. 6.8), ``contact_method`` (edge or clusters),
        ``n_road, n_tyre, n_outliers``, ``h_road`` (undistorted pixels), ``quality_ok, reason``.
    labels : the matches with ``label`` (0 road, 1 tyre, -1 outlier), ``speed_px_s``,
        ``h_error_px`` (undistorted pixels).
    """
    p = params
    rows, labelled = [], []
    row_s = np.nan
    recent: list = []
    groups = {j: g for j, g in matches.groupby("pair")} if len(matches) else {}
    for pr in pairs.itertuples(index=False):
        g = groups.get(pr.pair)
        reason = "" if pr.quality_ok else pr.reason
        n = 0 if g is None else len(g)
        H = None
        lab = np.full(n, OUTLIER, int)
        speed = herr = np.full(n, np.nan)
        if n:
            u0 = g[["ux0_px", "uy0_px"]].to_numpy(float)
            u1 = g[["ux1_px", "uy1_px"]].to_numpy(float)
            dt = float(pr.t1_s - pr.t0_s)
            speed = np.linalg.norm(u1 - u0, axis=1) / dt
            road = g["road_region"].to_numpy(bool)
            if road.sum() >= 4:
                H, inl = cv2.findHomography(u0[road], u1[road], cv2.RANSAC, p.homography_px, maxIters=1000)
            if H is not None:
                herr = np.linalg.norm(cv2.perspectiveTransform(u0.reshape(-1, 1, 2), H).reshape(-1, 2) - u1, axis=1)
        # the row the seeds are split at: this pair's boundary, else the smoothed one, else the window's
        raw = float(pr.edge_row_px)
        method = "edge"
        ref = raw if np.isfinite(raw) else (row_s if np.isfinite(row_s) else float(pr.window_row_px))
        if H is None:
            reason = reason or f"no road homography ({int(g['road_region'].sum()) if n else 0} road matches)"
        elif n:
            y = g["y0_px"].to_numpy(float)
            seed_road = herr < p.road_seed_px
            seed_tyre = (herr > p.tyre_seed_px) & (y < ref - p.seed_margin_px) & ~g["road_region"].to_numpy(bool)
            X = _zscore(np.column_stack([speed, g["uy0_px"].to_numpy(float), herr]))
            lab = seeded_clusters(X, seed_road, seed_tyre, p.threshold)
        n_road, n_tyre = int((lab == ROAD).sum()), int((lab == TYRE).sum())
        if not np.isfinite(raw) and n_road and n_tyre and g is not None:
            y = g["y0_px"].to_numpy(float)
            raw = 0.5 * (y[lab == ROAD].mean() + y[lab == TYRE].mean())   # the thesis' contact height
            method = "clusters"
        if not reason:
            if n_road < p.min_road:
                reason = f"road cluster too small ({n_road} < {p.min_road})"
            elif n_tyre < p.min_tyre:
                reason = f"tyre cluster too small ({n_tyre} < {p.min_tyre}): textureless or hidden tread?"
            elif not np.isfinite(pr.edge_row_px):
                reason = pr.reason or "no contact line visible"
        if np.isfinite(raw) and not reason:
            # eq. 6.8 on an upper quantile of the last few boundaries: at low slip the tread just
            # above the line moves nearly as the road does, so a pair's boundary fails one way,
            # a few rows high (lower row numbers), never below the line
            if not recent:   # the user's reading of the first frame's line starts the series
                recent = [float(pr.window_row_px)]
            recent = (recent + [raw])[-p.median_pairs:]
            med = float(np.quantile(recent, p.row_quantile))
            row_s = med if not np.isfinite(row_s) else row_s + p.smoothing * (med - row_s)
        rows.append({"pair": pr.pair, "t_s": pr.t_s, "t0_s": pr.t0_s, "t1_s": pr.t1_s, "column_px": pr.column_px,
                     "contact_row_raw_px": raw, "contact_row_px": row_s if not reason else np.nan,
                     "contact_method": method, "n_road": n_road, "n_tyre": n_tyre,
                     "n_outliers": int((lab == OUTLIER).sum()),
                     "tread_radius_mm": getattr(pr, "tread_radius_mm", np.nan),
                     "h_road": (H.ravel() if H is not None else np.full(9, np.nan)).tolist(),
                     "quality_ok": not reason, "reason": reason})
        if n:
            labelled.append(g.assign(label=lab, speed_px_s=speed, h_error_px=herr))
    labels = pd.concat(labelled, ignore_index=True) if labelled else matches.assign(label=[], speed_px_s=[],
                                                                                    h_error_px=[])
    return pd.DataFrame(rows), labels
