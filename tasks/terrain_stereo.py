"""stereo: one organised point cloud per sample of a calibrated stereo rig (thesis 7.2).

Outputs (the contract the terrain branch's later stages read):

* ``clouds.zarr``: ``xyz_mm`` float32 (n_samples, H, W, 3) in the rectified left camera frame
  (x right, y down, z forward, mm; NaN where invalid), ``grey`` uint8 (n, H, W) the rectified
  left image, ``valid`` bool (n, H, W); one sample per chunk, so a reader takes any sample alone
  and a 1 km run never has to fit in memory.
* ``samples.parquet``: sample, frame, t_s (DAQ clock), valid_share, depth_median_mm.
* ``rectification.json``: R1, P1, Q (and R2, P2, focal_px, baseline_mm), size [W, H], the SGBM
  disparity range used, and where the calibration came from.

Which frames become samples: every ``stride``-th frame from ``first_frame``, except frames either
camera stored with a bad buffer status (a live recording's incomplete or dropped frames: said on
the console and in the summary). The default, every
frame, is what the registration chain wants (it tracks features from one sample to the next, so
consecutive samples must overlap well); a stride thins a run recorded far faster than the ground
moves (the clouds cost 3.7 MB each at 640x480). Selecting samples by distance travelled needs
the motion, which the register stage estimates from these clouds.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np

from dicvd.errors import DicvdError
from dicvd.params import coerce_fields, param
from tasks.stage import stage

#: a sample with less than this share of valid pixels is said so on the console (blank, blurred
#: or over-exposed frames; the registration falls back to other paths on them)
LOW_VALID_SHARE = 0.2


@dataclass(frozen=True)
class StereoStageParams:
    """Sample selection, disparity search range and every SGBM setting (dicvd.terrain.stereo)."""

    stride: int = param(1, ge=1, le=1_000_000)              # every n-th frame becomes a sample
    first_frame: int = param(0, ge=0, le=100_000_000)       # the first sample's frame
    # the depths searched (mm along the optical axis); NaN: from the mount height (2/3x .. 1.5x the
    # distance to flat ground along the optical axis)
    depth_min_mm: float = param(float("nan"), gt=0, le=1e6, nan="2/3 of the ground distance")
    depth_max_mm: float = param(float("nan"), gt=0, le=1e6, nan="1.5 x the ground distance")
    # explicit disparity range instead of the depth range (num_disparities_px > 0: a multiple of 16)
    min_disparity_px: int = param(0, ge=-4096, le=4096)
    num_disparities_px: int = param(0, ge=0, le=4096)
    block_size_px: int = param(5, ge=1, le=31, odd=True)
    p1: int = param(0, ge=0, le=1_000_000)                  # 0: 8 x block^2
    p2: int = param(0, ge=0, le=1_000_000)                  # 0: 32 x block^2
    mode: str = param("sgbm", choices=("sgbm", "hh", "sgbm_3way", "hh4"))
    pre_filter_cap: int = param(63, ge=1, le=63)
    lr_max_diff_px: float = param(1.0, ge=-1, le=64)        # < 0: no left-right check
    uniqueness_ratio: int = param(10, ge=0, le=100)         # 0: off
    speckle_window_px: int = param(100, ge=0, le=1_000_000)  # 0: off
    speckle_range_px: int = param(1, ge=0, le=64)
    # dense Gauss-Newton sub-pixel refinement of SGBM's disparities (0: SGBM's parabola values)
    subpixel_window_px: int = param(9, ge=3, le=63, odd=True, or_zero=True)
    subpixel_iters: int = param(3, ge=1, le=20)
    subpixel_max_px: float = param(1.0, gt=0, le=16)
    compressor: str = param("zstd", choices=("lz4", "zstd", "none"))

    def __post_init__(self):
        coerce_fields(self)
        from dicvd.params import ParamError
        if self.num_disparities_px % 16:
            raise ParamError(("num_disparities_px",), f"must be 0 (from the depth range) or a multiple of 16, "
                                                      f"got {self.num_disparities_px}", prefix="StereoStageParams.")
        both = [math.isfinite(self.depth_min_mm), math.isfinite(self.depth_max_mm)]
        if all(both) and not self.depth_max_mm > self.depth_min_mm:
            raise ParamError(("depth_max_mm",), f"must be greater than depth_min_mm ({self.depth_min_mm:g}), "
                                                f"got {self.depth_max_mm:g}", prefix="StereoStageParams.")
        if self.p1 and self.p2 and self.p2 <= self.p1:
            raise ParamError(("p2",), f"must be greater than p1 ({self.p1}), got {self.p2}",
                             prefix="StereoStageParams.")


def load_stereo_calibration(ctx):
    """The calibrate stage's stereo calibration and mount; refuses a mono one, naming the fix."""
    from dicvd.calib.io import load_calibration
    cal_dir = ctx.input_dir("calibrate")
    path = cal_dir / "calibration.json"
    if not path.exists():
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: the stereo stage needs a stereo calibration and the campaign "
                         "has none; give rig.calibration (target images for left and right, or a stereo "
                         "calibration file)")
    cal = load_calibration(path)
    if not hasattr(cal, "R1"):
        raise DicvdError(f"{ctx.campaign}/{ctx.run}: the stereo stage needs a stereo calibration, but the calibrate "
                         f"stage has a mono one ({ctx.inputs['calibrate']['summary'].get('source')}); give "
                         "rig.calibration.images with left and right target images, or a stereo calibration file")
    mount = json.loads((cal_dir / "rig.json").read_text()).get("mount")
    return cal, mount


def _disparity_range(p: StereoStageParams, maps, mount: dict | None, where: str) -> tuple[int, int, list[str]]:
    """(min_disparity_px, num_disparities_px, notes) from the parameters or the depth range."""
    from dicvd.mount import Mount
    from dicvd.terrain.stereo import disparity_range_px
    if p.num_disparities_px > 0:
        return p.min_disparity_px, p.num_disparities_px, []
    lo, hi = p.depth_min_mm, p.depth_max_mm
    notes = []
    if not (math.isfinite(lo) and math.isfinite(hi)):
        if not mount:
            raise DicvdError(f"{where}: no mount (rig.mount) to take the depth range from; give "
                             "stereo.depth_min_mm and stereo.depth_max_mm (or num_disparities_px)")
        m = Mount.from_dict(mount)
        down = -float(m.R_body_cam[2, 2])       # cosine between the optical axis and straight down
        if down < 0.3:
            raise DicvdError(f"{where}: the left camera looks {math.degrees(math.acos(max(-1.0, min(1.0, down)))):.0f}"
                             " deg away from straight down, so the mount gives no ground distance; give "
                             "stereo.depth_min_mm and stereo.depth_max_mm")
        ground = m.height_mm / down
        lo = lo if math.isfinite(lo) else ground / 1.5
        hi = hi if math.isfinite(hi) else ground * 1.5
        notes.append(f"depths {lo:.0f}-{hi:.0f} mm searched (ground at {ground:.0f} mm along the optical axis)")
    if not hi > lo:
        raise DicvdError(f"{where}: stereo.depth_max_mm ({hi:g}) must be beyond depth_min_mm ({lo:g})")
    d0, n = disparity_range_px(maps.focal_px, maps.baseline_mm, lo, hi)
    return d0, n, notes


def sgbm_params(p: StereoStageParams, d0: int, n: int):
    from dicvd.terrain.stereo import SgbmParams
    return SgbmParams(min_disparity_px=int(d0), num_disparities_px=int(n), block_size_px=p.block_size_px,
                      p1=p.p1, p2=p.p2, mode=p.mode, pre_filter_cap=p.pre_filter_cap,
                      lr_max_diff_px=p.lr_max_diff_px, uniqueness_ratio=p.uniqueness_ratio,
                      speckle_window_px=p.speckle_window_px, speckle_range_px=p.speckle_range_px,
                      subpixel_window_px=p.subpixel_window_px, subpixel_iters=p.subpixel_iters,
                      subpixel_max_px=p.subpixel_max_px)


# v1: rectified SGBM over the full width, left-right check, uniqueness and speckle filters, dense sub-pixel
#     refinement; organised clouds per sample
# v2: frames either camera stored with a bad buffer status (incomplete, dropped) give no sample
@stage("stereo", version="2", params=StereoStageParams, upstream=("ingest", "calibrate"), spec_keys=("frames",))
def stereo(ctx) -> dict:
    import pandas as pd
    import zarr
    from dicvd.terrain.stereo import organised_cloud, rectify_maps, select_frames
    from storage.frames import FrameStore, _compressors, frame_times_s
    from storage.tables import write_table

    p = ctx.params
    where = f"{ctx.campaign}/{ctx.run}"
    fs = FrameStore(ctx.input_dir("ingest") / "frames.zarr")
    if not {"left", "right"} <= set(fs.cameras):
        raise DicvdError(f"{where}: the stereo stage needs frames.left and frames.right; the run has "
                         f"{fs.cameras}")
    n_left, n_right = fs.n_frames("left"), fs.n_frames("right")
    if n_left != n_right:
        raise DicvdError(f"{where}: {n_left} left frames but {n_right} right frames; a stereo pair needs one "
                         "right frame per left frame (check the recordings or the trigger)")
    cal, mount = load_stereo_calibration(ctx)
    w, h = cal.image_size_px
    shape = fs.array("left").shape
    if tuple(shape[1:]) != (h, w):
        raise DicvdError(f"{where}: frames are {shape[2]}x{shape[1]} px but the stereo calibration is for {w}x{h} "
                         "px; calibrate the rig at the recording's size")
    maps = rectify_maps(cal.left.K, cal.left.dist, cal.right.K, cal.right.dist, cal.R1, cal.R2, cal.P1, cal.P2,
                        cal.Q, (w, h))
    d0, nd, notes = _disparity_range(p, maps, mount, where)
    sp = sgbm_params(p, d0, nd)
    t_all = frame_times_s(fs.meta("left"), ctx.spec.get("fps"), f"{ctx.run}/frames")
    frames, left_out = select_frames(n_left, p.first_frame, p.stride, fs.meta("left").get("status"),
                                     fs.meta("right").get("status"))
    if frames.size == 0:
        raise DicvdError(f"{where}: no frame to make a sample of: stereo.first_frame={p.first_frame}, stride "
                         f"{p.stride}, {n_left} frames, {left_out.size} of them with a bad buffer status")

    group = zarr.open_group(str(ctx.out / "clouds.zarr"), mode="w")
    comp = _compressors(p.compressor)
    n = int(frames.size)
    common = dict(compressors=comp, attributes={"frame": "rectified left camera (x right, y down, z forward)"})
    xyz_a = group.create_array("xyz_mm", shape=(n, h, w, 3), chunks=(1, h, w, 3), dtype="float32",
                               fill_value=float("nan"), dimension_names=("sample", "y", "x", "xyz"), **common)
    grey_a = group.create_array("grey", shape=(n, h, w), chunks=(1, h, w), dtype="uint8", fill_value=0,
                                dimension_names=("sample", "y", "x"), **common)
    valid_a = group.create_array("valid", shape=(n, h, w), chunks=(1, h, w), dtype="bool", fill_value=False,
                                 dimension_names=("sample", "y", "x"), **common)
    share = np.empty(n)
    depth_med = np.full(n, np.nan)
    left_arr, right_arr = fs.array("left"), fs.array("right")
    for i, f in enumerate(frames):
        if ctx.progress:
            ctx.progress("", i, n, "sample")
        xyz, grey, valid, _ = organised_cloud(np.asarray(left_arr[int(f)]), np.asarray(right_arr[int(f)]), maps, sp)
        xyz_a[i] = xyz       # one whole chunk per write
        grey_a[i] = grey
        valid_a[i] = valid
        share[i] = float(valid.mean())
        if valid.any():
            depth_med[i] = float(np.median(xyz[..., 2][valid]))
    if ctx.progress:
        ctx.progress("", n, n, "sample")

    samples = pd.DataFrame({"sample": np.arange(n), "frame": frames.astype(np.int64), "t_s": t_all[frames],
                            "valid_share": share, "depth_median_mm": depth_med})
    write_table(samples, ctx.out / "samples.parquet", {"t_s": "s", "depth_median_mm": "mm"})
    rect = {"R1": maps.R1.tolist(), "P1": maps.P1.tolist(), "Q": maps.Q.tolist(), "size": [int(w), int(h)],
            "R2": np.asarray(cal.R2, float).tolist(), "P2": maps.P2.tolist(), "focal_px": maps.focal_px,
            "baseline_mm": maps.baseline_mm, "min_disparity_px": int(d0), "num_disparities_px": int(nd),
            "depth_range_mm": [maps.focal_px * maps.baseline_mm / (d0 + nd - 1),
                               maps.focal_px * maps.baseline_mm / d0 if d0 > 0 else None],
            "calibration": ctx.inputs["calibrate"]["summary"].get("source")}
    (ctx.out / "rectification.json").write_text(json.dumps(rect, indent=1))

    low = np.flatnonzero(share < LOW_VALID_SHARE)
    warnings = []
    if left_out.size:
        warnings.append(f"{left_out.size} frames left out: incomplete or dropped in a camera (frames.zarr status; "
                        f"frames {', '.join(map(str, left_out[:8]))}{' ...' if left_out.size > 8 else ''})")
    if low.size:
        warnings.append(f"{low.size} of {n} samples have less than {LOW_VALID_SHARE:.0%} valid pixels "
                        f"(frames {', '.join(map(str, frames[low][:8]))}{' ...' if low.size > 8 else ''}): blank, "
                        "blurred or out-of-range frames (stereo.depth_min_mm / depth_max_mm)")
    return {"samples": n, "frames": int(n_left), "stride": p.stride, "frames_left_out": int(left_out.size),
            "size_px": [int(w), int(h)],
            "disparity_px": [int(d0), int(d0 + nd - 1)], "valid_share_mean": float(share.mean()),
            "valid_share_min": float(share.min()), "depth_median_mm": float(np.nanmedian(depth_med))
            if np.isfinite(depth_med).any() else None, "notes": notes,
            "console_warnings": warnings}   # said by the runner on every run, Cached or not


def export_ply(store, campaign: str, run: str, sample: int, path) -> dict:
    """``dicvd export CAMPAIGN RUN stereo --sample N --ply FILE``: one stored sample as PLY."""
    import pandas as pd
    import zarr
    from dicvd.terrain.stereo import write_ply
    from storage.tables import read_table
    m = store.manifest(campaign, run, "stereo")
    if m.get("status") != "complete":
        raise DicvdError(f"{campaign}/{run}: stage 'stereo' did not complete; rerun it: "
                         f"dicvd run {campaign} {run} --stage stereo")
    chk = store.check_stage(campaign, run, "stereo", manifest=m)
    if not chk.ok:
        raise DicvdError(f"{campaign}/{run}: stage 'stereo' is damaged in the store ({chk.describe()}); "
                         f"recompute it: dicvd run {campaign} {run} --stage stereo --force")
    d = store.stage_dir(campaign, run, "stereo")
    samples: pd.DataFrame = read_table(d / "samples.parquet")
    if not 0 <= sample < len(samples):
        raise DicvdError(f"--sample {sample}: {campaign}/{run} has samples 0..{len(samples) - 1}")
    g = zarr.open_group(str(d / "clouds.zarr"), mode="r")
    n = write_ply(path, g["xyz_mm"][sample], g["grey"][sample], g["valid"][sample])
    row = samples.iloc[sample]
    return {"points": n, "frame": int(row["frame"]), "t_s": float(row["t_s"]), "path": str(path)}


def stereo_sections(store, campaign: str, run: str) -> list:
    """The stereo stage's part of a run's report (for the terrain branch's report builder, which
    the register stage registers): the clouds' summary, the valid share per sample and the first,
    middle and last samples' images and depth maps."""
    import zarr
    from dicvd.report import Section
    from dicvd.terrain.stereo import sample_figure
    from storage.tables import read_table
    d = store.stage_dir(campaign, run, "stereo")
    summary = json.loads((d / "summary.json").read_text())
    samples = read_table(d / "samples.parquet")
    g = zarr.open_group(str(d / "clouds.zarr"), mode="r")
    picks = sorted({0, len(samples) // 2, len(samples) - 1})
    figs = [sample_figure(g["grey"][i], g["xyz_mm"][i], g["valid"][i],
                          f"sample {i} (frame {int(samples['frame'].iloc[i])}, t = {samples['t_s'].iloc[i]:.3f} s)")
            for i in picks]
    items = {k: (json.dumps(v) if isinstance(v, (list, dict)) else v) for k, v in summary.items()}
    return [Section("Terrain: stereo point clouds", text="one organised cloud per sample (stages/stereo/clouds.zarr)",
                    items=items, tables=[samples.describe().T.reset_index()], figures=figs)]
