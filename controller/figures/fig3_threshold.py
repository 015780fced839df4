"""Fig. 3: max flow against the interference cap I_th in [-50, -10] dBm for 3D, xy, xz and yz.

One job: sweep the cap (the same at every SI) for each motion mode, each reading of the
reference loss eta and each seeded SI layout, plot the seed-mean final flow with its min-max band,
one panel per reading, and measure the knee I_max of every curve (the cap below which the flow
falls, :func:`controller.figures.common.knee_dbm`).

Why two readings: with Table I as written (eta = 20 log10(4 pi f_c / c), about 38.5 dB at
2 GHz) a UAV at P_max = 20 dBm puts 20 - 38.5 - 23.2 log10(d) dBm into an SI d metres away, which
is below -30 dBm beyond about 3.1 m: the cap then binds only within a few metres of an SI, and
at -10 dBm it can never bind (38.5 dB > 30 dB). Without eta the same -30 dBm cap binds out to about
140 m, and even -10 dBm binds within about 20 m.

A third panel runs 3D also at the caps of ``fig3_extended_i_th_dbm`` outside the paper's range,
so that each reading's knee can be located even where it falls outside [-50, -10] dBm.

Writes ``fig3_threshold.png``, ``fig3_threshold.csv`` (``reading, mode, i_th_dbm, mean_bps,
std_bps, min_bps, max_bps, n_seeds``), ``fig3_binding.csv`` (the UAV-SI distance within which
each cap can bind, per reading: arithmetic, see :func:`binding_rows`), ``fig3_extended.csv``
(3D over the union of both grids: ``reading, i_th_dbm, mean_bps, ...``) and ``fig3_knee.csv``
(``reading, mode, grid, knee_i_max_dbm, knee_i_max_dbm_5pct, plateau_bps, floor_bps,
drop_fraction``; ``grid`` is
``paper`` or ``extended``: the knee with the 1% criterion the figure uses, and with a looser 5%
one, to show how much the number depends on it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from controller.figures.common import (
    KNEE_DROP,
    MODE_COLORS,
    MODES,
    READING_TITLES,
    FigureConfig,
    band,
    knee_dbm,
    pyplot,
    save_figure,
    spread,
    style_axes,
    write_csv,
)
from controller.figures.sweep import RunOutcome, RunSpec, group_by, make_variant

NAME = "fig3"


def specs(cfg: FigureConfig) -> list[RunSpec]:
    """One run per reading, mode, cap and seed; plus 3D runs at the extended caps."""
    out = [RunSpec(make_variant(cfg.mission, cfg.layout, seed=s, mode=mode, reference_loss=reading,
                                i_th_dbm=th, max_iterations=cfg.max_iterations),
                   labels={"figure": NAME, "reading": reading, "mode": mode, "i_th_dbm": th}, seed=s)
           for reading in cfg.readings for mode in MODES for th in cfg.fig3_i_th_dbm for s in cfg.seeds]
    out += [RunSpec(make_variant(cfg.mission, cfg.layout, seed=s, mode="3d", reference_loss=reading,
                                 i_th_dbm=th, max_iterations=cfg.max_iterations),
                    labels={"figure": NAME, "reading": reading, "mode": "3d", "i_th_dbm": th}, seed=s)
            for reading in cfg.readings for th in _extra_caps(cfg) for s in cfg.seeds]
    return out


def binding_rows(cfg: FigureConfig, caps: list[float]) -> list[list[float | str]]:
    """Where each cap can bind: the UAV-SI distance below which P_max would exceed it.

    ``P_max - (eta + 10 alpha_A2G log10 d) > I_th``  <=>  ``d < 10^((P_max - I_th - eta) / (10 alpha_A2G))``
    (metres; 0 when even 1 m is far enough). Arithmetic on the mission's radio settings, no planner run.
    """
    rows: list[list[float | str]] = []
    for reading in cfg.readings:
        radio = make_variant(cfg.mission, cfg.layout, reference_loss=reading).radio
        for th in caps:
            exponent = (radio.p_max_dbm - th - radio.eta_db) / (10.0 * radio.alpha_a2g)
            rows.append([reading, radio.eta_db, th, radio.p_max_dbm, radio.alpha_a2g,
                         10.0 ** exponent if exponent > 0 else 0.0])
    return rows


def _extra_caps(cfg: FigureConfig) -> list[float]:
    return [th for th in cfg.fig3_extended_i_th_dbm if th not in cfg.fig3_i_th_dbm]


def _curve(groups: dict, reading: str, mode: str, caps: np.ndarray) -> list[dict[str, float]]:
    return [spread([o.final_flow_bps for o in groups[(reading, mode, th)]]) for th in caps]


def render(cfg: FigureConfig, outcomes: list[RunOutcome], out_dir: Path) -> list[Path]:
    """Write the curve CSVs, the knee CSV and the PNG (one panel per reading, one for the extended range)."""
    plt = pyplot()
    groups = group_by(outcomes, "reading", "mode", "i_th_dbm")
    caps = np.array(sorted(cfg.fig3_i_th_dbm))
    extended = bool(_extra_caps(cfg))
    rows: list[list[Any]] = []
    knees: list[list[Any]] = []
    ext_rows: list[list[Any]] = []
    n_panels = len(cfg.readings) + (1 if extended else 0)
    fig, axes = plt.subplots(1, n_panels, figsize=(6.0 * n_panels, 4.2), squeeze=False)
    # one panel per reading; the extended-range panel, when there is one, is the last and drawn below
    for ax, reading in zip(axes[0], cfg.readings, strict=False):
        for mode in MODES:
            stats = _curve(groups, reading, mode, caps)
            rows.extend([reading, mode, th, s["mean"], s["std"], s["min"], s["max"], s["n"]]
                        for th, s in zip(caps, stats, strict=True))
            mean = [s["mean"] for s in stats]
            knee = knee_dbm(caps, mean)
            knees.append([reading, mode, "paper", knee, knee_dbm(caps, mean, drop=0.05), mean[-1], mean[0],
                          KNEE_DROP])
            label = ("3D" if mode == "3d" else f"2D {mode}") + (f"  (knee {knee:g} dBm)" if np.isfinite(knee)
                                                               else "  (flat)")
            band(ax, caps, [{k: v / 1e3 for k, v in s.items()} for s in stats], color=MODE_COLORS[mode],
                 label=label)
            if np.isfinite(knee):
                ax.axvline(knee, color=MODE_COLORS[mode], linestyle=":", linewidth=0.8)
        style_axes(ax, READING_TITLES[reading], "interference threshold I_th (dBm)", "max flow R (kbit/s)")
    if extended:
        ax = axes[0][-1]
        wide = np.array(sorted(set(cfg.fig3_i_th_dbm) | set(cfg.fig3_extended_i_th_dbm)))
        for reading, color in zip(cfg.readings, ("tab:purple", "black"), strict=False):
            stats = _curve(groups, reading, "3d", wide)
            ext_rows.extend([reading, th, s["mean"], s["std"], s["min"], s["max"], s["n"]]
                            for th, s in zip(wide, stats, strict=True))
            mean = [s["mean"] for s in stats]
            knee = knee_dbm(wide, mean)
            knees.append([reading, "3d", "extended", knee, knee_dbm(wide, mean, drop=0.05), mean[-1], mean[0],
                          KNEE_DROP])
            band(ax, wide, [{k: v / 1e3 for k, v in s.items()} for s in stats], color=color,
                 label=f"3D, {READING_TITLES[reading].split(' (')[0]} (knee {knee:g} dBm)")
        ax.axvspan(caps[0], caps[-1], color="tab:gray", alpha=0.12, label="the paper's range")
        ax.axvline(-22.0, color="tab:red", linestyle="--", linewidth=1.0, label="the paper's 3D knee (-22 dBm)")
        style_axes(ax, "3D over a wider cap range, both readings", "interference threshold I_th (dBm)",
                   "max flow R (kbit/s)", legend_size=7)
    png = save_figure(plt, fig, out_dir / "fig3_threshold.png",
                      f"Fig. 3: max flow vs interference threshold, h_UE = {cfg.mission.ue_m[2]:g} m "
                      f"(mean and min-max over {len(cfg.seeds)} SI layouts; knee: flow more than "
                      f"{100 * KNEE_DROP:g}% below its value at the loosest cap)")
    out = [png]
    out.append(write_csv(out_dir / "fig3_threshold.csv",
                         ["reading", "mode", "i_th_dbm", "mean_bps", "std_bps", "min_bps", "max_bps", "n_seeds"],
                         rows))
    out.append(write_csv(out_dir / "fig3_knee.csv",
                         ["reading", "mode", "grid", "knee_i_max_dbm", "knee_i_max_dbm_5pct", "plateau_bps",
                          "floor_bps", "drop_fraction"], knees))
    out.append(write_csv(out_dir / "fig3_binding.csv",
                         ["reading", "eta_db", "i_th_dbm", "p_max_dbm", "alpha_a2g", "binding_distance_m"],
                         binding_rows(cfg, sorted(set(cfg.fig3_i_th_dbm) | set(cfg.fig3_extended_i_th_dbm)))))
    if extended:
        out.append(write_csv(out_dir / "fig3_extended.csv",
                             ["reading", "i_th_dbm", "mean_bps", "std_bps", "min_bps", "max_bps", "n_seeds"],
                             ext_rows))
    return out
