"""One small mechanism that turns a stage function into a cached Prefect task.

A stage is a function ``fn(ctx) -> summary`` that reads its inputs through ``ctx`` and writes its
outputs into ``ctx.out``. :func:`stage` registers it with a name, a version, a parameter
dataclass and its upstream stages. :class:`StageRunner` runs stages of one run as Prefect tasks:

* the Prefect cache key is the stage fingerprint (name, version, canonical parameters, upstream
  fingerprints, source fingerprint), so a hit shows as ``Cached`` in Prefect and calls nothing;
* the task's persisted result is a small JSON reference to the stored artifact, never data;
* the store is the source of truth: when the published artifact does not carry the fingerprint
  (deleted, replaced by another parameter set, killed mid-write) or fails its integrity check
  (a file missing, resized or rewritten since it was published), the cache is refreshed, and a
  damaged artifact is said so on the console;
* a stage that computes first checks every digest of its inputs: a damaged upstream of the same
  run is recomputed first, anything else (acquired frames, a stage read as it is) is refused
  with the damage and the fix named;
* the first stage of a run sweeps the debris of dead writers (unpublished versions) and says
  how much it freed;
* ``force`` reruns the named stages and, because their downstream must see the new outputs,
  every stage downstream of them in this flow run.
"""
from __future__ import annotations

import contextvars
import dataclasses
import importlib.metadata
import json
import os
import platform
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from prefect import task
from prefect.context import TaskRunContext

from dicvd.errors import DicvdError
from dicvd.params import ParamError, check_memory
from storage.fingerprint import canonical, hash_json, sources_held, stage_fingerprint, stat_fingerprint
from storage.store import Store, StoreBusy, recompute_command
from tasks.prefect_env import note_task_run

LIBRARIES = ("dicvd", "numpy", "opencv-python-headless", "open3d", "zarr", "pyarrow", "pandas",
             "prefect", "scipy")


@dataclass
class StageContext:
    """What a stage function sees."""

    store: Store
    campaign: str
    run: str
    stage: str
    params: Any
    out: Path
    inputs: dict[str, dict]          # upstream stage name -> StageRef dict
    spec: dict                       # the run's (or rig's) validated spec section
    progress: Callable | None = None

    def input_dir(self, stage: str) -> Path:
        """Directory of an upstream stage's published artifact."""
        ref = self.inputs[stage]
        return self.store.root / ref["path"]


@dataclass(frozen=True)
class StageDef:
    name: str
    version: str
    fn: Callable[[StageContext], dict]
    params: type
    upstream: tuple[str, ...] = ()
    sources: Callable[[dict], list[Path]] | None = None   # spec -> source files to fingerprint
    campaign_level: bool = False
    external: bool = False          # produced outside flows (live acquisition): read, never run
    spec_keys: tuple[str, ...] = ()  # parts of the run's (or rig's) spec that shape the output
    optional: tuple[str, ...] = ()   # inputs some runs have (acquire for live runs, compare for reports)
    resolved: Callable[[Any, dict], Any] | None = None  # the library settings the params resolve to
    sizes: Callable[[dict], dict | None] | None = None   # run spec -> {"frame": (bytes, what)}: buffer estimates
    task: Any = field(default=None, compare=False)


REGISTRY: dict[str, StageDef] = {}


def product_stages() -> dict[str, StageDef]:
    """The registered stages of dicvd itself (``tasks.*``), without stages a test registered."""
    return {n: s for n, s in REGISTRY.items() if s.fn.__module__.startswith("tasks.")}


def stage(name: str, version: str, params: type, upstream=(), sources=None, campaign_level=False,
          external=False, spec_keys=(), optional=(), resolved=None, sizes=None):
    """Register a stage function (decorator)."""
    def register(fn):
        t = task(name=name, cache_key_fn=_cache_key, persist_result=True, result_serializer="json",
                 task_run_name=f"{name}-{{run}}", **retry_options())(_execute)
        REGISTRY[name] = StageDef(name, str(version), fn, params, tuple(upstream), sources,
                                  campaign_level, external, tuple(spec_keys), tuple(optional), resolved, sizes, t)
        return fn
    return register


def retry_options() -> dict:
    """Prefect retries of a stage task: only when another writer held the stage's lock for the
    whole wait (StoreBusy); a bad input or a bug fails at once, where a retry would hide it.
    DICVD_LOCK_RETRIES (2) and DICVD_LOCK_RETRY_DELAY_S (60 s) set them."""
    return {"retries": int(os.environ.get("DICVD_LOCK_RETRIES", "2")),
            "retry_delay_seconds": float(os.environ.get("DICVD_LOCK_RETRY_DELAY_S", "60")),
            "retry_condition_fn": _retry_when_busy}


def _retry_when_busy(task, task_run, state) -> bool:
    exc = state.data if isinstance(state.data, BaseException) else None
    if isinstance(exc, StoreBusy):
        console(f"  {task_run.name}: {exc}; retrying in {task.retry_delay_seconds:g} s "
                f"(attempt {task_run.run_count + 1} of {task.retries + 1})")
        return True
    return False


def _cache_key(ctx: TaskRunContext, args: dict) -> str:
    return args["fingerprint"]


def _execute(stage_name: str, store_root: str, campaign: str, run: str, params: dict,
             inputs: dict, spec: dict, fingerprint: str, source_fp: str | None) -> dict:
    """The body of every stage task: call the stage function inside an atomic stage write."""
    sdef = REGISTRY[stage_name]
    store = Store(store_root)
    p = sdef.params(**params)
    manifest = {
        "stage": stage_name, "version": sdef.version, "fingerprint": fingerprint,
        "params": canonical(p), "inputs": {k: v["fingerprint"] for k, v in inputs.items()},
        "source_fingerprint": source_fp, "libraries": library_versions(),
        "host": {"python": platform.python_version(), "pid": os.getpid()},
    }
    for up, ref in inputs.items():   # never compute from damaged inputs (the runner checked every
        chk = store.check_stage(campaign, ref["run"], up)   # digest and repaired; this is the cheap net)
        if not chk.ok:
            raise DicvdError(damaged_input_message(campaign, ref["run"], up, chk, stage_name))
    t0 = time.perf_counter()
    bars = ProgressBars(f"{run}/{stage_name}")
    try:
        with store.write_stage(campaign, run, stage_name, manifest) as out, sources_held(   # a file still being
                sdef.sources(spec) if source_fp else [], source_fp, f"{campaign}/{run}: {stage_name}"):  # copied: refused
            ctx = StageContext(store, campaign, run, stage_name, p, out, inputs, spec, bars)
            summary = sdef.fn(ctx) or {}
            (out / "summary.json").write_text(json.dumps(canonical(summary), indent=2))
    finally:
        bars.close()
    return make_ref(store, campaign, run, stage_name, fingerprint, summary,
                    duration_s=time.perf_counter() - t0)


def damaged_input_message(campaign: str, run: str, stage_name: str, chk, needed_by: str) -> str:
    """The one-line refusal of a stage whose input artifact is damaged, with the fix."""
    sdef = REGISTRY.get(stage_name)
    if sdef is not None and sdef.external:
        frames = "; ".join(chk.frames_affected()) or chk.describe()
        return (f"{campaign}/{run}: the recorded frames (stage {stage_name!r}) are damaged -- {frames} "
                f"[{chk.describe()}]; they cannot be recomputed, so {needed_by!r} is not run on them: "
                f"restore the acquisition from a copy, or record the run again")
    return (f"{campaign}/{run}: stage {stage_name!r}, an input of {needed_by!r}, is damaged in the store "
            f"({chk.describe()}); recompute it: {recompute_command(campaign, run, stage_name)}")


def console(msg: str) -> None:
    """A line the user must see (damage, debris): on stderr, whatever the progress setting; on a
    Dask worker, sent to the campaign's client, which prints it (:func:`worker_console`)."""
    sink = _SINK.get()
    if sink is not None:
        sink[0](msg)
    else:
        print(msg, file=sys.stderr, flush=True)


# On a Dask worker the console is the campaign's client: many runs at once, each on its own process
# (perhaps its own machine), so lines are sent whole to the client, which prints them as they come,
# and progress bars (which redraw one terminal line) become a line now and then.
_SINK: contextvars.ContextVar = contextvars.ContextVar("dicvd_console_sink", default=None)
PROGRESS_LINE_EVERY_S = 10.0


@contextmanager
def worker_console(topic: str, progress: bool):
    """Inside a Dask task: console lines (and, with ``progress``, status and progress lines) go to
    the clients subscribed to ``topic`` (the campaign's) as Dask events."""
    import distributed
    worker = distributed.get_worker()

    def send(msg: str) -> None:
        try:
            worker.log_event(topic, msg)
        except Exception:   # noqa: BLE001 - the worker is closing: its own stderr still shows it
            print(msg, file=sys.stderr, flush=True)

    token = _SINK.set((send, progress))
    try:
        yield
    finally:
        _SINK.reset(token)


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def progress_enabled() -> bool:
    sink = _SINK.get()
    if sink is not None:      # on a Dask worker: as the campaign's client decided
        return sink[1]
    env = os.environ.get("DICVD_PROGRESS")
    return env == "1" or (env is None and sys.stderr.isatty())


class ProgressBars:
    """``progress(label, done, total, unit="frame")`` callback for stages: one tqdm bar per label on
    stderr, shown while the stage works (``leave=False``: the stage's status line replaces it).

    Quiet when stderr is not a terminal unless DICVD_PROGRESS=1, so logs stay readable.
    """

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.bars: dict = {}
        self.enabled = progress_enabled()
        sink = _SINK.get()    # taken here: stages call progress from their own worker threads too
        self.lines = sink[0] if sink is not None else None
        self._said: dict = {}

    def __call__(self, label: str, done: int, total: int | None = None, unit: str = "frame") -> None:
        if not self.enabled:
            return
        if self.lines is not None:   # runs in parallel: a whole line now and then, no redrawn bar
            now = time.monotonic()
            if now - self._said.setdefault(label, now) >= PROGRESS_LINE_EVERY_S:
                self._said[label] = now
                of = f"/{total}" if total else ""
                self.lines(f"  {self.prefix} {label}".rstrip() + f": {done}{of} {unit}s")
            return
        from tqdm import tqdm
        bar = self.bars.get(label)
        if bar is None:
            bar = self.bars[label] = tqdm(total=total, desc=f"{self.prefix} {label}".rstrip(), unit=unit,
                                          leave=False, file=sys.stderr, mininterval=0.5)
        if total is not None and bar.total != total:   # a stage that learns its step count on the way
            bar.total = total
        bar.update(done - bar.n)
        if total is not None and done >= total:
            bar.refresh()          # the last step shows even inside tqdm's mininterval

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()


def make_ref(store: Store, campaign, run, stage_name, fingerprint, summary, duration_s=None) -> dict:
    d = store.stage_dir(campaign, run, stage_name)
    return {"campaign": campaign, "run": run, "stage": stage_name, "fingerprint": fingerprint,
            "path": str(d.relative_to(store.root)), "summary": canonical(summary),
            "duration_s": duration_s}


def library_versions() -> dict[str, str]:
    out = {}
    for lib in LIBRARIES:
        try:
            out[lib] = importlib.metadata.version(lib)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def parse_params(sdef: StageDef, values: dict, sizes: dict | None = None) -> Any:
    """Build a stage's parameter dataclass, checking every value against its rule.

    Unknown keys are refused with the valid ones listed, a bad value with its path from the stage
    (``ingest.chunk_frames: must be an integer >= 1, got 0``, ``estimate.pose: unknown field 'x'``).
    ``sizes`` (``{"frame": (bytes, what)}``) also checks the buffers the parameters size
    (:func:`dicvd.params.check_memory`).
    """
    if not isinstance(values, dict):
        raise DicvdError(f"parameters of stage {sdef.name!r}: expected a mapping {{param: value}}, got {values!r}")
    fields = {f.name: f for f in dataclasses.fields(sdef.params)}
    unknown = sorted(set(map(str, values)) - set(fields))
    if unknown:
        import difflib
        near = difflib.get_close_matches(unknown[0], list(fields), n=1, cutoff=0.6)
        raise DicvdError(f"stage {sdef.name!r} has no parameter {unknown[0]!r}"
                         f"{f'; did you mean {near[0]!r}' if near else ''}; its parameters are {sorted(fields)}")
    try:
        p = sdef.params(**values)
        if sizes:
            check_memory(p, sizes)
    except ParamError as e:
        raise ParamError((sdef.name,) + e.path, e.reason) from None
    return p


def merged_params(spec: dict, run_spec: dict | None, sets: dict | None, sizes: bool = False) -> dict:
    """Stage parameters for one run: campaign ``defaults`` < the run's ``params`` < ``--set``.

    Every stage and key is checked against the registry and every value against its rule, so a
    typo or an out-of-range value fails before any work, naming where it was given (``--set``,
    ``defaults``, ``runs[2].params``). ``sizes``: also estimate the memory of the buffers the
    parameters size, from the run's sources (a frame header per camera).
    """
    run_key = "run params"
    if run_spec is not None:
        i = next((k for k, r in enumerate(spec.get("runs", [])) if r.get("name") == run_spec.get("name")), None)
        run_key = f"runs[{i}].params" if i is not None else f"run {run_spec.get('name')!r} params"
    layers = (("defaults", spec.get("defaults") or {}), (run_key, (run_spec or {}).get("params") or {}),
              ("--set", sets or {}))
    merged: dict = {}
    given_in: dict = {}
    for where, layer in layers:
        for stage_name, params in layer.items():
            if not isinstance(params, dict):
                raise DicvdError(f"{where}: {stage_name}: expected a mapping {{param: value}}, got {params!r}")
            merged.setdefault(stage_name, {}).update(params)
            given_in.update({(stage_name, k): where for k in params})
    for stage_name, params in merged.items():
        if stage_name not in REGISTRY:
            raise DicvdError(f"parameters given for stage {stage_name!r}, which does not exist; "
                             f"stages are {sorted(REGISTRY)}")
        sdef = REGISTRY[stage_name]
        try:
            parse_params(sdef, params, _sizes(sdef, run_spec) if sizes and run_spec is not None else None)
        except ParamError as e:
            where = given_in.get(tuple(e.path[:2]), "")
            raise ParamError(e.path, e.reason, prefix="--set " if where == "--set" else
                             f"{where}." if where else "") from None
    return merged


def _sizes(sdef: StageDef, run_spec: dict) -> dict | None:
    if sdef.sizes is None:
        return None
    return sdef.sizes(run_spec)


def _doc_default(v) -> str:
    if dataclasses.is_dataclass(v):   # a nested class: what differs from its own defaults
        base = type(v)()
        diff = [f"{f.name}={_doc_default(getattr(v, f.name))}" for f in dataclasses.fields(v)
                if getattr(v, f.name) != getattr(base, f.name)]
        return f"{type(v).__name__}({', '.join(diff)})"
    return "NaN" if isinstance(v, float) and v != v else "{}" if v == {} else json.dumps(v) if isinstance(v, str) \
        else str(v).lower() if isinstance(v, bool) else str(v)


def _doc_rows(cls, prefix: str, rules=None) -> tuple[list[str], list]:
    """Markdown rows ``| key | default | accepted |`` of one parameter class, and its nested classes."""
    from dicvd.params import BUFFER_LIMIT_BYTES, default_of, nested_class, describe, rule_of
    rows, nested = [], []
    for f in dataclasses.fields(cls):
        default, r = default_of(f), rule_of(f, rules)
        text = describe(r, default)
        if r is not None and r.nested:
            inner = nested_class(r)
            keys = list(r.only) if r.only is not None else [
                g.name for g in dataclasses.fields(inner) if g.name not in r.exclude]
            text = f"a mapping of {inner.__name__} fields: {', '.join(keys)}"
            nested.append(inner)
        elif dataclasses.is_dataclass(default):
            nested.append(type(default))
        if r is not None and r.per:
            text += (f"; x {r.per_each} x" if r.per_each > 1 else "; x") + \
                f" bytes per {r.per} <= {BUFFER_LIMIT_BYTES / 2**30:g} GiB"
        rows.append(f"| `{prefix}{f.name}` | {_doc_default(default)} | {text} |")
    return rows, nested


def parameter_table(nested: bool = False) -> str:
    """The stage parameters with their defaults and accepted values, as a markdown table (the
    README's); ``nested``: also one table per side-slip class the mappings hold (docs/parameters.md)."""
    from dicvd.sideslip.params import RULES
    head = ["| parameter | default | accepted |", "|---|---|---|"]
    rows, inner = [], []
    stages = product_stages()
    for name in sorted(stages):
        r, n = _doc_rows(stages[name].params, f"{name}.")
        rows += r
        inner += n
    out = "\n".join(head + rows) + "\n"
    if nested:
        seen, todo = [], list(inner)
        while todo:
            cls = todo.pop(0)
            if cls in seen:
                continue
            seen.append(cls)
            r, n = _doc_rows(cls, "", RULES.get(cls.__name__))
            todo += n
            out += f"\n### {cls.__name__} ({cls.__module__})\n\n" + "\n".join(head + r) + "\n"
    return out


def downstream_of(names) -> set[str]:
    """``names`` and every registered stage that depends on them, transitively."""
    out = set(names)
    grew = True
    while grew:
        grew = False
        for sdef in REGISTRY.values():
            if sdef.name not in out and out.intersection(sdef.upstream + sdef.optional):
                out.add(sdef.name)
                grew = True
    return out


class StageRunner:
    """Runs the stages of one run (or the campaign rig) as cached Prefect tasks.

    Parameters
    ----------
    store : the artifact store.
    campaign, run : where the artifacts go.
    spec : the run's (or rig's) validated spec section (sources, measurement parameters).
    overrides : {stage: {param: value}} from the spec and ``--set``.
    force : stages to rerun; their downstream stages rerun with them.
    start_at : run this stage and its downstream; stages upstream of it are read from the store
        as they are (an error names a missing one).
    rerun : stages recomputed earlier in this flow run (shared between runners of one flow).
    """

    def __init__(self, store: Store, campaign: str, run: str, spec: dict | None = None,
                 overrides: dict | None = None, force=(), start_at: str | None = None,
                 rerun: set | None = None):
        self.store, self.campaign, self.run = store, campaign, run
        self.spec = spec or {}
        self.overrides = overrides or {}
        self.force = set(force or ())
        self.active = downstream_of([start_at]) if start_at else None
        self.rerun: set[str] = rerun if rerun is not None else set()
        self.states: dict[str, str] = {}  # stage -> Prefect state name
        self._calls: dict[str, tuple] = {}  # stage -> its upstream refs, to recompute a damaged one
        self._memo: dict = {}               # input digests computed in this flow run
        self._swept = False

    def fingerprint(self, name: str, inputs: dict) -> tuple[str, str | None, Any]:
        sdef = REGISTRY[name]
        params = parse_params(sdef, self.overrides.get(name, {}))
        source_fp = stat_fingerprint(sdef.sources(self.spec)) if sdef.sources else None
        # the spec's say (channel maps, mount, methods...) counts like a parameter
        spec_fp = hash_json({k: self.spec.get(k) for k in sdef.spec_keys}) if sdef.spec_keys else None
        # library defaults behind the stage's parameters: a new default recomputes, like a new parameter
        lib_fp = hash_json(sdef.resolved(params, self.spec)) if sdef.resolved else None
        fp = stage_fingerprint(name, sdef.version, params,
                               {**{k: v["fingerprint"] for k, v in inputs.items()},
                                **({"source": source_fp} if source_fp else {}),
                                **({"spec": spec_fp} if spec_fp else {}),
                                **({"library": lib_fp} if lib_fp else {})})
        return fp, source_fp, params

    def stored_ref(self, name: str) -> dict:
        """Reference to the stage's published artifact, for stages upstream of ``start_at``."""
        m = self.store.manifest(self.campaign, self.run, name, missing_ok=REGISTRY[name].external)
        if m is None:
            raise DicvdError(f"{self.campaign}/{self.run}: no {name} in the store; record the run first: "
                             f"dicvd acquire {self.campaign} {self.run} --camera ID --frames N")
        if m["status"] != "complete":
            raise DicvdError(f"{self.campaign}/{self.run}: stage {name!r} did not complete; "
                             f"rerun it (dicvd run {self.campaign} {self.run} --stage {name})")
        chk = self.store.check_stage(self.campaign, self.run, name, manifest=m)
        if not chk.ok and not REGISTRY[name].external:
            raise DicvdError(f"{self.campaign}/{self.run}: stage {name!r} is damaged in the store "
                             f"({chk.describe()}) and this run reads it as it is (it starts downstream "
                             f"of it); recompute it: {recompute_command(self.campaign, self.run, name)}")
        summary_path = self.store.stage_dir(self.campaign, self.run, name) / "summary.json"
        summary = json.loads(summary_path.read_text()) if chk.ok and summary_path.exists() else {}
        self.states[name] = "Stored" if chk.ok else "Damaged"
        ref = make_ref(self.store, self.campaign, self.run, name, m["fingerprint"], summary)
        if not chk.ok:   # recorded frames: reported, never used (a stage that would read them refuses)
            console(f"  {self.run} {name}: DAMAGED, cannot be recomputed: "
                    f"{'; '.join(chk.frames_affected()) or chk.describe()} [{chk.describe()}]")
            ref["damage"] = chk.describe()
        return ref

    def sweep(self) -> None:
        """Remove the debris of dead writers of this run (once per runner) and say what was freed."""
        if self._swept:
            return
        self._swept = True
        found = self.store.sweep_debris(self.campaign, self.run)
        removed = [d for d in found if d["removed"]]
        if removed:
            stages = ", ".join(sorted({d["stage"] for d in removed}))
            console(f"  {self.run}: removed {len(removed)} interrupted write(s) ({stages}), "
                    f"{_mb(sum(d['bytes'] for d in removed))} freed")
        for d in found:
            if not d["removed"]:
                console(f"  {self.run}: kept {d['path']} ({_mb(d['bytes'])}): {d.get('why', 'could not remove it')}")

    def _cache_ok(self, name: str, fp: str) -> tuple[bool, str | None]:
        """(published artifact is current and intact, why it is not when that must be said)."""
        try:
            m = self.store.manifest(self.campaign, self.run, name, missing_ok=True)
        except DicvdError as e:
            return False, str(e).split(": ", 1)[-1].split(";")[0]
        if m is None and self.store.stage_dir(self.campaign, self.run, name).is_dir():
            return False, "damaged in the store (its manifest.json is missing)"
        if not m or m["status"] != "complete" or m["fingerprint"] != fp:
            return False, None
        chk = self.store.check_stage(self.campaign, self.run, name, manifest=m)
        return chk.ok, (None if chk.ok else f"damaged in the store ({chk.describe()})")

    def _check_inputs(self, name: str, inputs: dict) -> None:
        """Every digest of the inputs of a stage about to compute; recompute a damaged upstream
        of this run, refuse the rest (see :func:`damaged_input_message`)."""
        for up, ref in inputs.items():
            chk = self.store.check_stage(self.campaign, ref["run"], up, full=True, memo=self._memo)
            if chk.ok:
                continue
            if up in self._calls and ref["run"] == self.run and not REGISTRY[up].external:
                console(f"  {self.run} {up}: damaged in the store ({chk.describe()}); recomputing it before {name}")
                up_inputs = {r["stage"]: r for r in self._calls[up]}
                fp, source_fp, params = self.fingerprint(up, up_inputs)
                self._run(up, up_inputs, fp, source_fp, params, refresh=True)
                continue
            raise DicvdError(damaged_input_message(self.campaign, ref["run"], up, chk, name))

    def __call__(self, name: str, *upstream_refs: dict) -> dict:
        sdef = REGISTRY[name]
        inputs = {r["stage"]: r for r in upstream_refs}
        missing = set(sdef.upstream) - set(inputs)
        unexpected = set(inputs) - set(sdef.upstream) - set(sdef.optional)
        if missing or unexpected:
            raise RuntimeError(f"flow wiring: stage {name!r} needs {sorted(missing)}, got unexpected {sorted(unexpected)}")
        self.sweep()
        if sdef.external or (self.active is not None and name not in self.active):
            return self.stored_ref(name)
        fp, source_fp, params = self.fingerprint(name, inputs)
        self._calls[name] = upstream_refs
        forced = name in self.force or any(r["stage"] in self.rerun for r in upstream_refs)
        current, why = (False, None) if forced else self._cache_ok(name, fp)
        if why:
            console(f"  {self.run} {name}: {why}; recomputing")
        return self._run(name, inputs, fp, source_fp, params, refresh=forced or not current)

    def _run(self, name: str, inputs: dict, fp: str, source_fp, params, refresh: bool) -> dict:
        sdef = REGISTRY[name]
        if refresh:
            self._check_inputs(name, inputs)
        t0 = time.perf_counter()
        t = sdef.task.with_options(refresh_cache=refresh,
                                   result_storage=self.store.prefect_home() / "results")
        state = t(stage_name=name, store_root=str(self.store.root), campaign=self.campaign,
                  run=self.run, params=dataclasses.asdict(params), inputs=inputs, spec=self.spec,
                  fingerprint=fp, source_fp=source_fp, return_state=True)
        self.states[name] = state.name
        note_task_run(state)   # the local Prefect server is stopped only once it has recorded it
        if progress_enabled():
            took = "" if state.name == "Cached" else f" in {time.perf_counter() - t0:.1f} s"
            line = f"  {self.run:<14} {name:<11} {state.name}{took}"
            sink = _SINK.get()
            if sink is not None:
                sink[0](line)
            else:
                print(line, file=sys.stderr, flush=True)
        try:
            ref = state.result()  # re-raises a failed stage's exception (DicvdError with its message)
        except Exception as exc:
            # which run and stage failed, and the states so far: the campaign flow lists it and goes on
            if getattr(exc, "dicvd_stage", None) is None:
                exc.dicvd_run, exc.dicvd_stage, exc.dicvd_states = self.run, name, dict(self.states)
            raise
        if state.name != "Cached":
            self.rerun.add(name)
        # what a stage found the user must know (e.g. planar over rough ground): said on every
        # run of the flow, Cached or not, since the numbers it qualifies are read every time
        for w in (ref.get("summary") or {}).get("console_warnings", []):
            console(f"  {self.run:<14} {name:<11} WARNING: {w}")
        return ref
