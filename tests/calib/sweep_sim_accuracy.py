"""Seed sweep of the simulated calibration acceptance cases (run by hand, not collected by pytest).

    python -m tests.calib.sweep_sim_accuracy [--seeds 0-7] [--cases chessboard,circles,stereo]

Prints one line per (case, seed) with the error figures against the truth and the worst case
per case; the test suite itself runs one fixed seed per case (``simcases.SEEDS``).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from dicvd.calib import coverage
from tests.calib import simcases as sc


def run_case(case: str, seed: int) -> dict:
    if case == "stereo":
        sv = sc.stereo_views(seed)
        st = sc.calibrate_stereo_views(sv)
        fig = sc.stereo_figures(sv, st)
        fig["K_err_pct"] = max(fig["left_K_err_pct"], fig["right_K_err_pct"])
        for k in ("model_whole_px", "model_hull_px", "field_whole_px", "field_hull_px", "n_lost"):
            fig[k] = max(fig[f"left_{k}"], fig[f"right_{k}"])
        fig["retakes"] = sv.left.retakes.n_retakes if sv.left.retakes else 0
        # Views lost to exclusion (a corner view of one camera is skipped by the other by design).
        fig["n_lost"] = len(st.left.excluded_views) + len(st.right.excluded_views) + len(st.excluded_views)
        fig["corners_covered"] = all(coverage(c.image_points_px, c.image_size_px)["corners_covered"]
                                     for c in (st.left, st.right))
        return fig
    v = sc.chessboard_views(seed) if case == "chessboard" else sc.circles_views(seed)
    cal = sc.calibrate_mono_views(v)
    fig = sc.mono_figures(v.camera, cal)
    fig["corners_covered"] = coverage(cal.image_points_px, cal.image_size_px)["corners_covered"]
    fig["retakes"] = v.retakes.n_retakes if v.retakes else 0
    return fig


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-7")
    ap.add_argument("--cases", default="chessboard,circles,stereo")
    args = ap.parse_args(argv)
    keys = ["K_err_pct", "model_whole_px", "model_hull_px", "field_whole_px", "baseline_err_pct", "row_mean_px"]
    for case in args.cases.split(","):
        rows = []
        for seed in _seeds(args.seeds):
            t0 = time.perf_counter()
            fig = run_case(case, seed)
            rows.append(fig)
            cells = "  ".join(f"{k}={fig[k]:.4f}" for k in keys if k in fig)
            extra = (f"n={fig.get('n_views', fig.get('n_pairs'))} lost={fig['n_lost']} retakes={fig['retakes']} "
                     f"covered={fig['corners_covered']}")
            print(f"{case:10s} seed {seed:2d}  {cells}  {extra}  ({time.perf_counter() - t0:.1f} s)", flush=True)
        worst = "  ".join(f"{k}={max(r[k] for r in rows):.4f}" for k in keys if k in rows[0])
        print(f"{case:10s} WORST    {worst}", flush=True)


if __name__ == "__main__":
    main()
