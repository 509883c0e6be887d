"""Result tables in Parquet (pyarrow) with units and a schema version in the file metadata."""
from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from dicvd.errors import DicvdError

SCHEMA_VERSION = 1


def write_table(df: pd.DataFrame, path, units: dict[str, str] | None = None,
                meta: dict | None = None) -> Path:
    """Write ``df`` to Parquet with ``dicvd.units`` (column -> unit) and ``dicvd.schema_version``.

    Examples
    --------
    >>> write_table(pd.DataFrame({"t_s": [0.0]}), tmp / "a.parquet", {"t_s": "s"})  # doctest: +SKIP
    """
    path = Path(path)
    units = dict(units or {})
    unknown = set(units) - set(map(str, df.columns))
    if unknown:
        raise ValueError(f"units given for columns not in the table: {sorted(unknown)}")
    table = pa.Table.from_pandas(df, preserve_index=False)
    md = dict(table.schema.metadata or {})
    md[b"dicvd.schema_version"] = str(SCHEMA_VERSION).encode()
    md[b"dicvd.units"] = json.dumps(units).encode()
    if meta:
        md[b"dicvd.meta"] = json.dumps(meta, default=str).encode()
    table = table.replace_schema_metadata(md)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="zstd")
    return path


def units_by_suffix(columns, suffixes: dict[str, str]) -> dict[str, str]:
    """``{column: unit}`` from the unit in each name (``speed_m_s`` -> ``m/s``), longest suffix first.

    Examples
    --------
    >>> units_by_suffix(["t_s", "speed_m_s", "n"], {"_s": "s", "_m_s": "m/s"})
    {'t_s': 's', 'speed_m_s': 'm/s'}
    """
    order = sorted(suffixes, key=len, reverse=True)
    out = {}
    for c in map(str, columns):
        suf = next((s for s in order if c.endswith(s)), None)
        if suf is not None:
            out[c] = suffixes[suf]
    return out


def read_table(path) -> pd.DataFrame:
    """Read a dicvd Parquet table; ``df.attrs['units']`` and ``df.attrs['meta']`` hold the metadata."""
    path = Path(path)
    if not path.exists():
        raise DicvdError(f"{path}: table not found; run the stage that writes it")
    try:
        table = pq.read_table(path)
    except (pa.ArrowInvalid, OSError) as e:
        raise DicvdError(f"{path}: not a readable Parquet table ({e}){_recompute_hint(path)}") from None
    df = table.to_pandas()
    md = table.schema.metadata or {}
    df.attrs["units"] = json.loads(md.get(b"dicvd.units", b"{}"))
    df.attrs["meta"] = json.loads(md.get(b"dicvd.meta", b"{}"))
    df.attrs["schema_version"] = int(md.get(b"dicvd.schema_version", b"0"))
    return df


def _recompute_hint(path: Path) -> str:
    """'; it is an output of stage X: recompute it with ...' for a table inside a stage directory."""
    parts = Path(path).absolute().parts
    try:
        i = len(parts) - 1 - parts[::-1].index("stages")
        campaign, run = parts[i - 3], parts[i - 1]
        stage = parts[i + 1]
    except (ValueError, IndexError):
        return ""
    if stage == ".versions":                       # resolved path: .versions/<stage>-<fp>-<nonce>
        stage = parts[i + 2].rsplit("-", 2)[0]
    if parts[i - 2] != "runs" or parts[i - 4] != "campaigns":
        return ""
    from storage.store import recompute_command
    return (f"; it is an output of stage {stage!r} of {campaign}/{run}: recompute it with "
            f"{recompute_command(campaign, run, stage)}")


def table_units(path) -> dict[str, str]:
    md = pq.read_schema(path).metadata or {}
    return json.loads(md.get(b"dicvd.units", b"{}"))
