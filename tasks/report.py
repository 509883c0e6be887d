"""report: one self-contained HTML page per run, and the same summary as a Prefect artifact."""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Callable

from dicvd.report import Section, channels_figure, frame_timing_figure, html_report, markdown_report
from dicvd.errors import DicvdError
from dicvd.params import coerce_fields, param
from storage.frames import FrameStore, frame_times_s
from storage.tables import read_table
from tasks.stage import stage


@dataclass(frozen=True)
class ReportParams:
    max_channels: int = param(6, ge=1, le=64)      # DAQ channels plotted

    def __post_init__(self):
        coerce_fields(self)


def _stage_section(name: str, ref: dict, manifest: dict) -> Section:
    items = {"fingerprint": ref["fingerprint"], "version": manifest.get("version"),
             "duration_s": manifest.get("timings", {}).get("duration_s")}
    items.update({f"param {k}": v for k, v in manifest.get("params", {}).items()})
    items.update({k: (json.dumps(v) if isinstance(v, (dict, list)) else v)
                  for k, v in ref.get("summary", {}).items()})
    return Section(f"Stage {name}", items=items)


# The sections each measurement branch adds to the run's page: {the branch's last stage: builder(ctx) ->
# [Section]}. A branch's task module registers its own with @report_sections(stage), so the branches
# stay out of this file; the stage names are the report's optional inputs below.
SECTION_BUILDERS: dict[str, Callable] = {}
BRANCH_ENDS = ("compare", "compare_slip", "register", "profile")   # side-slip, slip ratio, terrain


def report_sections(stage_name: str):
    """Register ``fn(ctx) -> list[Section]`` for the report of runs whose flow feeds ``stage_name``."""
    if stage_name not in BRANCH_ENDS:
        raise ValueError(f"report: {stage_name!r} is not one of its optional inputs {BRANCH_ENDS}")

    def register(fn):
        SECTION_BUILDERS[stage_name] = fn
        return fn
    return register


# v6: wide tables scroll inside the page (a slip-ratio truth table made the page 1550 px wide)
@stage("report", version="6", params=ReportParams, upstream=("ingest", "calibrate"), optional=BRANCH_ENDS)
def report(ctx) -> dict:
    def step(done):   # the figures and their rendering take the time: progress in five steps
        if ctx.progress:
            ctx.progress("", done, 5, "step")
    step(0)
    sections = []
    ingest_dir = ctx.input_dir("ingest")
    frames_path = ingest_dir / "frames.zarr"
    if frames_path.exists():
        fs = FrameStore(frames_path)
        items = {f"{c} frames": fs.n_frames(c) for c in fs.cameras}
        try:
            times = {cam: frame_times_s(fs.meta(cam), ctx.spec.get("fps"), cam) for cam in fs.cameras}
            figures = [frame_timing_figure(times)]
        except DicvdError as e:   # no trigger, camera clock or fps: say so instead of plotting indices
            figures, items["frame times"] = [], str(e)
        sections.append(Section("Frames", items=items, figures=figures))
    step(1)
    daq_path = ingest_dir / "daq.parquet"
    if daq_path.exists():
        daq = read_table(daq_path)
        sections.append(Section("DAQ", items={"samples": len(daq), "channels": ", ".join(daq.columns),
                                              "units": json.dumps(daq.attrs["units"])},
                                figures=[channels_figure(daq, max_channels=ctx.params.max_channels)]))
    step(2)
    cal_dir = ctx.input_dir("calibrate")
    pngs = [f.read_bytes() for f in sorted(cal_dir.glob("*.png"))]
    if (cal_dir / "calibration.json").exists():
        s = ctx.inputs["calibrate"]["summary"]
        sections.append(Section("Calibration", text=f"source: {s.get('source')}",
                                items={k: v for k, v in s.items() if k != "source"}, figures=pngs))
    sync_path = ingest_dir / "sync.json"
    if sync_path.exists():
        sync = json.loads(sync_path.read_text())
        sections.append(Section("Trigger sync", text=sync["report"],
                                items={k: v for k, v in sync.items() if k != "report"}))
    for name in BRANCH_ENDS:
        if name in ctx.inputs:
            sections += SECTION_BUILDERS[name](ctx)
    for name in [n for n in ("calibrate", "ingest") + BRANCH_ENDS if n in ctx.inputs]:
        ref = ctx.inputs[name]
        manifest = ctx.store.manifest(ref["campaign"], ref["run"], name)
        sections.append(_stage_section(name, ref, manifest))
    step(3)
    html = html_report(f"dicvd report: {ctx.campaign} / {ctx.run}", sections,
                       subtitle=ctx.spec.get("notes", ""))
    (ctx.out / "report.html").write_text(html)
    step(4)
    _prefect_artifact(ctx, sections)
    step(5)
    return {"report": "report.html", "sections": [s.heading for s in sections]}


@report_sections("compare")
def _sideslip_sections(ctx) -> list[Section]:
    d = ctx.input_dir("compare")
    out = []
    ground = json.loads((d / "ground.json").read_text()) if (d / "ground.json").exists() else {}
    if ground.get("relief_mm") is not None:   # planar ran: its verdict on the ground, first
        out.append(Section("Side-slip: ground under the camera",
                           text=ground["message"] or "flat enough for the planar method",
                           items={k: ground[k] for k in ("relief_mm", "relief_p90_mm", "rough_share", "rough",
                                                         "recommended")}))
    truth = d / "truth_errors.parquet"
    if truth.exists():
        out.append(Section("Side-slip: error against ground truth", tables=[read_table(truth)],
                           text="simulated run: errors of each method against the exact motion"))
    table = read_table(d / "table_5_1.parquet")
    lags = read_table(d / "lags.parquet")
    figs = [(d / f"{n}.png").read_bytes() for n in ("slip_speed", "comparison", "rates") if (d / f"{n}.png").exists()]
    out.append(Section("Side-slip: comparison per set point (thesis table 5.1)", tables=[table, lags], figures=figs))
    psd = [f.read_bytes() for f in sorted(d.glob("psd_*.png"))]
    if psd:
        out.append(Section("Side-slip: slip angle and vertical velocity PSD (thesis fig 5.14)", figures=psd))
    return out


def _prefect_artifact(ctx, sections) -> None:
    """The report's sections as a Prefect markdown artifact (its tables; figures stay in the HTML
    report, which it links), so the Prefect UI shows them too."""
    from prefect.artifacts import create_markdown_artifact
    html = (ctx.store.stage_dir(ctx.campaign, ctx.run, "report") / "report.html").absolute()
    md = markdown_report(f"{ctx.campaign} / {ctx.run}", sections, links={f"HTML report: {html}": html.as_uri()})
    key = re.sub(r"[^a-z0-9-]", "-", f"dicvd-{ctx.campaign}-{ctx.run}-report".lower())
    create_markdown_artifact(markdown=md, key=key, description="dicvd run report")
    from prefect.artifacts import create_link_artifact   # the page itself, one click from the Prefect UI
    create_link_artifact(link=html.as_uri(), link_text=f"report {ctx.campaign} / {ctx.run}",
                         key=key.removesuffix("-report") + "-page", description="the run's HTML page")
