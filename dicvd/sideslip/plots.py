"""Figures of the side-slip measurement (matplotlib, Agg): the thesis' figs 5.10-5.17.

* :func:`plot_slip_speed` -- speed and slip angle against time, camera methods with the
  Correvit (figs 5.10, 5.12);
* :func:`plot_rates` -- vertical velocity, roll and pitch rates (figs 5.11, 5.13);
* :func:`plot_comparison` -- RMS error, mean error and STD per set point and source
  (figs 5.16-5.17, from :func:`dicvd.sideslip.compare.compare`'s table);
* :func:`plot_psd` -- PSD of slip angle and vertical velocity (fig. 5.14).

Every function returns a ``matplotlib.figure.Figure`` built without pyplot's global state,
so it is safe in worker processes; save it with ``fig.savefig(path)``.

Example
-------
>>> import pandas as pd
>>> df = pd.DataFrame({"t_s": [0.0, 0.1], "speed_m_s": [5.0, 5.1], "slip_angle_deg": [1.0, 1.1],
...                    "quality_ok": [True, True]})
>>> type(plot_slip_speed({"planar": df})).__name__
'Figure'
"""

from __future__ import annotations

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

__all__ = ["plot_slip_speed", "plot_rates", "plot_comparison", "plot_psd"]


def _good(df: pd.DataFrame) -> pd.DataFrame:
    return df[df["quality_ok"].astype(bool)] if "quality_ok" in df else df


def plot_slip_speed(methods: dict, correvit: pd.DataFrame | None = None, title: str = "") -> Figure:
    """Speed (km/h) and slip angle (deg) against time; flagged samples are left out."""
    fig = Figure(figsize=(9, 6), constrained_layout=True)
    ax_v, ax_b = fig.subplots(2, 1, sharex=True)
    if correvit is not None:
        ax_v.plot(correvit["t_s"], correvit["speed_m_s"] * 3.6, color="0.6", lw=0.8, label="Correvit")
        ax_b.plot(correvit["t_s"], correvit["slip_angle_deg"], color="0.6", lw=0.8, label="Correvit")
    for name, df in methods.items():
        g = _good(df)
        # markers: a short run's single sample still shows
        ax_v.plot(g["t_s"], g["speed_m_s"] * 3.6, lw=1.0, marker=".", ms=3, label=name)
        ax_b.plot(g["t_s"], g["slip_angle_deg"], lw=1.0, marker=".", ms=3, label=name)
    ax_v.set_ylabel("speed [km/h]")
    ax_b.set_ylabel("slip angle [deg]")
    ax_b.set_xlabel("time [s]")
    ax_v.legend(loc="best", fontsize=8)
    ax_v.grid(alpha=0.3)
    ax_b.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return fig


def plot_rates(methods: dict, ins: pd.DataFrame | None = None, title: str = "") -> Figure:
    """Vertical velocity (m/s), roll and pitch rates (deg/s) against time, with the INS if given."""
    fig = Figure(figsize=(9, 7), constrained_layout=True)
    axes = fig.subplots(3, 1, sharex=True)
    for ax, col, label in zip(axes, ("vz_m_s", "roll_rate_deg_s", "pitch_rate_deg_s"),
                              ("vz [m/s]", "roll rate [deg/s]", "pitch rate [deg/s]")):
        if ins is not None and col in ins:
            ax.plot(ins["t_s"], ins[col], color="0.6", lw=0.8, label="INS")
        for name, df in methods.items():
            g = _good(df)
            if col in g and np.isfinite(g[col]).any():
                ax.plot(g["t_s"], g[col], lw=1.0, marker=".", ms=3, label=name)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    if title:
        fig.suptitle(title)
    return fig


def plot_comparison(table: pd.DataFrame, title: str = "") -> Figure:
    """Grouped bars of RMS error, mean error and STD of the slip angle per set point and source."""
    fig = Figure(figsize=(10, 4), constrained_layout=True)
    axes = fig.subplots(1, 3)
    sources = list(dict.fromkeys(table["source"]))
    sps = list(dict.fromkeys(table["setpoint_deg"]))
    x = np.arange(len(sps))
    w = 0.8 / max(len(sources), 1)
    for ax, col, label in zip(axes, ("slip_rms_error_deg", "slip_mean_error_deg", "slip_std_deg"),
                              ("RMS error [deg]", "mean error [deg]", "STD [deg]")):
        for i, s in enumerate(sources):
            sub = table[table["source"] == s].set_index("setpoint_deg").reindex(sps)
            ax.bar(x + (i - (len(sources) - 1) / 2) * w, sub[col].to_numpy(float), w, label=s)
        ax.set_xticks(x, [f"{v:g}" for v in sps])
        ax.set_xlabel("set point [deg]")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    return fig


def plot_psd(psd: pd.DataFrame, title: str = "") -> Figure:
    """PSD of slip angle and of vertical velocity (two y axes), as in fig. 5.14."""
    fig = Figure(figsize=(7, 4), constrained_layout=True)
    ax = fig.subplots()
    f = psd["f_hz"].to_numpy()
    sel = f > 0
    ax.semilogy(f[sel], psd["slip_psd_deg2_hz"].to_numpy()[sel], color="C0", label="slip angle")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("slip angle PSD [deg²/Hz]", color="C0")
    ax2 = ax.twinx()
    ax2.semilogy(f[sel], psd["vz_psd_m2_s2_hz"].to_numpy()[sel], color="C1", label="vertical velocity")
    ax2.set_ylabel("vz PSD [(m/s)²/Hz]", color="C1")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    return fig
