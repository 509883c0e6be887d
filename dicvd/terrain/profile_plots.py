"""Figures of the road metrics (matplotlib, Agg, no pyplot state): what the run's report shows.

* :func:`plot_height_map` -- the detrended height map with the profile lines;
* :func:`plot_profiles` -- the longitudinal profiles;
* :func:`plot_psd` -- displacement PSD per line on the ISO 8608 class bands (A-H);
* :func:`plot_iri` -- IRI per segment.

Example
-------
>>> import pandas as pd
>>> psd = pd.DataFrame({"n_cyc_m": [0.2, 1.0, 5.0], "gd_m3": [1e-4, 4e-6, 1e-7]})
>>> type(plot_psd({0.0: psd}, {0.0: "B"})).__name__
'Figure'
"""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from dicvd.terrain.profile import ISO8608_LIMITS_M3, ISO8608_N0_CYC_M

__all__ = ["plot_height_map", "plot_profiles", "plot_psd", "plot_iri"]


def plot_height_map(height_mm, x0_mm: float, y0_mm: float, step_mm: float, lines_y_mm=(), title: str = "") -> Figure:
    """Height map (x along the track, m; y left, mm) with the profile lines drawn over it."""
    h = np.asarray(height_mm, float)
    fig = Figure(figsize=(10, 3.6), constrained_layout=True)
    ax = fig.subplots()
    x1 = (x0_mm + step_mm * (h.shape[0] - 1)) / 1000.0
    y1 = y0_mm + step_mm * (h.shape[1] - 1)
    finite = h[np.isfinite(h)]
    lo, hi = (np.percentile(finite, [1, 99]) if finite.size else (0.0, 1.0))
    im = ax.imshow(h.T, origin="lower", aspect="auto", extent=(x0_mm / 1000.0, x1, y0_mm, y1), cmap="viridis",
                   vmin=lo, vmax=hi, interpolation="nearest")
    for y in lines_y_mm:
        ax.axhline(y, color="w", lw=0.8, ls="--")
    ax.set_xlabel("x along the track (m)")
    ax.set_ylabel("y, left (mm)")
    ax.set_title(title or "detrended height map")
    fig.colorbar(im, ax=ax, label="height (mm)")
    return fig


def plot_profiles(profiles: dict, title: str = "") -> Figure:
    """Longitudinal profiles {y_mm: DataFrame(x_m, height_mm, filled)}; bridged nodes marked."""
    fig = Figure(figsize=(10, 3.6), constrained_layout=True)
    ax = fig.subplots()
    for y, df in profiles.items():
        ax.plot(df["x_m"], df["height_mm"], lw=0.7, label=f"y = {y:g} mm")
        if "filled" in df and df["filled"].any():
            f = df[df["filled"]]
            ax.plot(f["x_m"], f["height_mm"], ".", ms=2, color="r")
    ax.set_xlabel("x along the track (m)")
    ax.set_ylabel("height (mm)")
    ax.set_title(title or "longitudinal profiles")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def plot_psd(psds: dict, classes: dict | None = None, title: str = "") -> Figure:
    """Displacement PSD {y_mm: DataFrame(n_cyc_m, gd_m3)} on log axes over the ISO 8608 bands."""
    fig = Figure(figsize=(8, 5), constrained_layout=True)
    ax = fig.subplots()
    n_all = np.concatenate([d["n_cyc_m"].to_numpy() for d in psds.values()]) if psds else np.array([0.1, 10.0])
    n = np.geomspace(max(float(n_all.min()), 1e-3), float(n_all.max()), 50)
    limits = [ISO8608_LIMITS_M3[c] / 4 for c in "A"] + list(ISO8608_LIMITS_M3.values()) + [ISO8608_LIMITS_M3["G"] * 4]
    shades = ["0.97", "0.90"]
    for k in range(len(limits) - 1):
        lo = limits[k] * (n / ISO8608_N0_CYC_M) ** -2
        hi = limits[k + 1] * (n / ISO8608_N0_CYC_M) ** -2
        ax.fill_between(n, lo, hi, color=shades[k % 2], lw=0)
        ax.text(n[-1], np.sqrt(lo[-1] * hi[-1]), " " + "ABCDEFGH"[k], va="center", fontsize=8, color="0.4")
    for y, d in psds.items():
        cls = (classes or {}).get(y, "")
        ax.loglog(d["n_cyc_m"], d["gd_m3"], lw=0.9, label=f"y = {y:g} mm" + (f" (ISO 8608 {cls})" if cls else ""))
    ax.set_xscale("log")
    ax.set_yscale("log")
    g_all = np.concatenate([d["gd_m3"].to_numpy() for d in psds.values()]) if psds else np.array([1e-8, 1e-4])
    g_pos = g_all[g_all > 0]
    if g_pos.size:
        ax.set_ylim(g_pos.min() / 3, g_pos.max() * 3)
    ax.set_xlabel("spatial frequency n (cycles/m)")
    ax.set_ylabel("Gd(n) (m³)")
    ax.set_title(title or "displacement PSD and ISO 8608 classes")
    if psds:
        ax.legend(loc="lower left", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no PSD: no stretch long enough (see the notes)", transform=ax.transAxes, ha="center")
    ax.grid(alpha=0.3, which="both")
    return fig


def plot_iri(iris: dict, title: str = "") -> Figure:
    """IRI per segment {y_mm: DataFrame(start_m, end_m, iri_m_km, complete)} as steps."""
    fig = Figure(figsize=(10, 3.2), constrained_layout=True)
    ax = fig.subplots()
    for y, d in iris.items():
        for _, r in d.iterrows():
            ax.plot([r["start_m"], r["end_m"]], [r["iri_m_km"]] * 2, lw=2, ls="-" if r["complete"] else ":",
                    color=f"C{list(iris).index(y)}")
        ax.plot([], [], color=f"C{list(iris).index(y)}", label=f"y = {y:g} mm")
    ax.set_xlabel("x along the track (m)")
    ax.set_ylabel("IRI (m/km)")
    ax.set_title(title or "IRI per segment (dotted: shorter than a segment)")
    if iris:
        ax.legend(loc="upper right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no IRI: no stretch long enough (see the notes)", transform=ax.transAxes, ha="center")
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=0)
    return fig
