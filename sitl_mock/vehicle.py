"""Mock ArduCopter vehicles: the point-mass flight model and each vehicle's flight logic.

:class:`Fleet` holds the state of all N vehicles as numpy arrays (positions and velocities in the
mission ENU frame, metres and m/s) and steps them together at 50 Hz simulated
(:func:`sitl_mock.kinematics.step`, one compiled loop): a position or
velocity target is turned into a desired velocity by ArduPilot's square-root position controller
(linear near the target, constant deceleration further out), limited by the vehicle's speed,
climb and descent parameters, then reached under its acceleration limits. The ground is the WGS84
ellipsoid at the origin's altitude, which falls below the ENU tangent plane with the distance
(0.8 m at 3.2 km, :func:`ground_curvature`): vehicles start on it, cannot go below it, and stop
sliding on it; altitudes above home are measured from it, as the EKF's are.

:class:`Vehicle` is one vehicle's ArduCopter behaviour on top of the model: flight modes and their
numbers, arming checks (the simulated EKF needs ``ekf_warmup_s`` simulated seconds before it has a
position estimate), guided takeoff and setpoints, LAND and RTL sequences, the landing detector and
auto-disarm, the guided velocity timeout (``GUID_TIMEOUT``), the GCS failsafe, and battery drain;
and the faults a test injects: a reboot on the ground, a lost position estimate, failed sensors
(SYS_STATUS health bits cleared, :meth:`Vehicle.fail_sensors`) and another firmware's MAV_TYPE
(``mav_type``). It speaks in MAV_RESULT values and STATUSTEXT strings but knows nothing about encoding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

import sitl_mock.fence as fence_mod
import sitl_mock.kinematics as kinematics
from controller.core.units import dbm_to_w
from sitl_mock.auto import RUNNING, AutoMission
from sitl_mock.fence import Fence, fence_names
from sitl_mock.kinematics import BATT_CELLS, CTRL_ACC, CTRL_LAND, CTRL_OFF, CTRL_POS, CTRL_VEL, GRAVITY_M_S2
from sitl_mock.params import ParamStore

__all__ = [
    "CTRL_ACC",
    "CTRL_LAND",
    "CTRL_OFF",
    "CTRL_POS",
    "CTRL_VEL",
    "MODE_NAMES",
    "MODE_NUMBERS",
    "PHYSICS_DT_S",
    "Fleet",
    "Vehicle",
    "ground_curvature",
]

#: Flight model step, simulated seconds (50 Hz).
PHYSICS_DT_S = 0.02

# ArduCopter custom_mode numbers (ArduCopter 4.6, a multicopter build: no AUTOROTATE, heli only)
STABILIZE, ACRO, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, CIRCLE, LAND, BRAKE = 0, 1, 2, 3, 4, 5, 6, 7, 9, 17
DRIFT, SPORT, FLIP, AUTOTUNE, POSHOLD, THROW, AVOID_ADSB, GUIDED_NOGPS = 11, 13, 14, 15, 16, 18, 19, 20
SMART_RTL, FLOWHOLD, FOLLOW, ZIGZAG, SYSTEMID, AUTO_RTL, TURTLE = 21, 22, 23, 24, 25, 27, 28
MODE_NUMBERS: dict[str, int] = {
    "STABILIZE": STABILIZE, "ACRO": ACRO, "ALT_HOLD": ALT_HOLD, "AUTO": AUTO, "GUIDED": GUIDED,
    "LOITER": LOITER, "RTL": RTL, "CIRCLE": CIRCLE, "LAND": LAND, "DRIFT": DRIFT, "SPORT": SPORT,
    "FLIP": FLIP, "AUTOTUNE": AUTOTUNE, "POSHOLD": POSHOLD, "BRAKE": BRAKE, "THROW": THROW,
    "AVOID_ADSB": AVOID_ADSB, "GUIDED_NOGPS": GUIDED_NOGPS, "SMART_RTL": SMART_RTL, "FLOWHOLD": FLOWHOLD,
    "FOLLOW": FOLLOW, "ZIGZAG": ZIGZAG, "SYSTEMID": SYSTEMID, "AUTO_RTL": AUTO_RTL, "TURTLE": TURTLE,
}
MODE_NAMES: dict[int, str] = {v: k for k, v in MODE_NUMBERS.items()}
#: The names ArduCopter's modes give themselves in STATUSTEXT (``Mode::name()``).
_TEXT_NAMES = {**MODE_NAMES, SMART_RTL: "SMARTRTL", AUTO_RTL: "AUTO RTL"}
#: Modes whose ``requires_GPS()`` is true: refused while armed without a position estimate.
_NEEDS_POSITION = {AUTO, GUIDED, LOITER, RTL, CIRCLE, DRIFT, POSHOLD, BRAKE, THROW, AVOID_ADSB, SMART_RTL, FOLLOW,
                   ZIGZAG, AUTO_RTL}
#: Modes whose ``allows_arming()`` is true for a GCS arming command.
_ARMABLE = {STABILIZE, ACRO, ALT_HOLD, GUIDED, LOITER, DRIFT, SPORT, POSHOLD, THROW, GUIDED_NOGPS, FLOWHOLD,
            ZIGZAG}
_PILOT_MODES = {STABILIZE, ACRO, ALT_HOLD, LOITER, DRIFT, SPORT, POSHOLD, FLOWHOLD}
_RTL_MODES = {RTL, SMART_RTL, AUTO_RTL}
#: Modes whose ``allows_flip()`` / ``allows_autotune()`` is true (FLOWHOLD is never entered here).
_FLIP_FROM = {ACRO, STABILIZE, ALT_HOLD}
_AUTOTUNE_FROM = {STABILIZE, ALT_HOLD, LOITER, POSHOLD}

# MAV_RESULT
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
# MAV_SEVERITY
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6

_NAV_TAKEOFF, _DO_LAND_START = 22, 189  # MAV_CMD ids

#: Magic param2 of MAV_CMD_COMPONENT_ARM_DISARM that skips the checks (ArduPilot's force value).
FORCE_ARM_MAGIC = 21196.0

LANDED_SPEED_M_S = 0.2
#: Seconds on the ground in LAND before the landing detector trips and the motors disarm.
LAND_DISARM_DELAY_S = 2.0


def ground_curvature(lat_deg: float, alt_m: float) -> tuple[float, float]:
    """How the WGS84 ellipsoid at height ``alt_m`` falls below the ENU tangent plane at ``lat_deg``.

    Returns ``(c_e, c_n)`` in 1/m: the surface is at ``z = -(c_e x**2 + c_n y**2)`` (ENU metres),
    with ``c = 1 / (2 (R + h))`` for the prime-vertical radius along east and the meridian radius
    along north (within 2 micrometres of the exact surface at 3.2 km). This is SITL's ground
    (libraries/SITL/SIM_Aircraft.cpp): ``Aircraft::hagl`` measures height from ``ground_level``, the
    home altitude, and ``ground_height_difference`` is 0 without terrain, so the ground is at home's
    altitude everywhere, which the tangent plane leaves behind with the distance.
    """
    a, f = 6378137.0, 1.0 / 298.257223563
    e2 = f * (2.0 - f)
    s = math.sin(math.radians(lat_deg))
    w = math.sqrt(1.0 - e2 * s * s)
    n_radius, m_radius = a / w, a * (1.0 - e2) / w**3
    return 0.5 / (n_radius + alt_m), 0.5 / (m_radius + alt_m)


class Fleet:
    """Point-mass state of all vehicles, stepped together (mission ENU frame, m, m/s, m/s/s).

    Parameters
    ----------
    home_m:
        ``(N, 3)`` home positions: mission ENU x, y and the height above the ground (0: on it);
        vehicles start there at rest.
    curvature:
        ``(c_e, c_n)`` of :func:`ground_curvature` (zeros: a flat ground at ``z = 0``).
    """

    def __init__(self, home_m: NDArray[np.float64], curvature: tuple[float, float] = (0.0, 0.0)) -> None:
        home = np.asarray(home_m, dtype=float).reshape(-1, 3).copy()
        n = home.shape[0]
        self.n = n
        self.curv_e, self.curv_n = float(curvature[0]), float(curvature[1])
        home[:, 2] += self.ground_z(home)
        self.home_m = home.copy()
        self.pos_m = home.copy()
        self.vel_m_s = np.zeros((n, 3))
        self.acc_m_s2 = np.zeros((n, 3))
        self.yaw_rad = np.zeros(n)
        self.kind = np.zeros(n, dtype=np.int8)
        self.target_pos_m = home.copy()
        self.target_vel_m_s = np.zeros((n, 3))
        #: horizontal acceleration an attitude target asks for (CTRL_ACC: ENU, m/s/s)
        self.target_acc_m_s2 = np.zeros((n, 3))
        self.target_yaw_rad = np.zeros(n)
        self.armed = np.zeros(n, dtype=bool)
        self.vxy_max = np.full(n, 10.0)
        self.vup_max = np.full(n, 2.5)
        self.vdn_max = np.full(n, 1.5)
        self.axy_max = np.full(n, 2.5)
        self.az_max = np.full(n, 1.0)
        self.land_low_m_s = np.full(n, 0.5)
        self.land_high_m_s = np.full(n, 1.5)
        self.land_alt_low_m = np.full(n, 10.0)
        self.batt_capacity_mah = np.full(n, 3300.0)
        self.batt_consumed_mah = np.zeros(n)
        self.current_a = np.zeros(n)
        self.voltage_v = np.full(n, BATT_CELLS * 4.2)
        self.tx_power_w = np.full(n, float(dbm_to_w(20.0)))
        #: ENU z of the ground under each vehicle now, m
        self.ground_m = self.ground_z(self.pos_m)

    def ground_z(self, pos_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """ENU z (m) of the ground under the mission-ENU points ``pos_m`` (``(..., 2)`` or ``(..., 3)``)."""
        x, y = pos_m[..., 0], pos_m[..., 1]
        return -(self.curv_e * x * x + self.curv_n * y * y)

    def step(self, dt_s: float) -> None:
        """Advance every vehicle by ``dt_s`` simulated seconds (:func:`sitl_mock.kinematics.step`)."""
        kinematics.step(dt_s, self.curv_e, self.curv_n, self.pos_m, self.vel_m_s, self.acc_m_s2, self.yaw_rad,
                        self.kind, self.target_pos_m, self.target_vel_m_s, self.target_acc_m_s2,
                        self.target_yaw_rad, self.armed, self.vxy_max, self.vup_max, self.vdn_max, self.axy_max,
                        self.az_max, self.land_low_m_s, self.land_high_m_s, self.land_alt_low_m,
                        self.batt_capacity_mah, self.batt_consumed_mah, self.current_a, self.voltage_v,
                        self.tx_power_w, self.ground_m)

    def battery_remaining(self, i: int) -> float:
        """Remaining battery fraction of vehicle ``i``, in [0, 1]."""
        return min(1.0, max(0.0, 1.0 - float(self.batt_consumed_mah[i]) / float(self.batt_capacity_mah[i])))


@dataclass
class Vehicle:
    """One mock ArduCopter: flight logic over its row ``index`` of the :class:`Fleet`.

    Positions handed to and from this class are mission ENU metres.
    """

    index: int
    sysid: int
    fleet: Fleet
    params: ParamStore
    ekf_warmup_s: float
    mode: int = STABILIZE
    ekf_ready: bool = False
    flying: bool = False
    texts: list[tuple[int, str]] = field(default_factory=list)
    home_changed: bool = False
    touchdown_s: float | None = None
    armed_on_ground_s: float | None = None
    vel_target_s: float = 0.0
    rtl_phase: str = ""
    rtl_phase_s: float = 0.0
    gcs_seen: bool = False
    gcs_last_s: float = 0.0
    gcs_failsafe: bool = False
    target_set: bool = False
    #: Command ids of the stored mission after home (set by the mission protocol), for AUTO's checks.
    mission_commands: tuple[int, ...] = ()
    #: MAV_SYS_STATUS_SENSOR bits reported unhealthy in SYS_STATUS (fault injection: a failed sensor)
    sensor_faults: int = 0
    #: MAV_TYPE the HEARTBEAT reports (fault injection: a vehicle that is not a copter)
    mav_type: int = 2
    #: in a take-off climb (ModeGuided / ModeAuto ``is_taking_off``: until _AutoTakeoff completes)
    taking_off: bool = False
    #: the geofence (AC_Fence), checked at the logic rate
    fence: Fence = field(init=False)

    #: the mission flown in AUTO
    auto: AutoMission = field(init=False)
    #: GUIDED paused by DO_PAUSE_CONTINUE: the control kind and target to resume
    guided_paused: tuple[int, NDArray[np.float64]] | None = None

    def __post_init__(self) -> None:
        self.fence = Fence(self.params, self.text)
        self.auto = AutoMission()
        #: the EKF warm-up from boot, s (a commanded reboot warms up as long again)
        self.boot_warmup_s = self.ekf_warmup_s

    # ---------------------------------------------------------------- state views
    @property
    def armed(self) -> bool:
        return bool(self.fleet.armed[self.index])

    @property
    def pos_m(self) -> NDArray[np.float64]:
        return self.fleet.pos_m[self.index]

    @property
    def home_m(self) -> NDArray[np.float64]:
        return self.fleet.home_m[self.index]

    def z_above_home(self, xy: NDArray[np.float64], alt_m: float) -> float:
        """The ENU z (m) of ``alt_m`` above home at the mission-ENU point ``xy`` (the ground is curved)."""
        f = self.fleet
        home = self.home_m
        return float(f.ground_z(np.asarray(xy, dtype=float)) + (home[2] - f.ground_z(home)) + alt_m)

    def alt_above_home(self, pos_m: NDArray[np.float64]) -> float:
        """Altitude (m) of the mission-ENU point ``pos_m`` above home, as the EKF measures it."""
        f = self.fleet
        home = self.home_m
        return float(pos_m[2] - f.ground_z(pos_m) - (home[2] - f.ground_z(home)))

    def text(self, severity: int, message: str) -> None:
        """Queue a STATUSTEXT (at most 50 characters on the wire)."""
        self.texts.append((severity, message[:50]))

    def apply_params(self, name: str | None = None) -> None:
        """Copy the flight-model limits from the parameters (cm, cm/s, cm/s/s -> m, m/s, m/s/s)."""
        f, i, g = self.fleet, self.index, self.params.effective
        f.vxy_max[i] = g("WPNAV_SPEED") / 100.0
        f.vup_max[i] = g("WPNAV_SPEED_UP") / 100.0
        f.vdn_max[i] = g("WPNAV_SPEED_DN") / 100.0
        f.axy_max[i] = g("WPNAV_ACCEL") / 100.0
        f.az_max[i] = g("WPNAV_ACCEL_Z") / 100.0
        f.land_low_m_s[i] = g("LAND_SPEED") / 100.0
        high = g("LAND_SPEED_HIGH")
        f.land_high_m_s[i] = (high if high > 0 else g("WPNAV_SPEED_DN")) / 100.0
        f.land_alt_low_m[i] = g("LAND_ALT_LOW") / 100.0
        f.batt_capacity_mah[i] = max(g("BATT_CAPACITY"), 1.0)
        f.tx_power_w[i] = float(dbm_to_w(g("RLY_TX_PWR_DBM")))
        if name is None or name.startswith("FENCE_"):
            self.fence.update_params()

    # ---------------------------------------------------------------- control helpers
    def _hold(self) -> None:
        f, i = self.fleet, self.index
        f.target_pos_m[i] = f.pos_m[i]
        f.kind[i] = CTRL_POS if self.armed else CTRL_OFF

    def _land_here(self) -> None:
        f, i = self.fleet, self.index
        f.target_pos_m[i] = f.pos_m[i]
        f.kind[i] = CTRL_LAND if self.armed else CTRL_OFF

    def _disarm(self, reason: str) -> None:
        f, i = self.fleet, self.index
        f.armed[i] = False
        f.kind[i] = CTRL_OFF
        self.flying = self.taking_off = self.auto.auto_armed = False
        self.touchdown_s = None
        self.armed_on_ground_s = None
        self.rtl_phase = ""
        self.text(SEV_INFO, f"Disarming motors ({reason})")

    def hold_here(self) -> None:
        """Hold the position where the vehicle is (a stop)."""
        self._hold()

    def brake(self) -> None:
        """Stop at the stopping point ahead (``AC_WPNav::set_pause``: decelerate along the track)."""
        f, i = self.fleet, self.index
        self._hold()
        v = f.vel_m_s[i]
        speed = float(np.hypot(v[0], v[1]))
        if speed > 1e-3 and self.armed:
            d = speed * speed / (2.0 * max(float(f.axy_max[i]), 1e-3))
            f.target_pos_m[i, 0:2] = f.pos_m[i, 0:2] + v[0:2] / speed * d

    def land_here(self) -> None:
        """Descend and land where the vehicle is."""
        self._land_here()

    def fly_to(self, target_m: NDArray[np.float64]) -> None:
        """Fly to a mission-ENU position (AUTO's navigation; no mode or fence checks)."""
        f, i = self.fleet, self.index
        f.target_pos_m[i] = target_m
        f.kind[i] = CTRL_POS if self.armed else CTRL_OFF

    def start_rtl(self, now_s: float) -> None:
        """The RTL sequence (climb, return, loiter, land) in the current mode."""
        self._start_rtl(now_s)

    def disarm(self, reason: str) -> None:
        """Stop the motors (``reason`` in the STATUSTEXT)."""
        self._disarm(reason)

    def start_climb(self, alt_rel_m: float) -> bool:
        """Take off (or climb) to ``alt_rel_m`` above home where the vehicle is; False when not armed."""
        if not self.armed:
            return False
        f, i = self.fleet, self.index
        z = self.z_above_home(f.pos_m[i], alt_rel_m)
        self.flying = True
        self.touchdown_s = None
        self.auto.auto_armed = True
        if z <= f.pos_m[i, 2] + 0.1:
            return True  # already there: _AutoTakeoff completes at once
        f.target_pos_m[i] = (f.pos_m[i, 0], f.pos_m[i, 1], z)
        f.kind[i] = CTRL_POS
        self.taking_off = True
        return True

    # ---------------------------------------------------------------- commands
    def arm(self, arm: bool, force: bool, now_s: float) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM: returns the MAV_RESULT."""
        if arm:
            if self.armed:
                return ACCEPTED
            if not force:
                if not self.ekf_ready:
                    self.text(SEV_CRITICAL, "Arm: Need Position Estimate")
                    return FAILED
                if self.mode not in _ARMABLE:
                    self.text(SEV_CRITICAL, "Arm: Mode not armable")
                    return FAILED
                why = self.fence.prearm_failure()  # AP_Arming::fence_checks -> AC_Fence::pre_arm_check
                if why is not None:
                    self.text(SEV_CRITICAL, f"Arm: {why}")
                    return FAILED
            self.fleet.armed[self.index] = True
            self._hold()
            self.armed_on_ground_s = now_s
            self.text(SEV_INFO, "Arming motors")
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self.flying and not force:
            return FAILED
        self._disarm("command")
        return ACCEPTED

    def _mode_refusal(self, mode: int) -> str | None:
        """Why ArduCopter's ``Copter::set_mode`` would refuse ``mode`` now (its STATUSTEXT), or None.

        The checks apply while armed only (``ignore_checks = !armed``), except the position check
        (observed on SITL while disarmed too, see below) and the modes that cannot start at all:
        FOLLOW without FOLL_ENABLE, SMART_RTL without a recorded path (it records from arming),
        FLOWHOLD without an optical flow sensor, TURTLE without reversible motors, AUTO_RTL without
        a DO_LAND_START in the mission.
        """
        name = _TEXT_NAMES[mode]
        cmds = self.mission_commands
        failed = f"Mode change to {name} failed: init failed"
        if mode == FOLLOW:
            self.text(SEV_WARNING, "Set FOLL_ENABLE = 1")  # ModeFollow::init says why, then set_mode
            return failed
        if mode in (FLOWHOLD, TURTLE) or (mode == SMART_RTL and not self.armed):
            return failed
        # ModeFlip::init, AutoTune::init, ModeSystemId::init refuse unless flying, whatever
        # ignore_checks says (only allowed from some modes: allows_flip(), allows_autotune())
        if mode == FLIP and (not self.flying or self.mode not in _FLIP_FROM):
            return failed
        if mode == AUTOTUNE and (not self.flying or self.mode not in _AUTOTUNE_FROM):
            return failed
        if mode == SYSTEMID and not self.flying:
            return failed
        if mode == AUTO_RTL and _DO_LAND_START not in cmds:
            return f"Mode change to {name} failed: no DO_LAND_START"
        # ArduCopter's source skips the checks while disarmed (``ignore_checks = !armed``), but SITL
        # master was observed refusing GUIDED "requires position" before the EKF had a position,
        # disarmed (shared/notes/ardupilot-sitl.md): the mock follows the observation for GUIDED,
        # the mode the observation is about, and the source for the others.
        if mode == GUIDED and not self.ekf_ready:
            return f"Mode change to {name} failed: requires position"
        if not self.armed:
            return None
        if mode in _NEEDS_POSITION and not self.ekf_ready:
            return f"Mode change to {name} failed: requires position"
        if mode == AUTO and not cmds:
            return failed  # ModeAuto::init needs a mission
        if mode == AUTO and not self.flying and cmds[0] != _NAV_TAKEOFF:
            self.text(SEV_CRITICAL, "Auto: Missing Takeoff Cmd")
            return failed
        if mode == THROW:
            return failed  # ModeThrow::init: not when armed
        return None

    def set_mode(self, mode: int, now_s: float) -> int:
        """SET_MODE / MAV_CMD_DO_SET_MODE with an ArduCopter custom mode number.

        The mock flies GUIDED, AUTO (:mod:`sitl_mock.auto`), LAND and the RTL modes (SMART_RTL and
        AUTO_RTL as RTL); every other accepted mode holds position.
        """
        if mode == self.mode:
            return ACCEPTED
        if mode not in MODE_NAMES:
            self.text(SEV_WARNING, f"No such mode {mode}")
            return FAILED
        refusal = self._mode_refusal(mode)
        if refusal is not None:
            self.text(SEV_WARNING, refusal)
            return FAILED
        if self.mode == AUTO:
            self.auto.stop()  # Copter::exit_mode: the mission stops where it is
        self.guided_paused = None
        self.mode = mode
        self.target_set = False
        self.taking_off = False
        if self.fence.action() != fence_mod.REPORT_ONLY:
            # Copter::set_mode: a mode change during a breach is the pilot recovering by hand
            self.fence.manual_recovery_start(now_s)
        if mode == LAND:
            self._land_here()
        elif mode in _RTL_MODES:
            self._start_rtl(now_s)
        elif mode == AUTO:
            self.rtl_phase = ""
            self._hold()
            self.auto.start_or_resume(self, now_s)  # ModeAuto::run: waiting_to_start
        else:
            self.rtl_phase = ""
            self._hold()
        return ACCEPTED

    def takeoff(self, alt_rel_m: float, now_s: float) -> int:
        """MAV_CMD_NAV_TAKEOFF to ``alt_rel_m`` above home: GUIDED, armed and landed only."""
        if self.mode != GUIDED or not self.armed or self.flying or not math.isfinite(alt_rel_m):
            return FAILED
        f, i = self.fleet, self.index
        z = self.z_above_home(f.pos_m[i], alt_rel_m)
        if z <= f.pos_m[i, 2] + 0.1:
            return FAILED
        self.start_climb(alt_rel_m)  # do_user_takeoff: auto_armed too
        self.target_set = True
        return ACCEPTED

    def _takeoff_update(self) -> None:
        """``_AutoTakeoff::run`` (ArduCopter/takeoff.cpp): complete once at the target altitude (within
        the stopping distance from 10 % of the climb rate, at least 0.1 m: the mock's controller is a
        first-order lag) and climbing slower than 10 % of WPNAV_SPEED_UP."""
        f, i = self.fleet, self.index
        vup, az = float(f.vup_max[i]), float(f.az_max[i])
        stop_m = max(0.5 * (0.1 * vup) ** 2 / max(az, 1e-6), 0.1)
        if f.pos_m[i, 2] >= f.target_pos_m[i, 2] - stop_m and f.vel_m_s[i, 2] < 0.1 * vup:
            self.taking_off = False

    def _guided_target(self, kind: int, target: NDArray[np.float64], yaw_rad: float | None) -> bool:
        if self.mode != GUIDED or not self.armed or not self.flying:
            return False
        f, i = self.fleet, self.index
        if kind == CTRL_POS:
            # ModeGuided::set_pos_NEU_m: a destination outside the fence is refused
            if not self.fence.destination_ok(target, self.home_m, self.alt_above_home(target)):
                return False
            f.target_pos_m[i] = target
        else:
            f.target_vel_m_s[i] = target
        f.kind[i] = kind
        if yaw_rad is not None:
            f.target_yaw_rad[i] = yaw_rad
        self.target_set = True
        self.taking_off = False  # ModeGuided leaves SubMode::TakeOff for the new target
        return True

    def goto(self, target_m: NDArray[np.float64], yaw_rad: float | None = None) -> bool:
        """Guided position target (mission ENU, m), held until replaced; ignored outside GUIDED or on the ground."""
        return self._guided_target(CTRL_POS, target_m, yaw_rad)

    def reposition(self, target_m: NDArray[np.float64], change_mode: bool, now_s: float) -> int:
        """MAV_CMD_DO_REPOSITION to a mission-ENU target (``handle_command_int_do_reposition``,
        ArduCopter/GCS_MAVLink_Copter.cpp): outside GUIDED DENIED unless ``change_mode`` (then GUIDED,
        MAVProxy's "fly here"); FAILED for a target outside the fence or a refused mode change."""
        if self.mode != GUIDED and not change_mode:
            return DENIED
        if not self.fence.destination_ok(target_m, self.home_m, self.alt_above_home(target_m)):
            return FAILED
        if self.mode != GUIDED and self.set_mode(GUIDED, now_s) != ACCEPTED:
            return FAILED
        self.goto(target_m)  # on the ground GUIDED keeps it and does not take off
        return ACCEPTED

    def set_velocity(self, vel_m_s: NDArray[np.float64], now_s: float, yaw_rad: float | None = None) -> bool:
        """Guided velocity target (ENU, m/s), held for GUID_TIMEOUT simulated seconds."""
        if not self._guided_target(CTRL_VEL, vel_m_s, yaw_rad):
            return False
        self.vel_target_s = now_s
        return True

    def mission_start(self, first: float, last: float, now_s: float) -> int:
        """MAV_CMD_MISSION_START (``handle_MAV_CMD_MISSION_START``): AUTO, ``auto_armed``, the mission
        started or resumed; a first or last item is DENIED."""
        if first != 0 or last != 0:
            return DENIED
        if self.set_mode(AUTO, now_s) != ACCEPTED:
            return FAILED
        self.auto.auto_armed = True
        if self.auto.state != RUNNING:
            self.auto.start_or_resume(self, now_s)
        return ACCEPTED

    def pause_continue(self, action: float) -> int:
        """MAV_CMD_DO_PAUSE_CONTINUE (``handle_command_pause_continue``): 0 pauses AUTO on its way to a
        waypoint or GUIDED, 1 resumes; other modes FAILED with ArduCopter's text."""
        act = int(action) if math.isfinite(action) else -1
        if act not in (0, 1):
            return DENIED
        f, i = self.fleet, self.index
        if self.mode == AUTO:
            ok = self.auto.pause(self) if act == 0 else self.auto.resume(self)
        elif self.mode == GUIDED:
            ok = True
            if act == 0 and self.guided_paused is None and self.armed:
                self.guided_paused = (int(f.kind[i]), f.target_pos_m[i].copy())
                self.brake()
            elif act == 1 and self.guided_paused is not None:
                f.kind[i], f.target_pos_m[i] = self.guided_paused
                self.guided_paused = None
        else:
            ok = False
        if not ok:
            self.text(SEV_INFO, "Failed to pause" if act == 0 else "Failed to resume")
        return ACCEPTED if ok else FAILED

    def set_attitude(self, roll_rad: float, pitch_rad: float, yaw_rad: float | None, thrust: float,
                     now_s: float) -> bool:
        """SET_ATTITUDE_TARGET in GUIDED / GUIDED_NOGPS (``ModeGuided::set_angle``): the tilt
        accelerates the vehicle (g tan), the thrust is a climb rate (0.5 holds the altitude), held
        for GUID_TIMEOUT seconds."""
        if self.mode not in (GUIDED, GUIDED_NOGPS) or not self.armed or not self.flying:
            return False
        f, i = self.fleet, self.index
        yaw = float(f.yaw_rad[i]) if yaw_rad is None else yaw_rad
        a_fwd, a_right = -GRAVITY_M_S2 * math.tan(pitch_rad), GRAVITY_M_S2 * math.tan(roll_rad)
        # body forward/right -> ENU (yaw from north, clockwise)
        f.target_acc_m_s2[i] = (a_fwd * math.sin(yaw) + a_right * math.cos(yaw),
                                a_fwd * math.cos(yaw) - a_right * math.sin(yaw), 0.0)
        climb = (thrust - 0.5) * 2.0
        f.target_vel_m_s[i] = (0.0, 0.0, climb * (f.vup_max[i] if climb > 0 else f.vdn_max[i]))
        f.target_yaw_rad[i] = yaw
        f.kind[i] = CTRL_ACC
        self.target_set = True
        self.taking_off = False
        self.vel_target_s = now_s
        return True

    def terminate(self) -> int:
        """MAV_CMD_DO_FLIGHTTERMINATION: the motors stop at once, flying or not (the vehicle falls)."""
        if self.armed:
            self._disarm("termination")
        return ACCEPTED

    def set_speed(self, speed_m_s: float) -> int:
        """MAV_CMD_DO_CHANGE_SPEED: a new horizontal speed until the parameter changes."""
        if not math.isfinite(speed_m_s) or speed_m_s <= 0:
            return ACCEPTED if speed_m_s == -1 else FAILED
        self.fleet.vxy_max[self.index] = speed_m_s
        return ACCEPTED

    # ---------------------------------------------------------------- fault injection
    def reboot(self, now_s: float, warmup_s: float) -> bool:
        """Reboot on the ground: disarmed, STABILIZE, EKF warming up again for ``warmup_s``
        simulated seconds; parameters kept. Refused (False) while flying, as ArduPilot does."""
        if self.flying:
            return False
        if self.armed:
            self._disarm("reboot")
        self.auto.stop()
        self.mode = STABILIZE
        self.ekf_ready = False
        self.ekf_warmup_s = now_s + warmup_s
        self.target_set = False
        self.gcs_seen = self.gcs_failsafe = False
        self.text(SEV_INFO, "Rebooting")
        return True

    def fail_sensors(self, mask: int) -> None:
        """Report the MAV_SYS_STATUS_SENSOR bits of ``mask`` unhealthy in SYS_STATUS (0: all healthy
        again), as ArduCopter does when a sensor fails; the flight model is not affected."""
        self.sensor_faults = int(mask)
        if mask:
            self.text(SEV_CRITICAL, "Sensor failure")

    def lose_position(self, now_s: float, for_s: float) -> None:
        """GPS and the EKF's position lost for ``for_s`` simulated seconds (0, 0 positions, EKF flags
        without a position), as after a GPS failure; the vehicle keeps flying where it is."""
        self.ekf_ready = False
        self.ekf_warmup_s = now_s + for_s

    def set_down_armed(self, now_s: float) -> None:
        """Put the vehicle on the ground below where it is, armed in GUIDED, motors idling (a
        vehicle another GCS armed and never launched); DISARM_DELAY then counts from now."""
        f, i = self.fleet, self.index
        f.pos_m[i, 2] = f.ground_m[i] = f.ground_z(f.pos_m[i])
        f.vel_m_s[i] = 0.0
        f.armed[i] = True
        self.mode = GUIDED
        self.flying = False
        self.touchdown_s = None
        self.rtl_phase = ""
        self.armed_on_ground_s = now_s
        self._hold()

    # ---------------------------------------------------------------- RTL
    def _start_rtl(self, now_s: float) -> None:
        if not self.armed or not self.flying:
            self.rtl_phase = ""
            self._hold()
            return
        self.rtl_phase = "climb"
        self.rtl_phase_s = now_s
        f, i = self.fleet, self.index
        rtl_z = self.z_above_home(f.pos_m[i], self.params.get("RTL_ALT") / 100.0)
        f.target_pos_m[i] = (f.pos_m[i, 0], f.pos_m[i, 1], max(f.pos_m[i, 2], rtl_z))
        f.kind[i] = CTRL_POS

    def _rtl_update(self, now_s: float) -> None:
        f, i = self.fleet, self.index
        p, tgt = f.pos_m[i], f.target_pos_m[i]
        if self.rtl_phase == "climb" and abs(p[2] - tgt[2]) < 0.5:
            self.rtl_phase, self.rtl_phase_s = "return", now_s
            f.target_pos_m[i, 0:2] = self.home_m[0:2]
        elif self.rtl_phase == "return" and math.hypot(p[0] - tgt[0], p[1] - tgt[1]) < 1.0:
            self.rtl_phase, self.rtl_phase_s = "loiter", now_s
        elif self.rtl_phase == "loiter" and now_s - self.rtl_phase_s >= self.params.get("RTL_LOIT_TIME") / 1000.0:
            self.rtl_phase = "land"
            f.kind[i] = CTRL_LAND

    # ---------------------------------------------------------------- periodic logic
    def gcs_heartbeat(self, now_s: float) -> None:
        """A HEARTBEAT from the GCS system id (MAV_GCS_SYSID) arrived."""
        self.gcs_seen = True
        self.gcs_last_s = now_s
        if self.gcs_failsafe:
            self.gcs_failsafe = False
            self.text(SEV_CRITICAL, "GCS Failsafe Cleared")

    def update(self, now_s: float) -> None:
        """Slow logic (10 Hz simulated): EKF, landing detector, disarm, timeouts, RTL, failsafe."""
        f, i = self.fleet, self.index
        if not self.ekf_ready and now_s >= self.ekf_warmup_s:
            self.ekf_ready = True
            self.home_changed = True
            self.text(SEV_INFO, "EKF3 IMU0 is using GPS")
        if self.ekf_ready and self.fence.enabled_fences | self.fence.breaches:
            self._fence_check(now_s)
        if not self.armed:
            return
        p, v = f.pos_m[i], f.vel_m_s[i]
        on_ground = p[2] <= f.ground_m[i] + 0.01 and abs(v[2]) < LANDED_SPEED_M_S
        if self.flying:
            tgt = f.target_pos_m[i]
            descending = f.kind[i] in (CTRL_LAND, CTRL_VEL) or tgt[2] <= f.ground_z(tgt) + 0.05
            if on_ground and descending:
                if self.touchdown_s is None:
                    self.touchdown_s = now_s
                elif now_s - self.touchdown_s >= LAND_DISARM_DELAY_S:
                    self.flying = False
                    self.touchdown_s = None
                    if self.mode == LAND or self.mode in _RTL_MODES:
                        self._disarm("landed")
                        return
                    self.armed_on_ground_s = now_s
            else:
                self.touchdown_s = None
        else:
            delay = self.params.get("DISARM_DELAY")
            if delay > 0 and self.armed_on_ground_s is not None and now_s - self.armed_on_ground_s >= delay:
                self._disarm("auto disarm")
                return
        if f.kind[i] in (CTRL_VEL, CTRL_ACC) and now_s - self.vel_target_s > self.params.get("GUID_TIMEOUT"):
            # ArduCopter stops (zero velocity; level, zero climb) when targets stop arriving
            f.target_vel_m_s[i] = 0.0
            f.target_acc_m_s2[i] = 0.0
        if self.taking_off:
            self._takeoff_update()
        if self.rtl_phase and (self.mode in _RTL_MODES or self.mode == AUTO):
            self._rtl_update(now_s)
        if self.mode == AUTO:
            self.auto.update(self, now_s)
        self._failsafe_check(now_s)

    def _fence_check(self, now_s: float) -> None:
        """``Copter::fence_checks_async`` and ``Copter::fence_check`` (ArduCopter/fence.cpp): check
        the fence, and on a new breach of an armed vehicle say so and take FENCE_ACTION."""
        fence, p = self.fence, self.pos_m
        orig = fence.breaches
        new = fence.check(p, self.home_m, self.alt_above_home(p), now_s)
        if not new and orig and not fence.breaches and self.flying:
            self.text(SEV_NOTICE, "Fence breach cleared")
        if not self.armed or not new:
            return
        if self.flying:
            self.text(SEV_NOTICE, f"{fence_names(new)} breached")
        act = fence.action()
        if act == fence_mod.REPORT_ONLY:
            return
        if not self.flying:
            self._disarm("fence breach")
            return
        chain: tuple[int, ...]
        if fence.breach_distance(new) > fence_mod.GIVE_UP_DISTANCE_M or act == fence_mod.ALWAYS_LAND:
            chain = (LAND,)
        elif act == fence_mod.SMART_RTL:
            chain = (SMART_RTL, RTL, LAND)
        elif act == fence_mod.BRAKE:
            chain = (BRAKE, LAND)
        elif act == fence_mod.SMART_RTL_OR_LAND:
            chain = (SMART_RTL, LAND)
        else:
            chain = (RTL, LAND)
        for mode in chain:
            if self.set_mode(mode, now_s) == ACCEPTED:
                return

    def _failsafe_check(self, now_s: float) -> None:
        action = int(self.params.get("FS_GCS_ENABLE"))
        if action == 0 or not self.gcs_seen or self.gcs_failsafe:
            return
        if now_s - self.gcs_last_s < self.params.get("FS_GCS_TIMEOUT"):
            return
        self.gcs_failsafe = True
        self.text(SEV_CRITICAL, "GCS Failsafe")
        options = int(self.params.get("FS_OPTIONS"))
        if not self.flying:
            self._disarm("GCS failsafe")
            return
        if (options & 16 and self.mode in _PILOT_MODES) or (options & 2 and self.mode == AUTO):
            return
        if options & 8 and (self.mode == LAND or self.rtl_phase == "land"):
            return
        # 1, 2, 3, 6: RTL (SmartRTL and DO_LAND_START fall back to RTL); 4, 5, 7: LAND
        self.set_mode(RTL if action in (1, 2, 3, 6) else LAND, now_s)
