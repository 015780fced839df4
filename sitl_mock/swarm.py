"""The mock swarm: N vehicles, their UDP sockets and one event loop in one thread.

:class:`MockSwarm` runs a single ``selectors`` loop that (1) steps the shared flight model in fixed
20 ms simulated steps, ``speedup`` times faster than the wall clock, and the vehicles' slow logic
every fifth step, (2) reads every datagram that arrived and hands it to that vehicle's endpoint
(:mod:`sitl_mock.transport`, addressed by :mod:`sitl_mock.channels`), (3) sends the telemetry due
by the vectorized stream table, and (4) runs the faults injected through ``swarm.faults``
(:class:`~sitl_mock.faults.SwarmFaults`) on its own thread between physics steps.

Homes: with a mission, vehicle ``i`` starts on the ground (the ellipsoid at the origin's altitude)
under ``mission.uav_initial_m[i]``'s x, y, and the mission origin is the geodetic origin. Without one,
the origin is the ``home`` point and vehicles stand in a row along east, ``spacing_m`` apart.
Geodetic positions are computed for all vehicles at once per physics step.
"""

from __future__ import annotations

import logging
import math
import random
import selectors
import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from controller.model.mission import Mission
from sitl_mock.channels import MAX_CHANNELS, Channels
from sitl_mock.faults import SwarmFaults
from sitl_mock.geo_track import GeoTrack
from sitl_mock.loop_thread import LoopThread
from sitl_mock.monitor import CapMonitor
from sitl_mock.pacer import Pacer
from sitl_mock.protocol import STREAM_MSG_IDS, Clock, StreamTable, VehicleEndpoint
from sitl_mock.radio_reports import RadioReporter
from sitl_mock.roster import DEFAULT_HOME, build_vehicles, make_roster, signing_keys
from sitl_mock.transport import Transport
from sitl_mock.udp import find_free_port_range
from sitl_mock.vehicle import MODE_NAMES, PHYSICS_DT_S, Fleet, Vehicle, ground_curvature
from sitl_mock.world import World

__all__ = ["DEFAULT_HOME", "Clock", "MockSwarm", "find_free_port_range"]

log = logging.getLogger(__name__)

#: Logic update every this many physics steps (10 Hz simulated).
LOGIC_EVERY = 5
#: Loop turns coalesce events due within this wall time.
COALESCE_S = 0.002


class MockSwarm(LoopThread):
    """N mock ArduCopter vehicles on UDP, run by one event loop (``start()`` / ``stop()``, or ``run()``).

    Parameters
    ----------
    count:
        Number of vehicles (default: the mission's UAV count, else 1).
    base_port:
        Vehicle ``i`` binds ``host:base_port + i``. ``None`` picks a free consecutive range (tests).
    speedup:
        Simulated seconds per wall-clock second.
    home:
        (lat_deg, lon_deg, alt_m AMSL) geodetic origin when there is no mission.
    mission:
        A :class:`controller.model.mission.Mission`: origin, initial positions and system ids.
    gcs:
        Optional (host, port) every vehicle also streams to.
    ekf_warmup_s:
        Simulated seconds from boot until the EKF has a position estimate (arming refused before).
    signing_key:
        32-byte MAVLink 2 signing key, or None. With ``per_vehicle_keys`` (or a mission whose
        ``signing.keys`` is ``"per_vehicle"``) it is the master secret and vehicle ``i`` signs with
        :func:`controller.links.keys.vehicle_key` of it and its system id.
    per_vehicle_keys:
        Derive one key per vehicle from ``signing_key`` (default: the mission's ``signing.keys``).
    max_channels:
        Ground-station addresses a vehicle's port keeps as channels. 1 is one SITL serial port: the
        first address that sends an accepted packet is the peer, everyone else is dropped unparsed
        until it has been silent for :data:`~sitl_mock.channels.CHANNEL_IDLE_S`. 0 (with ``gcs``) is SITL's ``--out``
        alone: only datagrams from the ``gcs`` address are heard.
    host:
        Address the vehicles bind.
    spacing_m:
        Distance between vehicles along east when there is no mission, m.
    seed:
        Seed for the fault-injection random numbers.
    sysids:
        System ids (default ``i + 1``, repeating after 255, or the mission's ``uavs.sysids``).
    world:
        The true radio channel (:class:`sitl_mock.world.World`, with a mission). Given, the cap
        monitor judges with it and every vehicle sends radio reports (docs/RADIO_REPORTS.md); without
        one the monitor uses the mission's own law and no vehicle reports.

    Attributes
    ----------
    faults:
        The fault-injection API (:class:`~sitl_mock.faults.SwarmFaults`): ``swarm.faults.kill(i)``,
        ``.set(i, drop_prob=...)``, ``.set_mode(i, "RTL")``, ``.inject(i, fn)``, ...
    channels, transport:
        Who each vehicle talks to (:class:`~sitl_mock.channels.Channels`: ``addresses``, ``peers``,
        ``dropped``) and its datagrams (:class:`~sitl_mock.transport.Transport`: ``flood_dropped``).
    """

    thread_name = "sitl-mock"
    loop_name = "mock swarm"

    def __init__(self, count: int | None = None, base_port: int | None = 14560, speedup: float = 1.0,
                 home: Sequence[float] | None = None, mission: Mission | None = None,
                 gcs: tuple[str, int] | None = None,
                 ekf_warmup_s: float = 40.0, signing_key: bytes | None = None, host: str = "127.0.0.1",
                 spacing_m: float = 3.0, seed: int = 0, sysids: Sequence[int] | None = None,
                 per_vehicle_keys: bool | None = None, max_channels: int = MAX_CHANNELS,
                 world: World | None = None) -> None:
        super().__init__()
        roster = make_roster(count, home, mission, spacing_m, sysids)
        n, origin = len(roster.sysids), roster.origin
        if not (speedup > 0 and math.isfinite(speedup)):
            raise ValueError("speedup must be a finite number > 0")
        self.n = n
        self.host = host
        self.base_port = base_port
        self.speedup = float(speedup)
        self.origin = origin
        self.gcs = gcs
        self.clock = Clock(0.0, time.time(), self.speedup)
        self.fleet = Fleet(roster.home_m, ground_curvature(origin.lat_deg, origin.alt_m))
        self.streams = StreamTable(n)
        self._geo_track = GeoTrack(origin, n)
        self._geo = self._geo_track.geodetic(self.fleet.pos_m)
        self._geo_step = -1
        self._step = 0
        if per_vehicle_keys is None:
            per_vehicle_keys = mission is not None and mission.signing.keys == "per_vehicle"
        self.per_vehicle_keys = bool(per_vehicle_keys)
        self.vehicles: list[Vehicle]
        self.links: list[VehicleEndpoint]
        keys = signing_keys(signing_key, self.per_vehicle_keys, roster.sysids)
        self.vehicles, self.links = build_vehicles(roster, self.fleet, self.streams, self.clock, self.geo,
                                                   ekf_warmup_s, keys)
        self.channels = Channels(n, max_channels, gcs)
        self.transport = Transport(self.links, self.channels, random.Random(seed))
        self.wall_started_s = 0.0
        #: times simulated time slipped behind the wall clock (overload or a stopped process)
        self.clock_slips = 0
        #: exceptions caught in the loop (a correct mock keeps this at zero)
        self.errors = 0
        #: the interference monitor (true positions and powers at every physics step; mission only)
        if world is not None and mission is None:
            raise ValueError("a world needs its mission")
        self.world = world
        self.monitor: CapMonitor | None = (CapMonitor(mission, self.fleet, self.vehicles, world)
                                           if mission is not None else None)
        #: the relays' radio reports (with a world only)
        self.reporter: RadioReporter | None = (
            RadioReporter(world, self.fleet, self.vehicles, self.links, mission.vehicles.power_param, seed)
            if world is not None and mission is not None else None)
        self.faults = SwarmFaults([link.faults for link in self.links], self.vehicles, self.fleet, self.streams,
                                  self.clock, ekf_warmup_s, self.monitor)

    # ------------------------------------------------------------------ public API
    @property
    def ports(self) -> list[int]:
        """The UDP port of each vehicle (after :meth:`bind`)."""
        return [s.getsockname()[1] for s in self.transport.socks]

    def bind(self) -> None:
        """Bind every vehicle's socket (``OSError`` if a port is taken)."""
        if self.transport.socks:
            return
        self.base_port = self.transport.bind(self.host, self.base_port)
        self._open_wake()

    def close(self) -> None:
        """Close every socket."""
        self.transport.close()
        super().close()

    def position_enu_m(self, i: int) -> NDArray[np.float64]:
        """Vehicle ``i``'s position now, mission ENU metres (a copy)."""
        return self.fleet.pos_m[i].copy()

    def home_enu_m(self, i: int) -> NDArray[np.float64]:
        """Vehicle ``i``'s home, mission ENU metres (a copy)."""
        return self.fleet.home_m[i].copy()

    def param(self, i: int, name: str) -> float:
        """Vehicle ``i``'s stored value of parameter ``name``."""
        return self.vehicles[i].params.get(name)

    def mode(self, i: int) -> str:
        """Vehicle ``i``'s flight mode name now."""
        return MODE_NAMES.get(self.vehicles[i].mode, str(self.vehicles[i].mode))

    def armed(self, i: int) -> bool:
        return self.vehicles[i].armed

    def fence_breaches(self, i: int) -> int:
        """Geofence breaches of vehicle ``i`` since boot (ArduPilot's FENCE_STATUS.breach_count)."""
        return self.vehicles[i].fence.breach_count

    def geo(self) -> NDArray[np.float64]:
        """(N, 3) lat_deg, lon_deg, alt_m AMSL of every vehicle, computed once per physics step."""
        if self._geo_step != self._step:
            self._geo = self._geo_track.geodetic(self.fleet.pos_m)
            self._geo_step = self._step
        return self._geo

    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        """Run the event loop until :meth:`request_stop` (binds first if needed)."""
        self.bind()
        sel = selectors.DefaultSelector()
        transport = self.transport
        for i, s in enumerate(transport.socks):
            sel.register(s, selectors.EVENT_READ, i)
        assert self._wake_r is not None
        sel.register(self._wake_r, selectors.EVENT_READ, -1)
        wall0 = time.monotonic()
        self.wall_started_s = wall0
        pacer = Pacer(self.clock.sim_s, wall0, self.speedup)
        phys_s = self.clock.sim_s
        speedup = self.speedup
        fleet, links, vehicles, streams = self.fleet, self.links, self.vehicles, self.streams
        monitor = self.monitor
        logic_step = 0
        try:
            while not self._stop.is_set():
                now_w = time.monotonic()
                steps, target_sim, slipped = pacer.due(now_w, phys_s)
                if slipped:
                    self.clock_slips += 1
                self.faults.run_injected(phys_s)
                for _ in range(steps):
                    fleet.step(PHYSICS_DT_S)
                    if monitor is not None:
                        monitor.tick(PHYSICS_DT_S)
                    phys_s += PHYSICS_DT_S
                    self._step += 1
                    logic_step += 1
                    if logic_step >= LOGIC_EVERY:
                        logic_step = 0
                        self.clock.sim_s = phys_s
                        for veh in vehicles:
                            veh.update(phys_s)
                self.clock.sim_s = phys_s
                transport.release_delayed(now_w)
                # telemetry follows continuous simulated time; it reports the last physics step
                self._send_telemetry(target_sim + COALESCE_S * speedup)
                if self.reporter is not None:
                    self.reporter.tick(phys_s, transport.listening)
                busy = [link.tick(self._step) for link in links]
                transport.flush()
                # sleep until the next physics step, telemetry message or delayed datagram
                next_sim = min(phys_s + PHYSICS_DT_S, streams.next_due())
                wait = (next_sim - pacer.sim_at(time.monotonic())) / speedup
                due_w = transport.next_delayed_s()
                if due_w is not None:
                    wait = min(wait, due_w - time.monotonic())
                if any(busy):
                    wait = 0.0
                for key, _ in sel.select(max(0.0, min(wait, 0.05))):
                    i = key.data
                    if i < 0:
                        self._drain_wake()
                    else:
                        transport.read(i)
                transport.flush()
        except BaseException as err:
            self.failure = err
            raise
        finally:
            sel.close()

    def _send_telemetry(self, now_s: float) -> None:
        rows, cols = self.streams.take_due(now_s)
        if not rows.size:
            return
        links = self.links
        for i, c in zip(rows.tolist(), cols.tolist(), strict=True):
            link = links[i]
            if not self.transport.listening(i):
                continue  # nobody listening: do not spend the encoding
            try:
                link.telemetry(STREAM_MSG_IDS[c])
            except Exception:
                # one bad encoding must not stop the swarm; counted so that tests can insist on zero
                self.errors += 1
                log.exception("vehicle %d: encoding message %d failed", i, STREAM_MSG_IDS[c])
