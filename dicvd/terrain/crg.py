"""Terrain exports and imports: OpenCRG (through the ASAM reference C API), PLY, Parquet profiles.

OpenCRG (``.crg``, ASAM) is the road-surface format vehicle-simulation tools read (CarMaker,
VI-grade, Simpack, ADAMS, VTD ...): a grid of elevations z(u, v) along a reference line, u along
the road, v across it (positive to the left), evaluated by bilinear interpolation. dicvd writes
and reads it with PyPI ``pycrg``, which vendors the ASAM C API, so what dicvd writes is read by
the same code those tools use and what it reads is what they would see:

* :func:`write_grid_crg` -- a dicvd terrain grid (x along the track, y to the left, z up, mm) as
  a CRG with a straight reference line along x at y = 0: u = x, v = y, z = height, in metres,
  ``KRBI`` (single precision, as OpenCRG holds elevations anyway) and an empty modifiers block,
  so readers keep the data where it is (OpenCRG's default modifiers would move the start of the
  reference line to the origin).
* :func:`write_crg` -- any road on a regular u and a (possibly irregular) v, with the reference
  line's headings (re-exporting an imported road keeps its plan view).
* :func:`read_crg` -- a CRG as OpenCRG evaluates it (the file's modifiers and options applied):
  the absolute elevation at every node (uv_to_z there: reference-line elevation, slope and
  banking included) and the reference line's plan view.
* :func:`write_ply` -- the grid's measured nodes as a point cloud (Open3D), mm, height-coloured.
* :func:`write_profiles_parquet` -- longitudinal profiles as a Parquet table with units.

Examples
--------
>>> import tempfile, os
>>> h = np.zeros((11, 5), np.float32)
>>> path = os.path.join(tempfile.mkdtemp(), "flat.crg")
>>> write_grid_crg(path, h, x0_mm=0.0, y0_mm=-20.0, step_mm=10.0)["nu"]
11
>>> read_crg(path).z_m.shape
(11, 5)
"""

from __future__ import annotations

import os
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from dicvd.errors import DicvdError

__all__ = ["CrgRoad", "read_crg", "write_crg", "write_grid_crg", "write_ply", "write_profiles_parquet",
           "road_to_grid"]


@dataclass(frozen=True, eq=False)
class CrgRoad:
    """A road surface as OpenCRG evaluates it.

    u_m : (nu,) positions of the cross sections along the reference line (regular).
    v_m : (nv,) lateral positions of the long sections (positive left).
    z_m : (nu, nv) absolute elevation at the nodes (what ``uv_to_z`` returns there; NaN where
        the road is narrower, at the ends of a cross section).
    x_m, y_m, phi_rad : (nu,) the reference line's plan view at each cross section
        (``phi_rad[i]`` the heading of the segment ending at cross section i).
    path : the file read.
    """

    u_m: np.ndarray
    v_m: np.ndarray
    z_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    phi_rad: np.ndarray
    path: str = ""

    @property
    def du_m(self) -> float:
        return float(self.u_m[1] - self.u_m[0]) if self.u_m.size > 1 else 0.0

    @property
    def v_regular(self) -> bool:
        dv = np.diff(self.v_m)
        return bool(dv.size and np.max(np.abs(dv - dv.mean())) <= 1e-9 * max(1.0, float(self.v_m[-1] - self.v_m[0])))


def _pycrg():
    try:
        import pycrg
    except ImportError as e:  # pragma: no cover - pycrg is a dependency
        raise DicvdError("OpenCRG needs the Python package pycrg (pip install pycrg)") from e
    return pycrg


def read_crg(path) -> CrgRoad:
    """Load an OpenCRG file with the ASAM C API (pycrg), its modifiers and options applied.

    Raises
    ------
    DicvdError
        The file is missing, cannot be loaded (the C API's messages say why: a referenced file
        missing, a malformed header...) or fails OpenCRG's consistency check.
    """
    pycrg = _pycrg()
    p = Path(path)
    if not p.is_file():
        raise DicvdError(f"CRG file {p}: not found")
    try:
        with pycrg.DataSet.open(str(p), check=True) as ds:
            g = ds.grid()
            cp = ds.create_contact_point()
            uu, vv = np.meshgrid(g.u, g.v, indexing="ij")
            z = np.asarray(cp.uv_to_z_many(uu.ravel(), vv.ravel()), float).reshape(uu.shape)
    except pycrg.OpenCRGError as e:
        msg = " ".join(str(e).split())
        raise DicvdError(f"CRG file {p}: OpenCRG cannot read it: {msg}") from None
    if not np.isfinite(z).any():
        raise DicvdError(f"CRG file {p}: no elevation evaluates to a number")
    return CrgRoad(np.asarray(g.u, float), np.asarray(g.v, float), z, np.asarray(g.x, float),
                   np.asarray(g.y, float), np.asarray(g.phi, float), str(p))


def write_crg(path, z_m, u0_m: float, du_m: float, v_m, *, phi_rad=None, x0_m: float | None = None,
              y0_m: float = 0.0, comment: str | list[str] = "") -> None:
    """Write a road surface as OpenCRG ``KRBI`` with pycrg (which runs OpenCRG's consistency check).

    Parameters
    ----------
    z_m : (nu, nv) elevations, m, finite (NaN only at the ends of a cross section).
    u0_m, du_m : position of the first cross section and their spacing, m.
    v_m : (nv,) lateral positions, strictly increasing, m.
    phi_rad : heading of the reference line: None (0, straight), a number, or one per segment
        (nu - 1) or per cross section (nu, the first unused) as :class:`CrgRoad` holds it.
    x0_m, y0_m : start of the reference line in plan view (default: u0, 0 -- so x = u on a
        straight line along x).
    comment : the file's ``$CT`` text.

    The file carries an empty modifiers block: readers evaluate it where it was written.
    """
    pycrg = _pycrg()
    z = np.asarray(z_m, float)
    phi = phi_rad
    if phi is not None and np.ndim(phi) > 0:
        phi = np.asarray(phi, float)
        if np.ptp(phi[1:] if phi.size == z.shape[0] else phi) <= 1e-12:   # straight: the compact form
            phi = float(phi[-1])
    ct = comment.splitlines() if isinstance(comment, str) else list(comment)
    # OpenCRG header records are at most 72 characters: long lines (campaign names) are wrapped
    ct = [w for line in ct if line for w in textwrap.wrap(line, 70, break_long_words=True)]
    ct = [("." + w[1:]) if w.startswith("$") else w for w in ct] or ["road surface written by dicvd"]
    try:
        pycrg.write(os.fspath(path), z, float(du_m), np.asarray(v_m, float), phi, u0=float(u0_m),
                    x0=float(u0_m if x0_m is None else x0_m), y0=float(y0_m), fmt="KRBI", comment=ct, mods={})
    except ValueError as e:
        raise DicvdError(f"CRG file {path}: cannot write it: {e}") from None


def write_grid_crg(path, height_mm, *, x0_mm: float, y0_mm: float, step_mm: float, comment: str = "") -> dict:
    """Write a dicvd grid (nx, ny) as a CRG: u = x, v = y, z = height, in metres.

    OpenCRG allows NaN only at the two ends of a cross section; the grid's holes inside a cross
    section are filled by linear interpolation across it, cross sections with no height at the
    start or end of the grid are left out, and one with no height in between is refused (a
    vehicle simulation would drive over a made-up surface).

    Returns
    -------
    dict
        ``nu``, ``nv``, ``u0_m``, ``filled`` (nodes filled across), ``cropped`` (cross sections
        left out at the ends).
    """
    h = np.asarray(height_mm, float)
    if h.ndim != 2 or h.shape[0] < 2 or h.shape[1] < 2:
        raise DicvdError(f"CRG export: the grid must be (nx >= 2, ny >= 2), got shape {h.shape}")
    if not step_mm > 0:
        raise DicvdError(f"CRG export: step_mm must be positive, got {step_mm!r}")
    has = np.isfinite(h).any(axis=1)
    if not has.any():
        raise DicvdError("CRG export: the grid holds no height")
    i0, i1 = int(np.argmax(has)), int(h.shape[0] - np.argmax(has[::-1]))
    h = h[i0:i1]
    empty = np.flatnonzero(~np.isfinite(h).any(axis=1))
    if empty.size:
        x_bad = x0_mm + (i0 + empty[0]) * step_mm
        raise DicvdError(f"CRG export: the cross section at x = {x_bad:g} mm ({empty.size} in all) has no height; "
                         "OpenCRG needs every cross section")
    if h.shape[0] < 2:
        raise DicvdError("CRG export: fewer than 2 cross sections hold heights")
    filled = 0
    j = np.arange(h.shape[1])
    for r in np.flatnonzero((~np.isfinite(h)).any(axis=1)):
        row = h[r]
        ok = np.isfinite(row)
        a, b = int(np.argmax(ok)), int(row.size - np.argmax(ok[::-1]))
        inner = ~ok[a:b]
        if inner.any():   # holes between valid values: linear across; the NaN ends stay (OpenCRG allows them)
            row[a:b][inner] = np.interp(j[a:b][inner], j[ok], row[ok])
            filled += int(inner.sum())
    v = (y0_mm + step_mm * j) / 1000.0
    u0 = (x0_mm + i0 * step_mm) / 1000.0
    write_crg(path, h / 1000.0, u0, step_mm / 1000.0, v, comment=comment)
    return {"nu": int(h.shape[0]), "nv": int(h.shape[1]), "u0_m": u0, "filled": filled,
            "cropped": int(i0 + (np.asarray(height_mm).shape[0] - i1))}


def road_to_grid(road: CrgRoad) -> dict:
    """A CRG road as a dicvd grid (u -> x, v -> y): ``height_mm`` (nu, nv), ``x0_mm``, ``y0_mm``,
    ``step_mm``. Needs equal, regular u and v spacing (dicvd grids have one step)."""
    du = road.du_m
    dv = float(np.diff(road.v_m).mean()) if road.v_m.size > 1 else 0.0
    if not road.v_regular or abs(du - dv) > 1e-9 * max(du, 1e-9):
        raise DicvdError(f"CRG file {road.path}: a dicvd grid needs equal, regular steps along and across "
                         f"(u step {du:g} m, v steps {np.diff(road.v_m).min():g} .. {np.diff(road.v_m).max():g} m)")
    return {"height_mm": (road.z_m * 1000.0).astype(np.float32), "x0_mm": float(road.u_m[0] * 1000.0),
            "y0_mm": float(road.v_m[0] * 1000.0), "step_mm": round(du * 1000.0, 6)}


def write_ply(path, height_mm, *, x0_mm: float, y0_mm: float, step_mm: float, keep=None) -> int:
    """The grid's nodes as a PLY point cloud (Open3D, binary): x, y, z in mm, colour by height.

    ``keep`` (nx, ny) bool selects nodes (e.g. not extrapolated); NaN nodes are never written.
    Returns the number of points written.
    """
    import open3d as o3d
    from matplotlib import colormaps

    h = np.asarray(height_mm, float)
    sel = np.isfinite(h) if keep is None else (np.isfinite(h) & np.asarray(keep, bool))
    i, j = np.nonzero(sel)
    if i.size == 0:
        raise DicvdError("PLY export: no node of the grid holds a height")
    z = h[i, j]
    pts = np.column_stack([x0_mm + step_mm * i, y0_mm + step_mm * j, z])
    lo, hi = np.percentile(z, [1, 99]) if z.size > 1 else (z[0], z[0] + 1)
    col = colormaps["viridis"](np.clip((z - lo) / max(hi - lo, 1e-9), 0, 1))[:, :3]
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(col)
    if not o3d.io.write_point_cloud(os.fspath(path), pc, write_ascii=False):
        raise DicvdError(f"PLY export: Open3D could not write {path}")
    return int(i.size)


def write_profiles_parquet(path, profiles: pd.DataFrame) -> None:
    """Longitudinal profiles (columns line, y_mm, x_m, height_mm, filled) as Parquet, units in the
    schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(profiles, preserve_index=False)
    meta = dict(table.schema.metadata or {})
    meta[b"units"] = b'{"y_mm": "mm", "x_m": "m", "height_mm": "mm"}'
    pq.write_table(table.replace_schema_metadata(meta), os.fspath(path))
