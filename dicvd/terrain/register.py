"""Registration of a stereo rig's organised point clouds into one trajectory (thesis 7.3, eqs 7.1-7.5).

Every sample gets its pose by the thesis' chain:

1. **Chain** (every sample): corners in the previous sample's left (rectified) image, tracked by
   pyramidal LK into the current one (forward-backward checked); each track takes its 3D point
   from both samples' organised clouds at its sub-pixel position (bilinear); Arun/Kabsch in
   RANSAC (:func:`dicvd.sideslip.stereomatch.kabsch_ransac`) gives the rigid motion ``T_local``
   (eqs 7.1-7.3), accumulated as ``T_total = T_total T_local`` (eq. 7.4). ``T_local`` maps the
   current cloud into the previous sample's camera frame (the camera's motion), so ``T_total``
   maps a sample's cloud into the first sample's camera frame.
2. **ICP** (by distance travelled): once the chain says the current footprint overlaps the last
   key sample's by no more than ``overlap`` (default 50 %), point-to-plane ICP in Open3D between
   the two clouds, seeded by the chain, corrects ``T_total = T_ICP T_total`` (eq. 7.5) and the
   sample becomes the new key sample. Directions the clouds do not constrain (along a flat
   plane: the two in-plane translations and the rotation about its normal) keep the chain's
   value: the correction is projected onto the well-conditioned eigenvectors of the
   point-to-plane normal matrix (:func:`constrained_correction`), because Open3D's solver returns
   an arbitrary value there.
3. **Fallback**: when the chain fails (a blank or blurred image, too few tracks or inliers), ISS
   key points + FPFH features + RANSAC in Open3D give the initial alignment to the last posed
   sample, then ICP (:func:`register_fpfh`).

Which path made each pose (``chain``, ``chain+icp``, ``fpfh+icp``, or ``none`` with a reason when
no path could), with the ICP fitness and inlier RMSE, is in every row of :func:`register_run`'s
table. The world frame is the first sample's ground frame: the vehicle frame of the mount at the
first sample (x forward, y left, z up, origin on the ground below the mount's reference point).

Why Open3D and not hand-written ICP / FPFH: both are in Open3D (BSD), tested against PCL's
behaviour; only the glue (feature sampling, the chain's bookkeeping, the degeneracy projection)
is written here.

Examples
--------
>>> T = np.eye(4); T[:3, 3] = [1.0, 2.0, 3.0]
>>> np.round(invert(T)[:3, 3], 12).tolist()
[-1.0, -2.0, -3.0]
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.mount import Mount, as_mount, rotation_rpy_deg
from dicvd.params import coerce_fields, param
from dicvd.sideslip.stereomatch import kabsch, kabsch_ransac

__all__ = ["ChainParams", "IcpParams", "FpfhParams", "RegisterParams", "ChainStep", "PairResult",
           "invert", "euler_deg", "sample_cloud", "track_pair", "chain_step", "icp_refine",
           "constrained_correction", "register_fpfh", "ground_attitude", "register_run", "POSE_COLUMNS",
           "image_sharpness"]

METHODS = ("chain", "chain+icp", "fpfh+icp", "none")

POSE_COLUMNS = ["sample", "frame", "t_s", "x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg", "method",
                "fitness", "rmse_mm", "n_tracks", "n_inliers", "overlap", "height_mm", "ground_distance_mm",
                "ground_roll_deg", "ground_pitch_deg", "reason"]


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChainParams:
    """The 2D chain: LK-tracked corners with 3D points from both clouds, Kabsch in RANSAC.

    Parameters
    ----------
    max_corners, quality_level, min_distance_px : goodFeaturesToTrack on the previous left image.
    win_px, levels : pyramidal LK window and pyramid levels.
    fb_max_px : forward-backward error above which a track is dropped.
    threshold_mm : Kabsch RANSAC inlier distance ``||P_prev - (R P_cur + t)||``. 1 mm: dense SGBM
        depth is ~0.2-0.5 mm noisy at 600 mm (quarter-pixel disparities, 120 mm baseline).
    n_hypotheses, refine_iters : RANSAC hypotheses (all solved at once) and refits to the inliers.
    robust_mm : scale of three Cauchy-weighted refits (0: plain least squares), as the side-slip
        stereo method (heavy-tailed depth errors).
    min_inliers : fewer inliers make the chain fail (the fallback takes over).
    min_contrast : grey standard deviation (DN) below which an image counts as blank.
    min_sharpness_ratio : an image whose sharpness (variance of the Laplacian) is below this share
        of the previous posed image's counts as blurred (0: off).
    """

    max_corners: int = param(500, ge=10, le=20000)
    quality_level: float = param(0.005, gt=0, lt=1)
    min_distance_px: float = param(6.0, gt=0)
    win_px: int = param(21, ge=5, le=101, odd=True)
    levels: int = param(3, ge=0, le=8)
    fb_max_px: float = param(0.5, gt=0)
    threshold_mm: float = param(1.0, gt=0)
    n_hypotheses: int = param(128, ge=1, le=10000)
    refine_iters: int = param(2, ge=0, le=20)
    robust_mm: float = param(0.3, ge=0)
    min_inliers: int = param(30, ge=3)
    min_contrast: float = param(3.0, ge=0)
    min_sharpness_ratio: float = param(0.25, ge=0, lt=1)

    def __post_init__(self) -> None:
        coerce_fields(self)


@dataclass(frozen=True)
class IcpParams:
    """Point-to-plane ICP (Open3D) between a sample's cloud and the key sample's.

    Parameters
    ----------
    source_stride, target_stride : every n-th row and column of the organised clouds (not a voxel
        grid: voxel centroids sit at different places on the two clouds, a bias of ~0.1 mm per
        ICP on exact clouds; point-to-plane ICP onto raw target points has none).
    normal_radius_mm, normal_max_nn : normals of the target (hybrid radius / k search).
    max_distance_mm, levels : coarse-to-fine correspondence distances ``max_distance_mm / 2**i``,
        ``i = 0 .. levels-1``. The chain's seed is within ~0.1-0.5 mm, so 2 -> 1 mm: a wider
        start lets ICP slide along weakly curved ground into more overlap (measured: 32 mm along
        a sinusoid's crest from a 4 mm start, on exact clouds).
    max_correction_mm, max_correction_deg : an ICP that moves the chain's pose by more is refused
        (the chain's pose is kept and the row says why): the chain is good to a fraction of that.
    max_iterations : per level.
    robust : Tukey loss with the level's distance as scale (False: plain least squares).
    max_sigma_mm : directions ICP determines worse than this (1 sigma) keep the seed (see
        :func:`constrained_correction`; 0: take ICP's whole answer).
    min_fitness : an ICP with a smaller inlier share is refused (the seed is kept, flagged).
    """

    source_stride: int = param(2, ge=1, le=64)
    target_stride: int = param(1, ge=1, le=64)
    normal_radius_mm: float = param(6.0, gt=0)
    normal_max_nn: int = param(30, ge=3)
    max_distance_mm: float = param(2.0, gt=0)
    levels: int = param(2, ge=1, le=10)
    max_correction_mm: float = param(3.0, gt=0)
    max_correction_deg: float = param(0.3, gt=0)
    max_iterations: int = param(30, ge=1, le=1000)
    robust: bool = param(True)
    max_sigma_mm: float = param(0.02, ge=0)
    min_fitness: float = param(0.2, ge=0, le=1)

    def __post_init__(self) -> None:
        coerce_fields(self)

    def distances_mm(self) -> list[float]:
        return [self.max_distance_mm / 2.0 ** i for i in range(self.levels)]


@dataclass(frozen=True)
class FpfhParams:
    """ISS key points + FPFH features + RANSAC (Open3D), the fallback's initial alignment.

    Radii are in the clouds' unit (mm). Defaults suit 640 x 480 terrain clouds from 600 mm
    (~0.75 mm point spacing); the bunny test sets its own (5 mm spacing).

    Parameters
    ----------
    voxel_mm : down-sampling before everything (0: none).
    normal_radius_mm : normals for ISS and FPFH.
    salient_radius_mm, non_max_radius_mm, gamma_21, gamma_32, min_neighbors : ISS (Zhong 2009).
    feature_radius_mm, feature_max_nn : FPFH support.
    ransac_distance_mm : RANSAC inlier distance between matched key points.
    edge_length : Open3D's edge-length pre-check of the 3-point samples (similarity share).
    max_iterations, confidence : RANSAC stopping rule.
    attempts : independent RANSAC runs (seeds ``seed .. seed+attempts-1``); the one whose ICP
        refinement has the highest fitness (then lowest RMSE) is kept.
    seed : Open3D's random seed for the first attempt.
    max_sigma_mm : an answer whose worst-determined direction is known worse than this (1 sigma,
        :func:`direction_sigmas`) is refused: on flat or smooth ground the shape fixes neither the
        in-plane position nor the heading, and a high ICP fitness means nothing there.
    max_jump_mm, max_jump_deg : in a run, an answer further than this from the constant-velocity
        prediction (the last posed samples' motion) is refused (0: no check). Paving is a
        regular pattern: on exact clouds of Belgian paving FPFH + RANSAC + ICP returned a
        half-turn with fitness 0.63, which no vehicle makes between two samples.
    """

    voxel_mm: float = param(2.0, ge=0)
    normal_radius_mm: float = param(5.0, gt=0)
    salient_radius_mm: float = param(8.0, gt=0)
    non_max_radius_mm: float = param(8.0, gt=0)
    gamma_21: float = param(0.975, gt=0, le=1)
    gamma_32: float = param(0.975, gt=0, le=1)
    min_neighbors: int = param(5, ge=3)
    feature_radius_mm: float = param(15.0, gt=0)
    feature_max_nn: int = param(100, ge=5)
    ransac_distance_mm: float = param(3.0, gt=0)
    edge_length: float = param(0.9, gt=0, lt=1)
    max_iterations: int = param(100000, ge=100)
    confidence: float = param(0.999, gt=0, lt=1)
    attempts: int = param(3, ge=1, le=50)
    seed: int = param(0, ge=0)
    max_sigma_mm: float = param(0.5, gt=0)
    max_jump_mm: float = param(20.0, ge=0)
    max_jump_deg: float = param(5.0, ge=0)

    def __post_init__(self) -> None:
        coerce_fields(self)


@dataclass(frozen=True)
class RegisterParams:
    """The registration chain (thesis 7.3).

    Parameters
    ----------
    overlap : ICP runs once the current footprint overlaps the key sample's by this share or
        less (by the chain's travelled distance against the key cloud's length along it).
    icp : bool
        False: chain only (every pose ``chain``), for comparison.
    ground_radius_mm : the ground under the camera (height and ground attitude) is the plane
        through the cloud's points within this distance of the camera's nadir.
    seed : RANSAC seed of the chain.
    """

    overlap: float = param(0.5, gt=0, lt=1)
    use_icp: bool = param(True)
    ground_radius_mm: float = param(40.0, gt=0)
    seed: int = param(0, ge=0)
    chain: ChainParams = field(default_factory=ChainParams)
    icp: IcpParams = field(default_factory=IcpParams)
    fpfh: FpfhParams = field(default_factory=FpfhParams)

    def __post_init__(self) -> None:
        coerce_fields(self)


# ---------------------------------------------------------------------------------------------
# Small geometry helpers
# ---------------------------------------------------------------------------------------------
def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4 x 4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def _rt(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def euler_deg(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in degrees of ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (the INS convention).

    Examples
    --------
    >>> np.round(euler_deg(rotation_rpy_deg(1.0, -2.0, 30.0)), 9).tolist()
    [1.0, -2.0, 30.0]
    """
    pitch = np.degrees(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    roll = np.degrees(np.arctan2(R[2, 1], R[2, 2]))
    yaw = np.degrees(np.arctan2(R[1, 0], R[0, 0]))
    return float(roll), float(pitch), float(yaw)


def mount_transform(mount, R_rect: np.ndarray | None = None) -> np.ndarray:
    """``T_vehicle_cloud`` (mm): the clouds' frame -> vehicle frame. ``R_rect``: the stereo
    rectification's rotation of the left camera (OpenCV's ``R1``, ``X_rect = R1 X_cam``) when
    the clouds are in the rectified frame, as the stereo stage's are; the mount is the raw
    camera's."""
    m = as_mount(mount)
    R = m.R_body_cam if R_rect is None else m.R_body_cam @ np.asarray(R_rect, float).T
    return _rt(R, m.t_body_cam_mm)


def image_sharpness(grey: np.ndarray) -> float:
    """Variance of the Laplacian (a focus / motion-blur measure)."""
    return float(cv2.Laplacian(np.asarray(grey), cv2.CV_32F).var())


def sample_cloud(xyz: np.ndarray, pts_px: np.ndarray) -> np.ndarray:
    """3D points (N, 3) of an organised cloud (H, W, 3) at sub-pixel image positions (N, 2) (x, y),
    bilinear between the four neighbouring pixels; NaN where any of them is invalid or they span
    more than a depth step (an edge: a blend would be a point on neither side).

    Examples
    --------
    >>> xyz = np.zeros((4, 4, 3), np.float32); xyz[..., 0] = np.arange(4); xyz[..., 2] = 600
    >>> sample_cloud(xyz, np.array([[1.25, 2.0]])).tolist()
    [[1.25, 0.0, 600.0]]
    """
    pts = np.asarray(pts_px, np.float32).reshape(-1, 1, 2)
    if not len(pts):
        return np.zeros((0, 3))
    xyz = np.asarray(xyz, np.float32)
    out = cv2.remap(xyz, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=(np.nan, np.nan, np.nan)).reshape(-1, 3).astype(np.float64)
    # depth spread of the 4 neighbours: a blend across a step edge is no surface point
    z = np.ascontiguousarray(xyz[..., 2])
    zmax = cv2.dilate(z, np.ones((2, 2), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    zmin = cv2.erode(z, np.ones((2, 2), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
    x0 = np.clip(np.floor(pts[:, 0, 0]).astype(int), 0, z.shape[1] - 1)
    y0 = np.clip(np.floor(pts[:, 0, 1]).astype(int), 0, z.shape[0] - 1)
    spread = zmax[y0, x0] - zmin[y0, x0]
    step = np.abs(out[:, 2]) * 0.01      # 1 % of the depth (6 mm at 600 mm): a kerb or a sett edge
    out[~(spread <= step)] = np.nan
    return out


# ---------------------------------------------------------------------------------------------
# The chain (eqs 7.1-7.4)
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ChainStep:
    """One chain step: ``T_local`` (current cloud -> previous camera frame), or None with ``reason``."""

    T_local: np.ndarray | None
    n_tracks: int
    n_inliers: int
    rms_mm: float
    reason: str = ""


def track_pair(grey0: np.ndarray, grey1: np.ndarray, p: ChainParams, mask: np.ndarray | None = None,
               predict=None):
    """Corners of ``grey0`` tracked into ``grey1`` by pyramidal LK with a forward-backward check;
    ``(pts0, pts1)`` (N, 2) float32. ``predict(pts0) -> pts1`` (NaN where it cannot) starts LK
    where a motion prediction puts each corner; otherwise the whole image's shift by phase
    correlation does."""
    g0, g1 = np.asarray(grey0, np.uint8), np.asarray(grey1, np.uint8)
    m = None if mask is None else np.asarray(mask, np.uint8)
    p0 = cv2.goodFeaturesToTrack(g0, p.max_corners, p.quality_level, p.min_distance_px, mask=m, blockSize=7)
    if p0 is None or not len(p0):
        return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    lk = dict(winSize=(p.win_px, p.win_px), maxLevel=p.levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 40, 0.003))
    # the whole image's shift by phase correlation starts LK: at 50 % overlap the ground moves a
    # quarter of the image or more between samples, beyond the pyramid's reach from zero
    guess = None
    if predict is not None:
        guess = np.asarray(predict(p0.reshape(-1, 2)), np.float32).reshape(-1, 1, 2)
        keep = np.isfinite(guess).all(axis=(1, 2))
        p0, guess = p0[keep], guess[keep]
        if not len(p0):
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
    else:
        win = cv2.createHanningWindow(g0.shape[::-1], cv2.CV_32F)
        (dx, dy), _ = cv2.phaseCorrelate(g0.astype(np.float32), g1.astype(np.float32), win)
        guess = (p0 + np.float32([dx, dy])).astype(np.float32)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, guess, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    pb, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, p0.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **lk)
    fb = np.linalg.norm((pb - p0).reshape(-1, 2), axis=1)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (fb < p.fb_max_px)
    return p0.reshape(-1, 2)[ok], p1.reshape(-1, 2)[ok]


def chain_step(prev_xyz, prev_grey, cur_xyz, cur_grey, p: ChainParams, rng: np.random.Generator,
               prev_sharpness: float | None = None, K: np.ndarray | None = None,
               T_pred: np.ndarray | None = None) -> ChainStep:
    """``T_local`` of the current sample in the previous sample's camera frame (eqs 7.1-7.3).

    ``K`` (the rectified left camera matrix) and ``T_pred`` (a predicted ``T_local``) start each
    track where the prediction projects its 3D point (bridges gaps and periodic textures, where a
    whole-image shift is ambiguous)."""
    for name, g in (("previous", prev_grey), ("current", cur_grey)):
        if float(np.std(g)) < p.min_contrast:
            return ChainStep(None, 0, 0, np.nan, f"blank {name} image (grey std {float(np.std(g)):.1f} "
                                                 f"< {p.min_contrast:g} DN)")
    if prev_sharpness and p.min_sharpness_ratio > 0:
        s = image_sharpness(cur_grey)
        if s < p.min_sharpness_ratio * prev_sharpness:
            return ChainStep(None, 0, 0, np.nan, f"blurred image (sharpness {s:.3g} < "
                                                 f"{p.min_sharpness_ratio:g} x the previous {prev_sharpness:.3g})")
    valid0 = np.isfinite(np.asarray(prev_xyz)[..., 2])
    predict = None
    if K is not None and T_pred is not None:
        Ti = invert(T_pred)

        def predict(px):
            X = sample_cloud(prev_xyz, px) @ Ti[:3, :3].T + Ti[:3, 3]   # in the current camera frame
            uv = X @ np.asarray(K, float).T
            return uv[:, :2] / uv[:, 2:3]
    pts0, pts1 = track_pair(prev_grey, cur_grey, p, mask=valid0, predict=predict)
    P0 = sample_cloud(prev_xyz, pts0)
    P1 = sample_cloud(cur_xyz, pts1)
    ok = np.isfinite(P0).all(axis=1) & np.isfinite(P1).all(axis=1)
    n = int(ok.sum())
    if n < p.min_inliers:
        return ChainStep(None, n, 0, np.nan, f"too few tracks with 3D points: {n} < {p.min_inliers}")
    # T_local maps the current cloud into the previous camera frame: P_prev = R P_cur + t
    R, t, inl, rms = kabsch_ransac(P1[ok], P0[ok], p.threshold_mm, p.n_hypotheses, p.refine_iters, rng)
    k = int(inl.sum()) if R is not None else 0
    if R is None or k < p.min_inliers:
        return ChainStep(None, n, k, np.nan, f"too few inliers: {k} < {p.min_inliers} (Kabsch RANSAC)")
    A, B = P1[ok][inl], P0[ok][inl]
    if p.robust_mm > 0:
        for _ in range(3):
            r = np.linalg.norm(B - (A @ R.T + t), axis=1)
            R, t = kabsch(A, B, 1.0 / (1.0 + (r / p.robust_mm) ** 2))
    rms = float(np.sqrt(np.mean(np.sum((B - (A @ R.T + t)) ** 2, axis=1))))
    return ChainStep(_rt(R, t), n, k, rms)


# ---------------------------------------------------------------------------------------------
# Open3D: ICP (eq. 7.5) and ISS + FPFH + RANSAC
# ---------------------------------------------------------------------------------------------
def _o3d():
    import open3d as o3d  # imported on first use (1-2 s)

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    return o3d


def _points(xyz) -> np.ndarray:
    pts = np.asarray(xyz, np.float64).reshape(-1, 3)
    return pts[np.isfinite(pts).all(axis=1)]


def _cloud(pts: np.ndarray, voxel_mm: float):
    o3d = _o3d()
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    return pc.voxel_down_sample(voxel_mm) if voxel_mm > 0 else pc


def _with_normals(pc, radius_mm: float, max_nn: int):
    o3d = _o3d()
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_mm, max_nn=max_nn))
    # orient towards the camera (the origin of each cloud's own frame)
    pc.orient_normals_towards_camera_location(np.zeros(3))
    return pc


@dataclass(frozen=True)
class PairResult:
    """A cloud-to-cloud registration: ``T`` (source -> target frame), Open3D's fitness (inlier
    share of the source) and inlier RMSE (mm) at the finest ICP distance."""

    T: np.ndarray
    fitness: float
    rmse_mm: float
    reason: str = ""
    sigma_mm: float = np.nan       # 1-sigma of the worst-determined direction (:func:`direction_sigmas`)


def direction_sigmas(src_pts: np.ndarray, tgt_pts: np.ndarray, tgt_normals: np.ndarray):
    """``(sigmas_mm (6,), V (6, 6), r_mm)``: how well point-to-plane correspondences fix each
    eigen-direction of the pose (rotations scaled by the target's radius ``r``): ``rms residual /
    sqrt(eigenvalue)`` of ``H = sum J^T J``, ``J = [(q x n)^T / r, n^T]``; inf where H is singular."""
    q = tgt_pts - tgt_pts.mean(axis=0)
    r = float(np.sqrt(np.mean(np.sum(q ** 2, axis=1)))) or 1.0
    J = np.hstack([np.cross(tgt_pts, tgt_normals) / r, tgt_normals])
    res = np.sum((src_pts - tgt_pts) * tgt_normals, axis=1)
    sigma_res = max(float(np.sqrt(np.mean(res ** 2))), 1e-6)
    w, V = np.linalg.eigh(J.T @ J)
    # below 1e-4 of the largest, an eigenvalue is the normals' noise, not the shape: a plane with
    # 0.02 mm of noise gives 1e-5 in its in-plane directions (and a "sigma" of 0.07 mm), Belgian
    # paving's weakest direction 2e-4
    with np.errstate(divide="ignore"):
        sig = np.where(w >= 1e-4 * max(w[-1], 1e-300), sigma_res / np.sqrt(np.maximum(w, 1e-300)), np.inf)
    return sig, V, r


def constrained_correction(T_seed: np.ndarray, T_icp: np.ndarray, src_pts: np.ndarray, tgt_pts: np.ndarray,
                           tgt_normals: np.ndarray, max_sigma_mm: float) -> np.ndarray:
    """ICP's answer with the directions the clouds do not determine reset to the seed's.

    Point-to-plane ICP on near-flat ground cannot see the in-plane translations nor the rotation
    about the plane's normal (the normal matrix ``H = sum J^T J``, ``J = [(q x n)^T / r, n^T]``,
    is singular there), and Open3D's solver gives arbitrary values in them; weakly curved ground
    (a sinusoid's crest, a paving's grid along its joints) determines some only to tenths of a
    mm. The correction ``T_icp T_seed^-1`` (target frame) is taken as a twist (rotations times
    the target's radius ``r``, so every component is in mm) and projected onto the eigenvectors
    of ``H`` whose 1-sigma, ``rms residual / sqrt(eigenvalue)``, is at most ``max_sigma_mm``;
    the others keep the seed (the chain, good to a few hundredths of a mm between samples).
    ``src_pts`` (already moved by ``T_icp``) / ``tgt_pts`` / ``tgt_normals``: the correspondences.
    """
    if max_sigma_mm <= 0 or len(tgt_pts) < 6:
        return T_icp
    D = T_icp @ invert(T_seed)
    rvec = cv2.Rodrigues(D[:3, :3])[0].ravel()
    sig, V, r = direction_sigmas(src_pts, tgt_pts, tgt_normals)
    keep = sig <= max_sigma_mm
    x = np.concatenate([rvec * r, D[:3, 3]])
    x = V[:, keep] @ (V[:, keep].T @ x)
    D2 = _rt(cv2.Rodrigues(x[:3] / r)[0], x[3:])
    return D2 @ T_seed


def icp_refine(src_pts: np.ndarray, tgt, T_init: np.ndarray, p: IcpParams) -> PairResult:
    """Point-to-plane ICP of ``src_pts`` (N, 3) onto ``tgt`` (a prepared Open3D cloud with normals,
    see :func:`prepare_target`), coarse to fine from ``T_init``."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    src = _cloud(src_pts, 0.0)
    T = np.asarray(T_init, np.float64)
    res = None
    for d in p.distances_mm():
        est = (reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=d)) if p.robust
               else reg.TransformationEstimationPointToPlane())
        res = reg.registration_icp(src, tgt, d, T, est,
                                   reg.ICPConvergenceCriteria(relative_fitness=1e-9, relative_rmse=1e-9,
                                                              max_iteration=p.max_iterations))
        if len(res.correspondence_set) < 6:
            return PairResult(np.asarray(T_init, float), 0.0, np.nan,
                              f"ICP found {len(res.correspondence_set)} correspondences within {d:g} mm")
        T = np.asarray(res.transformation)
    c = np.asarray(res.correspondence_set)
    tp, tn = np.asarray(tgt.points)[c[:, 1]], np.asarray(tgt.normals)[c[:, 1]]
    sp = np.asarray(src.points)[c[:, 0]] @ T[:3, :3].T + T[:3, 3]
    sigma = float(direction_sigmas(sp, tp, tn)[0].max())
    T = constrained_correction(np.asarray(T_init, float), T, sp, tp, tn, p.max_sigma_mm)
    return PairResult(T, float(res.fitness), float(res.inlier_rmse), sigma_mm=sigma)


def prepare_target(pts: np.ndarray, p: IcpParams):
    """The ICP target with normals (reused while a key sample stays the key)."""
    return _with_normals(_cloud(pts, 0.0), p.normal_radius_mm, p.normal_max_nn)


def strided(xyz: np.ndarray, stride: int) -> np.ndarray:
    """The valid points (N, 3) of every ``stride``-th row and column of an organised cloud."""
    return _points(np.asarray(xyz)[::stride, ::stride])


def _iss_fpfh(pts: np.ndarray, p: FpfhParams):
    o3d = _o3d()
    pc = _with_normals(_cloud(pts, p.voxel_mm), p.normal_radius_mm, 30)
    kp = o3d.geometry.keypoint.compute_iss_keypoints(pc, salient_radius=p.salient_radius_mm,
                                                     non_max_radius=p.non_max_radius_mm, gamma_21=p.gamma_21,
                                                     gamma_32=p.gamma_32, min_neighbors=p.min_neighbors)
    feat = o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamHybrid(radius=p.feature_radius_mm, max_nn=p.feature_max_nn))
    allp = np.asarray(pc.points)
    kpts = np.asarray(kp.points)
    if not len(kpts):
        return pc, np.zeros(0, int), np.zeros((0, 33))
    from scipy.spatial import cKDTree
    idx = cKDTree(allp).query(kpts)[1]      # ISS returns points of the cloud: their indices
    return pc, idx, np.asarray(feat.data).T[idx]


def register_fpfh(src_pts: np.ndarray, tgt_pts: np.ndarray, p: FpfhParams, icp: IcpParams,
                  tgt=None, prior: np.ndarray | None = None) -> PairResult:
    """``src`` onto ``tgt`` with no prior: ISS key points of both, FPFH features at them, mutual
    nearest features as correspondences, Open3D's correspondence RANSAC scored on the whole
    clouds, then ICP (:func:`icp_refine`). ``attempts`` RANSAC runs; the best ICP fitness wins.
    ``tgt``: the ICP target prepared by :func:`prepare_target` (built here when None);
    ``prior``: a predicted transform; answers beyond ``max_jump_mm``/``max_jump_deg`` from it
    are refused."""
    from scipy.spatial import cKDTree

    o3d = _o3d()
    reg = o3d.pipelines.registration
    src_pts, tgt_pts = _points(src_pts), _points(tgt_pts)
    if len(src_pts) < 10 or len(tgt_pts) < 10:
        return PairResult(np.eye(4), 0.0, np.nan, f"too few points for FPFH ({len(src_pts)}, {len(tgt_pts)})")
    s, si, sf = _iss_fpfh(src_pts, p)
    t, ti, tf = _iss_fpfh(tgt_pts, p)
    if len(si) < 3 or len(ti) < 3:
        return PairResult(np.eye(4), 0.0, np.nan, f"too few ISS key points ({len(si)}, {len(ti)})")
    _, j = cKDTree(tf).query(sf)
    _, i = cKDTree(sf).query(tf)
    mutual = np.nonzero(i[j] == np.arange(len(si)))[0]
    if len(mutual) < 3:
        return PairResult(np.eye(4), 0.0, np.nan, f"{len(mutual)} mutual FPFH matches (< 3)")
    corres = o3d.utility.Vector2iVector(np.column_stack([si[mutual], ti[j[mutual]]]).astype(np.int32))
    tgt = prepare_target(tgt_pts, icp) if tgt is None else tgt
    best = None
    for a in range(p.attempts):
        o3d.utility.random.seed(int(p.seed + a))
        r = reg.registration_ransac_based_on_correspondence(
            s, t, corres, p.ransac_distance_mm, reg.TransformationEstimationPointToPoint(False), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(p.edge_length),
             reg.CorrespondenceCheckerBasedOnDistance(p.ransac_distance_mm)],
            reg.RANSACConvergenceCriteria(p.max_iterations, p.confidence))
        res = icp_refine(src_pts, tgt, np.asarray(r.transformation), replace_condition(icp))
        if not res.reason and not res.sigma_mm <= p.max_sigma_mm:
            res = PairResult(res.T, 0.0, np.nan, f"the clouds' shape does not fix the pose (a direction known to "
                                                 f"{res.sigma_mm:.3g} mm, > {p.max_sigma_mm:g}: flat or "
                                                 "featureless ground)", res.sigma_mm)
        if prior is not None and (p.max_jump_mm > 0 or p.max_jump_deg > 0) and not res.reason:
            mm, deg = _moved(prior, res.T)
            if (p.max_jump_mm > 0 and mm > p.max_jump_mm) or (p.max_jump_deg > 0 and deg > p.max_jump_deg):
                res = PairResult(res.T, 0.0, np.nan, f"{mm:.0f} mm, {deg:.1f} deg from the constant-velocity "
                                                      f"prediction (> {p.max_jump_mm:g} mm or {p.max_jump_deg:g} deg)")
        if best is None or (res.fitness, -np.nan_to_num(res.rmse_mm, nan=np.inf)) > \
                (best.fitness, -np.nan_to_num(best.rmse_mm, nan=np.inf)):
            best = res
    if best.reason:
        return best
    return best


def replace_condition(icp: IcpParams) -> IcpParams:
    """``icp`` without the degeneracy projection: a RANSAC seed is no better in any direction."""
    from dataclasses import replace
    return replace(icp, max_sigma_mm=0.0)


# ---------------------------------------------------------------------------------------------
# Ground under the camera
# ---------------------------------------------------------------------------------------------
def ground_attitude(xyz: np.ndarray, T_world_cam: np.ndarray, R_vehicle_cam: np.ndarray, radius_mm: float):
    """(height_mm, distance_mm, roll_deg, pitch_deg) of the rig over the ground below it.

    A quadratic surface (least squares, z on x, y of the world) is fitted to the cloud's points
    within ``radius_mm`` (horizontally) of the optical centre's nadir. ``height_mm``: the optical
    centre's height above it at the nadir, along the world's vertical (the truth's
    ``ride_height_mm``); ``distance_mm``: its distance to the surface's tangent plane there
    (needs no vertical); roll/pitch: the vehicle's attitude relative to that tangent plane (as the
    side-slip stereo method's ground plane). NaN when fewer than 50 points are there.
    """
    nan = (np.nan,) * 4
    pts = _points(xyz)
    if len(pts) < 50:
        return nan
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    w = pts @ R.T + c
    near = np.hypot(w[:, 0] - c[0], w[:, 1] - c[1]) <= radius_mm
    if near.sum() < 50:
        return nan
    q = w[near]
    dx, dy = q[:, 0] - c[0], q[:, 1] - c[1]
    # a quadratic surface: a plane's offset at the centre of a curved patch is ~curvature x r^2 / 4
    # (0.3 mm on the 60 mm x 1.8 m sinusoid at 40 mm radius)
    A = np.column_stack([np.ones(len(q)), dx, dy, dx * dx, dx * dy, dy * dy])
    coef, *_ = np.linalg.lstsq(A, q[:, 2], rcond=None)
    height = float(c[2] - coef[0])
    n_world = np.array([-coef[1], -coef[2], 1.0])
    n_world /= np.linalg.norm(n_world)
    distance = float(height * n_world[2])
    R_world_veh = R @ np.asarray(R_vehicle_cam, float).T
    u = R_world_veh.T @ n_world          # the ground's up-normal in the vehicle frame
    pitch = float(np.degrees(np.arcsin(np.clip(-u[0], -1.0, 1.0))))
    roll = float(np.degrees(np.arctan2(u[1], u[2])))
    return height, distance, roll, pitch


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------
def _usable(grey: np.ndarray, last, p: ChainParams) -> bool:
    """Whether an image can start the next chain step (not blank, not blurred against the last)."""
    if float(np.std(grey)) < p.min_contrast:
        return False
    return not (last is not None and p.min_sharpness_ratio > 0 and
                image_sharpness(grey) < p.min_sharpness_ratio * last[3])


def _root(D: np.ndarray, n: int) -> np.ndarray:
    """The per-sample motion of a motion over ``n`` samples (rotation vector and translation / n)."""
    rv = cv2.Rodrigues(D[:3, :3])[0].ravel() / n
    return _rt(cv2.Rodrigues(rv)[0], D[:3, 3] / n)


def _moved(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(mm, deg) between two poses of a cloud: the largest displacement of its centre region
    (the camera's optical axis at 600 mm, a stand-in for the points) and the rotation angle."""
    D = T_b @ invert(T_a)
    ang = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1.0, 1.0))))
    centre = T_a[:3, :3] @ np.array([0.0, 0.0, 600.0]) + T_a[:3, 3]
    return float(np.linalg.norm(D[:3, :3] @ centre + D[:3, 3] - centre)), ang


def _extent_along(pts: np.ndarray, direction: np.ndarray) -> float:
    """Length (mm) of a cloud along a unit direction (1st to 99th percentile)."""
    if len(pts) < 10:
        return np.nan
    s = pts @ direction
    lo, hi = np.percentile(s, [1.0, 99.0])
    return float(hi - lo)


def register_run(samples, mount, params: RegisterParams = RegisterParams(), K: np.ndarray | None = None,
                 R_rect: np.ndarray | None = None, R_level: np.ndarray | None = None, progress=None):
    """Poses of every sample of a run.

    Parameters
    ----------
    samples : iterable of (sample, frame, t_s, xyz (H, W, 3) mm, grey (H, W) uint8)
        In order; the organised clouds in each sample's (rectified left) camera frame, NaN
        where invalid; ``grey`` the rectified left image aligned with them.
    mount : the left camera's mount (:class:`dicvd.mount.Mount` or a dict)
    params : RegisterParams
    R_rect : (3, 3) the rectification's rotation of the left camera (``R1``) when the clouds are
        in the rectified frame (the stereo stage's are), else None.
    K : (3, 3) camera matrix of the clouds' (rectified left) image, or None. With it, the chain starts its
        tracks where the constant-velocity prediction projects them (else at the whole image's
        phase-correlation shift).
    R_level : (3, 3) rotation from the world (the first sample's vehicle frame) to a levelled
        frame (z along gravity: the INS attitude at the first sample), for ``height_mm`` only;
        None: the first sample's vertical.
    progress : callable(done) or None

    Returns
    -------
    (DataFrame of :data:`POSE_COLUMNS`, transforms (n, 4, 4) T_world_cam in mm)
        ``x_m .. yaw_deg``: the vehicle origin's position and attitude in the world frame (the
        first sample's ground frame), ``method`` the path that made the pose; ``none`` rows are
        NaN with a ``reason`` (their transform is NaN).
    """
    p = params
    T_vc = mount_transform(mount, R_rect)
    T_cv = invert(T_vc)
    rng = np.random.default_rng(p.seed)
    rows, Ts = [], []
    prev = None         # (xyz, grey, T_total, sharpness, i) of the last posed sample
    prev_img = None     # the same of the last posed sample whose image was usable (the chain's start)
    velocity = None     # (T per sample, i): the last chain motion, for the fallback's prediction
    key = None          # (pts, prepared target, T_total) of the key sample
    for n_done, (sample, frame, t_s, xyz, grey) in enumerate(samples):
        xyz = np.asarray(xyz, np.float32)
        grey = np.asarray(grey, np.uint8)
        pts = _points(xyz)
        row = dict(sample=int(sample), frame=int(frame), t_s=float(t_s), method="none", fitness=np.nan,
                   rmse_mm=np.nan, n_tracks=0, n_inliers=0, overlap=np.nan, reason="")
        T_total = None
        if prev is None:
            if len(pts) < 100:
                row["reason"] = f"first sample: {len(pts)} valid 3D points (< 100)"
            else:
                T_total, row["method"] = np.eye(4), "chain"
                row["overlap"] = 1.0
        else:
            # a blank or blurred image leaves a gap the chain bridges from the last usable one
            start = prev_img if prev_img is not None else prev
            T_pred = None if velocity is None else np.linalg.matrix_power(velocity, max(1, n_done - start[4]))
            step = chain_step(start[0], start[1], xyz, grey, p.chain, rng, start[3], K, T_pred)
            row["n_tracks"], row["n_inliers"] = step.n_tracks, step.n_inliers
            if step.T_local is not None:
                T_total = start[2] @ step.T_local                       # eq. 7.4
                row["method"], row["rmse_mm"] = "chain", step.rms_mm
                if p.use_icp and key is not None:
                    T_rel = invert(key[2]) @ T_total                    # current -> key camera frame
                    d = T_rel[:3, 3]
                    dist = float(np.linalg.norm(d))
                    length = _extent_along(key[0], d / dist) if dist > 0 else np.nan
                    ov = 1.0 - dist / length if np.isfinite(length) and length > 0 else np.nan
                    row["overlap"] = ov
                    if np.isfinite(ov) and ov <= p.overlap:
                        r = icp_refine(strided(xyz, p.icp.source_stride), key[1], T_rel, p.icp)
                        moved_mm, turned_deg = _moved(T_rel, r.T)
                        if not r.reason and (moved_mm > p.icp.max_correction_mm
                                             or turned_deg > p.icp.max_correction_deg):
                            r = PairResult(r.T, r.fitness, r.rmse_mm, f"it moved the chain's pose by {moved_mm:.2f} mm, "
                                                                      f"{turned_deg:.3f} deg")
                        if r.fitness >= p.icp.min_fitness and not r.reason:
                            T_total = key[2] @ r.T                      # eq. 7.5
                            row.update(method="chain+icp", fitness=r.fitness, rmse_mm=r.rmse_mm)
                        else:
                            row["reason"] = (f"ICP refused ({r.reason or f'fitness {r.fitness:.2f} < {p.icp.min_fitness:g}'}); "
                                             "chain pose kept")
            elif len(pts) >= 100:
                # the fallback: ISS + FPFH + RANSAC onto the last posed sample, then ICP
                prior = None
                if velocity is not None:
                    prior = np.linalg.matrix_power(velocity, max(1, n_done - prev[4]))
                r = register_fpfh(strided(xyz, p.icp.source_stride), strided(prev[0], p.icp.target_stride),
                                  p.fpfh, p.icp, prior=prior)
                if r.fitness >= p.icp.min_fitness and not r.reason:
                    T_total = prev[2] @ r.T
                    row.update(method="fpfh+icp", fitness=r.fitness, rmse_mm=r.rmse_mm,
                               reason=f"chain failed: {step.reason}")
                else:
                    row["reason"] = (f"chain failed: {step.reason}; FPFH+ICP failed: "
                                     f"{r.reason or f'fitness {r.fitness:.2f} < {p.icp.min_fitness:g}'}")
            else:
                row["reason"] = f"chain failed: {step.reason}; {len(pts)} valid 3D points (< 100) for FPFH"
        if T_total is None:
            Ts.append(np.full((4, 4), np.nan))
            row.update(x_m=np.nan, y_m=np.nan, z_m=np.nan, roll_deg=np.nan, pitch_deg=np.nan, yaw_deg=np.nan,
                       height_mm=np.nan, ground_distance_mm=np.nan, ground_roll_deg=np.nan,
                       ground_pitch_deg=np.nan)
        else:
            T_wc = T_vc @ T_total
            T_wv = T_wc @ T_cv
            r_, p_, y_ = euler_deg(T_wv[:3, :3])
            h, dist_mm, gr, gp = ground_attitude(xyz, T_wc, T_vc[:3, :3], p.ground_radius_mm)
            if R_level is not None:
                h = ground_attitude(xyz, _rt(np.asarray(R_level, float), np.zeros(3)) @ T_wc, T_vc[:3, :3],
                                    p.ground_radius_mm)[0]
            row.update(x_m=T_wv[0, 3] / 1000.0, y_m=T_wv[1, 3] / 1000.0, z_m=T_wv[2, 3] / 1000.0, roll_deg=r_,
                       pitch_deg=p_, yaw_deg=y_, height_mm=h, ground_distance_mm=dist_mm, ground_roll_deg=gr,
                       ground_pitch_deg=gp)
            Ts.append(T_wc)
            if prev is not None and row["method"] != "fpfh+icp":
                gap = n_done - prev[4]
                D = invert(prev[2]) @ T_total
                velocity = D if gap == 1 else _root(D, gap)
            prev = (xyz, grey, T_total, image_sharpness(grey), n_done)
            if _usable(grey, prev_img, p.chain):
                prev_img = prev
            if key is None or row["method"] in ("chain+icp", "fpfh+icp"):
                key = (pts, prepare_target(strided(xyz, p.icp.target_stride), p.icp) if p.use_icp else None,
                       T_total)
        rows.append(row)
        if progress:
            progress(n_done + 1)
    if not rows:
        raise DicvdError("register: no samples to register (the stereo stage wrote none)")
    df = pd.DataFrame(rows)[POSE_COLUMNS]
    return df, np.array(Ts)


# ---------------------------------------------------------------------------------------------
# Comparison with a reference (INS) and with a simulated run's truth
# ---------------------------------------------------------------------------------------------
def relative_vehicle_poses(R_world_veh: np.ndarray, p_world_mm: np.ndarray) -> np.ndarray:
    """Vehicle poses (n, 4, 4) relative to the first: ``T_0^-1 T_k`` (what the registration measures)."""
    T = np.tile(np.eye(4), (len(p_world_mm), 1, 1))
    T[:, :3, :3] = R_world_veh
    T[:, :3, 3] = p_world_mm
    return np.einsum("ij,njk->nik", invert(T[0]), T)


def reference_poses(ref: pd.DataFrame, t_s, lag_s: float = 0.0) -> pd.DataFrame:
    """A reference's vehicle poses at the samples' times, relative to its pose at the first of them.

    ``ref``: ``t_s`` (DAQ clock), ``roll_deg``, ``pitch_deg``, ``yaw_deg``, and ``x_m, y_m, z_m``
    or ``x_mm, y_mm, z_mm`` (INS reference file on the DAQ clock, or a simulated run's truth),
    linearly interpolated at ``t_s + lag_s``. Returns ``x_m .. yaw_deg`` in the reference's vehicle
    frame at the first time (the registration's world), NaN outside the reference's time span.
    """
    t_ref = ref["t_s"].to_numpy(float)
    tq = np.asarray(t_s, float) + lag_s
    if "x_m" in ref:
        pos = np.column_stack([ref[f"{a}_m"].to_numpy(float) * 1000.0 for a in "xyz"])
    elif "x_mm" in ref:
        pos = np.column_stack([ref[f"{a}_mm"].to_numpy(float) for a in "xyz"])
    else:
        raise DicvdError(f"reference poses: need x_m, y_m, z_m (or _mm) columns; have {list(ref.columns)}")
    missing = [c for c in ("roll_deg", "pitch_deg", "yaw_deg") if c not in ref]
    if missing:
        raise DicvdError(f"reference poses: no {missing} columns; have {list(ref.columns)}")
    ang = np.column_stack([np.unwrap(np.radians(ref[c].to_numpy(float))) for c in ("roll_deg", "pitch_deg", "yaw_deg")])
    inside = (tq >= t_ref[0]) & (tq <= t_ref[-1])
    out = pd.DataFrame({"t_s": np.asarray(t_s, float)})
    for c in ("x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg"):
        out[c] = np.nan
    first = np.nonzero(inside)[0]
    if not len(first):
        return out
    P = np.column_stack([np.interp(tq, t_ref, pos[:, k]) for k in range(3)])
    A = np.degrees(np.column_stack([np.interp(tq, t_ref, ang[:, k]) for k in range(3)]))
    Rs = np.array([rotation_rpy_deg(*a) for a in A])
    rel = relative_vehicle_poses(Rs[first[0]:], P[first[0]:])
    rows = np.zeros((len(rel), 6))
    for k, T in enumerate(rel):
        rows[k, :3] = T[:3, 3] / 1000.0
        rows[k, 3:] = euler_deg(T[:3, :3])
    sel = np.arange(first[0], len(tq))
    vals = np.where(inside[sel, None], rows, np.nan)
    out.loc[sel, ["x_m", "y_m", "z_m", "roll_deg", "pitch_deg", "yaw_deg"]] = vals
    return out


def pose_errors(poses: pd.DataFrame, ref: pd.DataFrame, reference: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per-sample errors of the registered poses against a reference's (:func:`reference_poses`,
    same rows), and the summary table (one row per quantity: n, bias, RMS, max |error|).

    Positions are compared as travelled since the first posed sample (both in the first sample's
    vehicle frame); ``drift_pct`` is the position error at the last posed sample per distance
    travelled along the reference's path.
    """
    ok = poses["method"].ne("none").to_numpy() & np.isfinite(ref["x_m"].to_numpy(float))
    err = pd.DataFrame({"sample": poses["sample"], "t_s": poses["t_s"]})
    for c in ("x_m", "y_m", "z_m"):
        err[c.replace("_m", "_error_mm")] = (poses[c] - ref[c]) * 1000.0
    for c in ("roll_deg", "pitch_deg", "yaw_deg"):
        d = poses[c] - ref[c]
        err[c.replace("_deg", "_error_deg")] = (d + 180.0) % 360.0 - 180.0
    err.loc[~ok, err.columns[2:]] = np.nan
    P = ref[["x_m", "y_m", "z_m"]].to_numpy(float) * 1000.0
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(np.where(np.isfinite(P), P, np.nan), axis=0),
                                                           axis=1))])
    err["distance_m"] = path / 1000.0
    rows = []
    for c in err.columns[2:-1]:
        e = err.loc[ok, c].to_numpy(float)
        e = e[np.isfinite(e)]
        unit = "mm" if c.endswith("_mm") else "deg"
        rows.append({"reference": reference, "quantity": c.replace("_error_mm", "").replace("_error_deg", ""),
                     "unit": unit, "n": int(len(e)), "bias": float(e.mean()) if len(e) else np.nan,
                     "rms": float(np.sqrt(np.mean(e ** 2))) if len(e) else np.nan,
                     "max_abs": float(np.abs(e).max()) if len(e) else np.nan})
    last = np.nonzero(ok)[0]
    if len(last) > 1:
        k = last[-1]
        e = err.loc[k, ["x_error_mm", "y_error_mm", "z_error_mm"]].to_numpy(float)
        dist = float(path[k] - path[last[0]])
        rows.append({"reference": reference, "quantity": "position drift", "unit": "% of distance",
                     "n": int(len(last)), "bias": np.nan,
                     "rms": np.nan, "max_abs": float(np.linalg.norm(e) / dist * 100.0) if dist > 0 else np.nan,
                     "distance_m": dist / 1000.0})
    return err, pd.DataFrame(rows)


def height_errors(heights_mm: np.ndarray, truth_mm: np.ndarray, reference: str) -> dict:
    """The summary row of ride-height errors (mm)."""
    e = np.asarray(heights_mm, float) - np.asarray(truth_mm, float)
    e = e[np.isfinite(e)]
    return {"reference": reference, "quantity": "height", "unit": "mm", "n": int(len(e)),
            "bias": float(e.mean()) if len(e) else np.nan, "rms": float(np.sqrt(np.mean(e ** 2))) if len(e) else np.nan,
            "max_abs": float(np.abs(e).max()) if len(e) else np.nan}


def plot_trajectory(poses: pd.DataFrame, refs: dict, title: str):
    """Trajectory (x-y and x-z), attitude and height of the registered poses, with the
    references' (``refs``: name -> :func:`reference_poses` frame); a matplotlib figure."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 7))
    styles = {"truth": dict(color="k", lw=1, ls="--"), "ins": dict(color="tab:orange", lw=1)}
    for name, ref in refs.items():
        st = styles.get(name, {})
        ax[0, 0].plot(ref["x_m"], ref["y_m"] * 1000, label=name, **st)
        ax[0, 1].plot(ref["x_m"], ref["z_m"] * 1000, label=name, **st)
        ax[1, 0].plot(ref["t_s"], ref["roll_deg"], **st)
        ax[1, 0].plot(ref["t_s"], ref["pitch_deg"], **st)
    ok = poses["method"].ne("none")
    for m, mk in (("chain", "."), ("chain+icp", "o"), ("fpfh+icp", "s")):
        sel = poses["method"].eq(m)
        if sel.any():
            ax[0, 0].plot(poses.loc[sel, "x_m"], poses.loc[sel, "y_m"] * 1000, mk, ms=4, label=m)
    ax[0, 1].plot(poses.loc[ok, "x_m"], poses.loc[ok, "z_m"] * 1000, ".-", ms=3, label="registered")
    ax[1, 0].plot(poses["t_s"], poses["roll_deg"], ".-", ms=3, label="roll")
    ax[1, 0].plot(poses["t_s"], poses["pitch_deg"], ".-", ms=3, label="pitch")
    ax[1, 1].plot(poses["t_s"], poses["height_mm"], ".-", ms=3, label="height over ground")
    ax[0, 0].set(xlabel="x (m)", ylabel="y (mm)", title="trajectory (first sample's vehicle frame)")
    ax[0, 1].set(xlabel="x (m)", ylabel="z (mm)")
    ax[1, 0].set(xlabel="t (s, DAQ clock)", ylabel="deg", title="attitude since the first sample")
    ax[1, 1].set(xlabel="t (s, DAQ clock)", ylabel="mm")
    for a in ax.ravel():
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig
