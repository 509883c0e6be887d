"""Calibration target specs, object points and detection in images.

Three planar targets are supported, all through OpenCV (thesis section 3.4.3):

- ``chessboard``: ``cols`` x ``rows`` *inner* corners (a board of 10 x 7 squares has 9 x 6
  inner corners), ``square_mm`` the square side. Detected with ``cv2.findChessboardCorners`` +
  ``cv2.cornerSubPix`` ("classic") or the sector-based ``cv2.findChessboardCornersSB`` ("sb");
  each image is tried with one then the other and the method that worked is recorded.
- ``circles``: symmetric grid of ``cols`` x ``rows`` dark circles on white, centres
  ``spacing_mm`` apart.
- ``acircles``: OpenCV's asymmetric grid, ``cols`` circles per row, ``rows`` rows; circle
  ``j`` of row ``i`` is at ``((2 j + i % 2) s, i s)`` with ``s = spacing_mm`` (OpenCV's
  ``samples/cpp/calibration.cpp`` layout, so neighbouring circles are ``s sqrt(2)`` apart).

Object points lie in the target plane ``Z = 0``, X along a row (``cols``), Y along a column
(``rows``), in millimetres, so calibrated translations come out in millimetres.

Example
-------
>>> spec = TargetSpec("chessboard", cols=9, rows=6, square_mm=25.0)
>>> object_points(spec).shape
(54, 3)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from dicvd.errors import DicvdError

__all__ = [
    "TargetSpec",
    "DetectionParams",
    "Detection",
    "object_points",
    "read_image",
    "detect_target",
    "detect_targets",
    "require_detections",
    "found_views",
    "refine_points_fronto_parallel",
]

TARGET_KINDS = ("chessboard", "circles", "acircles")
CHESSBOARD_METHODS = ("classic", "sb")


@dataclass(frozen=True)
class TargetSpec:
    """A planar calibration target.

    Parameters
    ----------
    kind : {"chessboard", "circles", "acircles"}
    cols, rows : int
        Inner corners (chessboard) or circles per row / number of rows (grids).
    square_mm : float
        Chessboard square side, or circle spacing ``s`` for the grids (see module doc).

    Example
    -------
    >>> TargetSpec.from_dict({"type": "acircles", "cols": 4, "rows": 11, "spacing_mm": 20}).kind
    'acircles'
    """

    kind: str
    cols: int
    rows: int
    square_mm: float

    def __post_init__(self):
        if self.kind not in TARGET_KINDS:
            raise DicvdError(f"target type {self.kind!r} is unknown; use one of {list(TARGET_KINDS)}")
        if int(self.cols) < 2 or int(self.rows) < 2:
            raise DicvdError(f"target cols/rows must be >= 2, got {self.cols}x{self.rows}")
        if not float(self.square_mm) > 0:
            raise DicvdError(f"target square_mm/spacing_mm must be > 0, got {self.square_mm}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """(cols, rows) as OpenCV's ``patternSize``."""
        return (int(self.cols), int(self.rows))

    @property
    def n_points(self) -> int:
        return int(self.cols) * int(self.rows)

    def describe(self) -> str:
        what = "inner corners" if self.kind == "chessboard" else "circles"
        return f"{self.kind} {self.cols}x{self.rows} {what}"

    @classmethod
    def from_dict(cls, d: dict) -> "TargetSpec":
        """Build from ``{type|kind, cols, rows, square_mm|spacing_mm}`` (the campaign-spec shape)."""
        try:
            kind = d.get("type", d.get("kind"))
            size = d.get("square_mm", d.get("spacing_mm"))
            if kind is None:
                raise KeyError("type")
            if size is None:
                raise KeyError("square_mm (or spacing_mm)")
            return cls(str(kind), int(d["cols"]), int(d["rows"]), float(size))
        except KeyError as exc:
            raise DicvdError(f"calibration target: missing key {exc.args[0]!r}; "
                             "expected {type, cols, rows, square_mm|spacing_mm}") from None

    def to_dict(self) -> dict:
        key = "square_mm" if self.kind == "chessboard" else "spacing_mm"
        return {"type": self.kind, "cols": int(self.cols), "rows": int(self.rows), key: float(self.square_mm)}


@dataclass(frozen=True)
class DetectionParams:
    """Detection settings.

    Parameters
    ----------
    methods : tuple of str
        Chessboard detectors in the order tried: "classic" (findChessboardCorners + cornerSubPix,
        OpenCV's calibration sample) and/or "sb" (findChessboardCornersSB, more robust to blur
        and noise, sub-pixel by itself).
    subpix_win_px : int or None
        cornerSubPix half window. None: 11 (OpenCV's sample) capped at 40 % of the smallest
        corner spacing so the window never spans a neighbouring corner.
    """

    methods: tuple[str, ...] = CHESSBOARD_METHODS
    subpix_win_px: int | None = None
    subpix_max_iter: int = 30
    subpix_eps: float = 1e-4


@dataclass(frozen=True, eq=False)
class Detection:
    """The target found (or not) in one image.

    ``corners_px`` is (N, 2) float32 in the order of :func:`object_points`, or None;
    ``method`` names the detector that worked ("classic", "sb", "circles", "acircles", "").
    """

    name: str
    image_size_px: tuple[int, int]  # (width, height)
    corners_px: np.ndarray | None
    method: str = ""

    @property
    def found(self) -> bool:
        return self.corners_px is not None


def object_points(spec: TargetSpec) -> np.ndarray:
    """Target points in the target frame (mm), float32 (N, 3), in OpenCV's detection order.

    Example
    -------
    >>> object_points(TargetSpec("chessboard", 3, 2, 10.0))[:, :2].tolist()
    [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [0.0, 10.0], [10.0, 10.0], [20.0, 10.0]]
    """
    cols, rows = spec.pattern_size
    s = float(spec.square_mm)
    i, j = np.meshgrid(np.arange(rows), np.arange(cols), indexing="ij")  # i: row, j: column
    if spec.kind == "acircles":
        x = (2 * j + i % 2) * s
    else:
        x = j * s
    y = i * s
    pts = np.zeros((rows * cols, 3), np.float32)
    pts[:, 0] = x.ravel()
    pts[:, 1] = y.ravel()
    return pts


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as 8-bit grey, raising DicvdError when it cannot be read."""
    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        why = "does not exist" if not p.exists() else "is not a readable image (corrupt or unsupported format)"
        raise DicvdError(f"calibration image {p} {why}; fix or remove it from the list")
    return img


def _as_gray(image: np.ndarray | str | Path) -> np.ndarray:
    if isinstance(image, (str, Path)):
        return read_image(image)
    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        # Detectors need 8 bit; scale floats in [0, 1] and clip everything else.
        img = np.clip(img * 255.0 if img.dtype.kind == "f" and img.max() <= 1.0 else img, 0, 255).astype(np.uint8)
    return img


def _subpix_window(corners: np.ndarray, spec: TargetSpec, params: DetectionParams) -> int:
    if params.subpix_win_px is not None:
        return int(params.subpix_win_px)
    grid = corners.reshape(spec.rows, spec.cols, 2)
    d_row = np.linalg.norm(np.diff(grid, axis=1), axis=2).min()
    d_col = np.linalg.norm(np.diff(grid, axis=0), axis=2).min()
    return int(np.clip(0.4 * min(d_row, d_col), 2, 11))


def _detect_chessboard(gray, spec, params) -> tuple[np.ndarray | None, str]:
    size = spec.pattern_size
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, params.subpix_max_iter, params.subpix_eps)
    for method in params.methods:
        if method == "classic":
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            ok, corners = cv2.findChessboardCorners(gray, size, flags=flags)
        elif method == "sb":
            flags = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
            ok, corners = cv2.findChessboardCornersSB(gray, size, flags=flags)
        else:
            raise DicvdError(f"chessboard detection method {method!r} is unknown; use {list(CHESSBOARD_METHODS)}")
        if ok:
            # cornerSubPix after SB too: on rendered, distorted, tilted boards SB's own corners were
            # 0.1-0.3 px RMS off the truth, cornerSubPix's 0.05 px (and on OpenCV's real stereo set
            # RMS 0.26 px vs 0.18 px).
            corners = np.ascontiguousarray(corners, np.float32).reshape(-1, 1, 2)
            win = _subpix_window(corners, spec, params)
            corners = cv2.cornerSubPix(gray, corners, (win, win), (-1, -1), crit)
            return corners.reshape(-1, 2).astype(np.float32), method
    return None, ""


def _detect_circles(gray, spec) -> tuple[np.ndarray | None, str]:
    flags = cv2.CALIB_CB_ASYMMETRIC_GRID if spec.kind == "acircles" else cv2.CALIB_CB_SYMMETRIC_GRID
    # OpenCV's default blob detector merges blobs closer than 10 px (the far side of a tilted
    # board: a wrong grid with centres 5-10 px off) and drops blobs over 5000 px^2 (close-ups);
    # try a permissive detector first, then the default one.
    for det in (_blob_detector(), None):
        if det is None:
            ok, centres = cv2.findCirclesGrid(gray, spec.pattern_size, flags=flags)
        else:
            ok, centres = cv2.findCirclesGrid(gray, spec.pattern_size, flags=flags, blobDetector=det)
        if ok and _plausible_grid(centres.reshape(-1, 2)):
            return centres.reshape(-1, 2).astype(np.float32), spec.kind
    return None, ""


def _plausible_grid(pts: np.ndarray) -> bool:
    """Reject grids with two centres on one circle (a blob found twice), which findCirclesGrid can return."""
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    nearest = d.min(axis=1)
    return bool(nearest.min() > 0.4 * np.median(nearest))


def _blob_detector():
    p = cv2.SimpleBlobDetector_Params()
    p.minArea = 8
    p.maxArea = 1e5
    p.minDistBetweenBlobs = 5
    return cv2.SimpleBlobDetector_create(p)


def detect_target(image: np.ndarray | str | Path, spec: TargetSpec, *, name: str | None = None,
                  params: DetectionParams = DetectionParams()) -> Detection:
    """Find the target in one image (array or path).

    Example
    -------
    >>> import numpy as np
    >>> d = detect_target(np.zeros((48, 64), np.uint8), TargetSpec("chessboard", 9, 6, 25.0), name="blank")
    >>> d.found, d.name
    (False, 'blank')
    """
    if name is None:
        name = str(image) if isinstance(image, (str, Path)) else "image"
    gray = _as_gray(image)
    h, w = gray.shape[:2]
    if spec.kind == "chessboard":
        corners, method = _detect_chessboard(gray, spec, params)
    else:
        corners, method = _detect_circles(gray, spec)
    return Detection(name=name, image_size_px=(w, h), corners_px=corners, method=method)


def detect_targets(images: Sequence[np.ndarray | str | Path], spec: TargetSpec, *,
                   names: Sequence[str] | None = None,
                   params: DetectionParams = DetectionParams(),
                   progress=None, label: str = "target views") -> list[Detection]:
    """Detect the target in every image; views without a detection come back with ``found=False``.

    All images must have the same size (one camera); unreadable files raise DicvdError.
    ``progress(label, done, total, unit)``, when given, is called after each image (detection
    and its sub-pixel refinement are most of a calibration's time).
    """
    images = list(images)
    if names is None:
        names = [Path(im).name if isinstance(im, (str, Path)) else f"view{k:03d}" for k, im in enumerate(images)]
    if len(names) != len(images):
        raise DicvdError(f"{len(names)} names given for {len(images)} calibration images")
    dets = []
    for im, n in zip(images, names):
        dets.append(detect_target(im, spec, name=n, params=params))
        if progress is not None:
            progress(label, len(dets), len(images), unit="view")
    sizes = {d.image_size_px for d in dets}
    if len(sizes) > 1:
        by_size = {s: [d.name for d in dets if d.image_size_px == s][:3] for s in sizes}
        raise DicvdError(f"calibration images of one camera differ in size: {by_size}; "
                         "use images from one camera at one resolution")
    return dets


# Fronto-parallel refinement (Datta, Kim & Kanade 2009, "Accurate camera calibration using iterative
# refinement of control points"): with a first calibration, each view is resampled onto the target
# plane (undistorted, perspective removed) and the points are located again there, where every
# corner has the same square neighbourhood, then mapped back through the same model. Sampling:
# at least 32 px per square and 2x the widest square of the view (on the renders corner error
# 0.019 px RMS at 1x, 0.015 px at 2x; the real set's RMS rose at 1x, not at 2x).
_FP_SPACING_PX = 32
_FP_OVERSAMPLE = 2.0
# cornerSubPix half window as a fraction of that spacing: the neighbouring corners' crossing edges
# are one spacing away, so 0.6 keeps them out of the window (0.4 and 0.8 were worse on the renders).
_FP_WIN_FRACTION = 0.6


def _fronto_parallel_image(gray, spec: TargetSpec, K, dist, rvec, tvec, spacing_px: float):
    """The view resampled on the target plane: (image float32, mm per px, offset mm, inside-image mask)."""
    s = float(spec.square_mm)
    obj = object_points(spec)
    x0, y0 = float(obj[:, 0].min()) - s, float(obj[:, 1].min()) - s  # one spacing around the outer points
    x1, y1 = float(obj[:, 0].max()) + s, float(obj[:, 1].max()) + s
    mm_px = s / spacing_px
    xs = np.arange(x0, x1 + 1e-9, mm_px)
    ys = np.arange(y0, y1 + 1e-9, mm_px)
    gx, gy = np.meshgrid(xs, ys)
    uv = _project_plane(gx, gy, K, dist, rvec, tvec).astype(np.float32)
    h, w = gray.shape[:2]
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)
    can = cv2.remap(np.asarray(gray, np.float32), uv[..., 0], uv[..., 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return can, mm_px, (x0, y0), inside


def _project_plane(gx, gy, K, dist, rvec, tvec) -> np.ndarray:
    """Pixels (..., 2) of target-plane points (gx, gy, 0): OpenCV's model (k1, k2, p1, p2, k3) in numpy.

    ``cv2.projectPoints`` took 80 ms per resampled view; this is the same formula, ~10x faster.
    Other distortion models go through OpenCV.
    """
    d = np.ravel(np.asarray(dist, float))
    R, _ = cv2.Rodrigues(np.asarray(rvec, float).reshape(3))
    t = np.asarray(tvec, float).reshape(3)
    if d.size > 5 and np.any(d[5:] != 0):
        plane = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
        uv, _ = cv2.projectPoints(plane, R, t, np.asarray(K, float), d)
        return uv.reshape(gx.shape + (2,))
    k1, k2, p1, p2, k3 = np.concatenate([d, np.zeros(5)])[:5]
    X = R[0, 0] * gx + R[0, 1] * gy + t[0]
    Y = R[1, 0] * gx + R[1, 1] * gy + t[1]
    Z = R[2, 0] * gx + R[2, 1] * gy + t[2]
    x, y = X / Z, Y / Z
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    K = np.asarray(K, float)
    # No skew term: cv2.projectPoints (the way back) ignores K[0, 1] too.
    return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)


def refine_points_fronto_parallel(image, spec: TargetSpec, K, dist, rvec, tvec, points_px, *,
                                  max_shift_px: float = 1.0) -> np.ndarray:
    """Locate the target points again on the fronto-parallel view given by a calibration; (N, 2) float32.

    ``(K, dist, rvec, tvec)`` are a first calibration of the camera and this view's pose,
    ``points_px`` the first detection (N, 2). The view is resampled onto the target plane
    (:data:`_FP_SPACING_PX` px per spacing at least, never coarser than the image), the points are
    found there and projected back with the same model, so an error of the first calibration
    cancels (the resampled image shows the true point wherever the model puts it); only its
    smoothness matters. Chessboard corners by ``cornerSubPix`` with a window of
    :data:`_FP_WIN_FRACTION` of the spacing; circle centres as the centroid of darkness in a disc
    around each centre (on the plane a circle is a circle, so its centroid is its centre: this
    removes the perspective/distortion bias of blob centroids in the image). Points whose window
    leaves the image, or that would move more than ``max_shift_px`` (a failed refinement), keep
    the first detection.
    """
    pts = np.asarray(points_px, np.float32).reshape(-1, 2)
    gray = _as_gray(image)
    grid = pts.reshape(spec.rows, spec.cols, 2)
    widest = max(np.linalg.norm(np.diff(grid, axis=1), axis=2).max(), np.linalg.norm(np.diff(grid, axis=0), axis=2).max())
    if spec.kind == "acircles":
        widest /= 2.0  # row neighbours are 2 s apart
    # Resampling coarser than the image loses detail (real set: RMS 0.28 px at 16 px per square, 0.18 px at 2x the image).
    spacing = max(_FP_SPACING_PX, _FP_OVERSAMPLE * float(widest))
    can, mm_px, (x0, y0), inside = _fronto_parallel_image(gray, spec, K, dist, rvec, tvec, spacing)
    obj = object_points(spec)
    c0 = np.column_stack([(obj[:, 0] - x0) / mm_px, (obj[:, 1] - y0) / mm_px]).astype(np.float32)
    if spec.kind == "chessboard":
        win = int(_FP_WIN_FRACTION * spacing)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-6)
        c = cv2.cornerSubPix(can, c0.reshape(-1, 1, 2).copy(), (win, win), (-1, -1), crit).reshape(-1, 2)
    else:
        nearest = spacing * (np.sqrt(2.0) if spec.kind == "acircles" else 1.0)
        win = int(np.ceil(_FP_DISC_FRACTION * nearest))
        c = _dark_centroids(can, c0, _FP_DISC_FRACTION * nearest).astype(np.float32)
    back = np.column_stack([c[:, 0] * mm_px + x0, c[:, 1] * mm_px + y0, np.zeros(len(c))])
    out, _ = cv2.projectPoints(back, np.asarray(rvec, float), np.asarray(tvec, float), np.asarray(K, float),
                               np.asarray(dist, float))
    out = out.reshape(-1, 2).astype(np.float32)
    ok = np.all(np.isfinite(out), axis=1) & (np.linalg.norm(out - pts, axis=1) <= max_shift_px)
    for k, (u, v) in enumerate(np.rint(c0).astype(int)):
        # The window (plus the gradient's 1 px) must be image, not replicated border.
        ok[k] &= bool(inside[max(v - win - 1, 0):v + win + 2, max(u - win - 1, 0):u + win + 2].all())
    return np.where(ok[:, None], out, pts)


# Circle grids: disc radius as a fraction of the distance to the nearest neighbouring centre. It
# must hold the whole blurred circle (the target's radius is not in the spec; OpenCV's pattern and
# ours have 0.3 of the spacing) and no part of a neighbour (at 1 - 0.3 = 0.7 of it).
_FP_DISC_FRACTION = 0.5


def _dark_centroids(img: np.ndarray, start: np.ndarray, radius: float, iterations: int = 8) -> np.ndarray:
    """Centroids (N, 2) of (white - grey) inside a disc of ``radius`` px around each start point,
    re-centred on the estimate until it settles.

    White is the 90th percentile of each disc (more than half of it is white paper), and the
    weights are clipped at 0 so the paper's noise adds almost no mass; with the disc centred on
    the estimate what remains is symmetric and pulls nowhere. All discs at once (vectorised).
    """
    c = np.asarray(start, float).reshape(-1, 2).copy()
    h, w = img.shape
    r = float(radius)
    k = np.arange(-int(np.ceil(r)) - 1, int(np.ceil(r)) + 2)
    ox, oy = np.meshgrid(k, k)
    ox, oy = ox.ravel()[None, :], oy.ravel()[None, :]
    for _ in range(iterations):
        base = np.rint(c)
        xx = base[:, :1] + ox
        yy = base[:, 1:] + oy
        disc = ((xx - c[:, :1]) ** 2 + (yy - c[:, 1:]) ** 2 <= r * r) & (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
        vals = img[np.clip(yy, 0, h - 1).astype(int), np.clip(xx, 0, w - 1).astype(int)].astype(float)
        # 90th percentile of each disc: sorted with the outside at -inf, the disc is the tail of each row.
        srt = np.sort(np.where(disc, vals, -np.inf), axis=1)
        n_in = disc.sum(axis=1)
        white = srt[np.arange(len(c)), srt.shape[1] - n_in + (0.9 * (n_in - 1)).astype(int)][:, None]
        wgt = np.where(disc, np.clip(white - vals, 0, None), 0.0)
        m = wgt.sum(axis=1)
        good = m > 0
        new = c.copy()
        new[good, 0] = (wgt * xx).sum(axis=1)[good] / m[good]
        new[good, 1] = (wgt * yy).sum(axis=1)[good] / m[good]
        step = np.abs(new - c).max()
        c = new
        if step < 1e-4:
            break
    return c


def found_views(detections: Sequence[Detection]) -> tuple[list[Detection], list[str]]:
    """Split into (found detections, names of the skipped views)."""
    found = [d for d in detections if d.found]
    skipped = [d.name for d in detections if not d.found]
    return found, skipped


def _probe_sizes(spec: TargetSpec) -> list[tuple[int, int]]:
    c, r = spec.pattern_size
    cand = [(c - 1, r - 1), (c + 1, r + 1), (c - 1, r), (c, r - 1), (c + 1, r), (c, r + 1), (r, c)]
    out = []
    for cc, rr in cand:
        if cc >= 2 and rr >= 2 and (cc, rr) != (c, r) and (cc, rr) not in out:
            out.append((cc, rr))
    return out


def _board_size_hint(images, names, spec: TargetSpec, max_images: int = 2) -> str:
    """Try neighbouring board sizes on a few images to tell the user what the target really is."""
    tried = [f"{c}x{r}" for c, r in _probe_sizes(spec)]
    for im, n in list(zip(images, names))[:max_images]:
        try:
            gray = _as_gray(im)
        except DicvdError:
            continue
        for c, r in _probe_sizes(spec):
            if spec.kind == "chessboard":
                ok, _ = cv2.findChessboardCorners(gray, (c, r), flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                                  | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK)
            else:
                flags = cv2.CALIB_CB_ASYMMETRIC_GRID if spec.kind == "acircles" else cv2.CALIB_CB_SYMMETRIC_GRID
                ok, _ = cv2.findCirclesGrid(gray, (c, r), flags=flags)
            if ok:
                return (f"a {c}x{r} {spec.kind} was found in {n}: set cols={c}, rows={r}"
                        + (" (chessboard sizes count INNER corners: squares minus one)" if spec.kind == "chessboard" else ""))
    hint = "check cols/rows"
    if spec.kind == "chessboard":
        hint += " (chessboard sizes count INNER corners, e.g. 10x7 squares -> cols=9, rows=6)"
    return f"{hint}; also tried {', '.join(tried)} on the first {max_images} images without success"


def require_detections(detections: Sequence[Detection], spec: TargetSpec, *, min_views: int,
                       images: Sequence | None = None, camera: str = "camera") -> tuple[list[Detection], list[str]]:
    """Check there are enough views with the target; return (found, skipped names).

    Raises DicvdError naming the images when no image or too few images show the target.
    ``images`` (the same list the detections came from) lets the error probe neighbouring
    board sizes for a hint.
    """
    found, skipped = found_views(detections)
    names = [d.name for d in detections]
    if not detections:
        raise DicvdError(f"{camera}: no calibration images given; need at least {min_views}")
    if not found:
        hint = _board_size_hint(images, names, spec) if images is not None else "check the target type and cols/rows"
        raise DicvdError(f"{camera}: no {spec.describe()} found in any of the {len(names)} images "
                         f"({_name_list(names)}); {hint}")
    if len(found) < min_views:
        raise DicvdError(f"{camera}: the {spec.describe()} was found in only {len(found)} of {len(names)} images "
                         f"({_name_list([d.name for d in found])}); need at least {min_views} views: add views "
                         f"(skipped: {_name_list(skipped)})")
    return found, skipped


def _name_list(names: Sequence[str], limit: int = 8) -> str:
    names = list(names)
    if not names:
        return "none"
    s = ", ".join(names[:limit])
    return s + (f", ... ({len(names)} in all)" if len(names) > limit else "")
