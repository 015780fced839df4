"""``skyrelay sim MISSION.toml [--out result.json] [--rrd FILE] [--spawn]``: Algorithm 1 on the model alone.

One job: run :class:`controller.optim.planner.Planner` from the mission's initial placement to
convergence, print one progress line per iteration on stderr (iteration, max flow, lambda_2, worst
interference margin) and write the result JSON (to ``--out``, or to stdout without it).

The JSON document (positions in the mission ENU frame, metres; ``inf`` thresholds as ``null``)
is :func:`controller.record.report.result_json`'s; its keys are listed in that module's docstring.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from controller.optim.planner import IterationResult

__all__ = ["add_arguments", "progress_line", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sim`` subcommand's arguments."""
    parser.add_argument("mission", metavar="MISSION.toml", help="mission file (see docs/MISSION_FORMAT.md)")
    parser.add_argument("--out", metavar="FILE", default=None,
                        help="write the result JSON here (default: stdout)")
    from controller.record import viz  # light: rerun itself is imported only when a logger is opened

    viz.add_arguments(parser)


def progress_line(res: IterationResult) -> str:
    """One line per iteration: iteration, max flow, lambda_2, worst interference margin."""
    margin = "none" if res.worst_margin_db == float("inf") else f"{res.worst_margin_db:.1f} dB"
    return (f"iteration {res.iteration:3d}: max flow {res.max_flow_bps:10.1f} bit/s, "
            f"lambda2 {res.lambda2:.6g}, worst margin {margin}, step {res.step_m:.2f} m")


def run(args: argparse.Namespace) -> int:
    """Plan the mission and write the result; progress on stderr."""
    from controller.commands.checks import check_outputs, in_mission_terms
    from controller.core.errors import InputError
    from controller.model.mission import load_mission
    from controller.optim.planner import Planner
    from controller.record.report import result_json, write_result

    mission = load_mission(args.mission)
    check_outputs({"--out": args.out, "--rrd": getattr(args, "rrd", None)}, [args.mission])
    from controller.record import viz

    try:
        planner = Planner(mission)
    except InputError as err:
        raise in_mission_terms(err, mission.source) from None
    logger = viz.logger_from_args(args, mission)

    def progress(r: IterationResult) -> None:
        print(progress_line(r), file=sys.stderr, flush=True)
        if logger is not None:
            logger.log_iteration(r)

    try:
        results = planner.run(progress=progress)
    except InputError as err:
        raise in_mission_terms(err, mission.source) from None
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
