"""The campaign page: every run of a campaign on one self-contained HTML page.

Pure page building (no store paths, no Prefect): :mod:`tasks.campaign_report` reads the store
into :class:`RunSummary` records and writes what :func:`campaign_sections` and
:func:`campaign_html` build from them. The page holds

* the runs: state (with the reason when a run failed or its results are not current), the
  measurements, key figures, a link to the run's page and to each of its plots;
* side-slip: thesis table 5.1 (set point; RMS, mean and STD of each camera method and the
  Correvit) across all runs whose results are current;
* trends across runs (thesis figs 5.16 / 5.17 per run, errors against ground truth, speed
  against the Correvit, processing time);
* the rig's calibration, the campaign spec and the software versions.

Links are relative to the page (the store's ``campaigns/<campaign>/``), so the page, the run
pages and their plots open from a copy of the store as well.

Examples
--------
>>> runs = [RunSummary("run01", "Completed", measurements=("sideslip",), page="runs/run01/report.html")]
>>> html = campaign_html("demo", campaign_sections("demo", runs, spec={"campaign": "demo"}, versions={}))
>>> "href='runs/run01/report.html'" in html
True
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from dicvd.report import Link, Section, html_report, markdown_report

#: states whose stored results are current: their figures go into the tables and trends
CURRENT_STATES = ("Completed", "Cached")


@dataclass(frozen=True, eq=False)
class RunSummary:
    """What the campaign page shows of one run (built by :mod:`tasks.campaign_report`).

    ``state``: ``Completed`` / ``Cached`` (results current), ``Failed`` (``stage`` and ``reason``
    say where and why), ``Stale`` (stored results older than their inputs), ``Incomplete``,
    ``Not processed``, ``Unreadable`` (the store could not be read; ``reason``).
    ``page`` and the hrefs of ``plots`` are relative to the campaign page.
    ``comparison``: the side-slip compare table (long: segment, setpoint_deg, source, slip_rms_deg,
    slip_mean_deg, slip_std_deg, slip_rms_error_deg, slip_mean_error_deg, speed_error_pct, ...);
    ``truth_errors``: its errors against the simulator's exact motion (simulated runs).
    """

    name: str
    state: str
    reason: str = ""
    stage: str | None = None
    finished_utc: str | None = None
    measurements: tuple = ()
    page: str | None = None
    plots: tuple = ()                      # Links to the run's plot files
    figures: dict = field(default_factory=dict)      # further key figures: name -> value
    comparison: pd.DataFrame | None = None
    truth_errors: pd.DataFrame | None = None
    durations_s: dict = field(default_factory=dict)  # stage -> seconds its stored version took
    frames: int | None = None
    notes: str = ""

    @property
    def current(self) -> bool:
        return self.state in CURRENT_STATES


# ---- key figures -----------------------------------------------------------------------------
def sideslip_key_figures(comparison: pd.DataFrame | None, truth_errors: pd.DataFrame | None) -> dict:
    """Key side-slip figures of one run: {(source, figure): value} for the camera methods and the Correvit.

    ``bias deg``: mean over the set points of (mean slip - set point); ``STD deg``: mean over the
    set points of the slip angle's STD; ``speed err %``: mean speed error against the Correvit;
    ``truth RMS deg``: RMS error against the exact motion while set points are held (simulated runs).

    Examples
    --------
    >>> cmp = pd.DataFrame({"setpoint_deg": [5.0, 5.0], "source": ["planar", "correvit"],
    ...                     "slip_mean_error_deg": [0.02, -0.3], "slip_std_deg": [0.01, 1.1],
    ...                     "speed_error_pct": [0.1, np.nan]})
    >>> sideslip_key_figures(cmp, None)[("correvit", "STD deg")]
    1.1
    """
    out = {}
    truth = {}
    if truth_errors is not None and len(truth_errors):
        held = truth_errors[truth_errors["part"] == "held set points"]
        for r in (held if len(held) else truth_errors[truth_errors["part"] == "whole run"]).itertuples():
            truth[r.source] = float(r.slip_rms_error_deg)
    if comparison is not None and len(comparison):
        for src in _sources([comparison]):
            g = comparison[comparison["source"] == src]
            out[(src, "bias deg")] = _mean(g.get("slip_mean_error_deg"))
            out[(src, "STD deg")] = _mean(g.get("slip_std_deg"))
            if src != "correvit" and "speed_error_pct" in g and np.isfinite(g["speed_error_pct"]).any():
                out[(src, "speed err %")] = _mean(g["speed_error_pct"])
            if src in truth:
                out[(src, "truth RMS deg")] = truth.pop(src)
    for src, v in truth.items():
        out[(src, "truth RMS deg")] = v
    return out


def _mean(s) -> float:
    if s is None:
        return float("nan")
    v = pd.to_numeric(s, errors="coerce").to_numpy(float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else float("nan")


def _sources(frames) -> list[str]:
    """Sources in first-seen order, the Correvit first (as thesis table 5.1)."""
    seen = list(dict.fromkeys(s for f in frames for s in f["source"]))
    return (["correvit"] if "correvit" in seen else []) + [s for s in seen if s != "correvit"]


def table_5_1_across_runs(runs: list[RunSummary], decimals: int | None = None) -> pd.DataFrame:
    """Thesis table 5.1 over the campaign: rows (run, set point), columns (source, RMS / Mean / STD).

    Only runs whose results are current (:data:`CURRENT_STATES`) with a side-slip comparison.
    """
    from dicvd.sideslip.compare import table_5_1
    cmps = {r.name: r.comparison for r in runs if r.current and r.comparison is not None and len(r.comparison)}
    if not cmps:
        return pd.DataFrame()
    wide = pd.concat({name: table_5_1(c) for name, c in cmps.items()}, names=["run", "setpoint_deg"])
    cols = [(s, k) for s in _sources(cmps.values()) for k in ("RMS", "Mean", "STD") if (s, k) in wide.columns]
    if not cols:   # comparisons without any source's figures (e.g. no good sample, no Correvit): no table
        return pd.DataFrame()
    wide = wide[cols]
    wide.columns = pd.MultiIndex.from_tuples(cols)
    return wide.round(decimals) if decimals is not None else wide


def _run_cell(r: RunSummary):
    return Link(r.name, r.page) if r.page else r.name


def _blank(df: pd.DataFrame) -> pd.DataFrame:
    """Missing values as empty cells (a failed run has no figures; NaN there would read as a result)."""
    return df.astype(object).where(df.notna(), "") if len(df) else df


def runs_table(runs: list[RunSummary]) -> pd.DataFrame:
    """One row per run: state, why, measurements, frames, when, processing time (the name links its page)."""
    rows = [{"run": _run_cell(r), "state": r.state,
             "reason": (f"{r.stage}: " if r.stage and r.reason and not r.reason.startswith(r.stage) else "") + r.reason,
             "measurements": ", ".join(r.measurements), "frames": r.frames, "notes": r.notes,
             "finished (UTC)": (r.finished_utc or "").replace("T", " ")[:19],
             "processing s": round(sum(r.durations_s.values()), 2) if r.durations_s else None,
             "plots": len(r.plots)} for r in runs]
    return _blank(pd.DataFrame(rows).set_index("run")) if rows else pd.DataFrame()


def sideslip_table(runs: list[RunSummary], decimals: int = 4) -> pd.DataFrame:
    """Key side-slip figures of each run with current results: rows run, columns (source, figure)."""
    rows = {}
    for r in runs:
        if r.current and r.comparison is not None:
            rows[r.name] = sideslip_key_figures(r.comparison, r.truth_errors)
    if not rows:
        return pd.DataFrame()
    cols = list(dict.fromkeys(c for v in rows.values() for c in v))
    order = _sources([pd.DataFrame({"source": [c[0] for c in cols]})])
    cols = sorted(cols, key=lambda c: order.index(c[0]))    # stable: figures keep their order per source
    df = pd.DataFrame([[v.get(c, np.nan) for c in cols] for v in rows.values()],
                      index=pd.Index([_run_cell(r) for r in runs if r.name in rows], name="run"),
                      columns=pd.MultiIndex.from_tuples(cols)).round(decimals)
    return _blank(df)


def other_figures_table(runs: list[RunSummary]) -> pd.DataFrame:
    """Key figures of the other measurements (their stages' summaries), runs with current results."""
    rows = [{"run": _run_cell(r), **r.figures} for r in runs if r.current and r.figures]
    return _blank(pd.DataFrame(rows).set_index("run")) if rows else pd.DataFrame()


def plots_table(runs: list[RunSummary]) -> pd.DataFrame:
    """The plot files of each run, linked, one column per plot (they are also on the run's page)."""
    rows = [{"run": _run_cell(r), **{p.text: Link("png", p.href) for p in r.plots}} for r in runs if r.plots]
    return pd.DataFrame(rows).set_index("run").fillna("") if rows else pd.DataFrame()


# ---- trends ----------------------------------------------------------------------------------
def _run_axis(ax, runs: list[RunSummary]):
    x = np.arange(len(runs))
    ax.set_xticks(x)
    ax.set_xticklabels([r.name for r in runs], rotation=45 if len(runs) > 6 else 0,
                       ha="right" if len(runs) > 6 else "center", fontsize=8)
    for lab, r in zip(ax.get_xticklabels(), runs):
        if not r.current:
            lab.set_color("#c00")     # failed, stale, not processed: no figures, name in red
    ax.set_xlim(-0.5, len(runs) - 0.5)
    ax.grid(alpha=0.3)
    return x


def _points(ax, x, y, fmt: str, label: str):
    """Markers at each run with a value, joined over the runs without one."""
    y = np.asarray(y, float)
    ok = np.isfinite(y)
    ax.plot(np.asarray(x)[ok], y[ok], fmt, ms=5, label=label)


def _width(runs) -> float:
    return float(min(max(8.0, 0.45 * len(runs)), 18.0))


def trend_figures(runs: list[RunSummary]) -> list:
    """Matplotlib figures of the trends across runs (runs in the spec's order, not-current ones
    marked red on the axis and left without points)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figs = []
    cmps = [r.comparison if r.current else None for r in runs]
    sources = _sources([c for c in cmps if c is not None and len(c)])
    if sources:   # thesis figs 5.16 / 5.17, one point per run: RMS error, mean error and STD per source
        fig, axes = plt.subplots(3, 1, figsize=(_width(runs), 6.6), sharex=True)
        for k, (col, what) in enumerate((("slip_rms_error_deg", "RMS error (deg)"),
                                         ("slip_mean_error_deg", "mean error (deg)"),
                                         ("slip_std_deg", "STD (deg)"))):
            ax = axes[k]
            x = _run_axis(ax, runs)
            for j, src in enumerate(sources):
                y = [_mean(c[c["source"] == src].get(col)) if c is not None and len(c) else np.nan for c in cmps]
                _points(ax, x + (j - (len(sources) - 1) / 2) * 0.08, y, "o:", src)
            ax.set_ylabel(what, fontsize=8)
        axes[0].set_title("side-slip angle against the set points, mean over each run's set points "
                          "(thesis figs 5.16 / 5.17)", fontsize=9)
        axes[0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        figs.append(fig)
    truth = [r.truth_errors if r.current else None for r in runs]
    if any(t is not None and len(t) for t in truth):
        fig, axes = plt.subplots(2, 1, figsize=(_width(runs), 4.6), sharex=True)
        methods = list(dict.fromkeys(s for t in truth if t is not None for s in t["source"]))
        for ax, col, what in ((axes[0], "slip_rms_error_deg", "slip RMS error (deg)"),
                              (axes[1], "slip_bias_deg", "slip bias (deg)")):
            x = _run_axis(ax, runs)
            for j, m in enumerate(methods):
                y = []
                for t in truth:
                    sel = t[(t["source"] == m) & (t["part"] == "held set points")] if t is not None else []
                    y.append(float(sel[col].iloc[0]) if len(sel) else np.nan)
                _points(ax, x + (j - (len(methods) - 1) / 2) * 0.08, y, "s:", m)
            ax.set_ylabel(what, fontsize=8)
        axes[0].set_title("simulated runs: camera methods against the exact motion, held set points", fontsize=9)
        axes[0].legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        figs.append(fig)
    cam = [s for s in sources if s != "correvit"]
    speed = [[_mean(c[c["source"] == m].get("speed_error_pct")) if c is not None and len(c) else np.nan
              for c in cmps] for m in cam]
    if any(np.isfinite(v).any() for v in map(np.asarray, speed)):
        fig, ax = plt.subplots(figsize=(_width(runs), 2.6))
        x = _run_axis(ax, runs)
        for j, (m, y) in enumerate(zip(cam, speed)):
            _points(ax, x + (j - (len(cam) - 1) / 2) * 0.08, y, "^:", m)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel("speed error vs\nCorrevit (%)", fontsize=8)
        ax.set_title("camera speed against the Correvit, mean over each run's set points", fontsize=9)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        figs.append(fig)
    stages = list(dict.fromkeys(s for r in runs for s in r.durations_s))
    if stages:
        fig, ax = plt.subplots(figsize=(_width(runs), 2.8))
        x = _run_axis(ax, runs)
        bottom = np.zeros(len(runs))
        for s in stages:
            h = np.array([r.durations_s.get(s, 0.0) or 0.0 for r in runs])
            ax.bar(x, h, 0.6, bottom=bottom, label=s)
            bottom += h
        ax.set_ylabel("time (s)", fontsize=8)
        ax.set_title("processing time of each run's stored stages", fontsize=9)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        figs.append(fig)
    return figs


# ---- the page --------------------------------------------------------------------------------
def campaign_sections(campaign: str, runs: list[RunSummary], spec: dict, versions: dict,
                      recorded_versions: dict | None = None, calibration: dict | None = None,
                      description: str = "", generated_utc: str = "", figures: bool = True) -> list[Section]:
    """The page's sections.

    ``versions``: {library: version} of the software writing the page; ``recorded_versions``:
    {library: {version: n}} as the stage manifests recorded them (``n`` stored stages);
    ``calibration``: the rig calibration's summary; ``figures``: False leaves the trend plots out
    (the Markdown summary, which cannot show them).
    """
    import yaml
    n_ok = sum(r.current for r in runs)
    states = pd.Series([r.state for r in runs], dtype=object).value_counts().to_dict() if runs else {}
    bad = [r for r in runs if not r.current]
    overview = {"campaign": campaign, "description": description or spec.get("description", ""),
                "runs": len(runs), **{f"runs {k}": v for k, v in states.items()}}
    if generated_utc:
        overview["page written (UTC)"] = generated_utc
    text = (f"{n_ok} of {len(runs)} runs have current results." +
            (f" Not current (left out of the tables and trends below): "
             f"{', '.join(f'{r.name} ({r.state})' for r in bad)}." if bad else ""))
    out = [Section("Campaign", text=text, items=overview),
           Section("Runs", text="state and measurements of each run; the run's name links to its page",
                   tables=[runs_table(runs)] if runs else [])]
    ss = sideslip_table(runs)
    if len(ss):
        out.append(Section("Side-slip: key figures per run",
                           text="bias: mean slip angle - set point, STD: of the slip angle, both averaged over "
                                "the run's set points; speed err: against the Correvit; truth RMS: against the "
                                "simulator's exact motion while set points are held (simulated runs)",
                           tables=[ss]))
    other = other_figures_table(runs)
    if len(other):
        out.append(Section("Other measurements: key figures per run", text="from each measurement's stage summary",
                           tables=[other]))
    t51 = table_5_1_across_runs(runs, decimals=3)
    if len(t51):
        out.append(Section("Side-slip: thesis table 5.1 across runs",
                           text="slip angle (deg) per run and set point: RMS, mean and STD of the Correvit "
                                "and each camera method, over the samples inside each held set point",
                           tables=[t51.map(lambda v: f"{v:.3f}" if np.isfinite(v) else "")]))
    if figures:
        trends = trend_figures(runs)
        if trends:
            out.append(Section("Trends across runs", text="runs in the spec's order; runs without current "
                                                         "results are named in red and have no points",
                               figures=trends))
    plots = plots_table(runs)
    if len(plots):
        out.append(Section("Plots of each run", text="the plot files in the store (each run's page shows "
                                                     "them with its tables)", tables=[plots]))
    if calibration:   # its plots as links, its warnings as text (paragraphs do not fit a table cell)
        cal = {k: v for k, v in calibration.items() if not isinstance(v, Link) and k != "warnings"}
        out.append(Section("Rig calibration", text=f"warnings: {calibration.get('warnings') or 'none'}",
                           items=cal, links=[v for v in calibration.values() if isinstance(v, Link)]))
    rec = recorded_versions or {}
    libs = list(dict.fromkeys(list(versions) + list(rec)))
    if libs:
        vt = pd.DataFrame([{"library": lib, "this page": versions.get(lib, ""),
                            "recorded in the stage manifests": ", ".join(
                                f"{v} ({n} stage{'s' if n != 1 else ''})" for v, n in rec.get(lib, {}).items())}
                           for lib in libs]).set_index("library")
        mixed = [lib for lib in libs if len(rec.get(lib, {})) > 1]
        out.append(Section("Software versions",
                           text=("stages were computed with different versions of: " + ", ".join(mixed))
                           if mixed else "", tables=[vt]))
    out.append(Section("Campaign spec", text="the spec these runs were processed with",
                       code=yaml.safe_dump(spec, sort_keys=False, default_flow_style=None, width=110)))
    return out


PAGE_CSS = ("summary{cursor:pointer;color:#555}"
            "td:has(> span.t){text-align:left}")   # words (a failure's reason) read from the left


def campaign_html(campaign: str, sections: list[Section]) -> str:
    """The campaign page: one self-contained HTML file (figures embedded), with a table of contents."""
    return html_report(f"dicvd campaign: {campaign}", sections, toc=True, css=PAGE_CSS)


def campaign_markdown(campaign: str, sections: list[Section], links: dict | None = None) -> str:
    """The same sections as Markdown (the Prefect artifact)."""
    return markdown_report(f"campaign {campaign}", sections, links=links)
