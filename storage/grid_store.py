"""Terrain grid stores: ``grid.zarr`` of the subsample and detrend stages.

Layout (zarr v3 group)::

    grid.zarr/
        height_mm      float32 (nx, ny)  x along the track, y to the left, z up; NaN where nothing
        count          uint16  (nx, ny)  points that entered the node's IDW (0: extrapolated / none)
        spread_mm      float32 (nx, ny)  standard deviation of those points' heights
        extrapolated   bool    (nx, ny)  the node's height is its nearest neighbour's (outside every cloud)
        trend_mm       float32 (nx, ny)  detrend only: the trend removed (height = measured - trend)
        attributes: x0_mm, y0_mm, step_mm, nx, ny, chunk_nx (node (i, j) at x0 + i step, y0 + j step)

Arrays are chunked along x only (``chunk_nx`` rows of every lateral node), so a long run is
written and read chunk by chunk, never whole.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from dicvd.errors import DicvdError

__all__ = ["GRID_ARRAYS", "GridWriter", "GridReader"]

GRID_ARRAYS = {"height_mm": (np.float32, np.nan), "count": (np.uint16, 0), "spread_mm": (np.float32, np.nan),
               "extrapolated": (np.bool_, False)}
TREND = {"trend_mm": (np.float32, np.nan)}


class GridWriter:
    """Creates ``grid.zarr`` for a grid of (nx, ny) nodes; :meth:`write` takes whole chunks of rows."""

    def __init__(self, path: Path, x0_mm: float, y0_mm: float, step_mm: float, nx: int, ny: int, chunk_nx: int,
                 with_trend: bool = False, attrs: dict | None = None):
        self.path, self.nx, self.ny, self.chunk_nx = Path(path), int(nx), int(ny), int(chunk_nx)
        g = zarr.open_group(str(self.path), mode="w-")
        meta = {"x0_mm": float(x0_mm), "y0_mm": float(y0_mm), "step_mm": float(step_mm), "nx": self.nx,
                "ny": self.ny, "chunk_nx": self.chunk_nx, **(attrs or {})}
        g.attrs.update(meta)
        arrays = dict(GRID_ARRAYS, **(TREND if with_trend else {}))
        self.arrays = {}
        for name, (dtype, fill) in arrays.items():
            self.arrays[name] = g.create_array(
                name, shape=(self.nx, self.ny), chunks=(min(self.chunk_nx, self.nx), self.ny), dtype=dtype,
                fill_value=fill, compressors=[BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")],
                dimension_names=("x", "y"))

    def write(self, ix0: int, **blocks: np.ndarray) -> None:
        for name, a in blocks.items():
            arr = self.arrays[name]
            a = np.asarray(a)
            arr[ix0:ix0 + a.shape[0], :] = a.astype(arr.dtype, copy=False)


class GridReader:
    """Read access to a ``grid.zarr``: its frame attributes and chunk-aligned blocks of rows."""

    def __init__(self, path: Path):
        self.path = Path(path)
        if not self.path.exists():
            raise DicvdError(f"{self.path}: no terrain grid; run the subsample stage")
        self.group = zarr.open_group(str(self.path), mode="r")
        a = self.group.attrs
        try:
            self.x0_mm, self.y0_mm, self.step_mm = float(a["x0_mm"]), float(a["y0_mm"]), float(a["step_mm"])
            self.nx, self.ny, self.chunk_nx = int(a["nx"]), int(a["ny"]), int(a["chunk_nx"])
        except KeyError as e:
            raise DicvdError(f"{self.path}: attribute {e} missing; not a dicvd terrain grid") from None

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    def x_mm(self, ix0: int = 0, ix1: int | None = None) -> np.ndarray:
        return self.x0_mm + self.step_mm * np.arange(ix0, self.nx if ix1 is None else ix1)

    def y_mm(self) -> np.ndarray:
        return self.y0_mm + self.step_mm * np.arange(self.ny)

    def __getitem__(self, name: str):
        return self.group[name]

    def blocks(self, *names: str) -> Iterator[tuple[int, dict]]:
        """(ix0, {name: rows [ix0, ix0 + chunk_nx)}) for every chunk, in order along x."""
        for ix0 in range(0, self.nx, self.chunk_nx):
            ix1 = min(ix0 + self.chunk_nx, self.nx)
            yield ix0, {n: self.group[n][ix0:ix1, :] for n in names}
