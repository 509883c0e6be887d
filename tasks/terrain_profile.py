"""profile: road metrics from the detrended terrain grid (thesis 7.4; ISO 8608; ASTM E1926).

Reads detrend's ``grid.zarr`` (height_mm (nx, ny), extrapolated; attributes x0_mm, y0_mm,
step_mm) column pair by column pair -- never the whole grid -- and writes:

* ``profiles.parquet`` -- line, y_mm, x_m, height_mm, filled, extrapolated (one row per node);
* ``psd.parquet`` -- line, y_mm, n_cyc_m, gd_m3; ``octaves.parquet`` the PSD per octave;
* ``iri.parquet`` -- line, y_mm, piece, start_m, end_m, iri_m_km, complete, flag;
* ``metrics.json`` -- per line: ISO 8608 class and Gd(n0), mean IRI, length, notes;
* ``height_map.png``, ``profiles.png``, ``psd.png``, ``iri.png`` for the run's report.

Lines: ``lines_y_mm`` if given, else the wheel tracks ``wheel_tracks_y_mm`` that lie on the
measured strip, else (a rig narrower than the track) the strip's centre line -- and the summary
says which and why.
"""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass

import numpy as np
import pandas as pd

from dicvd.errors import DicvdError
from dicvd.params import ParamError, coerce_fields, param
from tasks.report import report_sections
from tasks.stage import stage


def _lines_ok(name: str, values) -> tuple:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ParamError((name,), f"expected a list of lateral positions in mm, got {values!r}",
                         prefix="ProfileParams.") from None
    if not all(np.isfinite(out)) or any(abs(v) > 1e5 for v in out):
        raise ParamError((name,), f"positions must be finite and within 100 m, got {list(values)!r}",
                         prefix="ProfileParams.")
    return out


@dataclass(frozen=True)
class ProfileParams:
    """Road metrics. Lateral positions are in the grid's frame (y to the left of the first
    sample's ground frame, mm)."""

    wheel_tracks_y_mm: tuple = param((-750.0, 750.0))  # where the wheels run (a 1.5 m track)
    lines_y_mm: tuple = param(())                     # explicit lines instead (each on the strip)
    max_gap_mm: float = param(50.0, ge=0, le=10_000)  # holes bridged linearly; longer ones cut the line
    iri_segment_m: float = param(20.0, gt=0, le=100_000)
    psd_segment_m: float = param(5.0, gt=0, le=10_000)  # Welch segment: resolution 1/segment cycles/m
    min_measured_share: float = param(0.5, gt=0, le=1)  # a column belongs to the strip when this much is measured

    def __post_init__(self):
        coerce_fields(self)
        object.__setattr__(self, "wheel_tracks_y_mm", _lines_ok("wheel_tracks_y_mm", self.wheel_tracks_y_mm))
        object.__setattr__(self, "lines_y_mm", _lines_ok("lines_y_mm", self.lines_y_mm))
        if not self.wheel_tracks_y_mm and not self.lines_y_mm:
            raise ParamError(("wheel_tracks_y_mm",), "give at least one wheel track (or lines_y_mm)",
                             prefix="ProfileParams.")


def open_grid(path):
    """(group, height array, extrapolated array or None, x0_mm, y0_mm, step_mm) of a grid.zarr."""
    import zarr

    if not path.exists():
        raise DicvdError(f"{path}: no grid; run the detrend stage first")
    g = zarr.open_group(str(path), mode="r")
    h = g["height_mm"]
    attrs = {**dict(h.attrs), **dict(g.attrs)}
    missing = [k for k in ("x0_mm", "y0_mm", "step_mm") if k not in attrs]
    if missing:
        raise DicvdError(f"{path}: grid attributes {missing} missing; recompute the detrend stage")
    ext = g["extrapolated"] if "extrapolated" in g else None
    return g, h, ext, float(attrs["x0_mm"]), float(attrs["y0_mm"]), float(attrs["step_mm"])


def _strip(h, ext, y0_mm: float, step_mm: float, share: float) -> tuple[float, float, np.ndarray]:
    """(y_min, y_max) of the measured strip: columns with >= ``share`` measured nodes, counted
    chunk by chunk along x; and the per-column measured share."""
    nx, ny = h.shape
    step = int(h.chunks[0]) if h.chunks else 1000
    measured = np.zeros(ny)
    for a in range(0, nx, step):
        m = np.isfinite(np.asarray(h[a:a + step]))
        if ext is not None:
            m &= ~np.asarray(ext[a:a + step], bool)
        measured += m.sum(axis=0)
    frac = measured / max(nx, 1)
    cols = np.flatnonzero(frac >= share)
    if cols.size == 0:
        raise DicvdError(f"profile: no column of the grid has {share:.0%} of its nodes measured "
                         f"(best {frac.max():.0%}); lower profile.min_measured_share")
    return y0_mm + step_mm * cols[0], y0_mm + step_mm * cols[-1], frac


def _line(h, ext, y0_mm: float, step_mm: float, y_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Heights and extrapolated flags along y = y_mm (two columns read, linear between)."""
    from dicvd.terrain.profile import profile_along

    ny = h.shape[1]
    f = (y_mm - y0_mm) / step_mm
    j = int(np.clip(np.floor(f), 0, max(ny - 2, 0)))
    cols = np.asarray(h[:, j:j + 2], float)
    prof = profile_along(cols, y0_mm + j * step_mm, step_mm, y_mm)
    if ext is None:
        return prof, np.zeros(prof.size, bool)
    e = np.asarray(ext[:, j:j + 2], bool)
    w = f - j
    flags = e[:, 0] if w <= 1e-12 or e.shape[1] == 1 else (e[:, 0] & (w < 1)) | (e[:, 1] & (w > 0))
    return prof, flags


@stage("profile", version="1", params=ProfileParams, upstream=("detrend",))
def profile(ctx) -> dict:
    import matplotlib.pyplot as plt

    from dicvd.terrain import profile as pr
    from dicvd.terrain import profile_plots as pp
    from storage.tables import write_table

    p = ctx.params
    _, h, ext, x0, y0, step = open_grid(ctx.input_dir("detrend") / "grid.zarr")
    nx, ny = h.shape
    y_lo, y_hi, _ = _strip(h, ext, y0, step, p.min_measured_share)
    lines, note = pr.choose_lines(y_lo, y_hi, p.wheel_tracks_y_mm, p.lines_y_mm)
    x_m = (x0 + step * np.arange(nx)) / 1000.0
    profiles, psds, octs, iris, per_line, warnings = {}, {}, [], [], {}, []
    for k, y in enumerate(lines):
        if ctx.progress:
            ctx.progress("lines", k, len(lines), "line")
        heights, flags = _line(h, ext, y0, step, y)
        try:
            m = pr.line_metrics(x_m, heights, extrapolated=flags, max_gap_mm=p.max_gap_mm,
                                iri_segment_m=p.iri_segment_m, psd_segment_m=p.psd_segment_m)
        except DicvdError as e:   # a run too short (or too holed) for metrics: the profile, and why none
            why = f"no road metrics along y = {y:g} mm: {str(e).split(': ', 1)[-1]}"
            warnings.append(why)
            profiles[y] = pd.DataFrame({"x_m": x_m, "height_mm": np.where(flags, np.nan, heights),
                                        "filled": False, "extrapolated": flags})
            per_line[f"{y:g}"] = {"y_mm": y, "iso8608_class": "", "gd0_m3": float("nan"), "iso8608_note": why,
                                  "iri_mean_m_km": float("nan"), "iri_complete_segments": 0,
                                  "length_m": float(nx * step / 1000.0), "notes": [why]}
            continue
        profiles[y] = m.profile
        psds[y] = m.psd
        octs.append(m.octaves.assign(line=k, y_mm=y))
        iris.append(m.iri.assign(line=k, y_mm=y))
        full = m.iri[m.iri["complete"]]
        per_line[f"{y:g}"] = {
            "y_mm": y, "iso8608_class": m.iso_class, "gd0_m3": m.gd0_m3, "iso8608_note": m.iso_note,
            "iri_mean_m_km": float((full if len(full) else m.iri)["iri_m_km"].mean()),
            "iri_complete_segments": int(len(full)), "length_m": float(nx * step / 1000.0),
            "notes": list(m.notes)}

    def table(parts, cols):
        return pd.concat(parts, ignore_index=True)[cols] if parts else pd.DataFrame(columns=cols)
    line_of = {y: k for k, y in enumerate(lines)}
    write_table(table([d.assign(line=line_of[y], y_mm=y) for y, d in profiles.items()],
                      ["line", "y_mm", "x_m", "height_mm", "filled", "extrapolated"]), ctx.out / "profiles.parquet",
                {"y_mm": "mm", "x_m": "m", "height_mm": "mm"})
    write_table(table([d.assign(line=line_of[y], y_mm=y) for y, d in psds.items()],
                      ["line", "y_mm", "n_cyc_m", "gd_m3"]), ctx.out / "psd.parquet",
                {"y_mm": "mm", "n_cyc_m": "cycles/m", "gd_m3": "m^3"})
    write_table(table(octs, ["line", "y_mm", "n_lo_cyc_m", "n_hi_cyc_m", "n_centre_cyc_m", "points", "power_mm2",
                             "gd_mean_m3"]), ctx.out / "octaves.parquet",
                {"y_mm": "mm", "n_lo_cyc_m": "cycles/m", "n_hi_cyc_m": "cycles/m", "n_centre_cyc_m": "cycles/m",
                 "power_mm2": "mm^2", "gd_mean_m3": "m^3"})
    iri_df = table(iris, ["line", "y_mm", "piece", "start_m", "end_m", "iri_m_km", "complete", "flag"])
    write_table(iri_df, ctx.out / "iri.parquet", {"y_mm": "mm", "start_m": "m", "end_m": "m", "iri_m_km": "m/km"})
    metrics = {"lines_y_mm": lines, "lines_note": note, "strip_y_mm": [y_lo, y_hi], "lines": per_line}
    (ctx.out / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))

    title = f"{ctx.campaign} / {ctx.run}"
    k = max(1, int(np.ceil(nx / 2000)), int(np.ceil(ny / 400)))   # the map's figure: ~2000 x 400 nodes at most
    figs = {"height_map": pp.plot_height_map(np.asarray(h[::k, ::k], float), x0, y0, step * k, lines, title),
            "profiles": pp.plot_profiles(profiles, title),
            "psd": pp.plot_psd(psds, {y: v["iso8608_class"] for y, v in zip(lines, per_line.values())}, title),
            "iri": pp.plot_iri({y: d for y, d in zip([y for y in lines if y in psds], iris)}, title)}
    for name, fig in figs.items():
        fig.savefig(ctx.out / f"{name}.png", dpi=90, bbox_inches="tight")
        plt.close(fig)
    if ctx.progress:
        ctx.progress("lines", len(lines), len(lines), "line")
    return {"lines_y_mm": lines, "lines_note": note,
            "iso8608": {k: v["iso8608_class"] for k, v in per_line.items()},
            "iri_mean_m_km": {k: round(v["iri_mean_m_km"], 4) for k, v in per_line.items()},
            "console_warnings": warnings}   # said by the runner on every run, Cached or not


@report_sections("profile")
def _profile_sections(ctx) -> list:
    from dicvd.report import Section
    from storage.tables import read_table

    d = ctx.input_dir("profile")
    metrics = json.loads((d / "metrics.json").read_text())
    items = {"lines (y, mm)": ", ".join(f"{y:g}" for y in metrics["lines_y_mm"]),
             "measured strip (y, mm)": " .. ".join(f"{y:g}" for y in metrics["strip_y_mm"])}
    if metrics["lines_note"]:
        items["lines note"] = metrics["lines_note"]
    for key, m in metrics["lines"].items():
        if not m["iso8608_class"] and not m["iri_complete_segments"] and m["iri_mean_m_km"] != m["iri_mean_m_km"]:
            items[f"y = {key} mm"] = m["iso8608_note"]      # no metrics on this line, and why
            continue
        cls = m["iso8608_class"] or "n/a"
        items[f"y = {key} mm: ISO 8608 class"] = f"{cls} (Gd(n0) = {m['gd0_m3']:.3g} m³)" + (
            f"; {m['iso8608_note']}" if m["iso8608_note"] else "")
        items[f"y = {key} mm: IRI mean"] = f"{m['iri_mean_m_km']:.3f} m/km over {m['iri_complete_segments']} full segment(s)"
        if m["notes"]:
            items[f"y = {key} mm: notes"] = "; ".join(m["notes"])
    figs = [(d / f"{n}.png").read_bytes() for n in ("height_map", "profiles", "psd", "iri") if (d / f"{n}.png").exists()]
    iri = read_table(d / "iri.parquet")
    octaves = read_table(d / "octaves.parquet")
    return [Section("Terrain: road metrics (profiles, PSD and ISO 8608 class, IRI)", items=items,
                    tables=[iri, octaves[["line", "y_mm", "n_lo_cyc_m", "n_hi_cyc_m", "points", "power_mm2"]]],
                    figures=figs)]


# ---------------------------------------------------------------------------------------------
# dicvd export CAMPAIGN RUN profile --crg / --ply / --parquet
# ---------------------------------------------------------------------------------------------
def _checked_stage_dir(store, campaign: str, run: str, name: str, what: str):
    from storage.store import recompute_command

    m = store.manifest(campaign, run, name)
    if m["status"] != "complete":
        raise DicvdError(f"{campaign}/{run}: stage {name!r} did not complete; {what} needs it: "
                         f"dicvd run {campaign} {run} --stage {name}")
    chk = store.check_stage(campaign, run, name, manifest=m)
    if not chk.ok:
        raise DicvdError(f"{campaign}/{run}: stage {name!r} is damaged in the store ({chk.describe()}); "
                         f"recompute it: {recompute_command(campaign, run, name)}")
    return store.stage_dir(campaign, run, name)


def _block_mean(h, ext, factor: int, keep_extrapolated: bool):
    """The grid averaged over factor x factor blocks, read chunk by chunk (NaN-aware)."""
    nx, ny = h.shape
    nbx, nby = nx // factor, ny // factor
    out = np.empty((nbx, nby), np.float32)
    rows = max(factor, (int(h.chunks[0]) // factor) * factor if h.chunks else 1000)
    for a in range(0, nbx * factor, rows):
        b = min(a + rows, nbx * factor)
        blk = np.asarray(h[a:b, :nby * factor], np.float32)
        if ext is not None and not keep_extrapolated:
            blk = np.where(np.asarray(ext[a:b, :nby * factor], bool), np.nan, blk)
        blk = blk.reshape((b - a) // factor, factor, nby, factor)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN blocks stay NaN
            out[a // factor:b // factor] = np.nanmean(blk, axis=(1, 3))
    return out


def export_profile(store, campaign: str, run: str, *, crg=None, ply=None, parquet=None, step_mm: float | None = None,
                   limit_bytes: int | None = None) -> list[str]:
    """Write the run's terrain as OpenCRG (``crg``), PLY (``ply``) and its profiles as Parquet.

    The CRG and PLY are the detrended grid the profile stage read (detrend's ``grid.zarr``), at its
    step or averaged to ``step_mm`` (a whole multiple of it). The CRG carries every node (a vehicle
    simulation needs a full surface: extrapolated nodes included, counted in its comment); the PLY
    only measured nodes. Files are written beside the target and renamed into place when complete.
    Returns the lines to print.
    """
    import os
    import tempfile
    from pathlib import Path

    from dicvd.params import BUFFER_LIMIT_BYTES
    from dicvd.terrain import crg as crgio
    from storage.tables import read_table

    prof_dir = _checked_stage_dir(store, campaign, run, "profile", "export")
    targets = [(k, Path(v)) for k, v in (("crg", crg), ("ply", ply), ("parquet", parquet)) if v]
    if not targets:
        raise DicvdError("dicvd export ... profile: give --crg FILE, --ply FILE and/or --parquet FILE")
    for _, t in targets:
        if not t.parent.is_dir():
            raise DicvdError(f"export: folder {t.parent} does not exist")
    out = []

    def atomic(target: Path, write):
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=target.suffix, dir=target.parent)
        os.close(fd)
        try:
            res = write(tmp)
            os.replace(tmp, target)
            return res
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    if any(k in ("crg", "ply") for k, _ in targets):
        det_dir = _checked_stage_dir(store, campaign, run, "detrend", "export")
        _, h, ext, x0, y0, step = open_grid(det_dir / "grid.zarr")
        factor = 1 if step_mm is None else int(round(step_mm / step))
        if step_mm is not None and (factor < 1 or abs(factor * step - step_mm) > 1e-6 * step):
            raise DicvdError(f"export --step-mm {step_mm:g}: must be a whole multiple of the grid's {step:g} mm")
        nx, ny = h.shape[0] // factor, h.shape[1] // factor
        need = nx * ny * 8 * 2
        limit = BUFFER_LIMIT_BYTES if limit_bytes is None else limit_bytes
        if need > limit:
            least = step * int(np.ceil(np.sqrt(need / limit)))
            raise DicvdError(f"export: the grid ({h.shape[0]} x {h.shape[1]} nodes at {step:g} mm) needs "
                             f"{need / 2**30:.1f} GiB in memory as one surface; give --step-mm {least:g} or more")
        step_out = step * factor
        for kind, target in targets:
            if kind == "crg":
                grid = _block_mean(h, ext, factor, keep_extrapolated=True) if factor > 1 else np.asarray(h[:], np.float32)
                n_ext = int(np.asarray(ext[:], bool).sum()) if ext is not None else 0
                comment = [f"dicvd terrain: {campaign} / {run}, detrended grid (stage detrend), step {step_out:g} mm",
                           "u = x along the track, v = y to the left (m), z up (m)",
                           f"{n_ext} of {h.shape[0] * h.shape[1]} nodes extrapolated by the grid stage"]
                info = atomic(target, lambda tmp: crgio.write_grid_crg(tmp, grid, x0_mm=x0, y0_mm=y0, step_mm=step_out,
                                                                       comment="\n".join(comment)))
                out.append(f"wrote {target}: OpenCRG KRBI, {info['nu']} x {info['nv']} nodes at {step_out:g} mm, "
                           f"u {info['u0_m']:.3f} .. {info['u0_m'] + (info['nu'] - 1) * step_out / 1000:.3f} m"
                           + (f", {info['filled']} holes filled across" if info["filled"] else ""))
            elif kind == "ply":
                if factor > 1:
                    grid, keep = _block_mean(h, ext, factor, keep_extrapolated=False), None
                else:
                    grid = np.asarray(h[:], np.float32)
                    keep = None if ext is None else ~np.asarray(ext[:], bool)
                n = atomic(target, lambda tmp: crgio.write_ply(tmp, grid, x0_mm=x0, y0_mm=y0, step_mm=step_out,
                                                               keep=keep))
                out.append(f"wrote {target}: {n} measured nodes (x, y, z in mm, grid frame), height-coloured")
    for kind, target in targets:
        if kind == "parquet":
            prof = read_table(prof_dir / "profiles.parquet")
            atomic(target, lambda tmp: crgio.write_profiles_parquet(tmp, prof))
            out.append(f"wrote {target}: {prof['line'].nunique()} profile(s), {len(prof)} rows "
                       "(line, y_mm, x_m, height_mm, filled, extrapolated)")
    return out
