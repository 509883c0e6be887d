"""Dense stereo: rectified pairs -> disparity -> organised point clouds (thesis 4.2, 7.2).

One sample of a calibrated stereo rig becomes one *organised* cloud: X, Y, Z (mm) for every pixel
of the rectified left image, in the rectified left camera frame (OpenCV: x right, y down, z
forward), NaN where no trustworthy disparity was found, with the rectified grey value as colour
and the valid mask. The row/column structure is kept because the structured sub-sampling of the
terrain grid (thesis eqs 7.8-7.13) finds a grid node's neighbours through it instead of a search.

The steps, all OpenCV:

1. :func:`rectify_maps` / :func:`rectify_pair`: ``cv2.initUndistortRectifyMap`` + ``cv2.remap``
   from the stereo calibration (R1, R2, P1, P2), so rows are epipolar lines.
2. :func:`disparity_px`: ``cv2.StereoSGBM`` (semi-global matching, Hirschmueller 2008) with its
   sub-pixel (parabola, 1/16 px) disparities, a left-right consistency check (the right view's
   disparities from SGBM on the mirrored pair; a pixel whose two disparities differ by more than
   ``lr_max_diff_px`` is dropped), the uniqueness ratio (the best cost
   must beat the second best by this margin in %) and speckle filtering (connected regions of less
   than ``speckle_window_px`` pixels whose disparity varies by at most ``speckle_range_px`` are
   dropped: isolated blobs of wrong matches).
3. :func:`refine_subpixel`: SGBM's parabola sub-pixel values lean towards whole pixels; a dense
   Gauss-Newton window match (the thesis' DIC step) refines them.
4. :func:`reproject` : ``cv2.reprojectImageTo3D`` with Q (Z = f B / d, thesis eq 4.15).

Depth resolution: a disparity step ``dd`` moves the depth by ``Z^2 dd / (f B)`` (eq 4.16,
:func:`dicvd.rig.depth_resolution_canonical_mm`); SGBM's 1/16 px steps and its sub-pixel error
after the refinement (~0.1-0.2 px on rendered ground) set what a cloud can resolve.

:func:`plain_sgbm_px` is OpenCV's SGBM with the same matching costs and none of the filters: the
baseline the accuracy figures are stated against.

Example
-------
>>> import numpy as np
>>> p = SgbmParams(num_disparities_px=16, block_size_px=3)
>>> left = np.random.default_rng(0).integers(0, 255, (40, 64)).astype(np.uint8)
>>> right = np.roll(left, -4, axis=1)        # every pixel 4 px to the left in the right image
>>> d = disparity_px(left, right, p)
>>> round(float(np.nanmedian(d[:, 24:56])), 1)
4.0
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dicvd.errors import DicvdError

__all__ = ["SgbmParams", "RectifyMaps", "rectify_maps", "rectify_pair", "disparity_px", "plain_sgbm_px",
           "reproject", "organised_cloud", "disparity_range_px", "refine_subpixel", "to_uint8", "write_ply",
           "MODES"]

#: cv2.StereoSGBM modes by name: SGBM (5 paths), HH (8 paths, full-image DP), SGBM_3WAY, HH4
MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
         "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY, "hh4": cv2.STEREO_SGBM_MODE_HH4}


@dataclass(frozen=True)
class SgbmParams:
    """Settings of :func:`disparity_px` (``cv2.StereoSGBM_create``).

    Parameters
    ----------
    min_disparity_px : int
        Smallest disparity searched (the farthest depth: Z = f B / d).
    num_disparities_px : int
        Disparities searched from ``min_disparity_px``; a multiple of 16.
    block_size_px : int
        Odd matching window side.
    p1, p2 : int
        Smoothness penalties for a disparity change of 1 px and of more; 0 gives OpenCV's advice
        ``8 * block^2`` and ``32 * block^2`` (one channel).
    mode : str
        ``sgbm`` (5 paths), ``hh`` (8 paths), ``sgbm_3way``, ``hh4`` (:data:`MODES`).
    pre_filter_cap : int
        Clip of the x-derivative prefilter (1..63).
    lr_max_diff_px : float
        Left-right consistency: the most the left view's disparity and the right view's (its own
        SGBM run) may differ (px); < 0 switches the check off.
    uniqueness_ratio : int
        Margin (%) by which the best cost must beat the second best; 0 switches it off.
    speckle_window_px : int
        Largest connected blob (pixels) treated as speckle and dropped; 0 switches it off.
    speckle_range_px : int
        Largest disparity variation between neighbours inside one blob (px).
    subpixel_window_px : int
        Odd side of the window of the sub-pixel refinement (:func:`refine_subpixel`); 0 keeps
        SGBM's own parabola sub-pixel values.
    subpixel_iters : int
        Gauss-Newton steps of the refinement.
    subpixel_max_px : float
        A pixel the refinement moves further than this from SGBM's value is dropped (it did not
        converge: no texture, an occlusion edge).
    """

    min_disparity_px: int = 0
    num_disparities_px: int = 128
    block_size_px: int = 5
    p1: int = 0
    p2: int = 0
    mode: str = "sgbm"
    pre_filter_cap: int = 63
    lr_max_diff_px: float = 1.0
    uniqueness_ratio: int = 10
    speckle_window_px: int = 100
    speckle_range_px: int = 1
    subpixel_window_px: int = 9
    subpixel_iters: int = 3
    subpixel_max_px: float = 1.0

    def __post_init__(self):
        if self.num_disparities_px < 16 or self.num_disparities_px % 16:
            raise DicvdError(f"SgbmParams.num_disparities_px: must be a positive multiple of 16, "
                             f"got {self.num_disparities_px!r}")
        if self.block_size_px < 1 or self.block_size_px % 2 == 0:
            raise DicvdError(f"SgbmParams.block_size_px: must be an odd number >= 1, got {self.block_size_px!r}")
        if self.mode not in MODES:
            raise DicvdError(f"SgbmParams.mode: must be one of {sorted(MODES)}, got {self.mode!r}")
        if self.p1 and self.p2 and self.p2 <= self.p1:
            raise DicvdError(f"SgbmParams.p2: must be greater than p1 ({self.p1}), got {self.p2!r}")
        if self.subpixel_window_px and (self.subpixel_window_px < 3 or self.subpixel_window_px % 2 == 0):
            raise DicvdError(f"SgbmParams.subpixel_window_px: must be 0 (off) or an odd number >= 3, "
                             f"got {self.subpixel_window_px!r}")

    @property
    def penalties(self) -> tuple[int, int]:
        area = self.block_size_px ** 2
        p1 = self.p1 or 8 * area
        p2 = self.p2 or max(32 * area, p1 + 1)
        return int(p1), int(p2)


def _matcher(p: SgbmParams, filters: bool = True) -> cv2.StereoSGBM:
    p1, p2 = p.penalties
    return cv2.StereoSGBM_create(
        minDisparity=int(p.min_disparity_px), numDisparities=int(p.num_disparities_px),
        blockSize=int(p.block_size_px), P1=p1, P2=p2, mode=MODES[p.mode], preFilterCap=int(p.pre_filter_cap),
        # OpenCV's own disp12MaxDiff check derives the right view's disparity from the winners of the
        # left view's scan lines; on the Aloe pair it changed no pixel at 1 px, so the full check of
        # _left_right_check is used instead and OpenCV's is left off
        disp12MaxDiff=-1,
        uniquenessRatio=int(p.uniqueness_ratio) if filters else 0,
        speckleWindowSize=int(p.speckle_window_px) if filters else 0,
        speckleRange=int(p.speckle_range_px) if filters else 0)   # OpenCV multiplies it by 16 itself


def _to_px(raw: np.ndarray, p: SgbmParams) -> np.ndarray:
    """OpenCV's fixed-point disparities (16x) -> float px, NaN where it found none."""
    d = raw.astype(np.float32) / 16.0
    d[raw < 16 * p.min_disparity_px] = np.nan   # invalid: (minDisparity - 1) * 16
    return d


def _padded_px(left: np.ndarray, right: np.ndarray, p: SgbmParams) -> np.ndarray:
    """SGBM disparities of every left pixel, the first ``min + num`` columns included.

    SGBM leaves the first ``min + num`` columns of the left image without disparities (their
    search window would leave the right image), though those whose true disparity is smaller
    than their column do have a match: on a 640 px rig with disparities near 160 px and a range
    of 250 that is a third of the valid area. Both images are padded on the left by that band
    (replicated edge) and the padding cut off again; pixels whose match lies in the padding have
    no real match and fail the left-right check.
    """
    pad = int(max(0, p.min_disparity_px) + p.num_disparities_px)
    a = cv2.copyMakeBorder(np.ascontiguousarray(left), 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    b = cv2.copyMakeBorder(np.ascontiguousarray(right), 0, 0, pad, 0, cv2.BORDER_REPLICATE)
    return _to_px(_matcher(p, filters=True).compute(a, b), p)[:, pad:]


def _right_view_px(left: np.ndarray, right: np.ndarray, p: SgbmParams) -> np.ndarray:
    """Disparity of every *right* pixel (``x_left = x_right + d``), by SGBM on the mirrored pair
    (mirroring turns the right view into a left view with the same sign of disparity)."""
    d = _padded_px(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]), p)
    return np.ascontiguousarray(d[:, ::-1])


def _left_right_check(d_left: np.ndarray, d_right: np.ndarray, max_diff_px: float) -> np.ndarray:
    """``d_left`` with NaN where the right view does not agree within ``max_diff_px``.

    A left pixel x with disparity d matches right pixel x - d; both neighbouring right columns
    (floor, ceil) are tried, as OpenCV does, and the pixel is kept if either agrees. Occluded
    pixels (no right disparity there) are dropped: nothing confirms them.
    """
    h, w = d_left.shape
    x = np.arange(w, dtype=np.float32)[None, :] - np.nan_to_num(d_left, nan=0.0)
    ok = np.zeros(d_left.shape, bool)
    for xr in (np.floor(x), np.ceil(x)):
        inside = (xr >= 0) & (xr <= w - 1)
        idx = np.clip(xr, 0, w - 1).astype(np.intp)
        dr = np.take_along_axis(d_right, idx, axis=1)
        ok |= inside & (np.abs(dr - d_left) <= max_diff_px)
    out = d_left.copy()
    out[~ok] = np.nan
    return out


def _check_pair(left: np.ndarray, right: np.ndarray) -> None:
    if left.shape != right.shape or left.ndim != 2:
        raise DicvdError(f"stereo pair: left {left.shape} and right {right.shape} must be single-channel images "
                         "of one size")
    if left.dtype != np.uint8 or right.dtype != np.uint8:
        raise DicvdError("stereo pair: SGBM matches 8-bit images; convert with to_uint8 first")


def disparity_px(left: np.ndarray, right: np.ndarray, p: SgbmParams = SgbmParams()) -> np.ndarray:
    """Disparity of every left pixel (float32 px, ``x_right = x_left - d``), NaN where rejected.

    The pair must be rectified (rows are epipolar lines) and 8-bit. SGBM with uniqueness and
    speckle filtering over the whole width (:func:`_padded_px`), then the left-right check
    against the right view's own SGBM disparities (twice the matching cost; ``lr_max_diff_px < 0``
    skips both the check and the padding, so the first ``min + num`` columns stay empty).
    """
    _check_pair(left, right)
    if p.lr_max_diff_px < 0:    # without the check nothing would reject the padding's matches
        d = _to_px(_matcher(p, filters=True).compute(left, right), p)
    else:
        d = _left_right_check(_padded_px(left, right, p), _right_view_px(left, right, p), p.lr_max_diff_px)
    if p.subpixel_window_px:
        d = refine_subpixel(left, right, d, p.subpixel_window_px, p.subpixel_iters, p.subpixel_max_px)
    return d


def refine_subpixel(left: np.ndarray, right: np.ndarray, d: np.ndarray, window_px: int = 9, iters: int = 3,
                    max_step_px: float = 1.0) -> np.ndarray:
    """Sub-pixel disparities by a dense 1-D Gauss-Newton (Lucas-Kanade) refinement of ``d``.

    SGBM's sub-pixel values come from a parabola through three aggregated costs, which pulls
    them towards whole pixels ("pixel locking"): a rendered flat ground 0.25 px off a whole
    disparity came out 0.06 px off, a 0.94 mm depth bias at 600 mm for the terrain rig. This is
    the digital image correlation step of the thesis (4.1-4.2) done densely: every left pixel's
    window (Gaussian weights, ``window_px`` wide) is matched in the right image shifted by the
    pixel's disparity, both zero-mean in the window (a gain offset between the cameras does not
    matter), and the shift updated by ``sum(g e) / sum(g^2)`` (g the right image's x gradient,
    e the difference), ``iters`` times; bicubic interpolation (``cv2.remap``, 1/32 px lookup
    steps). On the same flat ground the bias left is below 0.03 px. Written with OpenCV filters
    because no library offers a dense disparity refinement (OpenCV's ximgproc filters smooth,
    they do not re-match). Pixels that move more than ``max_step_px`` or have no gradient are
    dropped.
    """
    L = left.astype(np.float32)
    R = right.astype(np.float32)
    g_right = cv2.Sobel(R, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)    # central difference
    h, w = L.shape
    xs = np.broadcast_to(np.arange(w, dtype=np.float32)[None, :], (h, w))
    ys = np.ascontiguousarray(np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)))
    ok = np.isfinite(d)
    d0 = np.where(ok, d, 0.0).astype(np.float32)
    dd = d0.copy()
    k, sigma = int(window_px), window_px / 4.0

    def smooth(a):
        return cv2.GaussianBlur(a, (k, k), sigma, borderType=cv2.BORDER_REPLICATE)

    Lc = L - smooth(L)
    den = np.zeros_like(L)
    for _ in range(max(1, int(iters))):
        mx = np.ascontiguousarray(xs - dd)
        W = cv2.remap(R, mx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        G = cv2.remap(g_right, mx, ys, cv2.INTER_CUBIC, borderMode=cv2.BORDER_REPLICATE)
        G -= smooth(G)
        e = (W - smooth(W)) - Lc
        den = smooth(G * G)
        dd += np.where(den > 1e-3, smooth(G * e) / np.maximum(den, 1e-3), 0.0).astype(np.float32)
    out = dd
    out[~ok | (np.abs(dd - d0) > max_step_px) | ~(den > 1e-3)] = np.nan
    return out


def plain_sgbm_px(left: np.ndarray, right: np.ndarray, p: SgbmParams = SgbmParams()) -> np.ndarray:
    """The baseline: OpenCV's SGBM with ``p``'s range, window, penalties and mode, and without
    the left-right check, uniqueness and speckle filters (their OpenCV defaults: off)."""
    _check_pair(left, right)
    return _to_px(_matcher(p, filters=False).compute(left, right), p)


def disparity_range_px(focal_px: float, baseline_mm: float, depth_min_mm: float,
                       depth_max_mm: float) -> tuple[int, int]:
    """(min_disparity_px, num_disparities_px) that cover depths [depth_min_mm, depth_max_mm].

    d = f B / Z (eq 4.15); the range is widened to OpenCV's multiple of 16.

    >>> disparity_range_px(800.0, 120.0, 400.0, 900.0)
    (106, 144)
    """
    if not (0 < depth_min_mm < depth_max_mm) or not np.isfinite(depth_max_mm):
        raise DicvdError(f"depth range [{depth_min_mm}, {depth_max_mm}] mm: need 0 < min < max")
    fb = abs(float(focal_px) * float(baseline_mm))
    d_lo = int(np.floor(fb / depth_max_mm))
    d_hi = int(np.ceil(fb / depth_min_mm))
    n = int(np.ceil((d_hi - d_lo + 1) / 16.0) * 16)
    return d_lo, n


def to_uint8(image: np.ndarray) -> np.ndarray:
    """An 8-bit view of a frame for SGBM: uint8 as is; wider types scaled so the frame's 99.9th
    percentile is 250 (12-bit data in 16-bit words would otherwise be near black)."""
    image = np.asarray(image)
    if image.dtype == np.uint8:
        return image
    top = float(np.percentile(image, 99.9)) or 1.0
    return np.clip(image.astype(np.float32) * (250.0 / top), 0, 255).astype(np.uint8)


@dataclass(frozen=True, eq=False)
class RectifyMaps:
    """Remap tables of both cameras and the rectified geometry (P1, Q, size)."""

    left: tuple[np.ndarray, np.ndarray]
    right: tuple[np.ndarray, np.ndarray]
    valid_left: np.ndarray       # bool (H, W): rectified left pixels that come from inside the image
    R1: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    Q: np.ndarray
    size: tuple[int, int]        # (width, height)

    @property
    def focal_px(self) -> float:
        return float(self.P1[0, 0])

    @property
    def baseline_mm(self) -> float:
        """B = -P2[0, 3] / f (OpenCV: P2[0, 3] = -f B for a horizontal rig)."""
        return float(abs(self.P2[0, 3] / self.P2[0, 0]))


def rectify_maps(K1, D1, K2, D2, R1, R2, P1, P2, Q, size: tuple[int, int]) -> RectifyMaps:
    """Remap tables (``cv2.initUndistortRectifyMap``, float maps for exact bilinear sampling)."""
    w, h = int(size[0]), int(size[1])
    P1, P2 = np.asarray(P1, float), np.asarray(P2, float)
    if abs(P2[1, 3]) > 1e-6 * abs(P2[0, 3]) + 1e-9:
        raise DicvdError("stereo calibration: the rectified rig is vertical (P2 has a y offset); the dense "
                         "matcher needs a side-by-side rig (horizontal baseline)")
    ml = cv2.initUndistortRectifyMap(np.asarray(K1, float), np.asarray(D1, float), np.asarray(R1, float), P1,
                                     (w, h), cv2.CV_32FC1)
    mr = cv2.initUndistortRectifyMap(np.asarray(K2, float), np.asarray(D2, float), np.asarray(R2, float), P2,
                                     (w, h), cv2.CV_32FC1)
    inside = (ml[0] >= 0) & (ml[0] <= w - 1) & (ml[1] >= 0) & (ml[1] <= h - 1)
    return RectifyMaps(ml, mr, inside, np.asarray(R1, float), P1, P2, np.asarray(Q, float), (w, h))


def rectify_pair(left: np.ndarray, right: np.ndarray, maps: RectifyMaps) -> tuple[np.ndarray, np.ndarray]:
    """Both images remapped into the rectified pair (bilinear)."""
    w, h = maps.size
    if left.shape[:2] != (h, w) or right.shape[:2] != (h, w):
        raise DicvdError(f"stereo pair of {left.shape[1]}x{left.shape[0]} and {right.shape[1]}x{right.shape[0]} px "
                         f"but the calibration is for {w}x{h} px; use the calibration of these cameras at this size")
    rl = cv2.remap(left, maps.left[0], maps.left[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    rr = cv2.remap(right, maps.right[0], maps.right[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    return rl, rr


def reproject(disparity: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 points (mm, rectified left camera frame), NaN where the disparity is."""
    d = np.nan_to_num(disparity, nan=0.0).astype(np.float32)
    xyz = cv2.reprojectImageTo3D(d, np.asarray(Q, np.float64), handleMissingValues=False)
    xyz[~np.isfinite(disparity) | (d <= 0)] = np.nan
    return xyz


def organised_cloud(left: np.ndarray, right: np.ndarray, maps: RectifyMaps, p: SgbmParams = SgbmParams()):
    """One sample: (xyz_mm (H, W, 3) float32, grey (H, W) uint8, valid (H, W) bool, disparity px).

    ``left``/``right`` are the raw (distorted, unrectified) frames.
    """
    rl, rr = rectify_pair(to_uint8(left), to_uint8(right), maps)
    d = disparity_px(rl, rr, p)
    d[~maps.valid_left] = np.nan
    xyz = reproject(d, maps.Q)
    valid = np.isfinite(xyz).all(axis=2)
    return xyz, rl, valid, d


def write_ply(path, xyz_mm: np.ndarray, grey: np.ndarray, valid: np.ndarray) -> int:
    """Write one organised cloud's valid points as a binary PLY (Open3D) with the grey value as
    colour; returns the number of points written. Units are mm, frame as in the cloud."""
    import open3d as o3d
    from pathlib import Path
    path = Path(path)
    valid = np.asarray(valid, bool) & np.isfinite(xyz_mm).all(axis=-1)
    pts = np.asarray(xyz_mm, np.float64)[valid]
    g = np.asarray(grey, np.float64)[valid] / 255.0
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(np.repeat(g[:, None], 3, axis=1))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise DicvdError(f"{path}: Open3D could not write the PLY file (check the folder and the name's .ply)")
    return int(pts.shape[0])


def sample_figure(grey: np.ndarray, xyz_mm: np.ndarray, valid: np.ndarray, title: str = ""):
    """One sample at a glance: the rectified left image and its depth map (Z, mm; blank where
    invalid), side by side (a matplotlib Figure)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    z = np.where(valid, xyz_mm[..., 2], np.nan)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4))
    a.imshow(grey, cmap="gray", vmin=0, vmax=255)
    a.set_title("rectified left")
    if np.isfinite(z).any():
        lo, hi = np.nanpercentile(z, [1, 99])
        im = b.imshow(z, cmap="viridis", vmin=lo, vmax=hi)
        fig.colorbar(im, ax=b, label="Z (mm)")
    b.set_title(f"depth, {np.mean(valid):.0%} valid")
    for ax in (a, b):
        ax.set_xticks([])
        ax.set_yticks([])
    if title:
        fig.suptitle(title)
    return fig


def select_frames(n_frames: int, first: int, stride: int, status_left=None, status_right=None):
    """(frames that become samples, frames left out for their buffer status).

    Every ``stride``-th frame from ``first``; a frame either camera stored with a non-ok status
    (storage.frames.FRAME_STATUS: incomplete buffer, timeout, a dropped frame's black
    placeholder) gives no cloud: matching a partial or blank image would give wrong points.

    >>> select_frames(6, 0, 2, [0, 0, 1, 0, 0, 0], [0, 0, 0, 0, 4, 0])
    (array([0]), array([2, 4]))
    """
    frames = np.arange(int(first), int(n_frames), int(stride))
    bad = np.zeros(int(n_frames), bool)
    for s in (status_left, status_right):
        if s is not None:
            bad |= np.asarray(s)[:n_frames] != 0
    return frames[~bad[frames]], frames[bad[frames]]
