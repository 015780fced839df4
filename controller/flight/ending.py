"""The end of a flight: the end action, the safe stop, and the result JSON.

One job: whatever way ``MissionLoop.run`` ends, the vehicles are left in a known state. A finished
mission settles, measures the final placement (mission ENU m) and the read-back powers, then
holds, lands or returns (``vehicles.end_action``) every vehicle still in the chain; a vehicle whose
final read failed is left out of the measurement, never out of the end action. An aborted or
interrupted one (any exception, any signal) gets the safe stop on every vehicle this controller
armed or took over: disarm on the ground, hold in the air, nothing in LAND or RTL (the autopilot is
bringing it down), nothing for a vehicle that left the chain (a pilot or failsafe has it).
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.units import dbm_to_w
from controller.flight.guard import VehicleLost
from controller.links.base import LinkError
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
        """Leave every vehicle this controller armed or took over in a safe state (best effort,
        bounded in time): on the ground disarm, in the air hold (GUIDED at its position), in LAND or
        RTL leave it alone (the autopilot is already bringing it down or home)."""
        ml = self.ml
        b = ml.backend
        hb = ml.heartbeat_timeout_wall_s
        ours = [s for s in ml.chain if s in ml.controlled or s in ml.arming]
        targets = [s for s in ours if s not in ml.fleet.left and b.alive(s, hb)]
        if not targets:
            return
        actions = {s: self.stop_action(s) for s in targets}
        ml.event("safe_stop", reason=reason, actions={str(s): a for s, a in actions.items()},
                 sysids=[s for s in targets if actions[s] != "none"])

        async def stop(s: int) -> None:
            if actions[s] == "disarm":
                try:
                    await b.disarm(s)
                    return
                except LinkError as exc:  # refused: it flies after all
                    actions[s] = "hold"
                    ml.event("disarm_refused", s, error=str(exc))
            if actions[s] == "hold":
                await b.hold(s)

        try:
            results = await asyncio.wait_for(ml.guard.each(targets, stop),
                                             timeout=max(2.0, 3 * b.ack_timeout_s))
        except asyncio.TimeoutError:
            ml.event("safe_stop_timeout", sysids=targets)
            return
        for s, r in results.items():
            if isinstance(r, BaseException):
                ml.event("safe_stop_failed", s, action=actions[s], error=str(r))

    def stop_action(self, sysid: int) -> str:
        """``"disarm"`` (on the ground), ``"hold"`` (flying, or in doubt), ``"none"`` (disarmed, or in
        LAND or RTL: never override the autopilot bringing it down).

        The HEARTBEAT's armed flag lags an accepted arm command by up to a second: a vehicle whose
        arming was acknowledged counts as armed, and one whose arm command went out unanswered gets
        a disarm (accepted by a disarmed ArduCopter, refused by a flying one, which is then held).
        """
        ml = self.ml
        b = ml.backend
        armed = b.armed(sysid) or sysid in ml.controlled
        if not armed:
            return "disarm" if sysid in ml.arming else "none"
        if b.armed(sysid) and b.mode_name(sysid) in ("LAND", "RTL"):
            return "none"
        # disarm only when surely on the ground; hold whenever in doubt (a hold is safe in the air)
        return "disarm" if ml.preflight.on_ground(sysid) else "hold"
