"""``skyrelay sim MISSION.toml [--out result.json] [--rrd FILE] [--spawn]``: Algorithm 1 on the model alone.

One job: run :class:`controller.optim.planner.Planner` from the mission's initial placement to
convergence, print one progress line per iteration on stderr (iteration, max flow, lambda_2, worst
interference margin) and write the result JSON (to ``--out``, or to stdout without it).

The JSON (positions in the mission ENU frame, metres; ``inf`` thresholds as ``null``, since JSON
has no infinity)::

    {"bs", "ue", "si", "si_power_dbm", "i_th_dbm", "initial_uav_positions_m", "uav_positions_m",
     "uav_power_dbm", "max_flow_bps", "lambda2", "iterations", "interference_dbm" [[per UAV, per SI]],
     "history": [{"iteration", "max_flow_bps", "lambda2", "uav_positions_m", "uav_power_dbm", ...}],
     ... extras: "initial_max_flow_bps", "hop_rates_bps", "worst_margin_db", "caps_hold",
     "p_cap_dbm", "total_power_w", "maxmin_total_power_w", "laplacian", "topology", "objective",
     "mode", "converged", "mission", "frame", "origin"}
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from controller.optim.planner import IterationResult

__all__ = ["add_arguments", "run", "progress_line"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sim`` subcommand's arguments."""
    parser.add_argument("mission", metavar="MISSION.toml", help="mission file (see docs/MISSION_FORMAT.md)")
    parser.add_argument("--out", metavar="FILE", default=None,
                        help="write the result JSON here (default: stdout)")
    from controller.record import viz  # light: rerun itself is imported only when a logger is opened

    viz.add_arguments(parser)


def progress_line(res: "IterationResult") -> str:
    """One line per iteration: iteration, max flow, lambda_2, worst interference margin."""
    margin = "none" if res.worst_margin_db == float("inf") else f"{res.worst_margin_db:.1f} dB"
    return (f"iteration {res.iteration:3d}: max flow {res.max_flow_bps:10.1f} bit/s, "
            f"lambda2 {res.lambda2:.6g}, worst margin {margin}, step {res.step_m:.2f} m")


def run(args: argparse.Namespace) -> int:
    """Plan the mission and write the result; progress on stderr."""
    from controller.core.errors import InputError
    from controller.model.mission import load_mission
    from controller.optim.reuse_planner import make_planner
    from controller.record.report import result_json, write_result

    mission = load_mission(args.mission)
    out_path = Path(args.out) if args.out else None
    if out_path is not None and not out_path.parent.exists():
        raise InputError("--out", args.out, "a file in an existing directory")
    from controller.record import viz

    planner = make_planner(mission)
    logger = viz.logger_from_args(args, mission)

    def progress(r: "IterationResult") -> None:
        print(progress_line(r), file=sys.stderr, flush=True)
        if logger is not None:
            logger.log_iteration(r)

    try:
        results = planner.run(progress=progress)
    finally:
        if logger is not None:
            logger.close()
    last = results[-1]
    converged = planner.converged
    write_result(result_json(mission, results, converged=converged), args.out)
    initial = results[0].max_flow_bps
    print(f"max flow {initial:.1f} -> {last.max_flow_bps:.1f} bit/s in {last.iteration} iterations"
          f"{'' if converged else ' (iteration cap)'}", file=sys.stderr)
    return 0
