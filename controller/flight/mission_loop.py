"""Fly a relay mission over MAVLink: the pre-flight sequence and the closed control loop.

One job: drive every vehicle of a mission through a :class:`~controller.links.base.LinkBackend`
on one asyncio event loop, closing the loop of Algorithm 1 on telemetry.

Sequence (:meth:`MissionLoop.run`):

1. connect every link and wait for each vehicle's HEARTBEAT (a vehicle that stays silent, or a
   link on which another system id answers, is a :class:`LinkError` naming it);
2. request telemetry (ArduCopter streams nothing but HEARTBEAT until asked), wait for a position;
3. GUIDED, arm (retried while ArduCopter's EKF has no position estimate, the autopilot's
   STATUSTEXT reason shown), take off all vehicles concurrently, fly to ``mission.uav_initial_m``;
4. per iteration: read positions from telemetry (never from the plan), run
   ``planner.step(measured_m, current_p_w)``, clip each target with
   :func:`controller.optim.safety.clip_setpoint` (clips logged as events), send the setpoints, write the
   power parameter where it changed by more than ``power_deadband_db`` (confirmed by read-back),
   and wait until every vehicle is within ``arrival_tolerance_m`` of its setpoint or the control
   period has passed;
5. stop at convergence (a change of max flow below ``planner.epsilon_bps``) or the iteration cap,
   settle, measure, read the powers back, then hold, land or RTL (``vehicles.end_action``).

Every per-vehicle operation is issued for all vehicles at once (:func:`asyncio.gather`) and is
guarded by the vehicle's heartbeat: a vehicle silent for ``heartbeat_timeout_s`` has its
operations cancelled, is marked lost and, under ``loss_policy = "replan"``, the chain is
re-planned with the survivors (the planner takes a chain of any length); under ``"abort"`` the
mission stops with :class:`MissionAbort`. A lost vehicle whose heartbeat returns is re-attached in
the background (telemetry re-requested, GUIDED, armed and lifted again if it restarted on the
ground) and rejoins at its chain position. Cancellation (Ctrl-C, SIGTERM) tells every airborne
vehicle to hold before it propagates.

Timing: mission durations (``control_period_s``, ``heartbeat_timeout_s``, ``arm_timeout_s`` and
the flight waits) are vehicle seconds. They become wall seconds by dividing by ``time_scale``,
which is the mock's speedup for the embedded mock and 1 for real links, so a mission file means
the same flight at any speedup. ``ack_timeout_s`` is a property of the link (a round trip), not of
the vehicle, and stays in wall seconds; the heartbeat timeout is never shorter than
:data:`HEARTBEAT_TIMEOUT_FLOOR_S` wall seconds.

Observers (:class:`MissionObserver`) receive the start, every event, every iteration and the
result; the flight log, the progress lines and the rerun visual log are observers, and an
observer that raises is reported once and then ignored, never crashing the flight.

Positions are mission ENU metres throughout; powers are W inside, dBm in the power parameter.
"""

from __future__ import annotations

import asyncio
import bisect
import math
import re
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from controller.core.units import dbm_to_w, w_to_dbm
from controller.flight.cap_watch import CapWatch
from controller.flight.observers import IterationRecord, MissionObserver
from controller.flight.power_policy import DEFAULT_ACCEL_M_S2, PowerPolicy, SpeedEstimate, stopping_distance_m
from controller.links.base import MAV_AUTOPILOT_ARDUPILOTMEGA, LinkBackend, LinkError, LinkEvent, MissionAbort
from controller.model.mission import Mission, VehicleLink
from controller.record.report import evaluate_configuration

__all__ = [
    "MissionLoop",
    "VehicleLost",
]

T = TypeVar("T")

#: Telemetry rate requested from every vehicle, vehicle Hz.
TELEMETRY_RATE_HZ = 10.0
#: Shortest wall time without a HEARTBEAT that counts as a loss. At a high mock speedup the
#: mission's heartbeat timeout shrinks to a fraction of a second, shorter than the pauses of an
#: in-process mock sharing the interpreter with a planner step; link silence is a wall-time matter.
HEARTBEAT_TIMEOUT_FLOOR_S = 1.0
#: A vehicle that has not arrived gets its setpoint again after this many vehicle seconds.
_RESEND_PERIOD_S = 0.5
#: Arrival polls per control period (the wait's resolution).
_POLLS_PER_PERIOD = 40
#: Vehicle seconds allowed per metre of flight to the initial positions and per metre of climb,
#: on top of a fixed allowance: 1 s/m is 1 m/s, well below ArduCopter's default WPNAV speeds
#: (WPNAV_SPEED 1000 cm/s = 10 m/s across, WPNAV_SPEED_UP 250 cm/s = 2.5 m/s up).
_FLIGHT_S_PER_M = 1.0
_FLIGHT_ALLOWANCE_S = 30.0


class VehicleLost(Exception):
    """A vehicle's heartbeat stopped while an operation on it was in flight."""

    def __init__(self, sysid: int) -> None:
        super().__init__(f"vehicle {sysid} lost")
        self.sysid = sysid


# ----------------------------------------------------------------------------------------------
# The loop
# ----------------------------------------------------------------------------------------------


class MissionLoop:
    """Fly ``mission`` through ``backend``; see the module docstring for the sequence.

    Parameters
    ----------
    mission:
        The validated mission (positions mission ENU m).
    backend:
        A not yet connected link backend; its ``on_event`` is taken over by the loop.
    links:
        One link per vehicle (URL and expected system id), in any order.
    time_scale:
        Vehicle seconds per wall second: the embedded mock's speedup, 1 for real vehicles.
    observers:
        Receive start, events, iterations and the result.
    planner:
        The planner to use; ``controller.optim.planner.Planner(mission)`` by default.
    max_iterations:
        Iteration cap; ``mission.planner.max_iterations`` by default.
    """

    def __init__(self, mission: Mission, backend: LinkBackend, links: Sequence[VehicleLink], *,
                 time_scale: float = 1.0, observers: Sequence[MissionObserver] = (),
                 planner: Any = None, max_iterations: int | None = None) -> None:
        if not time_scale > 0:
            raise ValueError("time_scale must be > 0")
        self.mission = mission
        self.cfg = mission.vehicles
        self.backend = backend
        self.links = list(links)
        self.time_scale = float(time_scale)
        self.observers = list(observers)
        self._broken_observers: set[int] = set()
        #: the first other ground station a link reported (vehicles.other_gcs decides what follows)
        self._other_gcs: LinkEvent | None = None
        if planner is None:
            from controller.optim.planner import Planner

            planner = Planner(mission)
        self.planner = planner
        self.max_iterations = int(max_iterations or mission.planner.max_iterations)
        self.chain: tuple[int, ...] = tuple(mission.uav_sysids)
        self.active: list[int] = list(self.chain)
        self.lost: set[int] = set()
        self.ready_to_rejoin: set[int] = set()
        self._reattach_tasks: dict[int, asyncio.Task] = {}
        self._reattach_failed_at: dict[int, float] = {}
        self.power_dbm: dict[int, float] = {}
        self.events: list[dict[str, Any]] = []
        self.iterations: list[IterationRecord] = []
        self.initial_evaluation: dict[str, Any] | None = None
        self.planner_results: list[Any] = []
        self._inflight: dict[int, set[asyncio.Task]] = {}
        self._airborne = False
        self._t0 = time.monotonic()
        self._iteration_events: list[dict[str, Any]] = []
        #: the interference caps on the whole path: the power-write policy and the telemetry check
        self.power = PowerPolicy(mission)
        self.cap_watch = CapWatch(mission)
        self.ground_m: dict[int, NDArray[np.float64]] = {}
        self._legs: dict[int, tuple[NDArray[np.float64], NDArray[np.float64], float]] = {}
        self._speed = SpeedEstimate()
        self._accel_m_s2: dict[int, float] = {}
        self._write_s = 0.0
        self._power_log: dict[int, list[tuple[float, float]]] = {}
        backend.on_event = self._on_link_event

    # ------------------------------------------------------------------ time
    def wall(self, vehicle_s: float) -> float:
        """Vehicle seconds to wall seconds."""
        return vehicle_s / self.time_scale

    def mission_time_s(self) -> float:
        """Vehicle seconds since the loop started."""
        return (time.monotonic() - self._t0) * self.time_scale

    @property
    def heartbeat_timeout_wall_s(self) -> float:
        """``heartbeat_timeout_s`` in wall seconds; at a speedup never below
        :data:`HEARTBEAT_TIMEOUT_FLOOR_S` (nor below the setting itself, whichever is less)."""
        hb = self.cfg.heartbeat_timeout_s
        return max(self.wall(hb), min(HEARTBEAT_TIMEOUT_FLOOR_S, hb))

    # ------------------------------------------------------------------ events and observers
    def _notify(self, hook: str, *args: Any) -> None:
        for k, obs in enumerate(self.observers):
            if k in self._broken_observers:
                continue
            try:
                getattr(obs, hook)(*args)
            except Exception as exc:  # noqa: BLE001 - reported as an observer_error event
                # a visual or log observer must never bring the flight down
                self._broken_observers.add(k)
                self.event("observer_error", observer=type(obs).__name__, error=f"{type(exc).__name__}: {exc}")

    def event(self, kind: str, sysid: int | None = None, **detail: Any) -> None:
        """Record an event (and pass it to the observers)."""
        ev: dict[str, Any] = {"kind": kind, "mission_time_s": round(self.mission_time_s(), 3)}
        if sysid is not None:
            ev["sysid"] = sysid
        ev.update(detail)
        self.events.append(ev)
        self._iteration_events.append(ev)
        self._notify("on_event", ev)

    def _on_link_event(self, ev: LinkEvent) -> None:
        if ev.kind == "other_gcs" and self._other_gcs is None:
            self._other_gcs = ev
        self.event(ev.kind, ev.sysid, **dict(ev.detail), **(
            {"policy": self.cfg.other_gcs} if ev.kind == "other_gcs" else {}))

    # ------------------------------------------------------------------ guarded concurrency
    async def _guarded(self, sysid: int, op: Awaitable[T]) -> T:
        """Run one vehicle's operation; cancelled with :class:`VehicleLost` when its heartbeat stops."""
        task = asyncio.ensure_future(op)
        self._inflight.setdefault(sysid, set()).add(task)
        try:
            return await task
        except asyncio.CancelledError:
            current = asyncio.current_task()
            if task.cancelled() and not (current is not None and current.cancelling()):
                raise VehicleLost(sysid) from None
            raise
        finally:
            self._inflight[sysid].discard(task)

    async def _watchdog(self) -> None:
        """Cancel the in-flight operations of any vehicle whose heartbeat has stopped."""
        period = max(0.01, min(0.25, self.heartbeat_timeout_wall_s / 4))
        while True:
            await asyncio.sleep(period)
            for sysid, tasks in self._inflight.items():
                if tasks and not self.backend.alive(sysid, self.heartbeat_timeout_wall_s):
                    for t in list(tasks):
                        t.cancel()

    async def _each(self, sysids: Sequence[int], fn: Callable[[int], Awaitable[T]]
                    ) -> dict[int, T | BaseException]:
        """``fn(sysid)`` for every vehicle at once; exceptions are returned, not raised."""
        results = await asyncio.gather(*(self._guarded(s, fn(s)) for s in sysids), return_exceptions=True)
        return dict(zip(sysids, results, strict=True))

    @staticmethod
    def _raise_first(results: dict[int, Any]) -> None:
        errors = [r for r in results.values() if isinstance(r, BaseException)]
        if not errors:
            return
        for err in errors:
            if not isinstance(err, (LinkError, VehicleLost)):
                raise err
        if len(errors) == 1:
            raise LinkError(str(errors[0]))
        # one line even for a swarm: the first few reasons, then a count
        text = "; ".join(str(e) for e in errors[:3])
        more = f"; and {len(errors) - 3} more" if len(errors) > 3 else ""
        raise LinkError(f"{len(errors)} vehicles failed: {text}{more}")

    async def _all(self, sysids: Sequence[int], fn: Callable[[int], Awaitable[T]]) -> dict[int, T]:
        """``fn(sysid)`` for every vehicle at once; any failure is a :class:`LinkError` naming them."""
        results = await self._each(sysids, fn)
        self._raise_first(results)
        return results  # type: ignore[return-value]

    # ------------------------------------------------------------------ waits
    async def _wait_positions(self, sysids: Sequence[int], timeout_wall_s: float) -> None:
        deadline = time.monotonic() + timeout_wall_s
        while True:
            pos, _ = self.backend.positions(sysids)
            missing = [s for s, p in zip(sysids, pos, strict=True) if not np.all(np.isfinite(p))]
            if not missing:
                return
            if time.monotonic() >= deadline:
                names = ", ".join(self.backend.describe(s) for s in missing)
                raise LinkError(f"no GLOBAL_POSITION_INT within {timeout_wall_s * self.time_scale:g} s "
                                f"(vehicle time) after requesting telemetry: {names}")
            await asyncio.sleep(min(0.05, timeout_wall_s / 20))

    async def _wait_arrival(self, sysids: Sequence[int], targets_m: NDArray[np.float64],
                            timeout_wall_s: float, tolerance_m: float,
                            on_poll: Callable[[NDArray[np.float64]], None] | None = None) -> bool:
        """Wait until every live vehicle is within ``tolerance_m`` of its target (mission ENU m).

        Setpoints are fire-and-forget, so a vehicle not there yet gets its setpoint again every
        :data:`_RESEND_PERIOD_S` vehicle seconds (a lost packet costs a resend period, not the
        mission; GUIDED keeps the last target, so a repeat changes nothing).
        """
        start = time.monotonic()
        deadline = start + timeout_wall_s
        poll = max(0.002, min(0.05, self.wall(self.cfg.control_period_s) / _POLLS_PER_PERIOD))
        resend_wall = self.wall(_RESEND_PERIOD_S)
        next_resend = start + resend_wall
        hb = self.heartbeat_timeout_wall_s
        while True:
            pos, _ = self.backend.positions(sysids)
            if on_poll is not None:
                on_poll(pos)
            dist = np.linalg.norm(pos - targets_m, axis=1)
            live = np.array([self.backend.alive(s, hb) for s in sysids], dtype=bool)
            there = dist <= tolerance_m
            if np.all(there | ~live):
                return True
            now = time.monotonic()
            if now >= deadline:
                return False
            if now >= next_resend:
                next_resend = now + resend_wall
                late = np.flatnonzero(~there & live)
                await self.backend.goto_many([sysids[k] for k in late.tolist()], targets_m[late])
            await asyncio.sleep(poll)

    # ------------------------------------------------------------------ pre-flight
    async def _preflight(self) -> None:
        b, cfg = self.backend, self.cfg
        sysids = list(self.chain)
        self.event("phase", phase="connect", links=len(self.links))
        await b.connect(self.links)
        self.event("phase", phase="wait_heartbeat")
        # Finding a vehicle is a link matter (sockets, discovery, the first GCS heartbeat reaching
        # it): the first heartbeat gets heartbeat_timeout_s of wall time, unscaled.
        first_wait = max(cfg.heartbeat_timeout_s, self.heartbeat_timeout_wall_s)
        idents = await self._all(sysids, lambda s: b.wait_heartbeat(s, first_wait))
        bad = [i for i in idents.values() if i.autopilot != MAV_AUTOPILOT_ARDUPILOTMEGA]
        if bad:
            raise LinkError(f"{b.describe(bad[0].sysid)}: autopilot is {bad[0].autopilot_name}, expected "
                            "ArduPilot (ArduCopter modes and parameters are used)")
        # the radio is on from boot: its lowest setting before anything else (power_policy)
        await self._write_lowest_power(sysids, strict=True)
        self.event("phase", phase="request_telemetry")
        await self._all(sysids, lambda s: b.request_telemetry(s, TELEMETRY_RATE_HZ))
        self.event("phase", phase="guided")
        # GUIDED, like arming, is refused until the EKF has a position estimate: same bound
        await self._all(sysids, lambda s: b.set_mode(s, "GUIDED", wait_s=self.wall(cfg.arm_timeout_s)))
        await self._wait_positions(sysids, self.heartbeat_timeout_wall_s)
        tgt = np.asarray(self.mission.uav_initial_m, dtype=float)  # chain order, as sysids
        await self._write_path_powers(sysids, tgt)
        self._watch("ground", sysids)
        await self._lift(sysids)
        self.event("phase", phase="fly_to_initial")
        pos, _ = b.positions(sysids)
        for k, s in enumerate(sysids):
            self._legs[s] = (pos[k].copy(), tgt[k].copy(), 0.0)
        await b.goto_many(sysids, tgt)
        dist = float(np.max(np.linalg.norm(pos - tgt, axis=1)))
        bound = self.wall(_FLIGHT_ALLOWANCE_S + _FLIGHT_S_PER_M * dist)
        if not await self._wait_arrival(sysids, tgt, bound, cfg.arrival_tolerance_m,
                                        on_poll=lambda p: self._watch("transit", sysids, p)):
            raise LinkError(f"vehicles did not reach their initial positions within "
                            f"{bound * self.time_scale:.0f} s (vehicle time)")
        read = await self._all(sysids, lambda s: b.get_param(s, cfg.power_param, cfg.power_param_component))
        self.power_dbm.update({s: float(v) for s, v in read.items()})
        for s in read:
            self._note_power(s)
        # iteration 0: the placement as flown, with the powers the vehicles have (measured) and
        # with the planner's optimal powers (the sim result's initial_max_flow_bps)
        measured, _ = b.positions(sysids)
        p_dbm = np.array([self.power_dbm[s] for s in sysids])
        self.initial_evaluation = evaluate_configuration(
            self.mission, measured, np.asarray(dbm_to_w(p_dbm), dtype=float).reshape(-1))
        self.initial_evaluation["uav_positions_m"] = measured
        self.initial_evaluation["uav_power_dbm"] = p_dbm
        # Algorithm 1 starts from the optimal powers of the initial placement, as skyrelay sim
        initial = self.planner.evaluate(measured, iteration=0)
        self.planner_results.append(initial)
        await self._write_powers(sysids, measured, initial.uav_power_w)

    async def _lift(self, sysids: Sequence[int]) -> None:
        """Arm and take off to ``takeoff_altitude_m``, each vehicle on its own, then wait for the climb.

        Each vehicle takes off as soon as it is armed: ArduCopter disarms a vehicle left armed on
        the ground for ``DISARM_DELAY`` (10 s), which waiting for the slowest vehicle's arming
        could exceed.
        """
        b, cfg, alt = self.backend, self.cfg, self.cfg.takeoff_altitude_m
        self.event("phase", phase="arm_and_takeoff", altitude_m=alt)
        ground, _ = b.positions(sysids)
        ground_z = {s: float(ground[k, 2]) for k, s in enumerate(sysids)}
        for k, s in enumerate(sysids):
            top = ground[k].copy()
            top[2] += alt
            self._legs[s] = (ground[k].copy(), top, 0.0)

        async def arm_and_takeoff(s: int) -> None:
            for attempt in range(3):
                await b.arm(s, self.wall(cfg.arm_timeout_s))
                self._airborne = True
                try:
                    await b.takeoff(s, alt)
                    return
                except LinkError as exc:
                    # NAV_TAKEOFF is not idempotent: when its ack is lost the retry is refused as
                    # the vehicle already climbs. A climb in telemetry is the real acceptance.
                    await asyncio.sleep(self.wall(1.0))
                    tel = b.position(s)
                    if tel is not None and tel.position_m[2] > ground_z[s] + 0.3:
                        self.event("takeoff_ack_lost", s, error=str(exc))
                        return
                    if b.armed(s) or attempt == 2:
                        raise
                    self.event("disarmed_before_takeoff", s, error=str(exc))

        await self._all(sysids, arm_and_takeoff)
        target_z = ground[:, 2] + alt
        deadline = time.monotonic() + self.wall(_FLIGHT_ALLOWANCE_S + _FLIGHT_S_PER_M * alt)
        poll = max(0.002, min(0.05, self.wall(self.cfg.control_period_s) / _POLLS_PER_PERIOD))
        while True:
            pos, _ = b.positions(sysids)
            self._watch("takeoff", sysids, pos)
            if np.all(pos[:, 2] >= target_z - max(self.cfg.arrival_tolerance_m, 0.05 * alt)):
                return
            if time.monotonic() >= deadline:
                low = [b.describe(s) for s, z, t in zip(sysids, pos[:, 2], target_z, strict=True) if not z >= t - 1.0]
                raise LinkError(f"take-off to {alt:g} m not reached: {', '.join(low)}")
            await asyncio.sleep(poll)

    # ------------------------------------------------------------------ losses and re-attachment
    def _check_losses(self) -> None:
        if self._other_gcs is not None and self.cfg.other_gcs == "abort":
            other = self._other_gcs.detail.get("other_sysid")
            raise MissionAbort(f"{self.backend.describe(self._other_gcs.sysid)}: another ground station "
                               f"(system id {other}) is commanding the vehicles and vehicles.other_gcs is \"abort\"")
        hb = self.heartbeat_timeout_wall_s
        newly = [s for s in self.active if not self.backend.alive(s, hb)]
        for s in newly:
            self._mark_lost(s)

    def _mark_lost(self, sysid: int) -> None:
        if sysid in self.lost:
            return
        self.lost.add(sysid)
        self.ready_to_rejoin.discard(sysid)
        if sysid in self.active:
            self.active.remove(sysid)
        self.event("vehicle_lost", sysid, heartbeat_age_s=round(self.backend.heartbeat_age(sysid) * self.time_scale, 3),
                   policy=self.cfg.loss_policy)
        if self.cfg.loss_policy == "abort":
            raise MissionAbort(f"{self.backend.describe(sysid)}: heartbeat lost for more than "
                               f"{self.cfg.heartbeat_timeout_s:g} s and vehicles.loss_policy is \"abort\"")
        if not self.active:
            raise MissionAbort("every vehicle is lost")
        self.event("replan", chain=list(self.active), reason=f"vehicle {sysid} lost")

    def _start_reattach(self) -> None:
        hb = self.heartbeat_timeout_wall_s
        now = time.monotonic()
        for s in sorted(self.lost):
            if s in self._reattach_tasks or s in self.ready_to_rejoin:
                continue
            if not self.backend.alive(s, hb):
                continue
            if now - self._reattach_failed_at.get(s, -math.inf) < 5 * self.wall(self.cfg.control_period_s):
                continue
            self.event("vehicle_back", s)
            self._reattach_tasks[s] = asyncio.create_task(self._reattach(s))

    async def _reattach(self, sysid: int) -> None:
        b, cfg = self.backend, self.cfg
        try:
            async def sequence() -> None:
                await b.request_telemetry(sysid, TELEMETRY_RATE_HZ)
                await b.set_mode(sysid, "GUIDED", wait_s=self.wall(cfg.arm_timeout_s))
                await self._wait_positions([sysid], self.heartbeat_timeout_wall_s)
                if not b.armed(sysid):
                    # it restarted on the ground, its radio at the boot default: the lowest setting,
                    # then the power that keeps the caps on the climb, then arm and lift it again
                    await self._write_lowest_power([sysid], strict=True)
                    here, _ = b.positions([sysid])
                    top = here.copy()
                    top[0, 2] += cfg.takeoff_altitude_m
                    await self._write_path_powers([sysid], top)
                    await self._lift([sysid])
                self.power_dbm[sysid] = float(await b.get_param(sysid, cfg.power_param,
                                                                cfg.power_param_component))
                self._note_power(sysid)

            await self._guarded(sysid, sequence())
            self.ready_to_rejoin.add(sysid)
        except (LinkError, VehicleLost) as exc:
            self._reattach_failed_at[sysid] = time.monotonic()
            self.event("reattach_failed", sysid, error=str(exc))
        finally:
            self._reattach_tasks.pop(sysid, None)

    def _rejoin(self) -> None:
        if not self.ready_to_rejoin:
            return
        back = sorted(self.ready_to_rejoin)
        self.ready_to_rejoin.clear()
        self.lost.difference_update(back)
        self.active = [s for s in self.chain if s in set(self.active) | set(back)]
        for s in back:
            self.event("rejoined", s, chain_position=self.chain.index(s))
        self.event("replan", chain=list(self.active), reason=f"vehicles {back} rejoined")

    def _split_failures(self, results: dict[int, Any], *, retry_later: str | None = None) -> dict[int, Any]:
        """Mark vehicles whose operation failed because they went silent as lost; raise on others.

        With ``retry_later`` (an event kind), a :class:`LinkError` of a vehicle that is still alive is
        logged under that kind instead of ending the mission: the caller retries next iteration.
        One lossy vehicle running out of PARAM_SET retries must not abort the whole swarm.
        """
        hb = self.heartbeat_timeout_wall_s
        ok: dict[int, Any] = {}
        fatal: dict[int, Any] = {}
        for s, r in results.items():
            if isinstance(r, VehicleLost) or (isinstance(r, LinkError) and not self.backend.alive(s, hb)):
                self._mark_lost(s)
            elif retry_later is not None and isinstance(r, LinkError):
                self.event(retry_later, sysid=s, error=str(r))
            elif isinstance(r, BaseException):
                fatal[s] = r
            else:
                ok[s] = r
        self._raise_first(fatal)
        return ok

    # ------------------------------------------------------------------ one iteration
    async def _iteration(self, k: int) -> tuple[IterationRecord, Any]:
        b, cfg, box = self.backend, self.cfg, self.mission.safety
        self._iteration_events = []
        self._rejoin()
        self._check_losses()
        self._start_reattach()
        # controller CPU: the loop thread's, less the receive path that runs in the same window
        cpu0, wall0, rx0 = time.thread_time(), time.monotonic(), b.receive_cpu_s

        sysids = list(self.active)
        measured, ages = b.positions(sysids)
        # when each position was sampled (wall): the planner step below takes time while vehicles fly
        sampled = time.monotonic() - ages
        # The trajectory step holds the max-min powers of the measured placement (every UAV at its
        # cap: Planner.step's default, what Planner.run passes); the powers the vehicles transmit
        # (min-power stage, deadband) are an output of the iteration, not the step's input.
        cpu_plan = time.thread_time()
        result = self.planner.step(measured)
        planner_cpu_s = time.thread_time() - cpu_plan
        from controller.optim.safety import clip_setpoint

        period = cfg.control_period_s
        setpoints, clips = clip_setpoint(measured, result.uav_positions_m, box, period)
        for text in clips:
            self.event("clip", detail=_name_vehicles(text, sysids))
        # the caps on the whole leg (power_policy): decreases confirmed before the setpoint goes out,
        # a vehicle whose decrease is unconfirmed holds; increases go out with the setpoint
        targets = setpoints.copy()
        plans = self._plan_moves(sysids, measured, targets, result.uav_power_w, sampled)
        first = {s: float(p.write_dbm) for s, p in plans.items() if p.write_first and p.write_dbm is not None}
        if first:
            # a vehicle still moving flies on while its decrease is confirmed: its leg is widened by
            # the distance it covers in the longest recent write round trip
            ahead = self._plan_moves(sysids, measured, targets, result.uav_power_w, sampled,
                                     extra_latency_s=self._write_s)
            first = {s: float(ahead[s].write_dbm) for s in first if ahead[s].write_dbm is not None}
        held = await self._write_confirmed(first) if first else set()
        start = measured
        if first:
            # the vehicles flew on while the decreases were confirmed: plan again from where they are
            # now; one that would need a further decrease holds this iteration
            start, ages = b.positions(sysids)
            plans = self._plan_moves(sysids, start, targets, result.uav_power_w, time.monotonic() - ages)
            again = {s for s, p in plans.items() if p.write_first and p.write_dbm is not None}
            for s in sorted(again - held):
                self.event("move_held", s, reason="the leg from the position after the power write needs less power")
            held |= again
        # the power each vehicle flies this iteration (a held one keeps what may be in force)
        new_dbm = np.array([float(w_to_dbm(self._in_force_w(s) if s in held else plans[s].flown_w)) for s in sysids])
        later = {s: float(p.write_dbm) for s, p in plans.items()
                 if not p.write_first and p.write_dbm is not None and s not in held}
        go = [j for j, s in enumerate(sysids) if s not in held and s in self.active]
        for j, s in enumerate(sysids):
            if s in held or s not in self.active:
                # holds its last setpoint, on the leg its power was written for
                setpoints[j] = self._legs.get(s, (start[j], start[j], 0.0))[1]
            else:
                setpoints[j] = plans[s].setpoint_m
                self._legs[s] = (start[j].copy(), setpoints[j].copy(), plans[s].detail["stopping_m"])

        # setpoints are fire-and-forget: this is the cost of converting, encoding and sending them all
        try:
            await b.goto_many([sysids[k] for k in go], setpoints[go])
        except LinkError as exc:
            self.event("send_error", error=str(exc))
        for s, dbm in later.items():
            self.power.written(s, dbm, confirmed=False)
            self._note_power(s)
        params_task = asyncio.ensure_future(self._each(
            list(later),
            lambda s: b.set_param(s, cfg.power_param, later[s], cfg.power_param_component)))
        await asyncio.sleep(0)  # let every PARAM_SET go out before the clock stops
        cpu_s = time.thread_time() - cpu0 - (b.receive_cpu_s - rx0)
        wall_s = time.monotonic() - wall0
        # the PARAM_VALUE round trips overlap with the vehicles' flight to their setpoints
        arrived = await self._wait_arrival(sysids, setpoints, self.wall(period), cfg.arrival_tolerance_m,
                                           on_poll=lambda p: self._watch("move", sysids, p, iteration=k))
        # a failed write keeps the last confirmed power in power_dbm (and the write as possibly in
        # force in the policy), so the next iteration writes again
        for s, readback in self._split_failures(await params_task, retry_later="power_write_failed").items():
            self.power_dbm[s] = float(readback)
            self.power.written(s, float(readback), confirmed=True)
            self._note_power(s)

        alive_ids = [s for s in sysids if s in self.active]
        readback = np.array([self.power_dbm[s] for s in sysids])
        margin = float(getattr(result, "worst_margin_db", math.nan))
        record = IterationRecord(
            iteration=k, mission_time_s=self.mission_time_s(), sysids=tuple(sysids), measured_m=measured,
            target_m=np.asarray(result.uav_positions_m, dtype=float), setpoint_m=setpoints,
            power_dbm=new_dbm, readback_power_dbm=readback, max_flow_bps=float(result.max_flow_bps),
            lambda2=float(result.lambda2), worst_margin_db=margin, alive=len(alive_ids),
            n_vehicles=len(self.chain), arrived=bool(arrived), controller_cpu_s=cpu_s,
            controller_wall_s=wall_s, planner_cpu_s=planner_cpu_s, events=list(self._iteration_events),
            flown_worst_margin_db=self.cap_watch.iterations.get(k, math.inf),
        )
        return record, result

    # ------------------------------------------------------------------ caps on the path (power_policy)
    def _in_force_w(self, sysid: int) -> float:
        """The largest power that may be in force on ``sysid`` (W); P_max before any read-back."""
        return self.power.in_force_w(sysid, self.power_dbm.get(sysid, self.mission.radio.p_max_dbm))

    def _note_power(self, sysid: int) -> None:
        """Log (wall time, largest power that may be in force, W) after every write and read-back."""
        self._power_log.setdefault(sysid, []).append((time.monotonic(), self._in_force_w(sysid)))

    def _in_force_at_w(self, sysid: int, t_wall: float) -> float:
        """The largest power that may have been in force on ``sysid`` at wall time ``t_wall`` (W)."""
        log = self._power_log.get(sysid)
        if not log:
            return self._in_force_w(sysid)
        k = bisect.bisect_right(log, t_wall, key=lambda e: e[0]) - 1
        return log[k][1] if k >= 0 else float(dbm_to_w(self.mission.radio.p_max_dbm))

    def _watch(self, phase: str, sysids: Sequence[int], positions_m: NDArray[np.float64] | None = None,
               iteration: int | None = None) -> None:
        """One telemetry sample: the caps at the measured positions, with the power that may have been
        in force when each was sampled (a position arrives late; a write may have gone out since),
        and the tracking of each leg."""
        if positions_m is None:
            positions_m, _ = self.backend.positions(sysids)
        _, ages = self.backend.positions(sysids)
        t_now = time.monotonic()
        p_w = np.array([self._in_force_at_w(s, t_now - a) if np.isfinite(a) else self._in_force_w(s)
                        for s, a in zip(sysids, ages, strict=True)])
        self.cap_watch.sample(phase, sysids, positions_m, p_w, iteration)
        now = self.mission_time_s()
        for k, s in enumerate(sysids):
            if np.isfinite(ages[k]):
                self._speed.update(s, positions_m[k], now - ages[k] * self.time_scale)
        legs = [k for k, s in enumerate(sysids) if s in self._legs]
        if legs:
            self.power.tracking.observe(positions_m[legs], np.array([self._legs[sysids[k]][0] for k in legs]),
                                        np.array([self._legs[sysids[k]][1] for k in legs]),
                                        np.array([self._legs[sysids[k]][2] for k in legs]))

    def _fading_g2(self, n_uav: int) -> NDArray[np.float64]:
        """``(N, M)`` the fading draws of each chain position's SI links in the planner's radio model
        (ones without fading), so the path rule and the planner's caps use the same channel."""
        model = getattr(self.planner, "model", None)
        if model is None or getattr(model, "fading", "none") == "none":
            return np.ones((n_uav, self.power.si_m.shape[0]))
        return np.asarray(model.structure(n_uav).g2_si[1:-1], dtype=float)

    async def _write_confirmed(self, change: dict[int, float], *, strict: bool = False) -> set[int]:
        """Write the power parameter (sysid -> dBm) and wait for each read-back; returns the unconfirmed.

        ``strict``: a failure is a :class:`LinkError` (pre-flight) instead of a logged retry.
        """
        cfg = self.cfg
        for s, dbm in change.items():
            self.power.written(s, dbm, confirmed=False)
            self._note_power(s)
        t0 = time.monotonic()
        results = await self._each(list(change), lambda s: self.backend.set_param(
            s, cfg.power_param, change[s], cfg.power_param_component))
        # the longest recent round trip (vehicle s), decaying by half per write
        self._write_s = max(0.5 * self._write_s, (time.monotonic() - t0) * self.time_scale)
        if strict:
            self._raise_first(results)
        ok = self._split_failures(results, retry_later="power_write_failed")
        for s, readback in ok.items():
            self.power_dbm[s] = float(readback)
            self.power.written(s, float(readback), confirmed=True)
            self._note_power(s)
        held = {s for s in change if s not in ok}
        for s in sorted(held):
            if s in self.active:
                self.event("move_held", s, reason="power decrease not confirmed", power_dbm=change[s])
        return held

    async def _write_lowest_power(self, sysids: Sequence[int], *, strict: bool) -> None:
        """The radio's lowest setting on every vehicle, confirmed: the safest power before anything is known."""
        p_min = float(self.mission.radio.p_min_dbm)
        await self._write_confirmed(dict.fromkeys(sysids, p_min), strict=strict)

    async def _write_path_powers(self, sysids: Sequence[int], starts_m: NDArray[np.float64]) -> None:
        """Before arming: the power that keeps every cap on the climb and the transit to ``starts_m``."""
        ground, _ = self.backend.positions(sysids)
        accel = await self._each(list(sysids), lambda s: self.backend.get_param(s, "WPNAV_ACCEL", 1))
        for s, v in accel.items():
            # cm/s^2; the braking of the stopping distance (power_policy), ArduCopter's default if unreadable
            self._accel_m_s2[s] = float(v) / 100.0 if not isinstance(v, BaseException) and float(v) > 0 \
                else DEFAULT_ACCEL_M_S2
        change = {}
        g2 = self._fading_g2(len(self.chain))
        for k, s in enumerate(sysids):
            self.ground_m[s] = ground[k].copy()
            p_w = self.power.preflight_w(self.backend.describe(s), ground[k], np.asarray(starts_m[k], dtype=float),
                                         g2[self.chain.index(s)])
            change[s] = float(w_to_dbm(p_w))
        self.event("preflight_power", powers_dbm={str(s): round(v, 3) for s, v in change.items()},
                   margin_m=round(self.power.margin_m, 3))
        await self._write_confirmed(change, strict=True)

    def _plan_moves(self, sysids: Sequence[int], measured_m: NDArray[np.float64], setpoints_m: NDArray[np.float64],
                    planned_w: NDArray[np.float64], sampled_wall_s: NDArray[np.float64],
                    extra_latency_s: float = 0.0) -> dict[int, Any]:
        """Each vehicle's :class:`~controller.flight.power_policy.MovePlan` for this iteration.

        ``sampled_wall_s``: when each of ``measured_m`` was sampled (``time.monotonic()``); the
        vehicle has flown on since, and flies on until the setpoint arrives (about one poll later).
        """
        planned = np.asarray(planned_w, dtype=float).reshape(-1)
        ages = time.monotonic() - np.asarray(sampled_wall_s, dtype=float)
        poll_s = self.cfg.control_period_s / _POLLS_PER_PERIOD
        g2 = self._fading_g2(len(sysids))
        plans = {}
        for k, s in enumerate(sysids):
            latency_s = (float(ages[k]) * self.time_scale if np.isfinite(ages[k]) else 1.0) + poll_s + extra_latency_s
            # GUIDED keeps flying to the last setpoint: during the latency a vehicle covers at most the
            # distance left to it; speeds beyond the mission's limit are telemetry artefacts
            leg = self._legs.get(s)
            left_m = float(np.linalg.norm(leg[1] - measured_m[k])) if leg is not None else math.inf
            speed = min(self._speed.speed_m_s.get(s, 0.0), self.mission.safety.max_speed_m_s)
            stop_m = stopping_distance_m(speed, latency_s, self._accel_m_s2.get(s, DEFAULT_ACCEL_M_S2),
                                         left_m=left_m)
            plan = self.power.plan_move(measured_m[k], setpoints_m[k], self._in_force_w(s), float(planned[k]),
                                        self.power_dbm.get(s, self.mission.radio.p_max_dbm), stopping_m=stop_m,
                                        g2=g2[k])
            plan.detail["stopping_m"] = stop_m
            if plan.shortened:
                self.event("move_shortened", s, by_m=round(float(np.linalg.norm(setpoints_m[k] - plan.setpoint_m)), 3),
                           **{key: round(v, 3) for key, v in plan.detail.items()})
            plans[s] = plan
        return plans

    async def _write_powers(self, sysids: Sequence[int], positions_m: NDArray[np.float64],
                            planned_w: NDArray[np.float64]) -> None:
        """Vehicles holding at ``positions_m``: the planned powers where safe within the margin, confirmed."""
        safe_w = self.power.point_caps_w(positions_m, self._fading_g2(len(sysids)))
        new_dbm = np.asarray(w_to_dbm(np.minimum(np.asarray(planned_w, dtype=float).reshape(-1), safe_w)),
                             dtype=float).reshape(-1)
        change = {s: float(new_dbm[k]) for k, s in enumerate(sysids)
                  if abs(new_dbm[k] - self.power_dbm[s]) > self.cfg.power_deadband_db
                  or self._in_force_w(s) > safe_w[k] * (1 + 1e-9)}
        await self._write_confirmed(change)

    # ------------------------------------------------------------------ end
    async def _end_action(self, action: str, sysids: Sequence[int]) -> dict[int, Any]:
        b = self.backend
        fn = {"land": b.land, "rtl": b.rtl, "hold": b.hold}[action]
        return await self._each(list(sysids), fn)

    async def _safe_stop(self, reason: str) -> None:
        """Tell every reachable airborne vehicle to hold (best effort, bounded in time)."""
        if not self._airborne:
            return
        hb = self.heartbeat_timeout_wall_s
        targets = [s for s in self.chain if self.backend.alive(s, hb)]
        self.event("safe_stop", action="hold", reason=reason, sysids=targets)
        try:
            await asyncio.wait_for(self._end_action("hold", targets), timeout=max(2.0, 3 * self.backend.ack_timeout_s))
        except TimeoutError:
            self.event("safe_stop_timeout", sysids=targets)

    async def run(self) -> dict[str, Any]:
        """Fly the mission; return the result JSON (see :meth:`result_json`)."""
        self._notify("on_start", self.mission, self.chain, self.backend.name)
        self._watchdog_task: asyncio.Task | None = None
        try:
            await self._preflight()
            # from here on a vehicle that falls silent is lost (before, silence is an error)
            self._watchdog_task = asyncio.create_task(self._watchdog())
            self.event("phase", phase="iterate", max_iterations=self.max_iterations)
            previous_flow = -math.inf
            previous_chain: tuple[int, ...] = ()
            stalled = 0
            converged = False
            for k in range(1, self.max_iterations + 1):
                record, result = await self._iteration(k)
                self.iterations.append(record)
                self.planner_results.append(result)
                self._notify("on_iteration", record, result)
                flow = record.max_flow_bps
                # Planner.run's rule: the flow changes by at most epsilon on two consecutive
                # iterations, or the step was rejected outright; a re-planned chain starts afresh
                # An iteration in which a vehicle held (its power decrease unconfirmed) did not fly the
                # plan: it neither counts towards convergence nor ends the mission.
                held = any(e.get("kind") == "move_held" for e in record.events)
                if not held and record.sysids == previous_chain \
                        and abs(flow - previous_flow) <= self.mission.planner.epsilon_bps:
                    stalled += 1
                else:
                    stalled = 0
                if not held and (stalled >= 2 or (float(result.step_m) == 0.0 and record.sysids == previous_chain)):
                    converged = True
                    break
                previous_flow, previous_chain = flow, record.sysids
            out = await self._finish(converged)
            self._notify("on_finish", out)
            return out
        except asyncio.CancelledError:
            self.event("interrupted")
            await asyncio.shield(self._safe_stop("interrupted"))
            raise
        except (LinkError, MissionAbort) as exc:
            self.event("abort", error=str(exc))
            await self._safe_stop(str(exc))
            raise
        finally:
            for task in list(self._reattach_tasks.values()):
                task.cancel()
            if self._watchdog_task is not None:
                self._watchdog_task.cancel()
            await self.backend.close()

    async def _finish(self, converged: bool) -> dict[str, Any]:
        b, cfg = self.backend, self.cfg
        self._check_losses()
        sysids = list(self.active)
        last = self.iterations[-1] if self.iterations else None
        if last is not None:
            # the last setpoints went out one period ago at most: give the vehicles time to settle
            index = {s: i for i, s in enumerate(last.sysids)}
            keep = [s for s in sysids if s in index]
            final_sp = np.array([last.setpoint_m[index[s]] for s in keep]).reshape(-1, 3)
            await self._wait_arrival(keep, final_sp, self.wall(2 * cfg.control_period_s),
                                     0.5 * cfg.arrival_tolerance_m)
        read = self._split_failures(await self._each(
            sysids, lambda s: b.get_param(s, cfg.power_param, cfg.power_param_component)))
        sysids = [s for s in sysids if s in read]
        measured, _ = b.positions(sysids)
        readback_dbm = np.array([float(read[s]) for s in sysids])
        evaluation = evaluate_configuration(self.mission, measured,
                                            np.asarray(dbm_to_w(readback_dbm), dtype=float).reshape(-1))
        self.event("phase", phase="end_action", action=cfg.end_action)
        await self._end_action_within_caps(cfg.end_action, sysids)
        return self.result_json(converged, sysids, measured, readback_dbm, evaluation)

    async def _end_action_within_caps(self, action: str, sysids: Sequence[int]) -> None:
        """The end action with the power lowered (confirmed) to what keeps every cap on its path,
        then watched from telemetry until the vehicles are down (land, rtl) or one period (hold).

        A vehicle whose lower power is not confirmed, or whose path no power keeps within the caps,
        holds instead (power_policy).
        """
        b = self.backend
        pos, _ = b.positions(sysids)
        rtl_alt_m: dict[int, float] = {}
        if action == "rtl":
            got = await self._each(list(sysids), lambda s: b.get_param(s, "RTL_ALT", 1))
            # RTL_ALT is in cm; ArduCopter's default 1500 when it cannot be read
            rtl_alt_m = {s: (float(v) if not isinstance(v, BaseException) else 1500.0) / 100.0 for s, v in got.items()}
        change: dict[int, float] = {}
        unsafe: set[int] = set()
        paths: dict[int, NDArray[np.float64]] = {}
        g2 = self._fading_g2(len(sysids))
        for k, s in enumerate(sysids):
            home = self.ground_m.get(s, np.array([pos[k, 0], pos[k, 1], 0.0]))
            paths[s] = self.power.end_path_m(action, pos[k], home, rtl_alt_m.get(s, 15.0))
            p_w, si = self.power.path_power_w(paths[s], None, g2[k])
            if p_w < self.power.p_min_w:
                unsafe.add(s)
                self.event("end_action_unsafe", s, action=action, si=si,
                           reason="no radio setting keeps the cap on the path")
            elif self._in_force_w(s) > p_w * (1 + 1e-9):
                change[s] = float(w_to_dbm(p_w))
        held = (await self._write_confirmed(change) if change else set()) | unsafe
        act = [s for s in sysids if s not in held]
        hold = [s for s in sysids if s in held]
        ends = await self._end_action(action, act) if act else {}
        ends.update(await self._end_action("hold", hold) if hold else {})
        for s, r in ends.items():
            if isinstance(r, BaseException):
                self.event("end_action_failed", s, error=str(r))
        # the end paths are polylines, not legs: no tracking statistic from here on (none is needed)
        for s in sysids:
            self._legs.pop(s, None)
        await self._watch_end(action if act else "hold", list(sysids), act, paths)

    async def _watch_end(self, phase: str, sysids: list[int], moving: Sequence[int],
                         paths: dict[int, NDArray[np.float64]]) -> None:
        """Sample the caps until the vehicles flying the end path are down, or one period for a hold."""
        b = self.backend
        length = max((float(np.sum(np.linalg.norm(np.diff(paths[s], axis=0), axis=1))) for s in moving), default=0.0)
        vehicle_s = self.cfg.control_period_s if phase == "hold" else _FLIGHT_ALLOWANCE_S + 2 * _FLIGHT_S_PER_M * length
        deadline = time.monotonic() + self.wall(vehicle_s)
        poll = max(0.002, min(0.05, self.wall(self.cfg.control_period_s) / _POLLS_PER_PERIOD))
        while time.monotonic() < deadline:
            pos, _ = b.positions(sysids)
            self._watch(phase, sysids, pos)
            if phase != "hold" and moving:
                idx = [sysids.index(s) for s in moving]
                down = [pos[i, 2] <= paths[s][-1][2] + 0.1 for i, s in zip(idx, moving, strict=True)]
                if all(down):
                    return
            await asyncio.sleep(poll)

    def result_json(self, converged: bool, sysids: Sequence[int], measured_m: NDArray[np.float64],
                    readback_dbm: NDArray[np.float64], evaluation: dict[str, Any]) -> dict[str, Any]:
        """The ``skyrelay sim`` result shape plus what was measured on the vehicles.

        ``max_flow_bps`` (and ``hop_rates_bps``, ``worst_margin_db``, ``caps_hold``) are computed
        from the measured final positions and the read-back powers; ``planned_max_flow_bps`` is
        the planner's own figure for its last targets.
        """
        from controller.record.report import result_json as sim_result_json

        out = sim_result_json(self.mission, self.planner_results, converged=converged)
        last = self.iterations[-1] if self.iterations else None
        out.update({
            "planned_max_flow_bps": out.get("max_flow_bps"),
            "max_flow_bps": evaluation["max_flow_bps"],
            "hop_rates_bps": evaluation["hop_rates_bps"],
            "worst_margin_db": evaluation["worst_margin_db"],
            "si_interference_dbm": evaluation["si_interference_dbm"],
            "caps_hold": evaluation["caps_hold"],
            "min_separation_m": evaluation["min_separation_m"],
            "sysids": list(sysids),
            "initial_measured": self.initial_evaluation,
            "measured_uav_positions_m": measured_m,
            "final_setpoints_m": [last.setpoint_m[list(last.sysids).index(s)] if s in last.sysids else None
                                  for s in sysids] if last is not None else [],
            "readback_uav_power_dbm": readback_dbm,
            "lost_sysids": sorted(self.lost),
            "events": self.events,
            "backend": self.backend.name,
            "time_scale": self.time_scale,
            "iterations_flown": len(self.iterations),
            "caps_in_flight": {**self.cap_watch.summary(), "tracking_margin_m": self.power.margin_m,
                               "tracking_observed_max_m": self.power.tracking.observed_max_m},
            "mission_time_s": self.mission_time_s(),
        })
        return out


_VEHICLE_INDEX = re.compile(r"(?<=vehicle )\d+|(?<=vehicles )\d+|(?<= and )\d+")


def _name_vehicles(text: str, sysids: Sequence[int]) -> str:
    """safety.clip_setpoint names vehicles by chain index; add their system ids for the log."""

    def sub(m: re.Match[str]) -> str:
        i = int(m.group(0))
        return f"{i} (sysid {sysids[i]})" if 0 <= i < len(sysids) else m.group(0)

    return _VEHICLE_INDEX.sub(sub, text)
