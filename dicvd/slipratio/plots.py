"""Figures of the slip-ratio comparison, laid out like thesis figures 6.8-6.12 (matplotlib, Agg)."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

__all__ = ["all_figures"]


def _flagged(ax, samples):
    bad = ~samples["quality_ok"].to_numpy(bool)
    for t in samples["t_s"].to_numpy(float)[bad]:
        ax.axvline(t, color="0.85", lw=0.8, zorder=0)


def all_figures(samples: pd.DataFrame, trad: pd.DataFrame, chans: dict, title: str) -> dict:
    """{name: figure}: fig_6_8_radius_speed, fig_6_9_tyre_speed, fig_6_11_slip, fig_6_12_fx_slip, quality."""
    t = samples["t_s"].to_numpy(float)
    figs = {}
    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ax[0].plot(t, trad["brake_pressure"], "k-")
    ax[0].set_ylabel("brake pressure")
    ax[1].plot(t, samples["rolling_radius_mm"], ".", label="camera R_e = V_tyre / omega")
    ax[1].plot(t, samples["rolling_radius_trend_mm"], "-", label="camera trend")
    ax[1].plot(t, trad["rolling_radius_mm"], "-", label="R_e used by eq. 6.1")
    ax[1].set_ylabel("rolling radius [mm]")
    ax[1].legend(fontsize=7)
    ax[2].plot(t, samples["v_road_m_s"], ".", label="camera V_road")
    ax[2].plot(t, trad["road_speed_m_s"], "-", label="road-speed sensor")
    ax[2].set_ylabel("speed [m/s]")
    ax[2].set_xlabel("t [s] (DAQ clock)")
    ax[2].legend(fontsize=7)
    for a in ax:
        _flagged(a, samples)
    fig.suptitle(f"{title}: brake pressure, rolling radius, road speed (thesis fig. 6.8)")
    figs["fig_6_8_radius_speed"] = fig

    fig, ax = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    ax[0].plot(t, trad["brake_pressure"], "k-")
    ax[0].set_ylabel("brake pressure")
    ax[1].plot(t, trad["fx_N"], "-")
    ax[1].set_ylabel("Fx [N]")
    ax[2].plot(t, samples["v_tyre_m_s"], ".", label="camera V_tyre")
    ax[2].plot(t, trad["v_tyre_trad_m_s"], "-", label="omega R_e")
    ax[2].set_ylabel("tyre speed [m/s]")
    ax[2].set_xlabel("t [s]")
    ax[2].legend(fontsize=7)
    fig.suptitle(f"{title}: tyre contact-patch speed (thesis fig. 6.9/6.10)")
    figs["fig_6_9_tyre_speed"] = fig

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, samples["slip_pct"], ".-", label="camera (eq. 6.9)")
    ax.plot(t, trad["slip_trad_pct"], "-", label="traditional (eq. 6.1)")
    _flagged(ax, samples)
    ax.set_ylabel("slip ratio [%]")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=7)
    ax.set_title(f"{title}: slip ratio (thesis fig. 6.11)")
    figs["fig_6_11_slip"] = fig

    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.plot(samples["slip_pct"], trad["fx_N"], ".", label="camera slip")
    ax.plot(trad["slip_trad_pct"], trad["fx_N"], ".", alpha=0.5, label="traditional slip")
    ax.set_xlabel("slip ratio [%]")
    ax.set_ylabel("Fx [N]")
    ax.legend(fontsize=7)
    ax.set_title(f"{title}: longitudinal force vs slip (thesis fig. 6.12)")
    figs["fig_6_12_fx_slip"] = fig

    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(t, samples["n_road"], label="road matches")
    ax.plot(t, samples["n_tyre"], label="tyre matches")
    bad = ~samples["quality_ok"].to_numpy(bool)
    ax.plot(t[bad], np.zeros(bad.sum()), "rx", label="flagged (NaN, reason in samples.parquet)")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=7)
    ax.set_title(f"{title}: classification per pair")
    figs["quality"] = fig
    return figs
