"""The end of a flight: the end action, the safe stop, and the result JSON.

One job: whatever way ``MissionLoop.run`` ends, the vehicles are left in a known state. A finished
mission settles, measures the final placement (mission ENU m) and the read-back powers, then
holds, lands or returns (``vehicles.end_action``); an aborted or interrupted one tells every
reachable airborne vehicle to hold (the safe stop), bounded in time.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.units import dbm_to_w
from controller.record.report import evaluate_configuration

__all__ = ["Ending"]


class Ending:
    """The end action, safe stop and result of one mission loop ``ml``."""

    def __init__(self, ml: Any) -> None:
        self.ml = ml

    async def end_action(self, action: str, sysids: Sequence[int]) -> dict[int, Any]:
        ml = self.ml
        b = ml.backend
        fn = {"land": b.land, "rtl": b.rtl, "hold": b.hold}[action]
        return await ml.guard.each(list(sysids), fn)

    async def safe_stop(self, reason: str) -> None:
        """Tell every reachable airborne vehicle to hold (best effort, bounded in time)."""
        ml = self.ml
        if not ml.airborne:
            return
        hb = ml.heartbeat_timeout_wall_s
        targets = [s for s in ml.chain if ml.backend.alive(s, hb)]
        ml.event("safe_stop", action="hold", reason=reason, sysids=targets)
        try:
            await asyncio.wait_for(self.end_action("hold", targets), timeout=max(2.0, 3 * ml.backend.ack_timeout_s))
        except TimeoutError:
            ml.event("safe_stop_timeout", sysids=targets)

    async def finish(self, converged: bool) -> dict[str, Any]:
        ml = self.ml
        b, cfg = ml.backend, ml.cfg
        ml.fleet.check_losses()
        sysids = list(ml.active)
        last = ml.iterations[-1] if ml.iterations else None
        if last is not None:
            # the last setpoints went out one period ago at most: give the vehicles time to settle
            index = {s: i for i, s in enumerate(last.sysids)}
            keep = [s for s in sysids if s in index]
            final_sp = np.array([last.setpoint_m[index[s]] for s in keep]).reshape(-1, 3)
            await ml.wait_arrival(keep, final_sp, ml.wall(2 * cfg.control_period_s),
                                     0.5 * cfg.arrival_tolerance_m)
        read = ml.fleet.split_failures(await ml.guard.each(
            sysids, lambda s: b.get_param(s, cfg.power_param, cfg.power_param_component)))
        sysids = [s for s in sysids if s in read]
        measured, _ = b.positions(sysids)
        readback_dbm = np.array([float(read[s]) for s in sysids])
        evaluation = evaluate_configuration(ml.mission, measured,
                                            np.asarray(dbm_to_w(readback_dbm), dtype=float).reshape(-1))
        ml.event("phase", phase="end_action", action=cfg.end_action)
        ends = await self.end_action(cfg.end_action, sysids)
        for s, r in ends.items():
            if isinstance(r, BaseException):
                ml.event("end_action_failed", s, error=str(r))
        return self.result_json(converged, sysids, measured, readback_dbm, evaluation)

    def result_json(self, converged: bool, sysids: Sequence[int], measured_m: NDArray[np.float64],
                    readback_dbm: NDArray[np.float64], evaluation: dict[str, Any]) -> dict[str, Any]:
        """The ``skyrelay sim`` result shape plus what was measured on the vehicles.

        ``max_flow_bps`` (and ``hop_rates_bps``, ``worst_margin_db``, ``caps_hold``) are computed
        from the measured final positions and the read-back powers; ``planned_max_flow_bps`` is
        the planner's own figure for its last targets.
        """
        ml = self.ml
        from controller.record.report import result_json as sim_result_json

        out = sim_result_json(ml.mission, ml.planner_results, converged=converged)
        last = ml.iterations[-1] if ml.iterations else None
        out.update({
            "planned_max_flow_bps": out.get("max_flow_bps"),
            "max_flow_bps": evaluation["max_flow_bps"],
            "hop_rates_bps": evaluation["hop_rates_bps"],
            "worst_margin_db": evaluation["worst_margin_db"],
            "si_interference_dbm": evaluation["si_interference_dbm"],
            "caps_hold": evaluation["caps_hold"],
            "min_separation_m": evaluation["min_separation_m"],
            "sysids": list(sysids),
            "initial_measured": ml.initial_evaluation,
            "measured_uav_positions_m": measured_m,
            "final_setpoints_m": [last.setpoint_m[list(last.sysids).index(s)] if s in last.sysids else None
                                  for s in sysids] if last is not None else [],
            "readback_uav_power_dbm": readback_dbm,
            "lost_sysids": sorted(ml.lost),
            "events": ml.events,
            "backend": ml.backend.name,
            "time_scale": ml.time_scale,
            "iterations_flown": len(ml.iterations),
            "mission_time_s": ml.mission_time_s(),
        })
        return out
