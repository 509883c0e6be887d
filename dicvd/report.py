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


@dataclass(frozen=True)
class Link:
    """A hyperlink as an item value or a table cell (a relative ``href`` resolves beside the page)."""

    text: str
    href: str

    def __str__(self) -> str:     # wherever links are not rendered (a CSV, a Prefect table): the text
        return self.text

    def html(self) -> str:
        return f"<a href='{_html.escape(self.href, quote=True)}'>{_html.escape(self.text)}</a>"


@dataclass
class Section:
    heading: str
    text: str = ""
    items: dict = field(default_factory=dict)          # key -> value, shown as a two-column table
    tables: list = field(default_factory=list)         # pandas DataFrames (cells may be Links)
    figures: list = field(default_factory=list)        # matplotlib Figures (closed after rendering)
    links: list = field(default_factory=list)          # Links, shown as one line under the text
    code: str = ""                                     # preformatted text (a spec, a log)


def figure_png(fig) -> bytes:
    """Render a matplotlib figure to PNG bytes and close it."""
    import matplotlib.pyplot as plt
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def _fmt(v) -> str:
    if isinstance(v, Link):
        return v.html()
    if isinstance(v, float):
        return f"{v:.6g}"
    return _html.escape(str(v))


def _label(v):
    """An index or column label as HTML (tuples of a MultiIndex element-wise)."""
    return tuple(_label(x) for x in v) if isinstance(v, tuple) else _fmt(v)


def _table_html(df) -> str:
    df = pd.DataFrame(df)
    if not any(isinstance(v, Link) for v in [*df.to_numpy(dtype=object).ravel(), *df.index]):
        return df.to_html(float_format=lambda x: f"{x:.6g}", border=0)
    # links are HTML: every other cell and label is escaped here, and pandas told not to; words
    # (more than a few) get a span a page's style can align to the left
    cells = df.astype(object).map(lambda v: f"<span class='t'>{_fmt(v)}</span>"
                                  if isinstance(v, str) and " " in v.strip() else _fmt(v))
    cells.index = cells.index.map(_label)
    cells.columns = cells.columns.map(_label)
    return cells.to_html(escape=False, border=0)


def _anchor(i: int, heading: str) -> str:
    """The id of a section's heading: stable for a page's sections, valid in a URL fragment."""
    import re
    return f"s{i}-" + re.sub(r"[^a-z0-9]+", "-", heading.lower()).strip("-")


def html_report(title: str, sections: list[Section], subtitle: str = "", toc: bool = False, css: str = "") -> str:
    """Build one self-contained HTML page (``toc``: a list of the sections, linked to their headings;
    ``css``: further style rules)."""
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{_html.escape(title)}</title>",
           "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
           "table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 8px;"
           "font-size:90%;text-align:right}th{background:#eee}td.k{text-align:left}"
           "img{max-width:100%}"
           # a table wider than the page (many columns) scrolls inside it instead of widening the page
           "table{display:block;overflow-x:auto;max-width:100%}"
           # (only pages with preformatted text carry its rule: the run pages stay as they were)
           + ("pre{background:#f6f6f6;padding:.5em;overflow:auto;font-size:85%}" if any(s.code for s in sections)
              else "") + css + "</style></head><body>",
           f"<h1>{_html.escape(title)}</h1>"]
    if subtitle:
        out.append(f"<p>{_html.escape(subtitle)}</p>")
    if toc:
        out.append("<nav><ul>" + "".join(f"<li><a href='#{_anchor(i, s.heading)}'>{_html.escape(s.heading)}</a></li>"
                                         for i, s in enumerate(sections)) + "</ul></nav>")
    for i, s in enumerate(sections):
        out.append(f"<h2 id='{_anchor(i, s.heading)}'>{_html.escape(s.heading)}</h2>" if toc
                   else f"<h2>{_html.escape(s.heading)}</h2>")
        if s.text:
            out.append(f"<p>{_html.escape(s.text)}</p>")
        if s.links:
            out.append("<p>" + " · ".join(link.html() for link in s.links) + "</p>")
        if s.items:
            out.append("<table>" + "".join(f"<tr><td class='k'>{_html.escape(str(k))}</td><td>{_fmt(v)}</td></tr>"
                                           for k, v in s.items.items()) + "</table>")
        for df in s.tables:
            out.append(_table_html(df))
        if s.code:   # folded: a campaign's spec runs to hundreds of lines
            out.append(f"<details><summary>{s.code.count(chr(10)) + 1} lines</summary>"
                       f"<pre>{_html.escape(s.code)}</pre></details>")
        for fig in s.figures:
            png = fig if isinstance(fig, bytes) else figure_png(fig)
            out.append(f"<img src='data:image/png;base64,{base64.b64encode(png).decode()}'>")
    out.append("</body></html>")
    return "\n".join(out)


def _md_cell(v) -> str:
    if isinstance(v, Link):
        return f"[{_md_cell(v.text)}]({v.href})"
    if isinstance(v, tuple):   # a MultiIndex column: ('planar', 'RMS') -> planar RMS
        return " ".join(_md_cell(x) for x in v)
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
        if s.links:
            out += ["", " · ".join(_md_cell(link) for link in s.links)]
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
        if s.code:
            out += ["", "```", s.code.rstrip("\n"), "```"]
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
