"""What watches a flight: the per-iteration record and the observers of the mission loop.

One job: :class:`IterationRecord` (one control iteration as flown) and the observer interface
:class:`MissionObserver` with its implementations: :class:`ProgressPrinter` (the console),
:class:`FlightLogObserver` (the JSON-lines flight log) and :class:`RerunMissionObserver` (the rerun
visual log, drawn by :mod:`controller.record.viz`). An observer that raises is reported once by the
loop and then ignored, never crashing the flight.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np
from numpy.typing import NDArray

from controller.core.units import format_rate
from controller.model.mission import Mission
from controller.optim.iteration import IterationResult
from controller.record.flight_log import FlightLog
from controller.record.viz import IterationLike, RerunLogger

__all__ = [
    "REFUSAL_REPEAT_EVERY",
    "FlightLogObserver",
    "IterationRecord",
    "MissionObserver",
    "ProgressPrinter",
    "RerunMissionObserver",
]


# ----------------------------------------------------------------------------------------------
# Records and observers
# ----------------------------------------------------------------------------------------------


@dataclass
class IterationRecord:
    """One control iteration as flown. Positions mission ENU m (chain order of ``sysids``)."""

    iteration: int
    mission_time_s: float
    sysids: tuple[int, ...]
    measured_m: NDArray[np.float64]
    target_m: NDArray[np.float64]
    setpoint_m: NDArray[np.float64]
    power_dbm: NDArray[np.float64]
    readback_power_dbm: NDArray[np.float64]
    max_flow_bps: float
    lambda2: float
    worst_margin_db: float
    alive: int
    n_vehicles: int
    arrived: bool
    controller_cpu_s: float
    controller_wall_s: float
    planner_cpu_s: float = 0.0
    events: list[dict[str, Any]] = field(default_factory=list)
    #: worst cap margin (dB) over the telemetry samples of this iteration's move (controller.flight.cap_watch)
    flown_worst_margin_db: float = math.inf
    #: max flow (bit/s) where the vehicles are at the end of this iteration's period, with the powers
    #: read back (``max_flow_bps`` is the plan's, at its targets with its powers); NaN without positions
    measured_max_flow_bps: float = math.nan
    #: the same from the relays' radio reports (controller.flight.radio_estimation); NaN without them
    reported_max_flow_bps: float = math.nan
    #: per sysid, its strongest SI link's gain (dB) as measured, by the mission's law, by the
    #: estimate, and the estimate's standard deviation there (controller.flight.radio_estimation)
    radio_gains_db: dict[int, dict[str, float]] | None = None
    #: the tracking margin (m) the flow planner planned this iteration's caps over (its
    #: ``set_hold_margin``); NaN for the other planners
    hold_margin_m: float = math.nan

    def to_json(self) -> dict[str, Any]:
        return {
            "iteration": self.iteration,
            "mission_time_s": self.mission_time_s,
            "sysids": list(self.sysids),
            "measured_m": self.measured_m,
            "target_m": self.target_m,
            "setpoint_m": self.setpoint_m,
            "power_dbm": self.power_dbm,
            "readback_power_dbm": self.readback_power_dbm,
            "max_flow_bps": self.max_flow_bps,
            "measured_max_flow_bps": self.measured_max_flow_bps,
            "reported_max_flow_bps": self.reported_max_flow_bps,
            "radio_gains_db": self.radio_gains_db,
            "lambda2": self.lambda2,
            "worst_margin_db": self.worst_margin_db,
            "alive": self.alive,
            "n_vehicles": self.n_vehicles,
            "arrived": self.arrived,
            "controller_cpu_s": self.controller_cpu_s,
            "controller_wall_s": self.controller_wall_s,
            "planner_cpu_s": self.planner_cpu_s,
            "events": self.events,
            "flown_worst_margin_db": self.flown_worst_margin_db,
            "hold_margin_m": self.hold_margin_m,
        }


class MissionObserver:
    """Receives a mission as it flies. Each hook does nothing by default; override what you need.

    Hooks run on the event loop between control steps and must return quickly.
    """

    def on_start(self, mission: Mission, sysids: Sequence[int], backend: str) -> None:
        """The mission starts flying ``sysids`` (chain order) over ``backend``."""

    def on_event(self, event: dict[str, Any]) -> None:
        """A retry, clip, loss, re-plan, phase change, ... (``event["kind"]`` says which)."""

    def on_iteration(self, record: IterationRecord, result: IterationResult) -> None:
        """One iteration flown; ``result`` is the planner's ``IterationResult``."""

    def on_finish(self, result: dict[str, Any]) -> None:
        """The result JSON of the mission."""

    def close(self) -> None:
        """Release files and viewers; called by whoever created the observer, also after an error."""


class FlightLogObserver(MissionObserver):
    """Writes the mission to a :class:`controller.record.flight_log.FlightLog`, one flushed line per record."""

    def __init__(self, log: FlightLog) -> None:
        self.log = log

    def on_start(self, mission: Mission, sysids: Sequence[int], backend: str) -> None:
        self.log.write("start", mission=mission.name, source=mission.source, backend=backend,
                       sysids=list(sysids), n_uav=mission.n_uav)

    def on_event(self, event: dict[str, Any]) -> None:
        fields = dict(event)
        # the record's own "kind" is "event"; the event's kind goes in "event"
        fields["event"] = fields.pop("kind")
        self.log.write("event", **fields)

    def on_iteration(self, record: IterationRecord, result: IterationResult) -> None:
        self.log.write("iteration", **record.to_json())

    def on_finish(self, result: dict[str, Any]) -> None:
        self.log.write("result", **result)

    def close(self) -> None:
        self.log.close()


#: Event kinds worth a line of their own on the console (the rest go to the flight log only).
_CONSOLE_EVENTS = {"phase", "refused", "vehicle_lost", "vehicle_back", "rejoined", "replan",
                   "reattach_failed", "abort", "interrupted", "observer_error", "first_contact",
                   "waiting_heartbeat", "waiting_position", "adopted", "adopt_wait_landed", "landed",
                   "left_chain", "not_rearmed", "safe_stop", "safe_stop_failed", "final_read_failed",
                   "end_action_failed", "warning", "other_gcs", "known_gcs", "signing_clock_ahead",
                   "foreign_datagrams", "unhealthy", "stray_transmitter", "stray_transmitter_cleared",
                   "outside_write", "end_action_unsafe", "disarm_refused"}


#: A refusal repeated with the same reason is printed again only every this many attempts (the
#: flight log keeps every one): ArduCopter refuses arming and GUIDED until its EKF has a position
#: estimate, and the loop asks again each ack timeout, which would fill the console after a boot.
REFUSAL_REPEAT_EVERY = 10


class ProgressPrinter(MissionObserver):
    """One progress line per iteration (max flow, lambda_2, worst margin, vehicles alive) on a stream."""

    def __init__(self, stream: IO[str] | None = None) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self._last_refusal: dict[Any, Any] = {}  # (sysid, command) -> reason last printed

    def on_event(self, event: dict[str, Any]) -> None:
        if event.get("kind") not in _CONSOLE_EVENTS:
            return
        if event["kind"] == "refused":
            key = (event.get("sysid"), event.get("command"))
            attempt = int(event.get("attempt", 1))
            repeat = self._last_refusal.get(key) == event.get("reason") and attempt > 1
            if repeat and attempt % REFUSAL_REPEAT_EVERY != 0:
                return
            self._last_refusal[key] = event.get("reason")
        detail = ", ".join(f"{k}={v}" for k, v in event.items() if k not in ("kind", "mission_time_s"))
        print(f"[{event.get('mission_time_s', 0.0):8.1f} s] {event['kind']}: {detail}", file=self.stream,
              flush=True)

    def on_iteration(self, record: IterationRecord, result: IterationResult) -> None:
        margin = f"{record.worst_margin_db:+.2f} dB" if math.isfinite(record.worst_margin_db) else "no cap"
        measured = (format_rate(record.measured_max_flow_bps) if math.isfinite(record.measured_max_flow_bps)
                    else "n/a")
        print(f"iter {record.iteration:3d}  max flow {format_rate(record.max_flow_bps):>14} planned, "
              f"{measured:>14} measured  "
              f"lambda2 {record.lambda2:.4g}  worst margin {margin}  "
              f"alive {record.alive}/{record.n_vehicles}  "
              f"{'arrived' if record.arrived else 'period'}", file=self.stream, flush=True)


class RerunMissionObserver(MissionObserver):
    """Logs a flown mission to rerun through a :class:`controller.record.viz.RerunLogger`.

    It passes each iteration's chain of system ids (so a lost vehicle drops out of the right
    entity) and the measured positions (the UAV entities show where the vehicles are; the planner
    targets go to ``world/uav/<sysid>/target``), and it writes the loop's events to ``events``.
    """

    def __init__(self, logger: RerunLogger) -> None:
        self.logger = logger

    def on_start(self, mission: Mission, sysids: Sequence[int], backend: str) -> None:
        self.logger.log_event(f"mission {mission.name} starts over {backend}: UAVs {list(sysids)}", time_s=0.0)

    def on_event(self, event: dict[str, Any]) -> None:
        detail = ", ".join(f"{k}={v}" for k, v in event.items() if k not in ("kind", "mission_time_s"))
        self.logger.log_event(f"{event.get('kind', 'event')}: {detail}", time_s=event.get("mission_time_s"))

    def on_iteration(self, record: IterationRecord, result: IterationLike) -> None:
        self.logger.log_iteration(result, time_s=float(record.mission_time_s), sysids=tuple(record.sysids),
                                  measured_m=np.asarray(record.measured_m, dtype=float),
                                  measured_max_flow_bps=float(record.measured_max_flow_bps))
        gains = getattr(record, "radio_gains_db", None)  # records from before radio reports have none
        if gains:
            self.logger.log_radio(gains, time_s=float(record.mission_time_s))

    def on_finish(self, result: dict[str, Any]) -> None:
        self.logger.flush()

    def close(self) -> None:
        self.logger.close()
