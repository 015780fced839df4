"""The mock's interference monitor: the ground truth of the interference caps at every physics tick.

One job: at every 20 ms physics step of the mock swarm, take every vehicle's TRUE position (the
flight model's, mission ENU metres, not telemetry) and the power its radio transmits (the mission's
``vehicles.power_param``, dBm, as stored on the vehicle), compute the interference
``P_i |h_im|^2`` it puts into every SI ``m`` with the TRUE channel, :class:`sitl_mock.world.World`
(the mission's own law without a world file: the planner's channel when ``radio.fading = "none"``;
with ``--world`` whatever that file says, which the controller does not know), and record per flight phase and per
SI the worst excess over the cap ``10 log10(P |h|^2 / I_th)`` (dB; <= 0 means the cap holds) and the
vehicle-time spent over a cap. Tests judge the controller by :meth:`CapMonitor.summary`; the mock
command prints :meth:`CapMonitor.summary_line` when it stops.

Phases, derived from the mock vehicle's own state (the mock knows nothing of the controller):

- ``boot``: on the ground, the power parameter unchanged since the vehicle booted: the radio is on
  at its boot default and no ground station has set it yet (the summary also gives the part of it
  spent armed, which a careful ground station keeps at zero, and after a ground station was heard);
- ``ground``: on the ground (disarmed, or armed and not flying) after the power was first set,
  including after a landing;
- ``takeoff``: flying in GUIDED towards the take-off target;
- ``transit``: flying in GUIDED towards the first target after take-off (the flight to the start);
- ``move`` / ``hold``: later GUIDED targets, moving faster than :data:`HOLD_SPEED_M_S` or not;
  LOITER and BRAKE count as ``hold``;
- ``land``, ``rtl``: armed in LAND or RTL.

A vehicle's phase counter restarts whenever it is on the ground, so a vehicle re-lifted after a
restart goes through take-off and transit again.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.units import dbm_to_w
from sitl_mock.truth_kernels import judge
from sitl_mock.world import World

__all__ = ["AIRBORNE", "HOLD_SPEED_M_S", "PHASES", "PHASE_EVERY", "CapMonitor"]

PHASES = ("boot", "ground", "takeoff", "transit", "move", "hold", "land", "rtl")
_IDX = {p: k for k, p in enumerate(PHASES)}
#: the phases in which a vehicle is in the air
AIRBORNE = ("takeoff", "transit", "move", "hold", "land", "rtl")
#: Phases are re-derived every this many physics ticks (the mock's logic rate: 10 Hz simulated).
PHASE_EVERY = 5
#: Below this speed (m/s) a vehicle between GUIDED targets counts as holding.
HOLD_SPEED_M_S = 0.2
# ArduCopter custom modes used here (sitl_mock.vehicle's numbers)
_LOITER, _RTL, _LAND, _BRAKE = 5, 6, 9, 17


class CapMonitor:
    """Worst interference excess per phase and SI over a mock flight (see the module docstring).

    Parameters
    ----------
    mission:
        The mission: SI positions (mission ENU m), caps, radio law, ``vehicles.power_param``.
    fleet, vehicles:
        The swarm's :class:`~sitl_mock.vehicle.Fleet` and its :class:`~sitl_mock.vehicle.Vehicle` list.
    world:
        The true channel (default: the mission's own, :class:`~sitl_mock.world.World`).
    """

    def __init__(self, mission: Any, fleet: Any, vehicles: Sequence[Any], world: World | None = None) -> None:
        self.world = World(mission) if world is None else world
        inter = mission.interference
        self.si_m = np.asarray(inter.si_m, dtype=float).reshape(-1, 3)
        i_th_w = np.asarray(inter.i_th_w, dtype=float).reshape(-1)
        self.capped = np.isfinite(i_th_w)
        self.i_th_w = np.where(self.capped, i_th_w, 1.0)
        self.param = mission.vehicles.power_param
        self.fleet = fleet
        self.vehicles = list(vehicles)
        n, m = fleet.n, self.si_m.shape[0]
        self.sysids = [int(v.sysid) for v in self.vehicles]
        self._sysid_array = np.array(self.sysids, dtype=np.int64)
        self._boot_dbm = np.array([v.params.get(self.param) for v in self.vehicles], dtype=float)
        self._written = np.zeros(n, dtype=bool)
        self._count = np.zeros(n, dtype=np.int64)
        self._last_target = fleet.target_pos_m.copy()
        self.worst_ratio = np.zeros((len(PHASES), m))
        self._inv_i_th = np.where(self.capped, 1.0 / self.i_th_w, 0.0)
        # the flight model keeps the transmit power of RLY_TX_PWR_DBM in W; another parameter is read
        self._tx_w = fleet.tx_power_w if self.param == "RLY_TX_PWR_DBM" else None
        self._boot_w = fleet.tx_power_w.copy()
        self._phase = np.zeros(n, dtype=np.intp)
        self._boot = np.zeros(n, dtype=bool)
        self._phase_count = np.zeros(len(PHASES), dtype=np.int64)
        self.worst_sysid = np.zeros((len(PHASES), m), dtype=np.int64)
        self.time_over_s = np.zeros(len(PHASES))
        self.time_s = np.zeros(len(PHASES))
        #: vehicle-seconds at the boot default while armed, and after a ground station was heard
        self.boot_armed_s = 0.0
        self.boot_after_gcs_s = 0.0
        self.ticks = 0

    def restart(self, i: int) -> None:
        """Vehicle ``i`` rebooted: its power parameter is at the boot default again."""
        self._boot_dbm[i] = self.vehicles[i].params.get(self.param)
        self._boot_w[i] = self.fleet.tx_power_w[i]
        self.ticks -= self.ticks % PHASE_EVERY  # re-derive the phases at the next tick
        self._written[i] = False
        self._count[i] = 0

    def phases(self) -> NDArray[np.intp]:
        """``(N,)`` the phase index (into :data:`PHASES`) of every vehicle now; updates the counters."""
        f = self.fleet
        flying = np.array([v.flying for v in self.vehicles], dtype=bool)
        mode = np.array([v.mode for v in self.vehicles])
        armed = f.armed
        changed = np.any(np.abs(f.target_pos_m - self._last_target) > 1e-6, axis=1)
        self._last_target[:] = f.target_pos_m
        self._count = np.where(flying, self._count + (changed & flying), 0)
        speed = np.sqrt(np.einsum("ij,ij->i", f.vel_m_s, f.vel_m_s))
        out = np.full(f.n, _IDX["hold"], dtype=np.intp)
        out[(self._count >= 3) & (speed > HOLD_SPEED_M_S)] = _IDX["move"]
        out[self._count == 2] = _IDX["transit"]
        out[self._count <= 1] = _IDX["takeoff"]
        out[(mode == _LOITER) | (mode == _BRAKE)] = _IDX["hold"]
        out[armed & (mode == _RTL)] = _IDX["rtl"]
        out[armed & (mode == _LAND)] = _IDX["land"]
        on_ground = ~flying & ~(armed & ((mode == _RTL) | (mode == _LAND)))
        out[on_ground] = np.where(self._written[on_ground], _IDX["ground"], _IDX["boot"])
        return out

    def tick(self, dt_s: float) -> None:
        """Evaluate every vehicle at its true position and power (one physics step of ``dt_s`` s).

        The phases are re-derived every :data:`PHASE_EVERY` ticks (the vehicles' modes change at the
        mock's 10 Hz logic rate or on a command); the interference is evaluated at every tick, in
        linear units (dB only in the reports).
        """
        if self._tx_w is not None:
            p_w = self._tx_w
            self._written |= p_w != self._boot_w
        else:
            p_dbm = np.array([v.params.get(self.param) for v in self.vehicles], dtype=float)
            self._written |= p_dbm != self._boot_dbm
            p_w = np.asarray(dbm_to_w(p_dbm), dtype=float)
        if self.ticks % PHASE_EVERY == 0:
            self._phase = self.phases()
            self._boot = self._phase == _IDX["boot"]
            self._phase_count = np.bincount(self._phase, minlength=len(PHASES))
        # the boot default ends at the controller's first write, at this tick, not at the next phase
        # update (a vehicle armed right after its write, within PHASE_EVERY ticks, is not at boot power)
        self._boot &= ~self._written
        ph = self._phase
        self.ticks += 1
        self.time_s += dt_s * self._phase_count
        if self._boot.any():
            self.boot_armed_s += dt_s * int(np.count_nonzero(self._boot & self.fleet.armed))
            self.boot_after_gcs_s += dt_s * sum(1 for i in np.flatnonzero(self._boot) if self.vehicles[i].gcs_seen)
        if not self.capped.any():
            return
        judge(np.ascontiguousarray(p_w, dtype=float), self.world.si_gain(self.fleet.pos_m), self._inv_i_th, ph,
              dt_s, self.worst_ratio, self.worst_sysid, self._sysid_array, self.time_over_s)

    @property
    def worst_db(self) -> NDArray[np.float64]:
        """``(phases, M)`` worst excess over each cap per phase, dB (-inf: not seen)."""
        with np.errstate(divide="ignore"):
            return 10.0 * np.log10(self.worst_ratio)

    # ------------------------------------------------------------------ reports
    def worst_excess_db(self, *, include_boot: bool = False) -> float:
        """The worst excess over every cap (dB) over all phases (``boot`` only if asked)."""
        rows = [k for k, p in enumerate(PHASES) if include_boot or p != "boot"]
        w = self.worst_db[rows]
        return float(w.max()) if w.size else -math.inf

    def summary(self) -> dict[str, Any]:
        """Per phase: worst excess (dB), the SI index and system id where it happened, time over cap
        and time in the phase (vehicle-seconds, summed over vehicles); per SI: its worst excess."""
        phases: dict[str, Any] = {}
        for k, name in enumerate(PHASES):
            if self.time_s[k] == 0.0:
                continue
            row = self.worst_db[k]
            j = int(np.argmax(row)) if row.size else -1
            phases[name] = {
                "worst_excess_db": float(row[j]) if j >= 0 else -math.inf,
                "si": j, "sysid": int(self.worst_sysid[k, j]) if j >= 0 else None,
                "time_over_s": float(self.time_over_s[k]), "time_s": float(self.time_s[k]),
            }
        return {
            "worst_excess_db": self.worst_excess_db(),
            "worst_excess_db_with_boot": self.worst_excess_db(include_boot=True),
            "time_over_s": float(self.time_over_s.sum() - self.time_over_s[_IDX["boot"]]),
            "phases": phases,
"boot_armed_s": self.boot_armed_s,
            "boot_after_gcs_s": self.boot_after_gcs_s,
            "si_worst_excess_db": [float(x) for x in self.worst_db.max(axis=0)] if self.worst_db.size else [],
            "ticks": self.ticks,
        }

    def airborne_summary(self) -> dict[str, Any]:
        """The caps in flight as the result JSON's ``true_caps_in_flight``: the worst excess over a cap
        (dB) and the vehicle-seconds over one while airborne (take-off, transit, move, hold, land, RTL),
        on the ground after the first write, and per phase."""
        air = [_IDX[p] for p in AIRBORNE]
        w = self.worst_db
        worst_air = float(w[air].max()) if w.size else -math.inf
        s = self.summary()
        return {"worst_excess_airborne_db": worst_air,
                "vehicle_s_over_cap_airborne": float(self.time_over_s[air].sum()),
                "worst_excess_ground_db": float(w[_IDX["ground"]].max()) if w.size else -math.inf,
                "vehicle_s_over_cap_ground": float(self.time_over_s[_IDX["ground"]]),
                "phases": s["phases"]}

    def summary_line(self) -> str:
        """One line: the worst excess after boot and where, and the boot default's."""
        s = self.summary()
        worst = max(s["phases"].items(), key=lambda kv: kv[1]["worst_excess_db"] if kv[0] != "boot" else -math.inf,
                    default=None)
        text = "caps: no sample"
        if worst is not None and worst[0] != "boot":
            name, w = worst
            text = (f"caps: worst excess {w['worst_excess_db']:+.2f} dB over I_th ({name}, SI {w['si']}, "
                    f"sysid {w['sysid']}), {s['time_over_s']:.1f} vehicle-s over a cap")
        boot = s["phases"].get("boot")
        if boot is not None:
            text += (f"; at the boot default power {boot['worst_excess_db']:+.2f} dB for "
                     f"{boot['time_over_s']:.1f} vehicle-s")
        return text
