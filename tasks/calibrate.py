"""calibrate: the campaign rig's calibration, computed once and referenced by every run."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from dicvd.errors import DicvdError
from tasks.stage import stage

IMAGE_EXT = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


@dataclass(frozen=True)
class CalibrateParams:
    """OpenCV calibration options (dicvd.calib.MonoParams / StereoParams)."""

    k3: bool = False
    fix_aspect_ratio: bool = False
    zero_tangent: bool = False
    min_views: int = 4
    exclude_outliers: bool = True
    refine_intrinsics: bool = False
    alpha: float = 0.0


def _images(folder: str) -> list[Path]:
    files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXT)
    if not files:
        raise DicvdError(f"{folder}: no calibration images ({', '.join(IMAGE_EXT)})")
    return files


def _sources(rig: dict) -> list[Path]:
    cal = rig.get("calibration", {})
    out = [Path(rig["file"])] if "file" in rig else []
    if "file" in cal:
        out.append(Path(cal["file"]))
    for folder in cal.get("images", {}).values():
        out.append(Path(folder))
    return out


@stage("calibrate", version="1", params=CalibrateParams, sources=_sources, campaign_level=True)
def calibrate(ctx) -> dict:
    rig, p = ctx.spec, ctx.params
    cal = rig.get("calibration")
    if not cal:
        return {"source": "none", "note": "no rig.calibration in the spec: measurements that need "
                                          "intrinsics will refuse to run"}
    if "file" in cal:
        from dicvd.calib import io as calib_io
        result = calib_io.load_calibration(cal["file"])
        source = cal["file"]
    else:
        from dicvd.calib.mono import MonoParams, calibrate_mono_images
        from dicvd.calib.stereo import StereoParams, calibrate_stereo_images
        from dicvd.calib.targets import TargetSpec
        target = TargetSpec.from_dict(cal["target"])
        mono = MonoParams(k3=p.k3, fix_aspect_ratio=p.fix_aspect_ratio, zero_tangent=p.zero_tangent,
                          min_views=p.min_views, exclude_outliers=p.exclude_outliers)
        left = _images(cal["images"]["left"])
        if "right" in cal["images"]:
            right = _images(cal["images"]["right"])
            result = calibrate_stereo_images(left, right, target, StereoParams(
                mono=mono, refine_intrinsics=p.refine_intrinsics, alpha=p.alpha))
        else:
            result = calibrate_mono_images(left, target, mono, camera="left")
        source = "images"
    d = result.to_dict()
    (ctx.out / "calibration.json").write_text(json.dumps(d, indent=2, default=float))
    summary = {"source": str(source), "kind": "stereo" if "R" in d else "mono",
               "rms_px": float(d.get("rms_px", d.get("rms", float("nan"))))}
    if "stereo_baseline_mm" in rig and hasattr(result, "baseline_mm"):
        want, got = rig["stereo_baseline_mm"], float(result.baseline_mm)
        summary["baseline_mm"] = got
        if abs(got - want) > 0.02 * want:
            raise DicvdError(f"rig.stereo_baseline_mm is {want:g} mm but the calibration gives "
                             f"{got:.1f} mm: check the target size (square_mm) or the rig")
    return summary
