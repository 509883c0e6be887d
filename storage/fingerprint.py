"""Fingerprints: stable hashes of stage identity, parameters, inputs and files.

A stage's fingerprint hashes its name, version, canonical parameters and its inputs' fingerprints,
so a changed parameter invalidates that stage and, through the chain, everything downstream.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from dicvd.errors import DicvdError, TransientError


def canonical(obj):
    """Turn parameters into plain JSON types with a stable form (sorted keys, floats by repr)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return canonical(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    if isinstance(obj, np.generic):
        return canonical(obj.item())
    if isinstance(obj, np.ndarray):
        return canonical(obj.tolist())
    if isinstance(obj, float):
        if math.isnan(obj) or math.isinf(obj):
            return repr(obj)
        return float(repr(obj)) if obj != int(obj) else (int(obj) if abs(obj) < 2**53 else obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def canonical_json(obj) -> str:
    return json.dumps(canonical(obj), sort_keys=True, separators=(",", ":"))


def hash_json(obj, n: int = 16) -> str:
    """Hex digest (``n`` bytes of blake2b) of the canonical JSON of ``obj``."""
    return hashlib.blake2b(canonical_json(obj).encode(), digest_size=n).hexdigest()


def stage_fingerprint(stage: str, version: str | int, params, inputs: dict[str, str]) -> str:
    """Fingerprint of one stage run: name, version, parameters and input fingerprints.

    Examples
    --------
    >>> a = stage_fingerprint("track", 1, {"n": 200}, {"ingest": "ab12"})
    >>> a == stage_fingerprint("track", 1, {"n": 200.0}, {"ingest": "ab12"})
    True
    >>> a == stage_fingerprint("track", 1, {"n": 201}, {"ingest": "ab12"})
    False
    """
    return hash_json({"stage": stage, "version": str(version), "params": params, "inputs": inputs})


def file_digest(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def tree_files(root: Path):
    """Files under ``root`` (or root itself), as sorted relative POSIX paths."""
    root = Path(root)
    if root.is_file():
        return [root.name]
    out = []
    for dirpath, _, files in os.walk(root):
        for f in files:
            out.append(Path(dirpath, f).relative_to(root).as_posix())
    return sorted(out)


def tree_digest(root: Path) -> dict:
    """Content fingerprint of a file or directory tree: file count, bytes and one blake2b digest."""
    root = Path(root)
    h = hashlib.blake2b(digest_size=16)
    n_bytes = 0
    files = tree_files(root)
    for rel in files:
        p = root if root.is_file() else root / rel
        n_bytes += p.stat().st_size
        h.update(rel.encode() + b"\0" + file_digest(p).encode())
    return {"files": len(files), "bytes": n_bytes, "blake2b": h.hexdigest()}


def stat_fingerprint(paths) -> str:
    """Cheap fingerprint of source files by (name, size, mtime): a changed file changes it.

    Recorded runs can be many GB, so sources are fingerprinted by metadata, not content. Names
    are relative and start with the source's own name (``cam0/000001.png``): two sources swapped
    between cameras differ, while moving the whole campaign folder keeps the fingerprint.

    Examples
    --------
    >>> stat_fingerprint(["run01/cam0", "run01/daq.csv"])            # doctest: +SKIP
    '5f0c...'
    """
    return hash_json(stat_items(paths))


def stat_items(paths) -> list[list]:
    """``[[name, size_bytes, mtime_ns], ...]`` of every source file (what :func:`stat_fingerprint` hashes)."""
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    items = []
    for p in map(Path, paths):
        if not p.exists():
            raise DicvdError(f"{p}: source not found; fix the path in the campaign spec")
        for rel in tree_files(p):
            f = p if p.is_file() else p / rel
            try:
                st = f.stat()
            except FileNotFoundError:   # removed while listed (a copy renaming its temporary file)
                raise SourcesChanged(f"{f}: source file vanished while it was being listed "
                                     "(still being copied?)") from None
            items.append([rel if p.is_file() else f"{p.name}/{rel}", st.st_size, st.st_mtime_ns])
    return items


class SourcesChanged(TransientError):
    """Source files changed while a stage read them (a camera file still being copied): nothing
    from that read is kept; the run is processed again once they hold still."""


@contextmanager
def sources_held(paths, fingerprint: str | None, what: str):
    """Refuse what a stage computed from source files that changed under it.

    The stage was fingerprinted from the files' names, sizes and mtimes (:func:`stat_fingerprint`);
    they are looked at again before the stage reads them and after, and any difference raises
    :class:`SourcesChanged` naming the files, inside the stage's write, so nothing is published:
    a file still being copied never yields a Completed stage over half its frames.
    """
    if not fingerprint:
        yield
        return
    before = stat_items(paths)
    if hash_json(before) != fingerprint:
        raise SourcesChanged(f"{what}: its source files changed between the cache check and the read "
                             "(still being copied?); nothing was stored -- it is processed again once "
                             "they hold still")
    yield
    after = stat_items(paths)
    if after != before:
        old, new = {i[0]: i[1:] for i in before}, {i[0]: i[1:] for i in after}
        diff = [f"{n} ({old[n][0]} -> {new[n][0]} bytes)" if n in old and n in new else
                f"{n} ({'appeared' if n in new else 'vanished'})"
                for n in sorted(set(old) | set(new)) if old.get(n) != new.get(n)]
        raise SourcesChanged(f"{what}: source files changed while the stage read them (still being "
                             f"copied?): {', '.join(diff[:5])}{f' and {len(diff) - 5} more' if len(diff) > 5 else ''}"
                             "; nothing was stored -- it is processed again once they hold still")
