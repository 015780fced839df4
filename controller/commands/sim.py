"""``skyrelay sim MISSION.toml [--out result.json] [--rrd FILE] [--spawn]``: Algorithm 1 on the model alone.

One job: run :class:`controller.planner.Planner` from the mission's initial placement to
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
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

if TYPE_CHECKING:
    from controller.mission import Mission
    from controller.planner import IterationResult

__all__ = ["add_arguments", "run", "result_json", "progress_line", "write_result"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``sim`` subcommand's arguments."""
    parser.add_argument("mission", metavar="MISSION.toml", help="mission file (see docs/MISSION_FORMAT.md)")
    parser.add_argument("--out", metavar="FILE", default=None,
                        help="write the result JSON here (default: stdout)")
    from controller import viz  # light: rerun itself is imported only when a logger is opened

    viz.add_arguments(parser)


def progress_line(res: "IterationResult") -> str:
    """One line per iteration: iteration, max flow, lambda_2, worst interference margin."""
    margin = "none" if res.worst_margin_db == float("inf") else f"{res.worst_margin_db:.1f} dB"
    return (f"iteration {res.iteration:3d}: max flow {res.max_flow_bps:10.1f} bit/s, "
            f"lambda2 {res.lambda2:.6g}, worst margin {margin}, step {res.step_m:.2f} m")


def result_json(mission: "Mission", results: Sequence["IterationResult"], converged: bool) -> dict[str, Any]:
    """The ``skyrelay sim`` result of a planner run (JSON-ready: lists, ``null`` for inf/NaN).

    Parameters
    ----------
    mission:
        The mission that was planned (positions mission ENU m).
    results:
        The planner's iterations in order; an iteration-0 entry (the initial placement, as
        :meth:`Planner.run` returns) is used for ``initial_max_flow_bps`` when present.
    converged:
        Whether the stopping rule fired (rather than the iteration cap).
    """
    import numpy as np

    from controller.planner import json_array, json_float

    inter = mission.interference
    last = results[-1] if results else None
    initial = results[0] if results and results[0].iteration == 0 else None
    out: dict[str, Any] = {
        "mission": mission.name,
        "frame": "mission ENU metres about the origin",
        "origin": {"lat_deg": mission.origin.lat_deg, "lon_deg": mission.origin.lon_deg,
                   "alt_m": mission.origin.alt_m},
        "bs": json_array(mission.bs_m),
        "ue": json_array(mission.ue_m),
        "si": json_array(np.asarray(inter.si_m).reshape(-1, 3)),
        "si_power_dbm": json_array(inter.si_power_dbm),
        "i_th_dbm": json_array(inter.i_th_dbm),
        "initial_uav_positions_m": json_array(mission.uav_initial_m),
        "topology": mission.graph.topology,
        "laplacian": mission.graph.laplacian,
        "objective": mission.planner.objective,
        "mode": mission.planner.mode,
        "iterations": int(last.iteration) if last is not None else 0,
        "converged": bool(converged),
        "initial_max_flow_bps": json_float(initial.max_flow_bps) if initial is not None else None,
    }
    if last is not None:
        entry = last.to_json()
        i_th_w = np.asarray(inter.i_th_w, dtype=float)
        worst_w = last.interference_w.max(axis=0) if last.interference_w.size else np.zeros(0)
        out.update({
            "uav_positions_m": entry["uav_positions_m"],
            "uav_power_dbm": entry["uav_power_dbm"],
            "max_flow_bps": entry["max_flow_bps"],
            "lambda2": entry["lambda2"],
            "interference_dbm": entry["interference_dbm"],
            "hop_rates_bps": entry["hop_rates_bps"],
            "worst_margin_db": entry["worst_margin_db"],
            "caps_hold": bool(np.all(worst_w <= i_th_w * (1.0 + 1e-9))),
            "p_cap_dbm": entry["p_cap_dbm"],
            "total_power_w": entry["total_power_w"],
            "maxmin_total_power_w": entry["maxmin_total_power_w"],
        })
    out["history"] = [r.to_json() for r in results]
    return out


def write_result(doc: dict[str, Any], out: str | None) -> None:
    """Write a JSON-ready result to the ``--out`` file ``out``, or to stdout when ``out`` is ``None``.

    ``allow_nan=False``: a stray inf or NaN is a bug to surface, not invalid JSON to hand on.
    """
    from controller.errors import InputError

    text = json.dumps(doc, indent=1, allow_nan=False)
    if out is None:
        print(text)
        return
    try:
        Path(out).write_text(text + "\n", encoding="utf-8")
    except OSError as exc:
        raise InputError("--out", out, f"a writable file ({exc.strerror or exc.__class__.__name__})") from None


def run(args: argparse.Namespace) -> int:
    """Plan the mission and write the result; progress on stderr."""
    from controller.errors import InputError
    from controller.mission import load_mission
    from controller.planner import Planner

    mission = load_mission(args.mission)
    out_path = Path(args.out) if args.out else None
    if out_path is not None and not out_path.parent.exists():
        raise InputError("--out", args.out, "a file in an existing directory")
    from controller import viz

    planner = Planner(mission)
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
