"""Pre-flight: from closed links to every vehicle at its initial position, powers written.

One job: the sequence before the first iteration of Algorithm 1:

1. connect every link and wait for each vehicle's HEARTBEAT (a vehicle that stays silent, or a
   link on which another system id answers, is a :class:`LinkError` naming it);
2. request telemetry (ArduCopter streams nothing but HEARTBEAT until asked), wait for a position;
3. GUIDED, arm (retried while ArduCopter's EKF has no position estimate, the autopilot's
   STATUSTEXT reason shown), take off all vehicles concurrently, fly to ``mission.uav_initial_m``;
4. read the power parameters, evaluate the flown placement (iteration 0) and write the planner's
   initial powers.

Positions are mission ENU metres; durations in the mission are vehicle seconds, converted with
:meth:`controller.flight.mission_loop.MissionLoop.wall`.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from controller.core.units import dbm_to_w
from controller.links.base import MAV_AUTOPILOT_ARDUPILOTMEGA, LinkError
from controller.record.report import evaluate_configuration

__all__ = ["FLIGHT_ALLOWANCE_S", "FLIGHT_S_PER_M", "TELEMETRY_RATE_HZ", "Preflight"]

#: Telemetry rate requested from every vehicle, vehicle Hz.
TELEMETRY_RATE_HZ = 10.0
#: Vehicle seconds allowed per metre of flight to the initial positions and per metre of climb,
#: on top of a fixed allowance: ArduCopter's default WPNAV speeds are 5 m/s across, 2.5 m/s up.
FLIGHT_S_PER_M = 1.0
FLIGHT_ALLOWANCE_S = 30.0


class Preflight:
    """The pre-flight sequence of one mission loop ``ml`` (see the module docstring)."""

    def __init__(self, ml: Any) -> None:
        self.ml = ml

    async def request_telemetry(self, sysid: int) -> None:
        await self.ml.backend.request_telemetry(sysid, TELEMETRY_RATE_HZ)

    async def wait_positions(self, sysids: Sequence[int], timeout_wall_s: float) -> None:
        """Wait until every vehicle has reported a position; :class:`LinkError` naming the others."""
        ml = self.ml
        deadline = time.monotonic() + timeout_wall_s
        while True:
            pos, _ = ml.backend.positions(sysids)
            missing = [s for s, p in zip(sysids, pos, strict=True) if not np.all(np.isfinite(p))]
            if not missing:
                return
            if time.monotonic() >= deadline:
                names = ", ".join(ml.backend.describe(s) for s in missing)
                raise LinkError(f"no GLOBAL_POSITION_INT within {timeout_wall_s * ml.time_scale:g} s "
                                f"(vehicle time) after requesting telemetry: {names}")
            await asyncio.sleep(min(0.05, timeout_wall_s / 20))

    async def run(self) -> None:
        ml = self.ml
        b, cfg = ml.backend, ml.cfg
        sysids = list(ml.chain)
        ml.event("phase", phase="connect", links=len(ml.links))
        await b.connect(ml.links)
        ml.event("phase", phase="wait_heartbeat")
        # Finding a vehicle is a link matter (sockets, discovery, the first GCS heartbeat reaching
        # it): the first heartbeat gets heartbeat_timeout_s of wall time, unscaled.
        first_wait = max(cfg.heartbeat_timeout_s, ml.heartbeat_timeout_wall_s)
        idents = await ml.guard.all(sysids, lambda s: b.wait_heartbeat(s, first_wait))
        bad = [i for i in idents.values() if i.autopilot != MAV_AUTOPILOT_ARDUPILOTMEGA]
        if bad:
            raise LinkError(f"{b.describe(bad[0].sysid)}: autopilot is {bad[0].autopilot_name}, expected "
                            "ArduPilot (ArduCopter modes and parameters are used)")
        ml.event("phase", phase="request_telemetry")
        await ml.guard.all(sysids, self.request_telemetry)
        ml.event("phase", phase="guided")
        # GUIDED, like arming, is refused until the EKF has a position estimate: same bound
        await ml.guard.all(sysids, lambda s: b.set_mode(s, "GUIDED", wait_s=ml.wall(cfg.arm_timeout_s)))
        await self.wait_positions(sysids, ml.heartbeat_timeout_wall_s)
        await self.lift(sysids)
        await self.fly_to_initial(sysids)
        read = await ml.guard.all(sysids, lambda s: b.get_param(s, cfg.power_param, cfg.power_param_component))
        ml.power_dbm.update({s: float(v) for s, v in read.items()})
        # iteration 0: the placement as flown, with the powers the vehicles have (measured) and
        # with the planner's optimal powers (the sim result's initial_max_flow_bps)
        measured, _ = b.positions(sysids)
        p_dbm = np.array([ml.power_dbm[s] for s in sysids])
        ml.initial_evaluation = evaluate_configuration(
            ml.mission, measured, np.asarray(dbm_to_w(p_dbm), dtype=float).reshape(-1))
        ml.initial_evaluation["uav_positions_m"] = measured
        ml.initial_evaluation["uav_power_dbm"] = p_dbm
        # Algorithm 1 starts from the optimal powers of the initial placement, as skyrelay sim
        initial = ml.planner.evaluate(measured, iteration=0)
        ml.planner_results.append(initial)
        await ml._write_powers(sysids, measured, initial.uav_power_w)

    async def fly_to_initial(self, sysids: Sequence[int]) -> None:
        """Fly every vehicle to its ``mission.uav_initial_m`` (mission ENU m), bounded in time."""
        ml = self.ml
        b = ml.backend
        ml.event("phase", phase="fly_to_initial")
        index = {s: k for k, s in enumerate(ml.chain)}
        tgt = np.asarray(ml.mission.uav_initial_m, dtype=float)[[index[s] for s in sysids]]
        await b.goto_many(sysids, tgt)
        pos, _ = b.positions(sysids)
        dist = float(np.max(np.linalg.norm(pos - tgt, axis=1)))
        bound = ml.wall(FLIGHT_ALLOWANCE_S + FLIGHT_S_PER_M * dist)
        if not await ml.wait_arrival(sysids, tgt, bound, ml.cfg.arrival_tolerance_m):
            raise LinkError(f"vehicles did not reach their initial positions within "
                            f"{bound * ml.time_scale:.0f} s (vehicle time)")

    async def lift(self, sysids: Sequence[int]) -> None:
        """Arm and take off to ``takeoff_altitude_m``, each vehicle on its own, then wait for the climb.

        Each vehicle takes off as soon as it is armed: ArduCopter disarms a vehicle left armed on
        the ground for ``DISARM_DELAY`` (10 s), which waiting for the slowest vehicle's arming
        could exceed.
        """
        ml = self.ml
        b, cfg, alt = ml.backend, ml.cfg, ml.cfg.takeoff_altitude_m
        ml.event("phase", phase="arm_and_takeoff", altitude_m=alt)
        ground, _ = b.positions(sysids)
        ground_z = {s: float(ground[k, 2]) for k, s in enumerate(sysids)}

        async def arm_and_takeoff(s: int) -> None:
            for attempt in range(3):
                await b.arm(s, ml.wall(cfg.arm_timeout_s))
                ml.airborne = True
                try:
                    await b.takeoff(s, alt)
                    return
                except LinkError as exc:
                    # NAV_TAKEOFF is not idempotent: when its ack is lost the retry is refused as
                    # the vehicle already climbs. A climb in telemetry is the real acceptance.
                    await asyncio.sleep(ml.wall(1.0))
                    tel = b.position(s)
                    if tel is not None and tel.position_m[2] > ground_z[s] + 0.3:
                        ml.event("takeoff_ack_lost", s, error=str(exc))
                        return
                    if b.armed(s) or attempt == 2:
                        raise
                    ml.event("disarmed_before_takeoff", s, error=str(exc))

        await ml.guard.all(sysids, arm_and_takeoff)
        target_z = ground[:, 2] + alt
        deadline = time.monotonic() + ml.wall(FLIGHT_ALLOWANCE_S + FLIGHT_S_PER_M * alt)
        while True:
            pos, _ = b.positions(sysids)
            if np.all(pos[:, 2] >= target_z - max(cfg.arrival_tolerance_m, 0.05 * alt)):
                return
            if time.monotonic() >= deadline:
                low = [b.describe(s) for s, z, t in zip(sysids, pos[:, 2], target_z, strict=True)
                       if not z >= t - 1.0]
                raise LinkError(f"take-off to {alt:g} m not reached: {', '.join(low)}")
            await asyncio.sleep(ml.poll_s)
