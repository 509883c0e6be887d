"""calibrate: the campaign rig's calibration, computed once and referenced by every run."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from dicvd.errors import DicvdError
from dicvd.params import coerce_fields, param
from tasks.stage import stage



@dataclass(frozen=True)
class CalibrateParams:
    """OpenCV calibration options (dicvd.calib.MonoParams / StereoParams)."""

    k3: bool = param(False)
    fix_aspect_ratio: bool = param(False)
    zero_tangent: bool = param(False)
    min_views: int = param(4, ge=3, le=10_000)
    exclude_outliers: bool = param(True)
    refine_intrinsics: bool = param(False)
    #: rectification scaling (cv2.stereoRectify): 0 only valid pixels, 1 all source pixels, -1 OpenCV's default
    alpha: float = param(0.0, ge=-1, le=1)
    #: passes of fronto-parallel point refinement (Datta et al. 2009); 0 is OpenCV's plain procedure
    refine_passes: int = param(2, ge=0, le=10)

    def __post_init__(self):
        coerce_fields(self)


def _write_mount(ctx) -> dict:
    """rig.json: the camera-to-vehicle mount every measurement uses (spec's rig.mount over the rig file's)."""
    rig = ctx.spec
    mount = {}
    if "file" in rig:
        from dicvd.rig import load_rig
        m = load_rig(rig["file"]).mount
        if m is not None:
            mount = {"height_mm": float(m.height_mm), "rpy_deg": [float(a) for a in m.rpy_deg]}
    mount.update(rig.get("mount", {}))
    doc = {"mount": mount or None, "stereo_baseline_mm": rig.get("stereo_baseline_mm")}
    (ctx.out / "rig.json").write_text(json.dumps(doc, indent=1))
    return doc


def _images(cal: dict, cam: str) -> list[Path]:
    from dicvd.ingest.images import IMAGE_SUFFIXES, list_camera_images
    return list_camera_images(cal["images"][cam], IMAGE_SUFFIXES + (".jpg", ".jpeg"),
                              key=f"rig.calibration.images.{cam}", pattern=cal.get("patterns", {}).get(cam))


def _sources(rig: dict) -> list[Path]:
    cal = rig.get("calibration", {})
    out = [Path(rig["file"])] if "file" in rig else []
    if "file" in cal:
        out.append(Path(cal["file"]))
    for folder in cal.get("images", {}).values():
        out.append(Path(folder))
    return out


def _nominal_stereo(left, rig_file, path: str):
    """The rig file's stereo pair as a StereoCalibration (nominal R, T; rectification by OpenCV)."""
    from dicvd.calib.stereo import StereoCalibration, nominal_geometry
    right = rig_file.cameras["right"]
    R, T = nominal_geometry(rig_file.stereo.baseline_mm, rig_file.stereo.toe_in_deg)
    w, h = left.image_size_px
    return StereoCalibration.from_dict({
        "image_width": w, "image_height": h, "M1": left.K.tolist(), "D1": list(map(float, left.dist)),
        "M2": right.K_array.tolist(), "D2": list(right.dist or [0.0] * 5), "R": R.tolist(), "T": T.ravel().tolist(),
        "rms": float("nan")}, source=path)


# v4: target points refined on the fronto-parallel view by default (refine_passes)
# v5: quality.json and the summary carry the model's pixel error from the parameters' covariance and warnings
# v6: a rig file with a stereo section (no target images) gives its nominal stereo calibration
@stage("calibrate", version="6", params=CalibrateParams, sources=_sources, campaign_level=True,
       spec_keys=("file", "calibration", "mount", "stereo_baseline_mm"))
def calibrate(ctx) -> dict:
    """Calibration from target images, a calibration file, or the rig file's nominal K (in that order)."""
    from dicvd.calib import io as calib_io
    from dicvd.calib import report as calib_report

    rig, p = ctx.spec, ctx.params
    _write_mount(ctx)
    cal = rig.get("calibration")
    warnings: list[str] = []
    if cal and "images" in cal:
        from dicvd.calib.mono import MonoParams, calibrate_mono_images
        from dicvd.calib.stereo import StereoParams, calibrate_stereo_images
        from dicvd.calib.targets import TargetSpec
        target = TargetSpec.from_dict(cal["target"])
        mono = MonoParams(k3=p.k3, fix_aspect_ratio=p.fix_aspect_ratio, zero_tangent=p.zero_tangent,
                          min_views=p.min_views, exclude_outliers=p.exclude_outliers,
                          refine_passes=p.refine_passes)
        left = _images(cal, "left")

        def views(label, done, total, unit="view"):   # the fit's bar appears when the views are done
            if ctx.progress:
                ctx.progress(label, done, total, unit)
                if done == total:
                    ctx.progress("fit, quality, plots", 0, 3, "step")
        if "right" in cal["images"]:
            result = calibrate_stereo_images(left, _images(cal, "right"), target, StereoParams(
                mono=mono, refine_intrinsics=p.refine_intrinsics, alpha=p.alpha), progress=views)
        else:
            result = calibrate_mono_images(left, target, mono, camera="left", progress=views)
        source = "target images"
    elif cal:
        result, source = calib_io.load_calibration(cal["file"]), cal["file"]
    elif "file" in rig:
        from dicvd.rig import load_rig
        cam = load_rig(rig["file"]).cameras["left"]
        from dicvd.calib.mono import Calibration
        result = Calibration.from_dict({"camera_matrix": cam.K_array.tolist(),
                                        "distortion_coefficients": list(cam.dist or [0.0] * 5),
                                        "image_width": cam.width_px, "image_height": cam.height_px},
                                       source=rig["file"])
        source = (f"{rig['file']} (K and dist as given in the rig file)" if cam.K is not None else
                  f"{rig['file']} (nominal K from lens and pixel size; distortion unknown)")
        if cam.K is None:
            warnings.append(f"left: not calibrated: K is the nominal one from {rig['file']}'s focal length and pixel "
                            "size and the distortion is taken as 0, so positions away from the image centre are off "
                            "by the lens' distortion; add rig.calibration (target images or a calibration file)")
        rig_file = load_rig(rig["file"])
        if rig_file.stereo is not None:   # a stereo rig without target images: its nominal geometry, said so
            result = _nominal_stereo(result, rig_file, rig["file"])
            source += "; stereo R, T nominal from its baseline and toe-in"
            warnings.append(f"stereo: not calibrated: R and T are {rig['file']}'s nominal baseline "
                            f"({rig_file.stereo.baseline_mm:g} mm) and toe-in ({rig_file.stereo.toe_in_deg:g} deg), "
                            "so depths scale with the baseline's error and a small turn between the cameras "
                            "tilts every cloud; add rig.calibration with target images of both cameras")
    else:
        return {"source": "none", "note": "no rig.calibration in the spec: measurements that need "
                                          "intrinsics will refuse to run"}
    def step(done):   # after the views: the fit is done; the quality report and plots take the rest
        if ctx.progress and source == "target images":
            ctx.progress("fit, quality, plots", done, 3, "step")
    step(1)
    calib_io.save_calibration(result, ctx.out / "calibration.json")
    stereo = hasattr(result, "R1")
    if stereo and not result.per_view_rms_px.size:   # nominal geometry: no views to judge
        quality, mono_views = {}, {}
    elif stereo:
        quality = calib_report.stereo_quality_report(result)
        mono_views = {"left": result.left, "right": result.right}
    else:
        quality = calib_report.quality_report(result, camera="left") if result.n_views else {}
        mono_views = {"left": result} if result.n_views else {}
    (ctx.out / "quality.json").write_text(json.dumps(quality, indent=1, default=float))
    step(2)
    for cam, c in mono_views.items():
        calib_report.plot_view_errors(c, ctx.out / f"view_errors_{cam}.png", title=f"{cam}: per-view RMS")
        calib_report.plot_coverage(c, ctx.out / f"coverage_{cam}.png", title=f"{cam}: target coverage")
    step(3)
    left = result.left if stereo else result
    summary = {"source": str(source), "kind": "stereo" if stereo else "mono",
               "rms_px": float(result.rms_px), "fx_px": float(left.K[0][0]), "fy_px": float(left.K[1][1]),
               "cx_px": float(left.K[0][2]), "cy_px": float(left.K[1][2]),
               "n_views": len(getattr(result, "view_names", ())),
               "skipped_views": list(getattr(result, "skipped_views", ())),
               "excluded_views": list(getattr(result, "excluded_views", ())),
               "warnings": warnings + list(quality.get("warnings", []))}
    if stereo:
        summary["baseline_mm"] = float(result.baseline_mm)
        summary["epipolar"] = quality.get("epipolar", {})
        want = rig.get("stereo_baseline_mm")
        if want and abs(result.baseline_mm - want) > 0.02 * want:
            raise DicvdError(f"rig.stereo_baseline_mm is {want:g} mm but the calibration gives "
                             f"{result.baseline_mm:.1f} mm: check the target size (square_mm) or the rig")
    return summary
