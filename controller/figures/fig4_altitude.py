"""Fig. 4: max flow against UE altitude in [0, 500] m for I_th in {-34, -30} dBm and no cap (3D).

One job: sweep the UE altitude for each cap, each reading of eta and each seeded SI layout, with
3D motion, and plot the seed-mean final flow with its min-max band (one panel per reading); find
the altitude of the peak of each curve. At 0 m the UE is a ground node (A2G links), above it is
aerial; the UAVs start evenly spaced on the BS-UE segment; the safety box's ceiling is raised to
``fig4_altitude_max_m`` because the paper puts no ceiling on the relays.

Writes ``fig4_altitude.png``, ``fig4_altitude.csv`` (``reading, i_th_dbm, ue_altitude_m, mean_bps,
std_bps, min_bps, max_bps, n_seeds``) and ``fig4_peak.csv`` (``reading, i_th_dbm,
peak_altitude_m, peak_mean_bps``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.figures.common import (
    READING_TITLES,
    FigureConfig,
    band,
    fmt_dbm,
    pyplot,
    save_figure,
    spread,
    style_axes,
    write_csv,
)
from controller.figures.sweep import RunOutcome, RunSpec, group_by, make_variant

NAME = "fig4"
_COLORS = ("tab:red", "tab:blue", "black")
#: distinct dashes, so curves that coincide (caps that never bind) stay visible
_STYLES = ("-", "--", ":")


def specs(cfg: FigureConfig) -> list[RunSpec]:
    """One run per reading, cap, UE altitude and seed."""
    return [RunSpec(make_variant(cfg.mission, cfg.layout, seed=s, mode="3d", reference_loss=reading, i_th_dbm=th,
                                 ue_altitude_m=h, altitude_max_m=cfg.fig4_altitude_max_m,
                                 max_iterations=cfg.max_iterations),
                    labels={"figure": NAME, "reading": reading, "i_th_dbm": th, "ue_altitude_m": h}, seed=s)
            for reading in cfg.readings for th in cfg.fig4_i_th_dbm for h in cfg.fig4_altitudes_m
            for s in cfg.seeds]


def render(cfg: FigureConfig, outcomes: list[RunOutcome], out_dir: Path) -> list[Path]:
    """Write the curve CSV, the peak CSV and the PNG (one panel per reading)."""
    plt = pyplot()
    groups = group_by(outcomes, "reading", "i_th_dbm", "ue_altitude_m")
    hs = np.array(sorted(cfg.fig4_altitudes_m))
    rows: list[list[Any]] = []
    peaks: list[list[Any]] = []
    fig, axes = plt.subplots(1, len(cfg.readings), figsize=(6.0 * len(cfg.readings), 4.2), squeeze=False)
    for ax, reading in zip(axes[0], cfg.readings, strict=True):
        for th, color, style in zip(cfg.fig4_i_th_dbm, _COLORS, _STYLES, strict=False):
            stats = [spread([o.final_flow_bps for o in groups[(reading, th, h)]]) for h in hs]
            rows.extend([reading, th, h, s["mean"], s["std"], s["min"], s["max"], s["n"]]
                        for h, s in zip(hs, stats, strict=True))
            mean = np.array([s["mean"] for s in stats])
            k = int(np.argmax(mean))
            peaks.append([reading, th, hs[k], mean[k]])
            band(ax, hs, [{key: v / 1e3 for key, v in s.items()} for s in stats], color=color,
                 label=f"I_th {fmt_dbm(th)} (peak at {hs[k]:g} m)", linestyle=style)
        style_axes(ax, READING_TITLES[reading], "UE altitude h_UE (m)", "max flow R (kbit/s)")
    png = save_figure(plt, fig, out_dir / "fig4_altitude.png",
                      f"Fig. 4: max flow vs UE altitude, 3D (mean and min-max over {len(cfg.seeds)} SI layouts)")
    csv = write_csv(out_dir / "fig4_altitude.csv",
                    ["reading", "i_th_dbm", "ue_altitude_m", "mean_bps", "std_bps", "min_bps", "max_bps", "n_seeds"],
                    rows)
    peak_csv = write_csv(out_dir / "fig4_peak.csv", ["reading", "i_th_dbm", "peak_altitude_m", "peak_mean_bps"], peaks)
    return [png, csv, peak_csv]
