"""Feature tracking for the ground camera: corners + pyramidal LK with prediction, SIFT fallback.

Thesis section 4.1.1 / 5.2: corners are tracked from frame to frame by pyramidal Lucas-Kanade;
features with a large LK error are rejected (and here also those failing a forward-backward
check). What makes it fast (DESIGN.md's measured costs: corner detection ~6 ms, LK ~2-6 ms per
640x480 frame):

* tracks are *kept* across frames: the tracked points of one sample are the features of the
  next; corners are detected again only when too few survive, and then only in the empty cells
  of a grid (FAST, ~0.5 ms, instead of Shi-Tomasi over the whole frame);
* positions are *predicted* from the previous motion and passed as the initial flow
  (``OPTFLOW_USE_INITIAL_FLOW``), so one pyramid level above the image suffices;
* variable-frequency sampling (:class:`KeyFrameOdometry`): the key frame ``I_t`` is held and
  ``I_t+k`` advanced until the motion exceeds a threshold (thesis 5.2.1); with a prediction the
  frames that cannot reach the threshold are not tracked at all.

When LK fails (too few good tracks: a jump, a dropped frame, a speed change the prediction
missed) the pair is matched with SIFT instead (thesis 4.1.2: slower but takes large motions).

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

from dataclasses import dataclass, field

import cv2
import numpy as np

from dicvd.errors import DicvdError
from dicvd.sideslip.vehicle import empty_row

__all__ = [
    "TrackParams",
    "SamplingParams",
    "TrackResult",
    "detect_corners",
    "lk_track",
    "sift_match",
    "image_quality",
    "FeatureTracker",
    "KeyFrameOdometry",
    "as_intrinsics",
    "undistort_px",
    "normalise_px",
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
        Pyramid levels with a prediction / without one (first pair, after a reset).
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
    """

    max_features: int = 120
    min_features: int = 70
    detector: str = "fast"
    fast_threshold: int = 20
    gftt_quality: float = 0.01
    min_distance_px: float = 12.0
    border_px: int = 12
    win_size_px: int = 15
    max_level: int = 1
    max_level_cold: int = 3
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

    def __post_init__(self) -> None:
        if self.detector not in ("fast", "gftt"):
            raise DicvdError(f"TrackParams: detector must be 'fast' or 'gftt', got {self.detector!r}")
        if not 0 < self.min_features <= self.max_features:
            raise DicvdError(f"TrackParams: need 0 < min_features <= max_features, got "
                             f"{self.min_features}, {self.max_features}")
        if self.win_size_px < 5 or self.win_size_px % 2 == 0:
            raise DicvdError(f"TrackParams: win_size_px must be odd and >= 5, got {self.win_size_px}")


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
    """

    pts0: np.ndarray
    pts1: np.ndarray
    index: np.ndarray
    tracker: str
    n_key: int

    @property
    def flow_px(self) -> np.ndarray:
        return self.pts1 - self.pts0

    def __len__(self) -> int:
        return int(self.pts0.shape[0])


# ---------------------------------------------------------------------------------------------
# Camera helpers
# ---------------------------------------------------------------------------------------------
def as_intrinsics(camera) -> tuple[np.ndarray, np.ndarray]:
    """``(K, dist)`` from a sim ``Camera``, a calibration (``.K``, ``.dist``) or a ``(K, dist)`` pair."""
    if isinstance(camera, tuple) and len(camera) == 2:
        K, dist = camera
    elif hasattr(camera, "K") and hasattr(camera, "dist"):
        K, dist = camera.K, camera.dist
    else:
        raise DicvdError(f"camera: expected an object with K and dist (or a (K, dist) pair), got {type(camera).__name__}")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).ravel()
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DicvdError(f"camera: focal lengths must be positive, K = {K.tolist()}")
    return K, dist


def normalise_px(pts_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Raw pixels (N, 2) -> undistorted normalised coordinates (N, 2) (z = 1 rays)."""
    p = np.asarray(pts_px, dtype=np.float64).reshape(-1, 1, 2)
    if p.shape[0] == 0:
        return np.zeros((0, 2))
    if np.any(dist):
        xy = cv2.undistortPointsIter(p, K, dist, None, None,
                                     (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10))
        return xy.reshape(-1, 2)
    # No distortion: a plain affine map, far cheaper than undistortPoints.
    q = p.reshape(-1, 2)
    return np.column_stack([(q[:, 0] - K[0, 2]) / K[0, 0] - K[0, 1] * (q[:, 1] - K[1, 2]) / (K[0, 0] * K[1, 1]),
                            (q[:, 1] - K[1, 2]) / K[1, 1]])


def undistort_px(pts_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Raw pixels -> pixels of the ideal pinhole camera with the same K (P = K)."""
    if not np.any(dist):
        return np.asarray(pts_px, dtype=np.float64).reshape(-1, 2)
    n = normalise_px(pts_px, K, dist)
    return np.column_stack([K[0, 0] * n[:, 0] + K[0, 1] * n[:, 1] + K[0, 2], K[1, 1] * n[:, 1] + K[1, 2]])


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------
def _grid_shape(shape: tuple[int, int], n: int) -> tuple[int, int]:
    h, w = shape
    cell = max(8.0, np.sqrt(h * w / (1.5 * n)))  # ~1.5 cells per wanted feature
    return max(1, int(round(h / cell))), max(1, int(round(w / cell)))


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
    kps = cv2.FastFeatureDetector_create(params.fast_threshold, True).detect(image)
    if len(kps) < 2 * n_want:
        kps = cv2.FastFeatureDetector_create(max(1, params.fast_threshold // 2), True).detect(image)
    if not kps:
        return np.zeros((0, 2), np.float32)
    pts = cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32)
    resp = np.fromiter((k.response for k in kps), np.float32, len(kps))
    inside = (pts[:, 0] >= b) & (pts[:, 0] < w - b) & (pts[:, 1] >= b) & (pts[:, 1] < h - b)
    pts, resp = pts[inside], resp[inside]
    gh, gw = _grid_shape((h, w), n_max)
    def cell_of(p):
        cy = np.minimum((p[:, 1] * gh / h).astype(np.int64), gh - 1)
        cx = np.minimum((p[:, 0] * gw / w).astype(np.int64), gw - 1)
        return cy * gw + cx
    cells = cell_of(pts)
    taken = np.zeros(gh * gw, bool)
    if len(existing):
        taken[cell_of(existing)] = True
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
    and OpenCV's Python binding cannot reuse pre-built pyramids (opencv#4777), so every level
    costs a pyramid build.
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
    h, w = image.shape[:2]
    # every 4th pixel: ~20x cheaper than an area resize, and blur/texture survive decimation
    small = np.ascontiguousarray(image[::4, ::4], dtype=np.float32)
    contrast = float(small.std())
    gx = cv2.Sobel(small, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(small, cv2.CV_32F, 0, 1, ksize=3)
    jxx, jyy, jxy = float(np.mean(gx * gx)), float(np.mean(gy * gy)), float(np.mean(gx * gy))
    tr, det = jxx + jyy, jxx * jyy - jxy * jxy
    if tr <= 1e-9:
        return contrast, 0.0
    disc = np.sqrt(max(tr * tr / 4 - det, 0.0))
    lmax, lmin = tr / 2 + disc, tr / 2 - disc
    return contrast, float(1.0 - lmin / lmax)


# ---------------------------------------------------------------------------------------------
# Tracker with kept tracks and prediction
# ---------------------------------------------------------------------------------------------
class FeatureTracker:
    """Key-frame feature tracker: features of the key frame ``I_t`` tracked into later frames.

    ``start(image)`` sets the first key frame; ``track(image, shift_px)`` tracks the key
    features into ``image`` (``shift_px``: predicted displacement, the initial LK flow);
    ``advance(result, keep)`` makes the tracked frame the new key frame, keeping the tracked
    points that ``keep`` selects and detecting new corners only if fewer than
    ``min_features`` survive.
    """

    def __init__(self, params: TrackParams = TrackParams()):
        self.params = params
        self.key_image: np.ndarray | None = None
        self.key_pts = np.zeros((0, 2), np.float32)
        self._cur_image = None
        self.n_detections = 0

    def start(self, image: np.ndarray) -> int:
        """Set the key frame and detect its corners; returns how many."""
        self.key_image = image
        self.key_pts = detect_corners(image, self.params)
        self.n_detections += 1
        return len(self.key_pts)

    def track(self, image: np.ndarray, shift_px: np.ndarray | None = None) -> TrackResult:
        if self.key_image is None:
            raise DicvdError("FeatureTracker.track: call start() with a key frame first")
        p = self.params
        cold = shift_px is None
        levels = p.max_level_cold if cold else p.max_level
        self._cur_image = image
        guess = None if cold else self.key_pts + np.asarray(shift_px, np.float32).reshape(1, 2)
        pts1, good, _ = lk_track(self.key_image, image, self.key_pts, p, guess, levels)
        h, w = image.shape[:2]
        b = p.border_px
        good &= (pts1[:, 0] >= b) & (pts1[:, 0] < w - b) & (pts1[:, 1] >= b) & (pts1[:, 1] < h - b)
        idx = np.nonzero(good)[0]
        if len(idx) >= p.min_tracks or not p.sift_fallback:
            return TrackResult(self.key_pts[idx], pts1[idx], idx, "lk", len(self.key_pts))
        s0, s1 = sift_match(self.key_image, image, p)
        return TrackResult(s0, s1, np.full(len(s0), -1), "sift", len(self.key_pts))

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
        self.key_image, self._cur_image = self._cur_image, None
        if len(pts) < self.params.min_features:
            new = detect_corners(self.key_image, self.params, pts)
            self.n_detections += 1
            pts = np.vstack([pts, new]) if len(new) else pts
        self.key_pts = pts
        return kept


# ---------------------------------------------------------------------------------------------
# Variable-frequency sampling pipeline (shared by the planar, pose and stereo methods)
# ---------------------------------------------------------------------------------------------
class KeyFrameOdometry:
    """Variable-frequency sampling around a :class:`FeatureTracker` (thesis figs 5.3, 5.6, 5.8).

    ``register_frame(image, t_s)`` returns a sample row (dict) when one completes, else
    ``None``. Subclasses implement :meth:`estimate` (the method proper) and may hook
    :meth:`on_key` (the stereo method keeps 3D points per feature).
    """

    columns: tuple = ()

    def __init__(self, track: TrackParams, sampling: SamplingParams):
        self.track_params = track
        self.sampling = sampling
        self.tracker = FeatureTracker(track)
        self.t_key: float | None = None
        self.v_px_s: np.ndarray | None = None  # image motion of the last sample, for the prediction
        self.n_tracked = 0  # frames actually tracked (the rest were skipped by the prediction)
        self.n_frames = 0

    # -- hooks ---------------------------------------------------------------------------------
    def estimate(self, res: TrackResult, t0_s: float, t1_s: float, image, right) -> tuple[dict, np.ndarray]:
        raise NotImplementedError

    def on_key(self, image, right, kept: np.ndarray) -> None:
        """Called after a new key frame is set; ``kept``: rows of the last result carried over
        (they are the first ``len(kept)`` key features, newly detected ones follow)."""

    # -- helpers -------------------------------------------------------------------------------
    def _frame_reason(self, image: np.ndarray) -> str:
        s = self.sampling
        contrast, aniso = image_quality(image)
        if contrast < s.min_contrast_dn:
            return f"textureless: contrast {contrast:.1f} DN < {s.min_contrast_dn:g}"
        if aniso > s.max_anisotropy:
            return f"motion blur: texture anisotropy {aniso:.2f} > {s.max_anisotropy:g}"
        return ""

    def _set_key(self, image, right, t_s: float) -> dict | None:
        reason = self._frame_reason(image)
        if reason:
            self.t_key = None
            return empty_row(t_s, t_s, reason)
        n = self.tracker.start(image)
        if n < self.track_params.min_tracks:
            self.t_key = None
            return empty_row(t_s, t_s, f"textureless: {n} corners < {self.track_params.min_tracks}", n_features=n)
        self.t_key = t_s
        self.on_key(image, right, np.zeros(0, np.int64))
        return None

    # -- main ----------------------------------------------------------------------------------
    def register_frame(self, image: np.ndarray, t_s: float, right: np.ndarray | None = None) -> dict | None:
        self.n_frames += 1
        if image.ndim != 2:
            raise DicvdError(f"frames must be grey [H, W] images, got shape {image.shape}")
        if self.t_key is None:
            return self._set_key(image, right, t_s)
        s = self.sampling
        dt = t_s - self.t_key
        if not dt > 0:
            raise DicvdError(f"frame times must increase: t = {t_s!r} s after key frame at {self.t_key!r} s")
        shift = None
        if s.predict and self.v_px_s is not None:
            shift = self.v_px_s * dt
            if np.hypot(*shift) < s.skip_margin * s.min_motion_px and dt < min(s.max_skip_s, s.max_hold_s):
                return None  # cannot have moved far enough yet: not even tracked
        reason = self._frame_reason(image)
        if reason:
            # A bad frame cannot be a key frame: drop the key, keep the prediction.
            row = empty_row(self.t_key, t_s, reason)
            self.t_key = None
            return row
        self.n_tracked += 1
        res = self.tracker.track(image, shift)
        n = len(res)
        if n < self.track_params.min_tracks:
            row = empty_row(self.t_key, t_s, f"tracking failed: {n} good tracks < {self.track_params.min_tracks}",
                            n_features=n, tracker=res.tracker)
            self.v_px_s = None
            self._set_key(image, right, t_s)
            return row
        flow = np.median(res.flow_px, axis=0)
        moved = float(np.hypot(*flow))
        if moved < s.min_motion_px and dt < s.max_hold_s:
            if s.predict:
                self.v_px_s = flow / dt  # refine the prediction, hold I_t
            return None
        if moved < s.min_motion_px:
            row = empty_row(self.t_key, t_s, f"no motion: {moved:.2f} px in {dt:.3f} s < {s.min_motion_px:g} px",
                            n_features=n, flow_px=moved, tracker=res.tracker)
            self.v_px_s = flow / dt
            kept = self.tracker.advance(res)
            self.t_key = t_s
            self.on_key(image, right, kept)
            return row
        row, inliers = self.estimate(res, self.t_key, t_s, image, right)
        row.setdefault("n_features", n)
        row.setdefault("flow_px", moved)
        row["tracker"] = res.tracker
        if s.predict:
            f = np.mean(res.flow_px[inliers], axis=0) if np.count_nonzero(inliers) else flow
            self.v_px_s = f / dt
        kept = self.tracker.advance(res, inliers)
        self.t_key = t_s
        self.on_key(image, right, kept)
        return row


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
