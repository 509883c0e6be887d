"""The artifact store: campaign / run / stage layout under one root.

Layout (DESIGN.md)::

    <root>/campaigns/<campaign>/
        calibration -> runs/_rig/stages/calibrate      (campaign-level stages live in the run "_rig")
        runs/<run>/
            frames.zarr   -> stages/ingest/frames.zarr
            daq.parquet   -> stages/ingest/daq.parquet
            reference     -> stages/ingest/reference
            stages/<stage> -> .versions/<stage>-<fingerprint>-<nonce>   (symlink, swapped atomically)
            stages/.versions/...                                        (complete stage directories)
            stages/.locks/<stage>.lock

A stage is written into a fresh directory under ``.versions`` and published by replacing the
``stages/<stage>`` symlink with ``os.replace`` -- atomic on POSIX -- so a reader sees either the
old complete version or the new complete one, and a writer killed mid-write leaves the old
version in place. Unpublished directories of dead writers are swept at the start of every run
(:meth:`Store.sweep_debris`; a writer at work holds its stage's lock, so its directory is kept).

Every file of a published version is recorded in its manifest with size, mtime and CRC-32C
(``contents``; see :mod:`storage.integrity`), checked by :meth:`Store.check_stage`.
"""
from __future__ import annotations

import errno
import json
import os
import re
import shutil
import socket
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import filelock

from dicvd.errors import DicvdError, TransientError
from storage import integrity

NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
RIG_RUN = "_rig"  # pseudo-run holding campaign-level stages (calibration)
RUN_LINKS = {"frames.zarr": "ingest/frames.zarr", "daq.parquet": "ingest/daq.parquet",
             "reference": "ingest/reference"}
MANIFEST = "manifest.json"
RUN_STATE = "state.json"      # the last processing of a run: runs/<run>/state.json (write_run_state)
RUN_STATES = ("Completed", "Cached", "Failed")
STATUSES = ("complete", "failed")
# errors that mean "the store's filesystem cannot take this write": reported as one line
DISK_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS}


class StoreBusy(TransientError):
    """A stage's lock was held by another writer for the whole wait (retried by the stage task)."""


def check_name(kind: str, name: str) -> str:
    """Refuse names that could escape the store or confuse the layout."""
    if not isinstance(name, str) or not NAME_RE.match(name) or ".." in name:
        raise DicvdError(f"{kind} name {name!r} is not allowed: use letters, digits, '.', '-', '_' "
                         f"(no '/', no '..', at most 128 characters, not starting with '.')")
    return name


def default_root() -> Path:
    return Path(os.environ.get("DICVD_STORE", "./dicvd-store"))


@dataclass
class StageInfo:
    """One row of the catalog."""

    campaign: str
    run: str
    stage: str
    status: str
    fingerprint: str
    version: str
    duration_s: float | None
    finished: str | None
    bytes: int
    manifest: dict = field(repr=False, default_factory=dict)


class Store:
    """A dicvd artifact store rooted at ``root``.

    Examples
    --------
    >>> store = Store(tmp / "store")                                 # doctest: +SKIP
    >>> with store.write_stage("demo", "run01", "track", manifest) as out:  # doctest: +SKIP
    ...     (out / "tracks.parquet").write_bytes(b"...")
    >>> store.manifest("demo", "run01", "track")["status"]           # doctest: +SKIP
    'complete'
    """

    def __init__(self, root=None, create: bool = True):
        root = Path(root) if root is not None else default_root()
        if root.exists() and not root.is_dir():
            raise DicvdError(f"store path {root} is a file, not a directory; "
                             f"set DICVD_STORE (or --store) to a directory")
        if not root.exists():
            if not create:
                raise DicvdError(f"store {root} does not exist; run `dicvd demo` or set DICVD_STORE")
            try:
                root.mkdir(parents=True)
            except OSError as e:
                raise DicvdError(f"cannot create store {root}: {e.strerror}") from None
        self.root = root.resolve()

    # ---- paths -------------------------------------------------------------------------------
    def campaign_dir(self, campaign: str) -> Path:
        return self.root / "campaigns" / check_name("campaign", campaign)

    def run_dir(self, campaign: str, run: str) -> Path:
        if run != RIG_RUN:
            check_name("run", run)
        return self.campaign_dir(campaign) / "runs" / run

    def stage_dir(self, campaign: str, run: str, stage: str) -> Path:
        """The published directory of a stage (through its symlink)."""
        return self.run_dir(campaign, run) / "stages" / check_name("stage", stage)

    def prefect_home(self) -> Path:
        return self.root / ".prefect"

    # ---- manifests ---------------------------------------------------------------------------
    def manifest(self, campaign: str, run: str, stage: str, missing_ok: bool = False) -> dict | None:
        """The manifest of a published stage, validated; None (if ``missing_ok``) when absent."""
        path = self.stage_dir(campaign, run, stage) / MANIFEST
        if not path.exists():
            if missing_ok:
                return None
            raise DicvdError(f"{campaign}/{run}: stage {stage!r} has no artifact in {self.root}; "
                             f"run it first (dicvd run {campaign} {run} --stage {stage})")
        try:
            m = json.loads(path.read_text())
            for key in ("stage", "version", "fingerprint", "status", "params", "inputs", "outputs"):
                m[key]  # noqa: B018 -- presence check
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise DicvdError(f"{path}: corrupted manifest ({type(e).__name__}: {e}); "
                             f"rerun the stage with --force to rewrite it") from None
        return m

    def is_current(self, campaign: str, run: str, stage: str, fingerprint: str) -> bool:
        """True when the published artifact of ``stage`` is complete and has ``fingerprint``."""
        try:
            m = self.manifest(campaign, run, stage, missing_ok=True)
        except DicvdError:
            return False
        return bool(m) and m["status"] == "complete" and m["fingerprint"] == fingerprint

    # ---- writing -----------------------------------------------------------------------------
    @contextmanager
    def lock(self, campaign: str, run: str, stage: str, timeout_s: float | None = None):
        """Exclusive lock on one stage; waits up to ``timeout_s`` (DICVD_LOCK_TIMEOUT_S, default 600)."""
        if timeout_s is None:
            timeout_s = float(os.environ.get("DICVD_LOCK_TIMEOUT_S", "600"))
        locks = self.run_dir(campaign, run) / "stages" / ".locks"
        locks.mkdir(parents=True, exist_ok=True)
        path = locks / f"{stage}.lock"
        owner = locks / f"{stage}.owner"
        lk = filelock.FileLock(str(path))
        try:
            lk.acquire(timeout=timeout_s)
        except filelock.Timeout:
            who = owner.read_text().strip() if owner.exists() else "another process"
            raise StoreBusy(f"{campaign}/{run}: stage {stage!r} is being written by {who}; "
                             f"waited {timeout_s:g} s -- wait for it to finish or raise "
                             f"DICVD_LOCK_TIMEOUT_S") from None
        try:
            owner.write_text(f"pid {os.getpid()} on {socket.gethostname()} since "
                             f"{time.strftime('%Y-%m-%dT%H:%M:%S')}")
            yield
        finally:
            owner.unlink(missing_ok=True)
            lk.release()

    @contextmanager
    def write_stage(self, campaign: str, run: str, stage: str, manifest: dict,
                    lock_timeout_s: float | None = None, keep_unpublished=None):
        """Write a stage's outputs into a fresh directory; publish it atomically on success.

        Yields the directory to write into. On any exception nothing is published and the
        previous version stays. ``manifest`` needs stage, version, fingerprint, params, inputs;
        outputs (digests), status, timings and library versions are added here (from the dict
        as it is when the block ends, so the block may add keys to it).

        ``keep_unpublished(directory) -> bool``: what cannot be recomputed (recorded frames) is
        never deleted: on an exception a directory it says holds such data is kept, unpublished,
        and the DicvdError raised names it.
        """
        run_dir = self.run_dir(campaign, run)
        stages = run_dir / "stages"
        versions = stages / ".versions"
        published = False
        kept = None
        try:   # a full disk anywhere in here (lock owner, outputs, manifest) is one line
            with self.lock(campaign, run, stage, lock_timeout_s):
                versions.mkdir(parents=True, exist_ok=True)
                self._sweep(stages, stage)
                new = versions / f"{stage}-{manifest['fingerprint'][:12]}-{uuid.uuid4().hex[:8]}"
                t0 = time.time()
                try:
                    new.mkdir()
                    yield new
                    contents = integrity.record_contents(new)
                    m = dict(manifest)
                    m.update(outputs=integrity.summarize(contents),
                             contents={"algorithm": integrity.ALGORITHM, "files": contents},
                             status="complete",
                             timings={**manifest.get("timings", {}),
                                      "started": _iso(t0), "finished": _iso(time.time()),
                                      "duration_s": round(time.time() - t0, 4)})
                    _atomic_write_text(new / MANIFEST, json.dumps(m, indent=2, default=str))
                    link = stages / stage
                    tmp_link = stages / f".{stage}.link-{uuid.uuid4().hex[:8]}"
                    os.symlink(Path(".versions") / new.name, tmp_link)
                    os.replace(tmp_link, link)  # the publish: atomic
                    published = True
                    _fsync_dir(stages)
                except BaseException:
                    if keep_unpublished is not None and new.is_dir() and keep_unpublished(new):
                        kept = new
                    else:
                        shutil.rmtree(new, ignore_errors=True)
                    raise
                self._sweep(stages, stage)
                if run != RIG_RUN and stage == "ingest":
                    self._link_run_artifacts(run_dir)
        except BaseException as e:
            err = _disk_error(e)
            if kept is not None and (err is not None or isinstance(e, Exception)):
                why = f"{err.strerror or err}, {_free(self.root)} free" if err is not None else str(e)
                raise DicvdError(
                    f"{campaign}/{run}: stage {stage!r} was not published ({why}); what it wrote is "
                    f"kept, unpublished, in {kept} -- it cannot be recomputed: move it away or "
                    f"delete it yourself") from None
            if err is None:
                raise
            if published:
                raise DicvdError(
                    f"{campaign}/{run}: stage {stage!r} was written to the store {self.root}, then the "
                    f"filesystem ran out of space ({err.strerror or err}, {_free(self.root)} free); free "
                    f"space there or choose another store (--store / DICVD_STORE)") from None
            raise DicvdError(
                f"{campaign}/{run}: stage {stage!r} could not be written to the store {self.root}: "
                f"{err.strerror or err}{f' ({err.filename})' if err.filename else ''}; the previous "
                f"version is kept and the partial write removed -- free space on that "
                f"filesystem ({_free(self.root)} free now) or choose another store "
                f"(--store / DICVD_STORE)") from None

    def _sweep(self, stages: Path, stage: str) -> None:
        """Remove versions of ``stage`` that are not published (older ones, or crashed writes)."""
        link = stages / stage
        current = os.readlink(link) if link.is_symlink() else None
        current = Path(current).name if current else None
        for d in (stages / ".versions").glob(f"{stage}-*"):
            if d.name != current and d.name.rsplit("-", 2)[0] == stage:
                if stage == "acquire" and not (d / MANIFEST).exists():
                    continue   # an unpublished recording: frames cannot be recomputed (sweep_debris)
                shutil.rmtree(d, ignore_errors=True)
        for tmp in stages.glob(f".{stage}.link-*"):
            tmp.unlink(missing_ok=True)

    def sweep_debris(self, campaign: str, run: str, remove: bool = True) -> list[dict]:
        """Remove the interrupted writes of this run (stage directories without a manifest) that
        no live writer owns.

        A writer holds its stage's lock for the whole write, and a dead writer's lock is released
        by the kernel, so a lock taken here without waiting proves the directory is debris; a
        held lock means work in progress, which is kept. Interrupted *acquisitions* are kept too
        (recorded frames cannot be recomputed) and only reported. Returns one dict per directory:
        stage, path, bytes, and ``removed`` (bool) with ``why`` when kept. ``remove=False``
        only reports (``dicvd verify``).
        """
        stages = self.run_dir(campaign, run) / "stages"
        versions = stages / ".versions"
        if not versions.is_dir():
            return []
        by_stage: dict[str, list[Path]] = {}
        for d in versions.iterdir():
            name = d.name.rsplit("-", 2)[0] if d.name.count("-") >= 2 else None
            if name is None:
                continue
            link = stages / name
            current = Path(os.readlink(link)).name if link.is_symlink() else None
            # the manifest is written last: without it the write never completed. A complete
            # version that is not published (its link removed by hand) is not debris of a killed
            # writer; the stage's next write replaces it, as before.
            if d.name != current and not (d / MANIFEST).exists():
                by_stage.setdefault(name, []).append(d)
        for tmp in stages.glob(".*.link-*"):
            by_stage.setdefault(tmp.name[1:].rsplit(".link-", 1)[0], [])
        out = []
        for name, dirs in sorted(by_stage.items()):
            sizes = {d: _tree_bytes(d) for d in dirs}
            if not remove:   # report only (verify): take no lock, write nothing (a read-only store)
                out += [{"stage": name, "path": d, "bytes": sizes[d], "removed": False,
                         "why": "an interrupted acquisition (kept)" if name == "acquire" else
                         "an interrupted write (or one in progress); the next run removes it if its "
                         "writer is gone"} for d in dirs]
                continue
            held = self._try_lock(campaign, run, name)
            if held is None:
                who = self._owner(campaign, run, name)
                out += [{"stage": name, "path": d, "bytes": sizes[d], "removed": False,
                         "why": f"being written by {who}"} for d in dirs]
                continue
            try:
                for d in dirs:
                    if name == "acquire":
                        out.append({"stage": name, "path": d, "bytes": sizes[d], "removed": False,
                                    "why": "an interrupted acquisition: recorded frames cannot be "
                                           "recomputed, so it is kept; move or delete it yourself"})
                        continue
                    shutil.rmtree(d, ignore_errors=True)
                    out.append({"stage": name, "path": d, "bytes": sizes[d], "removed": not d.exists()})
                for tmp in stages.glob(f".{name}.link-*"):
                    tmp.unlink(missing_ok=True)
            finally:
                held.release()
        return out

    def _try_lock(self, campaign: str, run: str, stage: str):
        """The stage's lock if free now (caller releases it), else None."""
        locks = self.run_dir(campaign, run) / "stages" / ".locks"
        locks.mkdir(parents=True, exist_ok=True)
        lk = filelock.FileLock(str(locks / f"{stage}.lock"))
        try:
            lk.acquire(timeout=0)
        except filelock.Timeout:
            return None
        return lk

    def _owner(self, campaign: str, run: str, stage: str) -> str:
        owner = self.run_dir(campaign, run) / "stages" / ".locks" / f"{stage}.owner"
        try:
            return owner.read_text().strip()
        except OSError:
            return "another process"

    # ---- integrity ---------------------------------------------------------------------------
    def check_stage(self, campaign: str, run: str, stage: str, full: bool = False,
                    manifest: dict | None = None, memo: dict | None = None) -> integrity.Check:
        """Check a published stage against its manifest: sizes (and changed files' digests), or
        with ``full`` every digest (``memo``: digests already computed in this flow run). See
        :mod:`storage.integrity`."""
        m = manifest if manifest is not None else self.manifest(campaign, run, stage)
        return integrity.check_artifact(self.stage_dir(campaign, run, stage), m, full=full, memo=memo)

    def _link_run_artifacts(self, run_dir: Path) -> None:
        for name, target in RUN_LINKS.items():
            link = run_dir / name
            if not link.is_symlink():
                os.symlink(Path("stages") / target, link)

    # ---- campaign specs ----------------------------------------------------------------------
    def save_spec(self, spec: dict) -> Path:
        """Keep the validated spec with the campaign, so `dicvd run CAMPAIGN RUN` can find it."""
        d = self.campaign_dir(spec["campaign"])
        d.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(d / "spec.json", json.dumps(spec, indent=2))
        return d / "spec.json"

    def campaign_page(self, campaign: str) -> Path:
        """The campaign's HTML page (links inside it are relative to the campaign's folder)."""
        return self.campaign_dir(campaign) / "report.html"

    def write_campaign_page(self, campaign: str, html: str) -> Path:
        """Replace the campaign page atomically: a reader sees the old page or the new one."""
        path = self.campaign_page(campaign)
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(path, html)
        return path

    def load_spec(self, campaign: str) -> dict:
        path = self.campaign_dir(campaign) / "spec.json"
        if not path.exists():
            raise DicvdError(f"no campaign {campaign!r} in {self.root} (campaigns: {self.campaigns()}); "
                             f"process its spec first: dicvd campaign run SPEC.yaml")
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as e:
            raise DicvdError(f"{path}: corrupted campaign spec ({e}); rerun dicvd campaign run SPEC.yaml") from None

    # ---- run state (what `dicvd ls` and the campaign page show of a run's last processing) -----
    def write_run_state(self, campaign: str, run: str, state: str, reason: str | None = None,
                        stage: str | None = None, flow_run_id: str | None = None,
                        stages: dict | None = None) -> Path:
        """Record how the last processing of ``run`` ended, in ``runs/<run>/state.json``.

        ``state`` is Completed (some stage computed), Cached (every stage was current) or Failed
        (``stage`` and ``reason`` say where and why); ``stages`` is {stage: Prefect state name}.
        Written atomically: a reader sees the previous record or this one.
        """
        if state not in RUN_STATES:
            raise ValueError(f"run state {state!r}: expected one of {RUN_STATES}")
        d = self.run_dir(campaign, run)
        d.mkdir(parents=True, exist_ok=True)
        record = {"state": state, "reason": reason, "stage": stage,
                  "finished_utc": _iso(time.time()), "flow_run_id": flow_run_id, "stages": stages or {}}
        _atomic_write_text(d / RUN_STATE, json.dumps(record, indent=2, default=str))
        return d / RUN_STATE

    def run_state(self, campaign: str, run: str) -> dict | None:
        """The run's state.json (see :meth:`write_run_state`); None when it has none, or an
        unreadable one (reported as ``{"state": "unreadable", "reason": ...}``)."""
        path = self.run_dir(campaign, run) / RUN_STATE
        try:
            return json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, json.JSONDecodeError) as e:
            return {"state": "unreadable", "reason": f"{path}: {e}", "stage": None}

    # ---- catalog -----------------------------------------------------------------------------
    def campaigns(self) -> list[str]:
        d = self.root / "campaigns"
        return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.exists() else []

    def runs(self, campaign: str) -> list[str]:
        d = self.campaign_dir(campaign) / "runs"
        if not self.campaign_dir(campaign).exists():
            raise DicvdError(f"no campaign {campaign!r} in {self.root}; campaigns: {self.campaigns()}")
        return sorted(p.name for p in d.iterdir() if p.is_dir()) if d.exists() else []

    def stages(self, campaign: str, run: str) -> list[StageInfo]:
        stages_dir = self.run_dir(campaign, run) / "stages"
        if not self.run_dir(campaign, run).exists():
            raise DicvdError(f"no run {run!r} in campaign {campaign!r}; runs: {self.runs(campaign)}")
        out = []
        for link in sorted(stages_dir.iterdir()) if stages_dir.exists() else []:
            if link.name.startswith(".") or not link.is_symlink():
                continue
            try:
                m = self.manifest(campaign, run, link.name)
                status = m["status"]
            except DicvdError:
                m, status = {}, "corrupt"
            t = m.get("timings", {})
            out.append(StageInfo(campaign, run, link.name, status, m.get("fingerprint", ""),
                                 str(m.get("version", "")), t.get("duration_s"), t.get("finished"),
                                 sum(o.get("bytes", 0) for o in m.get("outputs", {}).values()), m))
        order = {s: i for i, s in enumerate(STAGE_ORDER)}
        return sorted(out, key=lambda s: order.get(s.stage, 99))


# The design card's stage order: used for listing and for --stage validation.
STAGE_ORDER = ("calibrate", "acquire", "ingest", "track", "estimate", "register", "subsample", "detrend",
               "compare", "report")


def recompute_command(campaign: str, run: str, stage: str) -> str:
    """The command that recomputes one stage (and its downstream) of a run, as the user types it."""
    if run == RIG_RUN:
        return f"dicvd campaign run SPEC.yaml --force {stage}"
    return f"dicvd run {campaign} {run} --stage {stage} --force"


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)   # a full disk must not leave the half-written file behind
        raise


def _disk_error(e: BaseException) -> OSError | None:
    """The OSError behind ``e`` if it says the filesystem is full (or read-only), else None.

    Libraries wrap it (pyarrow raises OSError with the errno only in the text, zarr's async
    writers chain it), so the cause chain and the message are both looked at.
    """
    seen = set()
    while e is not None and id(e) not in seen and not isinstance(e, DicvdError):
        seen.add(id(e))
        if isinstance(e, OSError):
            if e.errno in DISK_ERRNOS:
                return e
            if "No space left on device" in str(e) or "Disk quota exceeded" in str(e):
                return OSError(errno.ENOSPC, "No space left on device")
        e = e.__cause__ or (None if e.__suppress_context__ else e.__context__)
    return None


def _free(path: Path) -> str:
    try:
        free = shutil.disk_usage(path).free
    except OSError:
        return "unknown"
    return f"{free / 1e6:.1f} MB" if free >= 1e6 else f"{free / 1e3:.0f} kB"


def _tree_bytes(path: Path) -> int:
    """Bytes that removing ``path`` frees: files hard-linked elsewhere (frames ingest took over
    from acquire) stay on disk and are not counted."""
    n = 0
    for dirpath, _, files in os.walk(path):
        for f in files:
            try:
                st = os.lstat(os.path.join(dirpath, f))
            except OSError:
                continue
            if st.st_nlink <= 1:
                n += st.st_size
    return n


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
