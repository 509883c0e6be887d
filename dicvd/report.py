"""Self-contained HTML reports: headings, key/value tables, data tables and matplotlib figures.

Figures are embedded as base64 PNG so a report is one file that can be mailed or archived. The
same sections also render as Markdown (:func:`markdown_report`, for the Prefect UI's artifacts).

Examples
--------
>>> html = html_report("run01", [Section("Frames", items={"frames": 400, "dropped": 0})])
>>> "<h2>Frames</h2>" in html
True
"""
from __future__ import annotations

import base64
import html as _html
import io
from dataclasses import dataclass, field

import pandas as pd


@dataclass
class Section:
    heading: str
    text: str = ""
    items: dict = field(default_factory=dict)          # key -> value, shown as a two-column table
    tables: list = field(default_factory=list)         # pandas DataFrames
    figures: list = field(default_factory=list)        # matplotlib Figures (closed after rendering)


def figure_png(fig) -> bytes:
    """Render a matplotlib figure to PNG bytes and close it."""
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    return _html.escape(str(v))


def html_report(title: str, sections: list[Section], subtitle: str = "") -> str:
    """Build one self-contained HTML page."""
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{_html.escape(title)}</title>",
           "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
           "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;"
           "font-size:90%;text-align:right}th{background:#eee}td.k{text-align:left}"
           "img{max-width:100%}</style></head><body>",
           f"<h1>{_html.escape(title)}</h1>"]
    if subtitle:
        out.append(f"<p>{_html.escape(subtitle)}</p>")
    for s in sections:
        out.append(f"<h2>{_html.escape(s.heading)}</h2>")
        if s.text:
            out.append(f"<p>{_html.escape(s.text)}</p>")
        if s.items:
            out.append("<table>" + "".join(f"<tr><td class='k'>{_html.escape(str(k))}</td><td>{_fmt(v)}</td></tr>"
                                           for k, v in s.items.items()) + "</table>")
        for df in s.tables:
            out.append(pd.DataFrame(df).to_html(float_format=lambda x: f"{x:.6g}", border=0))
        for fig in s.figures:
            png = fig if isinstance(fig, bytes) else figure_png(fig)
            out.append(f"<img src='data:image/png;base64,{base64.b64encode(png).decode()}'>")
    out.append("</body></html>")
    return "\n".join(out)


def _md_cell(v) -> str:
    if isinstance(v, float):
        v = f"{v:.6g}"
    # a cell is one line; '|' would end it
    return str(v).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def _md_table(header: list, rows: list[list]) -> list[str]:
    return (["| " + " | ".join(_md_cell(h) for h in header) + " |", "|" + "---|" * len(header)]
            + ["| " + " | ".join(_md_cell(v) for v in row) + " |" for row in rows])


def markdown_report(title: str, sections: list[Section], links: dict | None = None,
                    max_rows: int = 50) -> str:
    """The sections as Markdown: text, key/value tables and data tables (figures are in the HTML report).

    ``links`` maps a label to a URL (``[label](url)`` lines under the title). Written by hand
    because pandas' ``to_markdown`` needs the optional ``tabulate`` package.

    Examples
    --------
    >>> md = markdown_report("run01", [Section("Side-slip", tables=[pd.DataFrame({"n": [3]})])])
    >>> md.splitlines()[-3:]
    ['| n |', '|---|', '| 3 |']
    """
    out = [f"# {title}"]
    for label, url in (links or {}).items():
        out += ["", f"[{label}]({url})"]
    for s in sections:
        out += ["", f"## {s.heading}"]
        if s.text:
            out += ["", s.text]
        if s.items:
            out += [""] + _md_table(["key", "value"], [[k, v] for k, v in s.items.items()])
        for df in s.tables:
            df = pd.DataFrame(df)
            index = df.index.name is not None or not isinstance(df.index, pd.RangeIndex)
            if index:
                df = df.reset_index()
            out += [""] + _md_table(list(df.columns), df.head(max_rows).values.tolist())
            if len(df) > max_rows:
                out += ["", f"({len(df) - max_rows} more rows in the HTML report)"]
        if s.figures:
            out += ["", f"({len(s.figures)} figure(s) in the HTML report)"]
    return "\n".join(out) + "\n"


def frame_timing_figure(t_s_by_camera: dict, title: str = "frame intervals"):
    """Frame-to-frame interval per camera (ms): drops and jitter show at a glance."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, ax = plt.subplots(figsize=(8, 2.6))
    for cam, t in t_s_by_camera.items():
        t = np.asarray(t, float)
        if len(t) > 1:
            ax.plot(np.arange(1, len(t)), np.diff(t) * 1e3, ".", ms=2, label=cam)
    ax.set_xlabel("frame")
    ax.set_ylabel("interval (ms)")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.set_title(title)
    ax.legend(loc="upper right")
    return fig


def channels_figure(df: pd.DataFrame, time_col: str = "t_s", max_channels: int = 6):
    """The first channels of a table against time, one axis each."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cols = [c for c in df.columns if c != time_col and pd.api.types.is_numeric_dtype(df[c])][:max_channels]
    fig, axes = plt.subplots(len(cols) or 1, 1, figsize=(8, 1.6 * max(len(cols), 1)), sharex=True,
                             squeeze=False)
    for ax, c in zip(axes[:, 0], cols):
        ax.plot(df[time_col], df[c], lw=0.7)
        ax.set_ylabel(c, fontsize=8)
    axes[-1, 0].set_xlabel(f"{time_col}")
    return fig
