"""What `dicvd show CAMPAIGN RUN STAGE` prints: a stage's results in readable form.

Pure formatting of the small JSON documents a stage stores (``calibration.json``,
``quality.json``, ``rig.json``, ``sync.json``, ``summary.json``); the command reads them and
prints the lines. Keys a document does not hold are left out, so older artifacts (or a
sync.json without the camera-clock keys) print what they have.
"""
from __future__ import annotations

import json
import math

from dicvd.ingest.daq import frame_ranges

__all__ = ["format_calibrate", "format_ingest", "format_json_doc", "frame_list"]


def frame_list(idx, n: int = 12) -> str:
    """Frame indices as ranges, the first ``n`` runs of a long list: ``[3, 7-9, 15]``.

    Examples
    --------
    >>> frame_list([1, 2, 3, 7, 9, 10])
    '[1-3, 7, 9-10]'
    >>> frame_list([])
    'none'
    """
    return frame_ranges(idx, n) if len(idx) else "none"


def _num(v, fmt: str = ".4g") -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return format(v, fmt)


def _camera_lines(name: str, cal: dict, q: dict) -> list[str]:
    """K, distortion (with 1-sigma), RMS, coverage and model error of one camera."""
    K = cal.get("camera_matrix")
    dist = list(cal.get("distortion_coefficients", []))[:5] + [0.0] * max(0, 5 - len(cal.get("distortion_coefficients", [])))
    std = (q or {}).get("std_intrinsics") or cal.get("std_deviations_intrinsics") or {}
    flags = int(cal.get("flags", 0))

    def pm(key, v, fmt):
        s = std.get(key)
        return f"{key} {format(v, fmt)}" + (f" +/- {s:.2g}" if s else "")

    lines = [f"camera {name}: {cal.get('image_width')} x {cal.get('image_height')} px"]
    if K is not None:
        lines.append("  K           " + "   ".join([pm("fx", K[0][0], ".2f"), pm("fy", K[1][1], ".2f"),
                                                  pm("cx", K[0][2], ".2f"), pm("cy", K[1][2], ".2f")]) + "  (px)")
    import cv2
    names = ("k1", "k2", "p1", "p2", "k3")
    fixed = {"k3": bool(flags & cv2.CALIB_FIX_K3) and cal.get("nframes", 0) > 0,
             "p1": bool(flags & cv2.CALIB_ZERO_TANGENT_DIST), "p2": bool(flags & cv2.CALIB_ZERO_TANGENT_DIST)}
    parts = [f"{n} {dist[i]:.4g} (fixed)" if fixed.get(n) else pm(n, dist[i], ".4g") for i, n in enumerate(names)]
    lines.append("  distortion  " + "   ".join(parts))
    if not q:
        return lines
    pv = q.get("per_view_rms_px") or {}
    worst = max(pv.items(), key=lambda kv: kv[1]) if pv else None
    lines.append(f"  RMS reprojection error {_num(q.get('rms_px'), '.3f')} px over {q.get('n_views')} views"
                 + (f" (median view {_num(q.get('median_view_rms_px'), '.3f')} px, worst {worst[0]} "
                    f"{worst[1]:.3f} px)" if worst else ""))
    for key, label in (("skipped_views", "no target found"), ("excluded_views", "excluded as outliers"),
                       ("outlier_views", "outlier views kept")):
        if q.get(key):
            lines.append(f"  {label}: {', '.join(q[key])}")
    cov = q.get("coverage") or {}
    if cov:
        gaps = cov.get("corner_gaps_px") or {}
        lines.append(f"  coverage    target points span {100 * cov.get('hull_fraction', 0):.0f} % of the image "
                     f"(convex hull), {100 * cov.get('cells_fraction', 0):.0f} % of its 8 x 6 cells; "
                     f"corners {'reached' if cov.get('corners_covered') else 'NOT reached'}")
        if gaps:
            lines.append("              nearest point to each image corner: "
                         + ", ".join(f"{k} {v:.0f} px" for k, v in gaps.items())
                         + f" (reached within {cov.get('corner_tol_px', 0):.0f} px)")
    rel = q.get("reliability")
    if rel:
        lines.append(f"  model error (1 sigma, from the parameters' covariance): {rel['covered_std_px']:.2f} px "
                     f"inside the covered area, {rel['image_std_px']:.2f} px at worst ({rel['worst_where']}); "
                     f"flagged above {rel['limit_px']:g} px")
    elif q.get("reliability_note"):
        lines.append(f"  model error: not known ({q['reliability_note']})")
    return lines


def format_calibrate(calibration: dict | None, quality: dict | None, rig: dict | None,
                     summary: dict | None) -> list[str]:
    """Lines for the calibrate stage: source, per camera K, distortion, RMS, coverage, model error; stereo; mount; warnings."""
    summary, quality, rig = summary or {}, quality or {}, rig or {}
    lines = [f"source: {summary.get('source', '?')} ({summary.get('kind', '?')})"]
    if calibration is None:
        if summary.get("note"):
            lines.append(summary["note"])
        cams = []
    elif "left" in calibration and "M1" in calibration:
        cams = [("left", calibration["left"], quality.get("left")), ("right", calibration["right"], quality.get("right"))]
    else:
        cams = [("left", calibration, quality)]
    for name, cal, q in cams:
        lines += _camera_lines(name, cal, q)
    if calibration is not None and "M1" in calibration:
        lines.append(f"stereo: baseline {_num(quality.get('baseline_mm', calibration.get('baseline_mm')), '.2f')} mm, "
                     f"rotation {_num(quality.get('rotation_deg'), '.3f')} deg, RMS {_num(quality.get('rms_px'), '.3f')} px "
                     f"over {quality.get('n_pairs', '?')} pairs")
        ep = quality.get("epipolar") or {}
        if ep:
            lines.append(f"  epipolar error mean {ep['epipolar_mean_px']:.3f} px (max {ep['epipolar_max_px']:.3f}); "
                         f"rectified rows mean {ep['rectified_row_mean_px']:.3f} px (max {ep['rectified_row_max_px']:.3f})")
    m = rig.get("mount")
    if m:
        from dicvd.rig import image_axes_in_vehicle, rotation_rpy_deg
        ax = image_axes_in_vehicle(rotation_rpy_deg(m.get("rpy_deg", (180.0, 0.0, -90.0))))
        lines.append(f"mount: {m.get('height_mm')} mm above the ground, rpy_deg {m.get('rpy_deg')}: top of the image "
                     f"points {ax['image_top']}, image x {ax['image_x']}")
    warnings = summary.get("warnings", quality.get("warnings", []))
    lines.append("warnings:" if warnings else "warnings: none")
    lines += [f"  - {w}" for w in warnings]
    return lines


def format_ingest(summary: dict | None, sync: dict | None) -> list[str]:
    """Lines for the ingest stage: frames per camera, DAQ, references, and the trigger sync as far as sync.json holds it."""
    summary = summary or {}
    lines = []
    cams = summary.get("cameras") or {}
    for cam, c in cams.items():
        shape = "x".join(str(v) for v in c.get("shape_hw", []))
        lines.append(f"frames {cam}: {c.get('frames')} ({c.get('kind')} {c.get('source')}, {shape} {c.get('dtype')})")
    if summary.get("daq_rate_hz"):
        lines.append(f"DAQ: {summary['daq_rate_hz']:g} Hz, channels {', '.join(summary.get('daq_channels', []))}")
    for sensor, r in (summary.get("reference") or {}).items():
        lines.append(f"reference {sensor}: {r.get('rows')} rows, clock offset {_num(r.get('offset_s'), '.6g')} s")
    if sync is None:
        lines.append("sync: no DAQ trigger in the spec (frame times from the nominal fps)")
        return lines
    n = next(iter(cams.values()), {}).get("frames") if cams else None
    lines.append(f"sync: {sync.get('report', '')}")
    if "trustworthy" in sync or "ok" in sync:
        ok = sync.get("trustworthy", sync.get("ok"))
        lines.append(f"  trustworthy: {'yes' if ok else 'NO'}" + ("" if sync.get("ok", True) else " (problems found)"))
    if "method" in sync:
        lines.append(f"  method: {sync['method']}")
    bad = set(sync.get("missing_pulse_frames", [])) | set(sync.get("ambiguous_frames", [])) \
        | set(sync.get("untrusted_frames", []))
    if n is not None:
        lines.append(f"  frames matched to a trigger edge: {n - len(bad)} of {n}")
    if "missing_pulse_frames" in sync:
        lines.append(f"  missing trigger pulses (frames without an edge): {frame_list(sync['missing_pulse_frames'])}")
    if "extra_pulse_after_frame" in sync:
        lines.append(f"  extra trigger pulses (after frame): {frame_list(sync['extra_pulse_after_frame'])}")
    for key, label in (("ambiguous_frames", "ambiguous frames"), ("duplicate_frames", "duplicated frames"),
                       ("untrusted_frames", "frames the log does not place"),
                       ("dropped_frame_edges", "edges of dropped frames")):
        if sync.get(key):
            lines.append(f"  {label}: {frame_list(sync[key])}")
    if sync.get("bursts"):
        b = sync["bursts"]
        lines.append(f"  bursts: {len(b)}: " + ", ".join(f"{x[0]}-{x[1]}" for x in b[:12])
                     + (" ..." if len(b) > 12 else ""))
    if sync.get("period_s"):
        lines.append(f"  trigger period {1e3 * sync['period_s']:.4f} ms ({1 / sync['period_s']:.2f} Hz), "
                     f"residual RMS {_num(1e6 * sync['residual_rms_s'] if sync.get('residual_rms_s') is not None else None, '.3g')} us")
    if "camera_clock_offset_s" in sync or "camera_clock_drift_ppm" in sync:
        lines.append(f"  camera clock against the DAQ: offset {_num(sync.get('camera_clock_offset_s'), '.6g')} s, "
                     f"drift {_num(sync.get('camera_clock_drift_ppm'), '.3g')} ppm")
    if "warnings" in sync:
        lines.append("  warnings:" if sync["warnings"] else "  warnings: none")
        lines += [f"    - {w}" for w in sync["warnings"]]
    return lines


def format_json_doc(name: str, doc) -> list[str]:
    """A stage's other JSON document as ``key: value`` lines (one level of nesting spelled out)."""
    lines = [f"{name}:"]
    if not isinstance(doc, dict):
        return lines + [f"  {json.dumps(doc)}"]
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"  {k}:")
            lines += [f"    {kk}: {json.dumps(vv, default=str)}" for kk, vv in v.items()]
        else:
            lines.append(f"  {k}: {v if isinstance(v, str) else json.dumps(v, default=str)}")
    return lines
