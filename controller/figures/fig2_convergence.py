"""Fig. 2: max flow against iteration for 3D and the three 2D motion modes (h_UE = 25 m).

One job: run Algorithm 1 in each mode over the seeded SI layouts at the cap ``fig2_i_th_dbm``,
for each reading of eta, and plot the seed-mean flow per iteration with its min-max band. A run
that stopped early (``|R(t-1) - R(t-2)| <= epsilon``) keeps its final flow for the later
iterations: the algorithm has converged, the relays stay where they are.

Writes ``fig2_convergence.png`` and ``fig2_convergence.csv`` (columns ``reading, mode, iteration,
mean_bps, std_bps, min_bps, max_bps, n_seeds``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.figures.common import (
    MODE_COLORS,
    MODES,
    READING_TITLES,
    FigureConfig,
    band,
    pyplot,
    save_figure,
    spread,
    style_axes,
    write_csv,
)
from controller.figures.sweep import RunOutcome, RunSpec, group_by, make_variant

NAME = "fig2"


def specs(cfg: FigureConfig) -> list[RunSpec]:
    """One run per reading, mode and seed."""
    return [RunSpec(make_variant(cfg.mission, cfg.layout, seed=s, mode=mode, reference_loss=reading,
                                 i_th_dbm=cfg.fig2_i_th_dbm, max_iterations=cfg.max_iterations),
                    labels={"figure": NAME, "reading": reading, "mode": mode}, seed=s)
            for reading in cfg.readings for mode in MODES for s in cfg.seeds]


def padded_flows(runs: list[RunOutcome]) -> np.ndarray:
    """``(runs, T)`` flow histories, each padded with its final flow to the longest run's length."""
    t = max(len(r.flow_bps) for r in runs)
    return np.stack([np.concatenate([r.flow_bps, np.full(t - len(r.flow_bps), r.flow_bps[-1])]) for r in runs])


def render(cfg: FigureConfig, outcomes: list[RunOutcome], out_dir: Path) -> list[Path]:
    """Write the CSV and the PNG (one panel per reading)."""
    plt = pyplot()
    groups = group_by(outcomes, "reading", "mode")
    rows: list[list[Any]] = []
    fig, axes = plt.subplots(1, len(cfg.readings), figsize=(6.0 * len(cfg.readings), 4.2), squeeze=False,
                             sharey=False)
    for ax, reading in zip(axes[0], cfg.readings, strict=True):
        for mode in MODES:
            runs = groups[(reading, mode)]
            first = runs[0].extra.get("first_iteration", 0)
            flows = padded_flows(runs)
            its = first + np.arange(flows.shape[1])
            stats = [spread(flows[:, j]) for j in range(flows.shape[1])]
            rows.extend([reading, mode, int(it), s["mean"], s["std"], s["min"], s["max"], s["n"]]
                        for it, s in zip(its, stats, strict=True))
            band(ax, its, [{k: v / 1e3 for k, v in s.items()} for s in stats], color=MODE_COLORS[mode],
                 label=mode.upper() if mode == "3d" else f"2D {mode}", marker=None)
        style_axes(ax, READING_TITLES[reading], "iteration", "max flow R (kbit/s)")
    png = save_figure(plt, fig, out_dir / "fig2_convergence.png",
                      f"Fig. 2: convergence, I_th = {cfg.fig2_i_th_dbm:g} dBm, h_UE = {cfg.mission.ue_m[2]:g} m "
                      f"(mean and min-max over {len(cfg.seeds)} SI layouts)")
    csv = write_csv(out_dir / "fig2_convergence.csv",
                    ["reading", "mode", "iteration", "mean_bps", "std_bps", "min_bps", "max_bps", "n_seeds"], rows)
    return [png, csv]
