"""Fig. 5: the relays' 3D trajectories at UE altitudes 25 m (black) and 200 m (green).

One job: run Algorithm 1 in 3D on the mission's own SI layout (the first seed) at the cap
``fig2_i_th_dbm`` for each UE altitude of ``fig5_altitudes_m`` and each reading of eta, keep every
iteration's positions, and draw the paths (one 3D panel per reading) with the BS, the UEs and the
SIs. Same UE-altitude rules as Fig. 4.

Writes ``fig5_trajectories.png`` and ``fig5_trajectories.csv`` (``reading, ue_altitude_m, kind,
sysid, iteration, x_m, y_m, z_m``; ``kind`` is ``uav``, ``bs``, ``ue`` or ``si``; mission ENU metres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.figures.common import READING_TITLES, FigureConfig, pyplot, save_figure, write_csv
from controller.figures.sweep import RunOutcome, RunSpec, group_by, make_variant

NAME = "fig5"
_COLORS = ("black", "tab:green", "tab:purple", "tab:brown")


def specs(cfg: FigureConfig) -> list[RunSpec]:
    """One run per reading and UE altitude, on the first layout seed, keeping the trajectory."""
    seed = cfg.seeds[0]
    return [RunSpec(make_variant(cfg.mission, cfg.layout, seed=seed, mode="3d", reference_loss=reading,
                                 i_th_dbm=cfg.fig2_i_th_dbm, ue_altitude_m=h, altitude_max_m=cfg.fig4_altitude_max_m,
                                 max_iterations=cfg.max_iterations),
                    labels={"figure": NAME, "reading": reading, "ue_altitude_m": h}, seed=seed, keep_trajectory=True)
            for reading in cfg.readings for h in cfg.fig5_altitudes_m]


def render(cfg: FigureConfig, outcomes: list[RunOutcome], out_dir: Path) -> list[Path]:
    """Write the trajectory CSV and the PNG."""
    plt = pyplot()
    groups = group_by(outcomes, "reading", "ue_altitude_m")
    m = cfg.mission
    si = cfg.layout.positions_m(cfg.seeds[0])
    rows: list[list[object]] = []
    fig = plt.figure(figsize=(6.2 * len(cfg.readings), 5.2))
    for j, reading in enumerate(cfg.readings):
        ax = fig.add_subplot(1, len(cfg.readings), j + 1, projection="3d")
        ax.scatter(*m.bs_m, color="tab:blue", marker="^", s=40, label="BS")
        rows.append([reading, "", "bs", "", "", *m.bs_m])
        ax.scatter(si[:, 0], si[:, 1], si[:, 2], color="tab:red", marker="x", s=30, label="SI")
        rows.extend([reading, "", "si", k, "", *p] for k, p in enumerate(si))
        for h, color in zip(cfg.fig5_altitudes_m, _COLORS, strict=False):
            run = groups[(reading, h)][0]
            traj = run.trajectory_m
            if traj is None:
                raise RuntimeError("fig5 runs must keep their trajectories")
            first = run.extra.get("first_iteration", 0)
            ue = np.array([m.ue_m[0], m.ue_m[1], h])
            ax.scatter(*ue, color=color, marker="*", s=60, label=f"UE at {h:g} m")
            rows.append([reading, h, "ue", "", "", *ue])
            for i, sid in enumerate(m.uav_sysids):
                path = traj[:, i, :]
                ax.plot(path[:, 0], path[:, 1], path[:, 2], color=color, linewidth=1.0)
                ax.scatter(*path[-1], color=color, s=12)
                rows.extend([reading, h, "uav", sid, first + t, *p] for t, p in enumerate(path))
            final = np.vstack([m.bs_m, traj[-1], ue])
            ax.plot(final[:, 0], final[:, 1], final[:, 2], color=color, linewidth=0.6, linestyle="--",
                    label=f"final chain, h_UE {h:g} m ({run.final_flow_bps / 1e3:.2f} kbit/s)")
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.set_zlabel("z up (m)")
        ax.set_title(READING_TITLES[reading], fontsize=10)
        ax.legend(fontsize=7, loc="upper left")
    png = save_figure(plt, fig, out_dir / "fig5_trajectories.png",
                      f"Fig. 5: 3D trajectories, I_th = {cfg.fig2_i_th_dbm:g} dBm, SI layout seed {cfg.seeds[0]}")
    csv = write_csv(out_dir / "fig5_trajectories.csv",
                    ["reading", "ue_altitude_m", "kind", "sysid", "iteration", "x_m", "y_m", "z_m"], rows)
    return [png, csv]
