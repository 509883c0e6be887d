"""Integrity of stored artifacts: per-file content digests recorded at publish, checked on read.

Every file of a stage version (zarr chunks included: in a local zarr v3 store each chunk is one
file) is recorded in the manifest's ``contents`` as ``[bytes, mtime_ns, crc32c]``. Two levels of
check:

* **cheap** (``dicvd ls``, before a cache hit is accepted, stages read from the store as they
  are): every file is stat'ed -- present, recorded size -- and the digest is recomputed for files
  whose modification time changed (a rewrite in place keeps the size but not the time), and
  files that appeared are flagged. Costs one ``stat`` per file.
* **full** (``dicvd verify``, and the inputs of every stage that computes): every digest.

CRC-32C, not a cryptographic hash: the threat is damage (a lost chunk, a truncated copy, a bad
disk), not an adversary, and google-crc32c (zarr's own dependency) runs at 13.5 GB/s on these
machines against 0.67 GB/s for hashlib's blake2b and 1.3 GB/s for sha256 (64 MiB in memory,
one core; xxhash is not installed), so a full check costs about what reading
the files costs. The size is recorded beside it, so a truncation is caught without reading.

Manifests written before per-file digests (no ``contents``) carry one blake2b tree digest per
output: the cheap check compares file counts and total sizes, the full check recomputes that
digest; such artifacts are reported as ``legacy`` (damage found by size only, not which file).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import google_crc32c

from storage.fingerprint import hash_json, tree_digest, tree_files

ALGORITHM = "crc32c"
MANIFEST = "manifest.json"
_BLOCK = 1 << 22


def file_crc32c(path: Path) -> str:
    """CRC-32C of a file's content, as 8 hex digits (streamed in 4 MiB blocks)."""
    c = google_crc32c.Checksum()
    with open(path, "rb") as f:
        while block := f.read(_BLOCK):
            c.update(block)
    return c.hexdigest().decode()


def _digest(path: Path, st: os.stat_result, memo: dict | None = None) -> str:
    """CRC-32C of ``path``; ``memo`` (one flow run's) keeps it by (path, inode, size, mtime_ns), so a
    flow whose track and report both read ingest's frames reads them for checking once. Never a
    process-wide memo: a rewrite that keeps size and time is what the full check is there for."""
    if memo is None:
        return file_crc32c(path)
    key = (str(path), st.st_ino, st.st_size, st.st_mtime_ns)
    if key not in memo:
        memo[key] = file_crc32c(path)
    return memo[key]


def record_contents(version_dir: Path) -> dict[str, list]:
    """{relative path: [bytes, mtime_ns, crc32c]} of every file of a stage version but its manifest."""
    out = {}
    for rel in tree_files(version_dir):
        if rel == MANIFEST:
            continue
        p = version_dir / rel
        st = p.stat()
        out[rel] = [st.st_size, st.st_mtime_ns, _digest(p, st)]
    return out


def summarize(contents: dict[str, list]) -> dict[str, dict]:
    """The manifest's ``outputs``: per top-level output, file count, bytes and one digest."""
    groups: dict[str, list] = {}
    for rel, rec in sorted(contents.items()):
        groups.setdefault(rel.split("/", 1)[0], []).append([rel, rec[0], rec[2]])
    return {name: {"files": len(items), "bytes": sum(i[1] for i in items), "digest": hash_json(items)}
            for name, items in groups.items()}


@dataclass(frozen=True)
class Damage:
    """One damaged file (or, for legacy manifests, output) of an artifact."""

    path: str              # relative to the stage directory
    problem: str           # missing | size ... | content differs | unexpected file
    frames: str | None = None   # for frame stores: which frames it holds

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}" + (f" ({self.frames})" if self.frames else "")


@dataclass
class Check:
    """Result of checking one stage artifact against its manifest."""

    level: str                      # cheap | full
    method: str                     # digests | legacy
    files: int = 0
    bytes: int = 0
    digested_bytes: int = 0
    damage: list[Damage] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.damage

    def describe(self, limit: int = 4) -> str:
        parts = [str(d) for d in self.damage[:limit]]
        if len(self.damage) > limit:
            parts.append(f"and {len(self.damage) - limit} more")
        return "; ".join(parts)

    def frames_affected(self) -> list[str]:
        return [d.frames for d in self.damage if d.frames]


def check_artifact(stage_dir: Path, manifest: dict, full: bool = False, memo: dict | None = None) -> Check:
    """Check a published stage directory against its manifest (see the module docstring)."""
    stage_dir = Path(stage_dir)
    contents = (manifest.get("contents") or {}).get("files")
    if contents is None:
        return _check_legacy(stage_dir, manifest, full)
    chk = Check("full" if full else "cheap", "digests")
    for rel, (size, mtime_ns, crc) in contents.items():
        p = stage_dir / rel
        try:
            st = p.stat()
        except FileNotFoundError:
            chk.damage.append(Damage(rel, "missing", frames_of(stage_dir, rel)))
            continue
        except OSError as e:
            chk.damage.append(Damage(rel, f"unreadable ({e.strerror})", frames_of(stage_dir, rel)))
            continue
        chk.files += 1
        chk.bytes += st.st_size
        if st.st_size != size:
            chk.damage.append(Damage(rel, f"{st.st_size} bytes, {size} recorded", frames_of(stage_dir, rel)))
            continue
        if full or st.st_mtime_ns != mtime_ns:
            chk.digested_bytes += st.st_size
            try:
                same = _digest(p, st, memo) == crc
            except OSError as e:     # a bad block reads as EIO: damage, not a traceback
                chk.damage.append(Damage(rel, f"unreadable ({e.strerror})", frames_of(stage_dir, rel)))
                continue
            if not same:
                chk.damage.append(Damage(rel, "content differs from its recorded digest",
                                         frames_of(stage_dir, rel)))
    for rel in set(tree_files(stage_dir)) - set(contents) - {MANIFEST}:
        chk.damage.append(Damage(rel, "unexpected file (not written by the stage)", frames_of(stage_dir, rel)))
    return chk


def _check_legacy(stage_dir: Path, manifest: dict, full: bool) -> Check:
    chk = Check("full" if full else "cheap", "legacy")
    outputs = manifest.get("outputs", {})
    present = {p.name for p in stage_dir.iterdir()} - {MANIFEST} if stage_dir.is_dir() else set()
    for name, rec in outputs.items():
        p = stage_dir / name
        if not p.exists():
            chk.damage.append(Damage(name, "missing"))
            continue
        files = tree_files(p)
        n_bytes = sum((p if p.is_file() else p / f).stat().st_size for f in files)
        chk.files += len(files)
        chk.bytes += n_bytes
        if (len(files), n_bytes) != (rec.get("files"), rec.get("bytes")):
            chk.damage.append(Damage(name, f"{len(files)} files of {n_bytes} bytes, "
                                           f"{rec.get('files')} of {rec.get('bytes')} recorded"))
        elif full and "blake2b" in rec:
            chk.digested_bytes += n_bytes
            if tree_digest(p)["blake2b"] != rec["blake2b"]:
                chk.damage.append(Damage(name, "content differs from its recorded digest"))
    for name in present - set(outputs):
        chk.damage.append(Damage(name, "unexpected file (not written by the stage)"))
    return chk


def frames_of(stage_dir: Path, rel: str) -> str | None:
    """Which frames a file of a ``frames.zarr`` holds: 'camera left, frames 16-31'.

    Chunk files of zarr v3's default encoding are ``<array>/c/<i>/<j>/...``; the array's own
    ``zarr.json`` gives its length and chunk size. None for files outside a frame store.
    """
    parts = rel.split("/")
    if len(parts) < 2 or parts[0] != "frames.zarr":
        return None
    parts = parts[1:]
    if "c" in parts:
        k = parts.index("c")
        array, index = parts[:k], parts[k + 1:k + 2]
    else:
        array, index = parts[:-1], []
    if not array:
        return "the frame store's metadata: every camera"
    what = _array_label(array)
    meta = _array_meta(stage_dir / "frames.zarr" / "/".join(array))
    if meta is None:
        return f"{what}, every frame (its array metadata is unreadable)"
    n, chunk = meta
    if not index or not index[0].isdigit():
        return f"{what}, all {n} frames"
    first = int(index[0]) * chunk
    last = min(first + chunk, n) - 1
    if first > last:
        return f"{what}, beyond the {n} frames stored"
    return f"{what}, frames {first}-{last}"


def _array_label(array: list[str]) -> str:
    if len(array) == 1:
        return f"camera {array[0]}"
    if len(array) == 2 and array[0].endswith("_meta"):
        return f"frame metadata {array[1]} of camera {array[0].removesuffix('_meta')}"
    return "/".join(array)


def _array_meta(array_dir: Path) -> tuple[int, int] | None:
    try:
        meta = json.loads((array_dir / "zarr.json").read_text())
        n = int(meta["shape"][0])
        chunk = int(meta["chunk_grid"]["configuration"]["chunk_shape"][0])
        return n, chunk
    except (OSError, ValueError, KeyError, IndexError, TypeError):
        return None
