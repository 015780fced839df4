"""Reproduce the paper's Sec. V figures (and two comparisons beyond it) as PNG + CSV.

One job: build every figure's runs, run them all in one sweep (local processes or Dask, see
:mod:`controller.figures.sweep`), hand each figure its outcomes, and write the claims table.
One module per figure:

- :mod:`~controller.figures.fig2_convergence`: flow against iteration, 3D and 2D modes;
- :mod:`~controller.figures.fig3_threshold`: flow against the cap I_th, with the knee I_max;
- :mod:`~controller.figures.fig4_altitude`: flow against UE altitude for three caps;
- :mod:`~controller.figures.fig5_trajectories`: 3D trajectories at two UE altitudes;
- :mod:`~controller.figures.ablations`: the min-power stage and the softmin objective;
- :mod:`~controller.figures.claims`: ``claims.csv``, the numbers ``docs/RESULTS.md`` quotes.

Every figure is drawn for both readings of the paper's reference loss eta
(``radio.reference_loss``), because which one the paper used decides whether its caps bind.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from controller.figures import ablations, claims, fig2_convergence, fig3_threshold, fig4_altitude, fig5_trajectories
from controller.figures.common import FigureConfig, write_csv
from controller.figures.sweep import RunOutcome, run_specs

__all__ = ["FIGURES", "BuildReport", "build_figures"]

FIGURES: tuple[ModuleType, ...] = (fig2_convergence, fig3_threshold, fig4_altitude, fig5_trajectories, ablations)


@dataclass(frozen=True)
class BuildReport:
    """What a build wrote and how long its sweep took."""

    files: tuple[Path, ...]
    runs: int
    sweep_wall_s: float
    total_wall_s: float


def build_figures(cfg: FigureConfig, out_dir: Path, *, dask_address: str | None = None, workers: int | None = None,
                  progress: bool = True, figures: Sequence[ModuleType] = FIGURES) -> BuildReport:
    """Run every figure's sweep and write its PNG and CSVs into ``out_dir``.

    The claims table is written when all of :data:`FIGURES` were built (it reads their CSVs).
    """
    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    per_fig = [(mod, mod.specs(cfg)) for mod in figures]
    all_specs = [s for _, specs in per_fig for s in specs]
    outcomes = run_specs(all_specs, dask_address=dask_address, workers=workers, progress=progress,
                         desc="skyrelay figures")
    sweep_wall = time.perf_counter() - t0
    files: list[Path] = []
    k = 0
    for mod, specs in per_fig:
        mine: list[RunOutcome] = outcomes[k:k + len(specs)]
        k += len(specs)
        files.extend(mod.render(cfg, mine, out_dir))
    if tuple(figures) == FIGURES:
        files.append(claims.write_claims(out_dir))
    total = time.perf_counter() - t0
    files.append(write_csv(out_dir / "sweep_info.csv",
                           ["quick", "seeds", "max_iterations", "runs", "planner_s_summed", "sweep_wall_s",
                            "total_wall_s", "executor"],
                           [[cfg.quick, " ".join(str(s) for s in cfg.seeds), cfg.max_iterations, len(all_specs),
                             sum(o.wall_s for o in outcomes), sweep_wall, total,
                             "dask" if dask_address else f"local x{workers or 'auto'}"]]))
    return BuildReport(files=tuple(files), runs=len(all_specs), sweep_wall_s=sweep_wall, total_wall_s=total)
