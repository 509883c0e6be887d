"""Feature tracking for the ground camera: corners + pyramidal LK with prediction, SIFT fallback.

Thesis section 4.1.1 / 5.2: corners are tracked from frame to frame by pyramidal Lucas-Kanade;
features with a large LK error are rejected (and here also those failing a forward-backward
check). What makes it fast (DESIGN.md's measured costs: corner detection ~6 ms, LK ~2-6 ms per
640x480 frame):

* tracks are *kept* across frames: the tracked points of one sample are the features of the
  next; corners are detected again only when too few survive, and then only in the empty cells
  of a grid (FAST instead of Shi-Tomasi over the whole frame), searched only in the empty bands
  along the edges where new ground entered when there are such bands;
* positions are *predicted* from the previous motion and passed as the initial flow
  (``OPTFLOW_USE_INITIAL_FLOW``), so the full-resolution level alone suffices (a pair the
  prediction missed is tracked again with the cold pyramid);
* variable-frequency sampling (:class:`KeyFrameOdometry`): the key frame ``I_t`` is held and
  ``I_t+k`` advanced until the motion exceeds a threshold (thesis 5.2.1); with a prediction the
  frames that cannot reach the threshold are not tracked at all.

When LK fails (too few good tracks: a jump, a dropped frame, a speed change the prediction
missed) the pair is matched with SIFT instead (thesis 4.1.2: slower but takes large motions).

Tracking and estimation are two steps with a table between them (:func:`track_run`): the
tracker prunes its correspondences on its own -- LK error, forward-backward, and a cheap
direction/magnitude consistency RANSAC on the undistorted flow (wide tolerances, so roll,
pitch and yaw rates pass) -- and keeps every surviving feature as a key feature of the next
interval; the estimators (:mod:`dicvd.sideslip.estimate`) then work from the stored
correspondences alone, so new estimator parameters need no re-tracking. For a stereo rig the
tracker also stores each feature's 3D point at both ends of every interval (sparse left->right
matching at the key frame and at the tracked frame).

Example
-------
>>> rng = np.random.default_rng(0)
>>> img0 = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 2.0)
>>> img1 = np.roll(img0, (3, -2), axis=(0, 1))
>>> tr = FeatureTracker(TrackParams(max_features=60, min_features=30))
>>> tr.start(img0) > 20
True
>>> res = tr.track(img1)
>>> bool(np.allclose(np.median(res.pts1 - res.pts0, axis=0), [-2.0, 3.0], atol=0.05))
True
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.sideslip.camera import as_intrinsics, normalise_px, undistort_px
from dicvd.sideslip.params import coerce_fields
from dicvd.sideslip.stereomatch import (StereoGeometry, as_stereo, ground_depth_mm, kabsch_ransac, match_stereo,
                                        overlap_box_px)
from dicvd.sideslip.vehicle import Mount, as_mount, empty_row, fit_plane

__all__ = [
    "TrackParams",
    "SamplingParams",
    "TrackResult",
    "detect_corners",
    "lk_track",
    "sift_match",
    "image_quality",
    "FeatureTracker",
    "Interval",
    "KeyFrameTracker",
    "KeyFrameOdometry",
    "direction_ransac",
    "track_run",
    "INTERVAL_COLUMNS",
    "TRACK_COLUMNS",
    "XYZ_COLUMNS",
    "as_intrinsics",
    "undistort_px",
    "normalise_px",
    "feed",
    "iter_frames",
]


@dataclass(frozen=True)
class TrackParams:
    """Parameters of the corner tracker.

    Parameters
    ----------
    max_features, min_features : int
        Features kept per key frame; corners are detected again when fewer survive (the thesis
        uses ~50 points for the 3D method).
    detector : {"fast", "gftt"}
        FAST corners bucketed on a grid (fast) or Shi-Tomasi ``goodFeaturesToTrack``.
    fast_threshold : int
        FAST intensity threshold (DN); halved once when it finds too few corners (low-contrast
        road). High enough to keep the candidate list short: converting 10 000 keypoints to
        arrays costs more than detecting them.
    gftt_quality, min_distance_px : float
        Shi-Tomasi quality level and minimum distance.
    border_px : int
        Features closer than this to the edge are dropped (their LK window leaves the image).
    win_size_px : int
        LK window side (OpenCV default 21; 15 suffices on road texture and is ~2x cheaper).
    max_level, max_level_cold : int
        Pyramid levels with a prediction / without one (first pair, after a reset, a retry).
        With the prediction the features start within a fraction of a pixel of their match
        (the flow changes little between frames at 500 fps), so the full-resolution level
        alone (0) suffices and costs half of one level more.
    cold_shift_guess : bool
        Without a prediction, start LK from the global image shift found by phase correlation
        (``cv2.phaseCorrelate``). Why: the pyramid captures about ``win_size_px / 2 * 2^levels``
        (56 px at 15 px and 3 levels); a run that starts at 25 km/h moves 62 px per frame at
        200 fps, the cold pair converged on wrong flows and the stereo method got no sample at
        all.
    retry_fraction : float
        With a prediction, when fewer than this fraction of the key features track, the
        prediction missed (a speed change, a dropped frame): the pair is tracked again
        without it (``max_level_cold``) before the SIFT fallback. 0 disables the retry.
    lk_iters, lk_eps : int, float
        LK stopping criteria.
    max_lk_error : float
        Reject tracks whose LK error (mean absolute window difference, DN) is above this
        (thesis 5.2, first outlier rejection) ...
    lk_error_factor : float
        ... or above this many times the median error of the pair.
    forward_backward : bool
        Also track back and reject features that do not return to within ``fb_max_px``.
    fb_max_px : float
    min_tracks : int
        Below this many good tracks LK has failed: SIFT fallback (or a flagged sample).
    sift_fallback : bool
    sift_features, sift_ratio, sift_downscale : int, float, int
        SIFT keypoints per image, Lowe ratio, image down-scaling (SIFT costs ~380 ms full frame,
        ~70 ms at half size).
    consistency : bool
        Keep only the tracks that move together: a one-feature RANSAC on the undistorted flow
        (:func:`direction_ransac`) with the wide tolerances below. It replaces the estimator's
        inliers as the pruning of the key features (body rates, yaw about the optical axis and
        the parallax of rough ground stay well inside them).
    consistency_angle_deg, consistency_magnitude_tol, consistency_min_px : float
        Direction tolerance, relative length tolerance and its floor (px).
    stereo_win_size_px : int
        LK window of the left -> right match (0: ``win_size_px``).
    stereo_max_level : int
        Pyramid levels of the left -> right LK (the disparity guess is within a few pixels).
    stereo_level0_px : float
        A tracked feature's left -> right match starts from its key-frame depth (within ~1 px)
        on the full-resolution level alone; it is redone with ``stereo_max_level`` levels if it
        fails or ends further than this from the guess (0: always the pyramid). Saves ~1/3 of
        the stereo LK time.
    stereo_epipolar_max_px : float
        Left-right matches whose triangulated point reprojects further than this are rejected.
    stereo_err_factor, stereo_err_quantile, stereo_err_min_n : float, float, int
        Left-right matches with an LK error above ``stereo_err_factor`` times the noise level
        (the ``stereo_err_quantile`` quantile of the errors of a frame's matches, from at least
        ``stereo_err_min_n`` of them) are rejected (:func:`~dicvd.sideslip.stereomatch.match_stereo`):
        windows across a depth step (paving joints) match badly and give depths off by mm. On
        flat asphalt 1.3 x the 20 % quantile keeps ~95 % of the matches, on Belgian paving the
        ~40 % on the sett tops.
    stereo_refine_iters : int
        Gauss-Newton iterations of the float sub-pixel refinement of each left -> right match
        (:func:`dicvd.sideslip._subpixel.refine_matches`; 0: OpenCV's LK result as it is). It
        took the Belgian-paving pitch-rate RMS from 0.22-0.52 to 0.15-0.28 deg/s (seeds 0-8)
        for ~1.2 ms per 300 matches (stereo at 40 km/h: ~270 -> ~225 fps).
    stereo_carry_mm : float
        Stereo: a feature whose 3D points at the two ends of the interval disagree with the
        rigid motion of the others by more than this (a loose 3D RANSAC) is stored but not
        carried into the next interval (its 3D point is suspect); 0 disables the check.
    """

    max_features: int = 120
    min_features: int = 70
    detector: str = "fast"
    fast_threshold: int = 20
    gftt_quality: float = 0.01
    min_distance_px: float = 12.0
    border_px: int = 12
    win_size_px: int = 15
    max_level: int = 0
    max_level_cold: int = 3
    cold_shift_guess: bool = True
    retry_fraction: float = 0.5
    lk_iters: int = 20
    lk_eps: float = 0.01
    max_lk_error: float = 40.0
    lk_error_factor: float = 4.0
    forward_backward: bool = True
    fb_max_px: float = 0.5
    min_tracks: int = 15
    sift_fallback: bool = True
    sift_features: int = 800
    sift_ratio: float = 0.75
    sift_downscale: int = 2
    consistency: bool = True
    consistency_angle_deg: float = 10.0
    consistency_magnitude_tol: float = 0.3
    consistency_min_px: float = 1.0
    stereo_win_size_px: int = 0
    stereo_max_level: int = 2
    stereo_epipolar_max_px: float = 0.5
    stereo_err_factor: float = 1.3
    stereo_err_quantile: float = 0.2
    stereo_err_min_n: int = 30
    stereo_carry_mm: float = 1.0
    stereo_refine_iters: int = 3
    stereo_level0_px: float = 1.5

    def __post_init__(self) -> None:
        coerce_fields(self)
        if self.detector not in ("fast", "gftt"):
            raise DicvdError(f"TrackParams: detector must be 'fast' or 'gftt', got {self.detector!r}")
        if not 0 < self.min_features <= self.max_features:
            raise DicvdError(f"TrackParams: need 0 < min_features <= max_features, got "
                             f"{self.min_features}, {self.max_features}")
        if self.max_level < 0 or self.max_level_cold < 0:
            raise DicvdError(f"TrackParams: max_level and max_level_cold must be >= 0, got "
                             f"{self.max_level}, {self.max_level_cold}")
        if not 0 <= self.retry_fraction <= 1:
            raise DicvdError(f"TrackParams: retry_fraction must be in [0, 1], got {self.retry_fraction!r}")
        if self.win_size_px < 5 or self.win_size_px % 2 == 0:
            raise DicvdError(f"TrackParams: win_size_px must be odd and >= 5, got {self.win_size_px}")
        w = self.stereo_win_size_px
        if w != 0 and (w < 5 or w % 2 == 0):
            raise DicvdError(f"TrackParams: stereo_win_size_px must be 0 or odd and >= 5, got {w}")
        if self.stereo_refine_iters < 0:
            raise DicvdError(f"TrackParams: stereo_refine_iters must be >= 0 (0: no refinement), got "
                             f"{self.stereo_refine_iters}")


@dataclass(frozen=True)
class SamplingParams:
    """Variable-frequency sampling and frame-quality gates (thesis 5.2.1).

    Parameters
    ----------
    min_motion_px : float
        A sample is taken once the features moved this far from the key frame ``I_t``.
    max_hold_s : float
        Give up waiting (vehicle stopped): a flagged "no motion" sample, new key frame.
    predict : bool
        Predict the motion from the previous sample: initial LK flow and frame skipping.
    skip_margin : float
        Frames predicted to move less than ``skip_margin * min_motion_px`` are not tracked ...
    max_skip_s : float
        ... unless ``max_skip_s`` passed since the key frame (the vehicle may have started
        moving after a stop: the prediction is then checked on every frame).
    min_contrast_dn : float
        Frames with a smaller intensity standard deviation are textureless (flagged).
    max_anisotropy : float
        ``1 - lambda_min / lambda_max`` of the image structure tensor above this means the
        texture is smeared along one direction: motion blur (flagged).
    """

    min_motion_px: float = 10.0
    max_hold_s: float = 0.5
    predict: bool = True
    skip_margin: float = 0.9
    max_skip_s: float = 0.05
    min_contrast_dn: float = 4.0
    max_anisotropy: float = 0.85

    def __post_init__(self) -> None:
        coerce_fields(self)
        if not self.min_motion_px > 0:
            raise DicvdError(f"SamplingParams: min_motion_px must be > 0, got {self.min_motion_px!r}")
        if not self.max_hold_s > 0:
            raise DicvdError(f"SamplingParams: max_hold_s must be > 0, got {self.max_hold_s!r}")


@dataclass(frozen=True, eq=False)
class TrackResult:
    """Correspondences between the key frame and the current frame.

    Attributes
    ----------
    pts0, pts1 : ndarray (M, 2) float32
        Raw (distorted) pixel coordinates in the key and the current frame.
    index : ndarray (M,) int
        Row of each correspondence in the tracker's key features (-1 for SIFT matches).
    tracker : str
        ``"lk"`` or ``"sift"``.
    n_key : int
        Key features that were tracked.
    feature : ndarray (M,) int or None
        Track id of each correspondence (a feature keeps its id while it is tracked).
    xyz0, xyz1 : ndarray (M, 3) or None
        Stereo: 3D points (mm, left camera frame) in the key and the current frame, NaN where
        the left -> right match failed.
    """

    pts0: np.ndarray
    pts1: np.ndarray
    index: np.ndarray
    tracker: str
    n_key: int
    feature: np.ndarray | None = None
    xyz0: np.ndarray | None = None
    xyz1: np.ndarray | None = None

    @property
    def flow_px(self) -> np.ndarray:
        return self.pts1 - self.pts0

    def subset(self, rows) -> "TrackResult":
        """The correspondences ``rows`` (mask or indices) select."""
        rows = np.asarray(rows)
        pick = (lambda a: None if a is None else a[rows])
        return TrackResult(self.pts0[rows], self.pts1[rows], self.index[rows], self.tracker, self.n_key,
                           pick(self.feature), pick(self.xyz0), pick(self.xyz1))

    def __len__(self) -> int:
        return int(self.pts0.shape[0])


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------
def _grid_shape(shape: tuple[int, int], n: int) -> tuple[int, int]:
    h, w = shape
    cell = max(8.0, np.sqrt(h * w / (1.5 * n)))  # ~1.5 cells per wanted feature
    return max(1, int(round(h / cell))), max(1, int(round(w / cell)))


def _fast(image: np.ndarray, params: TrackParams, box: tuple, n_want: int) -> tuple[np.ndarray, np.ndarray]:
    """FAST corners ``(pts, response)`` in ``image[y0:y1, x0:x1]`` (full-image pixels), away from
    the border; the threshold is halved once when it finds too few."""
    y0, y1, x0, x1 = box
    roi = image[y0:y1, x0:x1]
    kps = cv2.FastFeatureDetector_create(params.fast_threshold, True).detect(roi)
    if len(kps) < 2 * n_want:
        kps = cv2.FastFeatureDetector_create(max(1, params.fast_threshold // 2), True).detect(roi)
    if not kps:
        return np.zeros((0, 2), np.float32), np.zeros(0, np.float32)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32) + np.float32([x0, y0])
    resp = np.fromiter((k.response for k in kps), np.float32, len(kps))
    h, w = image.shape[:2]
    b = params.border_px
    inside = (pts[:, 0] >= b) & (pts[:, 0] < w - b) & (pts[:, 1] >= b) & (pts[:, 1] < h - b)
    return pts[inside], resp[inside]


def _fast_in_bands(image: np.ndarray, params: TrackParams, free: np.ndarray,
                   n_want: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """FAST only in the empty bands along the image edges (the ground that entered the view
    since the last detection: the kept features have moved away from it), or ``(None, None)``
    when there is no band or it has fewer than ``n_want`` empty cells (then the whole frame).

    ``free`` (gh, gw): grid cells holding no feature. A band is the run of grid rows (columns)
    with no feature from the top/bottom (left/right) edge. Each band is searched with a 4 px
    margin (FAST's circle and its 3x3 non-maximum suppression), so a corner inside it is found
    as in the whole frame; a detection costs the band's share of the frame.
    """
    gh, gw = free.shape
    h, w = image.shape[:2]
    if free.all():
        return None, None

    def run(v):  # leading run of True
        return int(np.argmin(v)) if not v.all() else len(v)

    rows, cols = free.all(axis=1), free.all(axis=0)
    top, bottom, left, right = run(rows), run(rows[::-1]), run(cols), run(cols[::-1])
    boxes = []
    if top:
        boxes.append((0, min(h, -(-top * h // gh) + 4), 0, w))
    if bottom:
        boxes.append((max(0, (gh - bottom) * h // gh - 4), h, 0, w))
    if left:
        boxes.append((0, h, 0, min(w, -(-left * w // gw) + 4)))
    if right:
        boxes.append((0, h, max(0, (gw - right) * w // gw - 4), w))
    n_cells = (top + bottom) * gw + (left + right) * gh  # corner cells may count twice: a bound
    if not boxes or n_cells < n_want:
        return None, None
    found = [_fast(image, params, bx, n_want) for bx in boxes]
    pts = np.concatenate([f[0] for f in found])
    resp = np.concatenate([f[1] for f in found])
    if len(boxes) > 1:  # bands overlapping in a corner: a corner there is found twice
        _, first = np.unique(pts[:, 1].astype(np.int64) * w + pts[:, 0].astype(np.int64), return_index=True)
        pts, resp = pts[first], resp[first]
    return pts, resp


def detect_corners(image: np.ndarray, params: TrackParams = TrackParams(), existing_px: np.ndarray | None = None,
                   n_max: int | None = None) -> np.ndarray:
    """Corners (N, 2) float32 in cells of a grid not yet holding a feature.

    With ``detector="fast"``: FAST corners, the strongest per empty grid cell, so features
    spread over the image and new ones do not crowd the kept ones.

    Examples
    --------
    >>> rng = np.random.default_rng(1)
    >>> img = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (0, 0), 1.5)
    >>> detect_corners(img, TrackParams(max_features=30, min_features=10)).shape[1]
    2
    """
    n_max = params.max_features if n_max is None else int(n_max)
    h, w = image.shape[:2]
    b = params.border_px
    existing = np.zeros((0, 2), np.float32) if existing_px is None else np.asarray(existing_px, np.float32).reshape(-1, 2)
    n_want = n_max - len(existing)
    if n_want <= 0:
        return np.zeros((0, 2), np.float32)
    if params.detector == "gftt":
        mask = np.zeros((h, w), np.uint8)
        mask[b:h - b, b:w - b] = 255
        r = int(params.min_distance_px)
        for x, y in existing:
            cv2.circle(mask, (int(x), int(y)), r, 0, -1)
        c = cv2.goodFeaturesToTrack(image, n_want, params.gftt_quality, params.min_distance_px, mask=mask)
        return np.zeros((0, 2), np.float32) if c is None else c.reshape(-1, 2).astype(np.float32)
    gh, gw = _grid_shape((h, w), n_max)
    def cell_of(p):
        cy = np.minimum((p[:, 1] * gh / h).astype(np.int64), gh - 1)
        cx = np.minimum((p[:, 0] * gw / w).astype(np.int64), gw - 1)
        return cy * gw + cx
    taken = np.zeros(gh * gw, bool)
    if len(existing):
        taken[cell_of(existing)] = True
    free = ~taken.reshape(gh, gw)
    pts, resp = _fast_in_bands(image, params, free, n_want)
    if pts is None:
        pts, resp = _fast(image, params, (0, h, 0, w), n_want)
    cells = cell_of(pts)
    order = np.lexsort((-resp, cells))  # by cell, strongest first
    cells_o = cells[order]
    first = np.ones(len(order), bool)
    first[1:] = cells_o[1:] != cells_o[:-1]
    best = order[first & ~taken[cells_o]]
    best = best[np.argsort(-resp[best])][:n_want]
    return pts[best]


def lk_track(img0: np.ndarray, img1: np.ndarray, pts0: np.ndarray, params: TrackParams,
             guess_px: np.ndarray | None = None, max_level: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track ``pts0`` from image 0 to 1; returns ``(pts1, good, err)``.

    ``good`` combines LK's status, the LK error test (absolute and relative to the median)
    and the forward-backward check. The backward pass starts from the original points and
    runs on the full-resolution level only: they are already within a fraction of a pixel,
    and OpenCV's Python binding cannot reuse pre-built pyramids (opencv#4777; a list from
    ``buildOpticalFlowPyramid`` is still refused by 4.14), so each call pays for the
    derivatives of its first image (~0.13 ms at 640x480, one core) besides ~2 us per point.
    """
    p0 = np.ascontiguousarray(pts0, np.float32).reshape(-1, 1, 2)
    n = p0.shape[0]
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool), np.zeros(0, np.float32)
    levels = params.max_level if max_level is None else max_level
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, params.lk_iters, params.lk_eps)
    win = (params.win_size_px, params.win_size_px)
    flags = 0
    p1 = None
    if guess_px is not None:
        p1 = np.ascontiguousarray(guess_px, np.float32).reshape(-1, 1, 2).copy()
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    p1, st, err = cv2.calcOpticalFlowPyrLK(img0, img1, p0, p1, winSize=win, maxLevel=levels, criteria=crit,
                                           flags=flags)
    good = st.ravel() == 1
    err = err.ravel().astype(np.float32)
    if np.any(good):
        lim = min(params.max_lk_error, params.lk_error_factor * max(float(np.median(err[good])), 1.0))
        good &= err <= lim
    if params.forward_backward and np.any(good):
        back, st2, _ = cv2.calcOpticalFlowPyrLK(img1, img0, p1, p0.copy(), winSize=win, maxLevel=0,
                                                criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        fb = np.linalg.norm((back - p0).reshape(-1, 2), axis=1)
        good &= (st2.ravel() == 1) & (fb <= params.fb_max_px)
    return p1.reshape(-1, 2), good, err


_SIFT_CACHE: dict = {}


def sift_match(img0: np.ndarray, img1: np.ndarray, params: TrackParams = TrackParams()) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints matched by Lowe's ratio test (thesis 4.1.2); ``(pts0, pts1)`` in pixels.

    Examples
    --------
    >>> rng = np.random.default_rng(2)
    >>> a = cv2.GaussianBlur((rng.random((200, 260)) * 255).astype(np.uint8), (0, 0), 2.0)
    >>> p0, p1 = sift_match(a, np.roll(a, 40, axis=1), TrackParams(sift_downscale=1))
    >>> bool(np.median(p1[:, 0] - p0[:, 0]) == 40.0) or abs(float(np.median(p1[:, 0] - p0[:, 0])) - 40) < 0.5
    True
    """
    key = (params.sift_features,)
    sift = _SIFT_CACHE.get(key)
    if sift is None:
        sift = _SIFT_CACHE[key] = cv2.SIFT_create(nfeatures=params.sift_features)
    s = max(1, int(params.sift_downscale))
    def prep(im):
        return im if s == 1 else cv2.resize(im, (im.shape[1] // s, im.shape[0] // s), interpolation=cv2.INTER_AREA)
    k0, d0 = sift.detectAndCompute(prep(img0), None)
    k1, d1 = sift.detectAndCompute(prep(img1), None)
    if d0 is None or d1 is None or len(k0) < 2 or len(k1) < 2:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    matches = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d0, d1, k=2)
    good = [m[0] for m in matches if len(m) == 2 and m[0].distance < params.sift_ratio * m[1].distance]
    if not good:
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    # Scale back to full-resolution pixel coordinates (pixel centres at integers on both scales).
    p0 = (np.array([k0[m.queryIdx].pt for m in good], np.float32) + 0.5) * s - 0.5
    p1 = (np.array([k1[m.trainIdx].pt for m in good], np.float32) + 0.5) * s - 0.5
    return p0, p1


def image_quality(image: np.ndarray) -> tuple[float, float]:
    """``(contrast_dn, anisotropy)`` of a frame, on every 4th pixel (~0.05 ms).

    ``contrast_dn`` is the intensity standard deviation (textureless below a few DN);
    ``anisotropy = 1 - lambda_min / lambda_max`` of the mean structure tensor: ~0-0.3 for
    road texture, towards 1 when motion blur smears it along the direction of travel.

    Examples
    --------
    >>> rng = np.random.default_rng(3)
    >>> img = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 2.0)
    >>> c, a = image_quality(img); bool(c > 4 and a < 0.5)
    True
    >>> c, a = image_quality(cv2.blur(img, (1, 41))); bool(a > 0.85)
    True
    """
    # every 4th pixel: ~20x cheaper than an area resize, and blur/texture survive decimation
    small = np.ascontiguousarray(image[::4, ::4])
    contrast = float(cv2.meanStdDev(small)[1][0, 0])
    gx = cv2.Sobel(small, cv2.CV_32F, 1, 0, ksize=3).ravel()
    gy = cv2.Sobel(small, cv2.CV_32F, 0, 1, ksize=3).ravel()
    n = gx.size
    jxx, jyy, jxy = float(gx @ gx) / n, float(gy @ gy) / n, float(gx @ gy) / n
    tr, det = jxx + jyy, jxx * jyy - jxy * jxy
    if tr <= 1e-9:
        return contrast, 0.0
    disc = np.sqrt(max(tr * tr / 4 - det, 0.0))
    lmax, lmin = tr / 2 + disc, tr / 2 - disc
    return contrast, float(1.0 - lmin / lmax)


# ---------------------------------------------------------------------------------------------
# Consistency of the flow (the tracker's own outlier rejection; the planar method's RANSAC)
# ---------------------------------------------------------------------------------------------
def direction_ransac(flow_px: np.ndarray, angle_tol_deg: float = 2.0, magnitude_tol: float = 0.05,
                     min_px_tol: float = 0.3, n_hypotheses: int = 64,
                     rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Direction of travel by RANSAC on flow vectors; ``(mean_flow_px (2,), inliers (N,))``.

    Each hypothesis is one feature's flow; a feature agrees when its direction is within
    ``angle_tol_deg`` (compared over the full circle, no folding) and its length within
    ``magnitude_tol`` (relative, at least ``min_px_tol``). All hypotheses are scored at once
    (an (n_hypotheses, N) array), the best one's inliers are averaged, and the inliers are
    taken once more around that mean.

    Examples
    --------
    >>> f = np.array([[-1.0, -1.7320508]] * 20 + [[1.0, 0.0]] * 3)   # -120 deg travel
    >>> m, inl = direction_ransac(f)
    >>> round(float(np.degrees(np.arctan2(m[1], m[0]))), 4), int(inl.sum())
    (-120.0, 20)
    """
    f = np.asarray(flow_px, dtype=np.float64).reshape(-1, 2)
    n = f.shape[0]
    if n == 0:
        return np.full(2, np.nan), np.zeros(0, bool)
    rng = np.random.default_rng(0) if rng is None else rng
    fx, fy = f[:, 0], f[:, 1]
    mag = np.hypot(fx, fy)
    # |angle| <= tol  <=>  dot >= cos(tol) |h| |f|  (no arctan2: ~3x cheaper on the (H, N) array)
    cos_tol = np.cos(min(np.radians(angle_tol_deg), np.pi))
    near2 = min_px_tol * min_px_tol

    def agree(h):
        # h: (H, 2) hypothesis flows -> (H, N) agreement
        hx, hy = h[:, 0, None], h[:, 1, None]
        hm = np.hypot(hx, hy)
        ang_ok = hx * fx + hy * fy >= (cos_tol * hm) * mag
        mag_ok = np.abs(mag - hm) <= np.maximum(magnitude_tol * hm, min_px_tol)
        dx, dy = fx - hx, fy - hy
        near = dx * dx + dy * dy <= near2
        # direction + length test; a tiny flow has no reliable direction, so a vector distance too
        return (ang_ok & mag_ok) | near

    hyp = rng.choice(n, size=min(n_hypotheses, n), replace=False)
    inl = agree(f[hyp])
    best = inl[int(np.argmax(inl.sum(axis=1)))]
    mean = f[best].mean(axis=0)
    # Re-take the inliers around the mean model (less dependent on the one drawn feature).
    best = agree(mean[None, :])[0]
    if np.any(best):
        mean = f[best].mean(axis=0)
    return mean, best


def phase_shift_px(img0: np.ndarray, img1: np.ndarray, min_response: float = 0.05) -> np.ndarray | None:
    """Global shift (dx, dy) px of ``img1`` against ``img0`` by phase correlation
    (``cv2.phaseCorrelate`` with a Hann window), or None when the peak is too weak.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> a = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 2)
    >>> b = cv2.warpAffine(a, np.float32([[1, 0, -25], [0, 1, 40]]), (320, 240), borderMode=cv2.BORDER_REFLECT)
    >>> np.round(phase_shift_px(a, b)).tolist()     # b: the scene 25 px left, 40 px down
    [-25.0, 40.0]
    """
    a = np.asarray(img0, np.float32)
    b = np.asarray(img1, np.float32)
    win = cv2.createHanningWindow(a.shape[::-1], cv2.CV_32F)
    (dx, dy), response = cv2.phaseCorrelate(a, b, win)
    if not (np.isfinite(dx) and np.isfinite(dy)) or response < min_response:
        return None
    return np.array([dx, dy])


# ---------------------------------------------------------------------------------------------
# Tracker with kept tracks and prediction
# ---------------------------------------------------------------------------------------------
class FeatureTracker:
    """Key-frame feature tracker: features of the key frame ``I_t`` tracked into later frames.

    ``start(image)`` sets the first key frame; ``track(image, shift_px)`` tracks the key
    features into ``image`` (``shift_px``: predicted displacement, the initial LK flow);
    ``advance(result, keep)`` makes the tracked frame the new key frame, keeping the tracked
    points that ``keep`` selects and detecting new corners only if fewer than
    ``min_features`` survive. Every feature has a track id (``key_ids``) that it keeps while
    it is tracked.
    """

    def __init__(self, params: TrackParams = TrackParams()):
        self.params = params
        self.key_image: np.ndarray | None = None
        self.key_pts = np.zeros((0, 2), np.float32)
        self.key_ids = np.zeros(0, np.int64)
        self._cur_image = None
        self.roi_px: tuple | None = None  # (y0, y1, x0, x1): detect only there (stereo: the overlap)
        self._next_id = 0
        self.n_detections = 0
        self.n_retries = 0  # pairs tracked again without the prediction

    def _new_ids(self, n: int) -> np.ndarray:
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        return ids

    def _detect(self, image: np.ndarray, existing: np.ndarray, n_max: int | None = None) -> np.ndarray:
        """New corners in the free cells, within ``roi_px`` when one is set."""
        n_max = self.params.max_features if n_max is None else n_max
        if self.roi_px is None:
            return detect_corners(image, self.params, existing, n_max)
        y0, y1, x0, x1 = self.roi_px
        off = np.float32([x0, y0])
        inside = ((existing[:, 0] >= x0) & (existing[:, 0] < x1) & (existing[:, 1] >= y0)
                  & (existing[:, 1] < y1))
        n_in = n_max - int(np.count_nonzero(~inside))  # features outside still count towards n_max
        return detect_corners(image[y0:y1, x0:x1], self.params, existing[inside] - off, n_in) + off

    def start(self, image: np.ndarray) -> int:
        """Set the key frame and detect its corners; returns how many."""
        self.key_image = image
        self.key_pts = self._detect(image, np.zeros((0, 2), np.float32))
        self.key_ids = self._new_ids(len(self.key_pts))
        self.n_detections += 1
        return len(self.key_pts)

    def drop(self, keep: np.ndarray) -> None:
        """Keep only the key features ``keep`` (mask) selects."""
        self.key_pts, self.key_ids = self.key_pts[keep], self.key_ids[keep]

    def refill(self, blocked_px: np.ndarray) -> int:
        """Detect corners in the key frame's free cells, the cells of ``blocked_px`` (rejected
        corners, which the detector would pick again) counting as taken; returns how many."""
        blocked = np.asarray(blocked_px, np.float32).reshape(-1, 2)
        new = self._detect(self.key_image, np.vstack([self.key_pts, blocked]),
                           self.params.max_features + len(blocked))
        self.n_detections += 1
        if len(new):
            self.key_pts = np.vstack([self.key_pts, new.astype(np.float32)])
            self.key_ids = np.concatenate([self.key_ids, self._new_ids(len(new))])
        return len(new)

    def _lk(self, image: np.ndarray, guess: np.ndarray | None, levels: int) -> tuple[np.ndarray, np.ndarray]:
        p = self.params
        pts1, good, _ = lk_track(self.key_image, image, self.key_pts, p, guess, levels)
        h, w = image.shape[:2]
        b = p.border_px
        good &= (pts1[:, 0] >= b) & (pts1[:, 0] < w - b) & (pts1[:, 1] >= b) & (pts1[:, 1] < h - b)
        return pts1, good

    def _cold_guess(self, image: np.ndarray) -> np.ndarray | None:
        """Initial LK positions of a pair without a prediction: the key features moved by the
        global image shift (phase correlation), or None (LK's pyramid alone)."""
        if not self.params.cold_shift_guess:
            return None
        shift = phase_shift_px(self.key_image, image)
        return None if shift is None else self.key_pts + shift.astype(np.float32).reshape(1, 2)

    def track(self, image: np.ndarray, shift_px: np.ndarray | None = None) -> TrackResult:
        if self.key_image is None:
            raise DicvdError("FeatureTracker.track: call start() with a key frame first")
        p = self.params
        cold = shift_px is None
        levels = p.max_level_cold if cold else p.max_level
        self._cur_image = image
        guess = self._cold_guess(image) if cold else self.key_pts + np.asarray(shift_px, np.float32).reshape(1, 2)
        pts1, good = self._lk(image, guess, levels)
        if not cold and np.count_nonzero(good) < p.retry_fraction * len(self.key_pts):
            # the prediction missed: track the pair again as a first pair
            self.n_retries += 1
            pts1, good = self._lk(image, self._cold_guess(image), p.max_level_cold)
        idx = np.nonzero(good)[0]
        if len(idx) >= p.min_tracks or not p.sift_fallback:
            return TrackResult(self.key_pts[idx], pts1[idx], idx, "lk", len(self.key_pts), self.key_ids[idx])
        s0, s1 = sift_match(self.key_image, image, p)
        return TrackResult(s0, s1, np.full(len(s0), -1), "sift", len(self.key_pts), self._new_ids(len(s0)))

    def advance(self, result: TrackResult, keep: np.ndarray | None = None) -> np.ndarray:
        """Make the last tracked frame the key frame; returns the rows of ``result`` kept.

        The new key features are ``result.pts1[kept]`` followed by newly detected corners.
        """
        if self._cur_image is None:
            raise DicvdError("FeatureTracker.advance: nothing tracked yet")
        keep = np.ones(len(result), bool) if keep is None else np.asarray(keep, bool)
        if result.tracker != "lk":
            keep = np.zeros(len(result), bool)  # SIFT keypoints are poor LK features: start afresh
        kept = np.nonzero(keep)[0][: self.params.max_features]
        pts = result.pts1[kept].astype(np.float32)
        ids = (result.feature[kept] if result.feature is not None else self._new_ids(len(kept))).astype(np.int64)
        self.key_image, self._cur_image = self._cur_image, None
        if len(pts) < self.params.min_features:
            new = self._detect(self.key_image, pts)
            self.n_detections += 1
            if len(new):
                pts = np.vstack([pts, new])
                ids = np.concatenate([ids, self._new_ids(len(new))])
        self.key_pts = pts
        self.key_ids = ids
        return kept


# ---------------------------------------------------------------------------------------------
# Variable-frequency sampling (thesis 5.2.1), shared by the planar, pose and stereo methods
# ---------------------------------------------------------------------------------------------
@dataclass(eq=False)
class Interval:
    """One sample interval of :class:`KeyFrameTracker`: key frame -> tracked frame.

    Flagged intervals (``quality_ok`` False) carry their ``reason`` and no ``result``.
    """

    frame0: int
    frame1: int
    t0_s: float
    t1_s: float
    n_features: int = 0
    flow_px: float = float("nan")
    tracker: str = ""
    quality_ok: bool = False
    reason: str = ""
    result: TrackResult | None = None

    def flagged_row(self) -> dict:
        """The interval as a flagged sample row (NaN values, its reason)."""
        return empty_row(self.t0_s, self.t1_s, self.reason, n_features=self.n_features, flow_px=self.flow_px,
                         tracker=self.tracker)


class KeyFrameTracker:
    """Variable-frequency sampling around a :class:`FeatureTracker` (thesis figs 5.3, 5.6, 5.8).

    ``register_frame(image, t_s, right)`` returns an :class:`Interval` when a sample interval
    completes (or is flagged), else ``None``. The key frame ``I_t`` is held and later frames
    tracked until the features moved ``sampling.min_motion_px``; the correspondences are pruned
    by the tracker alone (LK error, forward-backward, flow consistency) and every surviving
    feature is kept as a key feature of the next interval. With a stereo rig (``geo``) each
    correspondence gets its 3D point in the key frame and in the tracked frame.

    Parameters
    ----------
    track, sampling : TrackParams, SamplingParams
    K, dist : ndarray, optional
        Intrinsics of the (left) camera: the consistency check runs on undistorted flow.
    geo : StereoGeometry, optional
        Stereo rig; then ``register_frame`` needs the right image.
    mount : Mount, optional
        Mounting of the (left) camera: the ground plane is the first stereo depth guess.
    """

    def __init__(self, track: TrackParams = TrackParams(), sampling: SamplingParams = SamplingParams(),
                 K: np.ndarray | None = None, dist: np.ndarray | None = None, geo: StereoGeometry | None = None,
                 mount: Mount | None = None, seed: int = 0):
        self.track_params = track
        self.sampling = sampling
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self.dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
        self.geo = geo
        if geo is not None and self.K is None:
            self.K, self.dist = geo.K1, geo.d1
        self.mount = Mount() if mount is None else mount
        self.tracker = FeatureTracker(track)
        self._rng = np.random.default_rng(seed)
        self.t_key: float | None = None
        self.frame_key = -1
        self.v_px_s: np.ndarray | None = None  # image motion of the last sample, for the prediction
        self.n_tracked = 0  # frames actually tracked (the rest were skipped by the prediction)
        self.n_frames = 0
        self.key_xyz = np.zeros((0, 3))
        self.key_right: np.ndarray | None = None
        self._plane: tuple | None = None  # last ground plane (camera frame): depth guess of new features
        self._stereo_err_ref: float | None = None  # noise level of the left -> right LK error (DN)

    # -- stereo --------------------------------------------------------------------------------
    def _depth_guess(self, pts_px: np.ndarray) -> np.ndarray:
        nl = normalise_px(pts_px, self.geo.K1, self.geo.d1)
        return ground_depth_mm(np.column_stack([nl, np.ones(len(nl))]), self.mount, self._plane)

    def _match(self, left, right, pts_px, depth_mm=None, near_guess=None) -> np.ndarray:
        if len(pts_px) == 0:
            return np.zeros((0, 3))
        z = self._depth_guess(pts_px) if depth_mm is None else depth_mm
        X, _, self._stereo_err_ref = match_stereo(left, right, pts_px, z, self.geo, self.track_params,
                                                  self._stereo_err_ref, near_guess)
        return X

    def _key_xyz(self, image, right, carried: np.ndarray | None) -> None:
        """3D points of the new key features: carried over where known, matched where not.

        Features without a 3D point (outside the overlap of the two views, or rejected by the
        left -> right match: a window across a depth step) are dropped, and corners are detected
        once more in their place if fewer than ``min_features`` remain: a feature without a
        3D point costs tracking time and adds nothing to the stereo method, and on Belgian paving
        half of the corners are on the joints.
        """
        if self.geo is None:
            return
        trk = self.tracker
        n = len(trk.key_pts)
        xyz = np.full((n, 3), np.nan)
        if carried is not None and len(carried):
            xyz[:len(carried)] = carried
        miss = ~np.isfinite(xyz).all(axis=1)
        if miss.any():
            xyz[miss] = self._match(image, right, trk.key_pts[miss])
        bad = ~np.isfinite(xyz).all(axis=1)
        if bad.any():
            rejected = trk.key_pts[bad]
            trk.drop(~bad)
            xyz = xyz[~bad]
            if len(trk.key_pts) < self.track_params.min_features and trk.refill(rejected):
                new = self._match(image, right, trk.key_pts[len(xyz):])
                good = np.isfinite(new).all(axis=1)
                trk.drop(np.concatenate([np.ones(len(xyz), bool), good]))
                xyz = np.vstack([xyz, new[good]])
        self.key_xyz = xyz
        self.key_right = right

    def _set_overlap(self, shape: tuple) -> None:
        """Stereo: detect corners only where the right camera sees the ground too."""
        if self.geo is not None and self.tracker.roi_px is None:
            self.tracker.roi_px = overlap_box_px(self.geo, self.mount, shape, self.track_params.border_px)

    def _update_plane(self, X: np.ndarray) -> None:
        X = X[np.isfinite(X).all(axis=1)]
        if len(X) >= 3:
            nrm, d, _ = fit_plane(X)
            if d > 0 and nrm[2] > 0.5:
                self._plane = (nrm, d)

    def _rigid_consistent(self, X0: np.ndarray, X1: np.ndarray) -> np.ndarray:
        """Features to carry: those without both 3D points, and those moving rigidly with the rest."""
        tol = self.track_params.stereo_carry_mm
        n = len(X0)
        valid = np.isfinite(X0).all(axis=1) & np.isfinite(X1).all(axis=1)
        if tol <= 0 or valid.sum() < 6:
            return np.ones(n, bool)
        _, _, inl, _ = kabsch_ransac(X0[valid], X1[valid], tol, 64, 1, self._rng)
        carry = np.ones(n, bool)
        carry[np.nonzero(valid)[0][~inl]] = False
        return carry

    # -- helpers -------------------------------------------------------------------------------
    def _frame_reason(self, image: np.ndarray) -> str:
        s = self.sampling
        contrast, aniso = image_quality(image)
        if contrast < s.min_contrast_dn:
            return f"textureless: contrast {contrast:.1f} DN < {s.min_contrast_dn:g}"
        if aniso > s.max_anisotropy:
            return f"motion blur: texture anisotropy {aniso:.2f} > {s.max_anisotropy:g}"
        return ""

    def _set_key(self, image, right, t_s: float, frame: int) -> Interval | None:
        reason = self._frame_reason(image)
        if reason:
            self.t_key = None
            return Interval(frame, frame, t_s, t_s, reason=reason)
        n = self.tracker.start(image)
        if n < self.track_params.min_tracks:
            self.t_key = None
            return Interval(frame, frame, t_s, t_s, n_features=n,
                            reason=f"textureless: {n} corners < {self.track_params.min_tracks}")
        self.t_key, self.frame_key = t_s, frame
        self._key_xyz(image, right, None)
        return None

    def _consistent(self, res: TrackResult) -> np.ndarray:
        p = self.track_params
        if not p.consistency or len(res) == 0:
            return np.ones(len(res), bool)
        if self.K is not None:
            flow = undistort_px(res.pts1, self.K, self.dist) - undistort_px(res.pts0, self.K, self.dist)
        else:
            flow = res.flow_px
        _, keep = direction_ransac(flow, p.consistency_angle_deg, p.consistency_magnitude_tol, p.consistency_min_px,
                                   32, self._rng)
        return keep

    # -- main ----------------------------------------------------------------------------------
    def register_frame(self, image: np.ndarray, t_s: float, right: np.ndarray | None = None) -> Interval | None:
        frame = self.n_frames
        self.n_frames += 1
        if image.ndim != 2:
            raise DicvdError(f"frames must be grey [H, W] images, got shape {image.shape}")
        if self.geo is not None and right is None:
            raise DicvdError("stereo tracking: register_frame needs the right image too")
        if self.t_key is None:
            self._set_overlap(image.shape[:2])
            return self._set_key(image, right, t_s, frame)
        s = self.sampling
        tp = self.track_params
        dt = t_s - self.t_key
        if not dt > 0:
            raise DicvdError(f"frame times must increase: t = {t_s!r} s after key frame at {self.t_key!r} s")
        shift = None
        if s.predict and self.v_px_s is not None:
            shift = self.v_px_s * dt
            if abs(shift[0]) >= image.shape[1] or abs(shift[1]) >= image.shape[0]:
                # a gap in the recording (bursts, dropped frames): the ground in view cannot
                # overlap the key frame's, so any matches found are false; start afresh here
                iv = Interval(self.frame_key, frame, self.t_key, t_s,
                              reason=f"no overlap: {np.hypot(*shift):.0f} px of motion predicted in {dt:.3f} s")
                self._set_key(image, right, t_s, frame)
                return iv
            if np.hypot(*shift) < s.skip_margin * s.min_motion_px and dt < min(s.max_skip_s, s.max_hold_s):
                return None  # cannot have moved far enough yet: not even tracked
        f0, t0 = self.frame_key, self.t_key
        reason = self._frame_reason(image)
        if reason:
            # A bad frame cannot be a key frame: drop the key, keep the prediction.
            self.t_key = None
            return Interval(f0, frame, t0, t_s, reason=reason)
        self.n_tracked += 1
        res = self.tracker.track(image, shift)
        n = len(res)
        if n < tp.min_tracks:
            iv = Interval(f0, frame, t0, t_s, n_features=n, tracker=res.tracker,
                          reason=f"tracking failed: {n} good tracks < {tp.min_tracks}")
            self.v_px_s = None
            self._set_key(image, right, t_s, frame)
            return iv
        flow = np.median(res.flow_px, axis=0)
        moved = float(np.hypot(*flow))
        if moved < s.min_motion_px and dt < s.max_hold_s:
            if s.predict:
                self.v_px_s = flow / dt  # refine the prediction, hold I_t
            return None
        if moved < s.min_motion_px:
            iv = Interval(f0, frame, t0, t_s, n_features=n, flow_px=moved, tracker=res.tracker,
                          reason=f"no motion: {moved:.2f} px in {dt:.3f} s < {s.min_motion_px:g} px")
            self.v_px_s = flow / dt
            self.tracker.advance(res)
            self.t_key, self.frame_key = t_s, frame
            self._key_xyz(image, right, None)  # the features moved: match them again
            return iv
        keep = self._consistent(res)
        k = int(np.count_nonzero(keep))
        if k < tp.min_tracks:
            iv = Interval(f0, frame, t0, t_s, n_features=n, flow_px=moved, tracker=res.tracker,
                          reason=f"tracking failed: {k} of {n} tracks move consistently < {tp.min_tracks}")
            self.v_px_s = None
            self._set_key(image, right, t_s, frame)
            return iv
        sub = res.subset(np.nonzero(keep)[0])
        if self.geo is not None:
            if sub.tracker == "lk":
                X0 = self.key_xyz[sub.index]
            else:  # SIFT matches are not key features: match them in the key pair now
                X0 = self._match(self.tracker.key_image, self.key_right, sub.pts0)
            # depth guess in the current frame: the point's key-frame depth (moves by vz dt only)
            z = np.where(np.isfinite(X0[:, 2]), X0[:, 2], self._depth_guess(sub.pts1))
            X1 = self._match(image, right, sub.pts1, z, np.isfinite(X0[:, 2]))
            sub = TrackResult(sub.pts0, sub.pts1, sub.index, sub.tracker, sub.n_key, sub.feature, X0, X1)
            self._update_plane(X1)
            carry = self._rigid_consistent(X0, X1)
        else:
            carry = None
        mean_flow = np.mean(sub.flow_px, axis=0)
        if s.predict:
            self.v_px_s = mean_flow / dt
        kept = self.tracker.advance(sub, carry)
        self.t_key, self.frame_key = t_s, frame
        self._key_xyz(image, right, None if sub.xyz1 is None else sub.xyz1[kept])
        return Interval(f0, frame, t0, t_s, n_features=len(sub), flow_px=float(np.hypot(*np.median(sub.flow_px, 0))),
                        tracker=sub.tracker, quality_ok=True, result=sub)


class KeyFrameOdometry(KeyFrameTracker):
    """A :class:`KeyFrameTracker` with an estimator: frame-by-frame sample rows (KISS-ICP style).

    ``register_frame(image, t_s)`` returns a sample row (dict) when one completes, else
    ``None``. Subclasses implement :meth:`estimate` (the method proper) on the tracker's pruned
    correspondences; the estimator's inliers no longer steer the tracking, so this gives the
    same samples as :func:`track_run` followed by
    :func:`~dicvd.sideslip.estimate.estimate_from_tracks`.
    """

    columns: tuple = ()

    def estimate(self, res: TrackResult, t0_s: float, t1_s: float, image, right) -> tuple[dict, np.ndarray]:
        raise NotImplementedError

    def register_frame(self, image: np.ndarray, t_s: float, right: np.ndarray | None = None) -> dict | None:
        iv = super().register_frame(image, t_s, right)
        if iv is None:
            return None
        if not iv.quality_ok:
            return iv.flagged_row()
        row, _ = self.estimate(iv.result, iv.t0_s, iv.t1_s, image, right)
        row.setdefault("n_features", iv.n_features)
        row.setdefault("flow_px", iv.flow_px)
        row["tracker"] = iv.tracker
        return row


# ---------------------------------------------------------------------------------------------
# Track a whole run into tables
# ---------------------------------------------------------------------------------------------
INTERVAL_COLUMNS = ("sample", "frame0", "frame1", "t0_s", "t1_s", "n_features", "flow_px", "tracker", "quality_ok",
                    "reason")
TRACK_COLUMNS = ("sample", "feature", "x0_px", "y0_px", "x1_px", "y1_px")
XYZ_COLUMNS = ("X0_mm", "Y0_mm", "Z0_mm", "X1_mm", "Y1_mm", "Z1_mm")


def _no_usable(n_frames: int, reasons: list[str]) -> DicvdError:
    counts: dict = {}
    for r in reasons:
        k = r.split(":")[0]
        counts[k] = counts.get(k, 0) + 1
    if not counts:
        return DicvdError(f"side-slip: no usable sample in {n_frames} frames (no motion reached the sampling "
                          "threshold): either the vehicle moved less than sampling.min_motion_px over the clip "
                          "(lower it) or the features could not be followed from frame to frame (check the frame "
                          "rate against the speed: `dicvd rig` prints the maximum speed)")
    return DicvdError(f"side-slip: no usable sample in {n_frames} frames ({counts}); check exposure/focus, "
                      "the texture of the road, or lower sampling.min_motion_px")


def intervals_to_tables(intervals: list[Interval], stereo: bool) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The ``(intervals, tracks)`` tables of :func:`track_run` from a list of :class:`Interval`."""
    iv = pd.DataFrame({
        "sample": np.arange(len(intervals), dtype=np.int64),
        "frame0": np.array([i.frame0 for i in intervals], np.int64),
        "frame1": np.array([i.frame1 for i in intervals], np.int64),
        "t0_s": np.array([i.t0_s for i in intervals], float),
        "t1_s": np.array([i.t1_s for i in intervals], float),
        "n_features": np.array([i.n_features for i in intervals], np.int64),
        "flow_px": np.array([i.flow_px for i in intervals], float),
        "tracker": pd.Series([i.tracker for i in intervals], dtype=object).astype(str),
        "quality_ok": np.array([i.quality_ok for i in intervals], bool),
        "reason": pd.Series([i.reason for i in intervals], dtype=object).astype(str),
    }, columns=list(INTERVAL_COLUMNS))
    cols = {c: [] for c in TRACK_COLUMNS + (XYZ_COLUMNS if stereo else ())}
    for k, i in enumerate(intervals):
        r = i.result
        if r is None:
            continue
        m = len(r)
        cols["sample"].append(np.full(m, k, np.int64))
        cols["feature"].append(np.asarray(r.feature if r.feature is not None else np.full(m, -1), np.int64))
        p0, p1 = np.asarray(r.pts0, float), np.asarray(r.pts1, float)
        for name, a in (("x0_px", p0[:, 0]), ("y0_px", p0[:, 1]), ("x1_px", p1[:, 0]), ("y1_px", p1[:, 1])):
            cols[name].append(a)
        if stereo:
            x0 = r.xyz0 if r.xyz0 is not None else np.full((m, 3), np.nan)
            x1 = r.xyz1 if r.xyz1 is not None else np.full((m, 3), np.nan)
            for j, name in enumerate(XYZ_COLUMNS):
                cols[name].append((x0 if j < 3 else x1)[:, j % 3].astype(float))
    dtypes = {"sample": np.int64, "feature": np.int64}
    tr = pd.DataFrame({c: (np.concatenate(v) if v else np.zeros(0, dtypes.get(c, float))) for c, v in cols.items()})
    return iv, tr


def track_run(frames, t_s, camera, params: TrackParams = TrackParams(), sampling: SamplingParams = SamplingParams(),
              right=None, rig=None, mount=None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Track a run with variable-frequency sampling: the correspondences every method estimates from.

    Parameters
    ----------
    frames : ndarray [N, H, W] uint8, or iterable of [n, H, W] chunks (or of (chunk, t_s) pairs)
        The (left) camera.
    t_s : array_like (N,) or None
        Frame times on the DAQ time base (None: the chunks carry them).
    camera : object with ``K`` and ``dist`` (a ``dicvd.calib`` Calibration, a sim Camera) or
        ``(K, dist)``; for a stereo run the left camera (None: the rig's left camera)
    params, sampling : TrackParams, SamplingParams
    right : like ``frames``, optional
        The right camera of a stereo rig (synchronised with ``frames``); needs ``rig``.
    rig : ``dicvd.calib`` StereoCalibration (``R``, ``T`` mm, ``left``/``right``), sim StereoRig
        or StereoGeometry; only used with ``right``
    mount : Mount, dict ``{height_mm, rpy_deg, xyz_mm}`` or object with ``height_mm``/``rpy_deg``
        Needed for a stereo run (the ground plane is the first depth guess of the matching).

    Returns
    -------
    intervals : DataFrame
        One row per sample interval, flagged ones included: ``sample`` (int, row number),
        ``frame0``, ``frame1`` (frame indices of the key and the tracked frame), ``t0_s``,
        ``t1_s``, ``n_features``, ``flow_px`` (median flow), ``tracker`` (``lk`` / ``sift``),
        ``quality_ok``, ``reason``.
    tracks : DataFrame
        One row per tracked feature per good interval: ``sample``, ``feature`` (track id),
        ``x0_px``, ``y0_px``, ``x1_px``, ``y1_px`` (raw, distorted pixels); for stereo also
        ``X0_mm, Y0_mm, Z0_mm, X1_mm, Y1_mm, Z1_mm`` (left camera frame; NaN where unmatched).

    Raises
    ------
    DicvdError
        Bad input (frames, times, camera, rig), fewer than 2 frames, or no good interval.
    """
    geo = None
    if right is not None:
        if rig is None:
            raise DicvdError("track_run: right frames given but no stereo rig; pass rig= (a StereoCalibration)")
        geo = as_stereo(rig)
        if mount is None:
            raise DicvdError("track_run: stereo tracking needs the mount of the left camera "
                             "({height_mm, rpy_deg}) for the first depth guess")
    if camera is None:
        if geo is None:
            raise DicvdError("track_run: camera is None; pass the calibration (K, dist) of the camera")
        K, dist = geo.K1, geo.d1
    else:
        K, dist = as_intrinsics(camera)
    m = as_mount(mount) if mount is not None else None
    trk = KeyFrameTracker(params, sampling, K, dist, geo, m)
    out: list[Interval] = list(feed(trk, frames, t_s, right if geo is not None else None))
    if trk.n_frames < 2:
        raise DicvdError(f"side-slip: {trk.n_frames} frame(s); need at least 2 overlapping frames")
    if not any(i.quality_ok for i in out):
        raise _no_usable(trk.n_frames, [i.reason for i in out])
    return intervals_to_tables(out, geo is not None)


def feed(pipeline, frames, t_s, right=None):
    """Push frames (and, for a stereo rig, the right frames) through ``pipeline.register_frame``;
    yield what it returns for each completed sample. Shared by tracking and the live pipelines."""
    if right is None:
        for img, t in iter_frames(frames, t_s):
            out = pipeline.register_frame(img, t)
            if out is not None:
                yield out
        return
    for (img, t), (rimg, _) in zip(iter_frames(frames, t_s), iter_frames(right, t_s), strict=True):
        if rimg.shape != img.shape:
            raise DicvdError(f"stereo frames: left {img.shape} and right {rimg.shape} differ in size")
        out = pipeline.register_frame(img, t, rimg)
        if out is not None:
            yield out


def iter_frames(frames, t_s=None):
    """Yield ``(image, t_s)`` from a [N, H, W] stack or an iterable of [n, H, W] chunks.

    ``t_s`` is the array of all frame times (DAQ time base) or None to use the chunks'
    own ``(frames, times)`` pairs.
    """
    t_all = None if t_s is None else np.asarray(t_s, dtype=float).ravel()
    if isinstance(frames, np.ndarray):
        chunks = [frames if frames.ndim == 3 else frames[None]]
    else:
        chunks = frames
    i = 0
    for chunk in chunks:
        if isinstance(chunk, tuple):
            chunk, tc = chunk
            tc = np.asarray(tc, dtype=float).ravel()
        else:
            tc = None
        chunk = np.asarray(chunk)
        if chunk.ndim == 2:
            chunk = chunk[None]
        if chunk.ndim != 3:
            raise DicvdError(f"frames: expected [N, H, W] chunks of grey images, got shape {chunk.shape}")
        if chunk.dtype != np.uint8:
            raise DicvdError(f"frames: expected uint8 images, got {chunk.dtype}; convert (e.g. >> 8 for 16-bit)")
        for j in range(chunk.shape[0]):
            if tc is not None:
                t = float(tc[j])
            elif t_all is not None:
                if i >= t_all.size:
                    raise DicvdError(f"frames: more frames than timestamps ({t_all.size})")
                t = float(t_all[i])
            else:
                raise DicvdError("frames: no timestamps; pass t_s or chunks of (frames, t_s)")
            yield chunk[j], t
            i += 1
    if t_all is not None and i != t_all.size:
        raise DicvdError(f"frames: {i} frames but {t_all.size} timestamps")
