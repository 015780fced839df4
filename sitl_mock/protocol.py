"""MAVLink 2 for one mock vehicle: decode what arrives, act on it as ArduCopter does, encode replies.

:class:`VehicleLink` owns a vehicle's pymavlink objects (the generated ``ardupilotmega`` dialect,
MAVLink 2): one ``MAVLink`` instance encodes everything the vehicle sends (sysid ``i + 1``, compid 1,
signed when a key is set) and a second one parses datagrams. Each datagram is parsed on its own, so a
truncated frame can never swallow the next datagram, and every parser exception (bad CRC, bad
length, garbage) is caught and the parse resynchronises on the next byte: a bad frame costs nothing
but itself. With signing on, frames are checked by :class:`~controller.links.signature.SignatureChecker`.

Handled as ArduCopter handles them: HEARTBEAT (GCS presence for the failsafe), SET_MODE,
COMMAND_LONG / COMMAND_INT (arm/disarm, DO_SET_MODE, NAV_TAKEOFF, NAV_LAND, NAV_RETURN_TO_LAUNCH,
DO_CHANGE_SPEED, CONDITION_YAW, DO_REPOSITION, SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL,
REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION; anything else
MAV_RESULT_UNSUPPORTED), the parameter protocol, REQUEST_DATA_STREAM with ArduPilot's stream groups,
SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, TIMESYNC and the read side of the mission protocol
(the mission holds only home, as on a fresh ArduCopter).

Positions: the vehicle's local NED frame is NED about its own home (ArduPilot's EKF origin is where
the vehicle got its first fix); global frames go through the mission's :class:`~controller.core.frames.GeoOrigin`.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from controller.core.frames import GeoOrigin
from controller.links.signature import SignatureChecker
from sitl_mock.params import ParamStore
from sitl_mock.vehicle import (
    ACCEPTED,
    CTRL_LAND,
    CTRL_VEL,
    FAILED,
    FORCE_ARM_MAGIC,
    GUIDED,
    LAND,
    RTL,
    UNSUPPORTED,
    Vehicle,
)

__all__ = ["STREAM_GROUPS", "STREAM_MSG_IDS", "Clock", "Faults", "StreamTable", "VehicleLink", "mavlink"]

M = mavlink
log = logging.getLogger(__name__)
#: Messages the vehicle can stream at a set interval (column order of the stream table).
STREAM_MSG_IDS: tuple[int, ...] = (
    M.MAVLINK_MSG_ID_HEARTBEAT,
    M.MAVLINK_MSG_ID_SYS_STATUS,
    M.MAVLINK_MSG_ID_SYSTEM_TIME,
    M.MAVLINK_MSG_ID_GPS_RAW_INT,
    M.MAVLINK_MSG_ID_ATTITUDE,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    M.MAVLINK_MSG_ID_MISSION_CURRENT,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    M.MAVLINK_MSG_ID_VFR_HUD,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED,
    M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT,
    M.MAVLINK_MSG_ID_BATTERY_STATUS,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    M.MAVLINK_MSG_ID_HOME_POSITION,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
)
STREAM_COLUMN: dict[int, int] = {mid: c for c, mid in enumerate(STREAM_MSG_IDS)}
#: REQUEST_DATA_STREAM groups (MAV_DATA_STREAM id -> messages), ArduCopter's SRn_ groups restricted
#: to the messages the mock implements; NAMED_VALUE_FLOAT "RLY_PWR" rides in EXTRA3.
STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    M.MAV_DATA_STREAM_RAW_SENSORS: (),
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (
        M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_MISSION_CURRENT, M.MAVLINK_MSG_ID_GPS_RAW_INT,
        M.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT, M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    ),
    M.MAV_DATA_STREAM_RC_CHANNELS: (),
    M.MAV_DATA_STREAM_RAW_CONTROLLER: (),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (
        M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_BATTERY_STATUS,
        M.MAVLINK_MSG_ID_EKF_STATUS_REPORT, M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
    ),
}

CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
)
#: ArduCopter 4.6.2, official release: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE
FLIGHT_SW_VERSION = (4 << 24) | (6 << 16) | (2 << 8) | M.FIRMWARE_VERSION_TYPE_OFFICIAL
FLIGHT_CUSTOM_VERSION = b"mocksitl"

SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_PREARM_CHECK
)
SENSORS_NOT_READY = SENSORS & ~(M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_PREARM_CHECK)
EKF_FLAGS_READY = (
    M.EKF_ATTITUDE | M.EKF_VELOCITY_HORIZ | M.EKF_VELOCITY_VERT | M.EKF_POS_HORIZ_REL
    | M.EKF_POS_HORIZ_ABS | M.EKF_POS_VERT_ABS | M.EKF_PRED_POS_HORIZ_REL | M.EKF_PRED_POS_HORIZ_ABS
)
EKF_FLAGS_WARMUP = M.EKF_ATTITUDE | M.EKF_VELOCITY_VERT | M.EKF_POS_VERT_ABS | M.EKF_CONST_POS_MODE

# SET_POSITION_TARGET type_mask bits
_POS_IGNORE = 0x7
_VEL_IGNORE = 0x38
_YAW_IGNORE = 0x400
_LOCAL_FRAMES = (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_OFFSET_NED, M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED)
_GLOBAL_FRAMES = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
_RELATIVE_FRAMES = (
    M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
    M.MAV_FRAME_GLOBAL_TERRAIN_ALT, M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
)
#: Parameters sent per vehicle per loop turn while answering PARAM_REQUEST_LIST.
PARAM_BURST = 20


@dataclass
class Clock:
    """Simulated time shared by the swarm: ``sim_s`` since boot, and the Unix time at boot."""

    sim_s: float = 0.0
    unix0_s: float = 0.0
    speedup: float = 1.0


class StreamTable:
    """Message intervals of every vehicle, as arrays: rows are vehicles, columns :data:`STREAM_MSG_IDS`.

    Times are simulated seconds (telemetry rates are in simulated time, as on SITL with a speedup).
    Only HEARTBEAT streams (1 Hz) until a client asks for more, as ArduCopter's stream rates default
    to zero.
    """

    def __init__(self, n: int) -> None:
        m = len(STREAM_MSG_IDS)
        self.interval_s = np.full((n, m), np.inf)
        self.next_due_s = np.full((n, m), np.inf)
        hb = STREAM_COLUMN[M.MAVLINK_MSG_ID_HEARTBEAT]
        self.interval_s[:, hb] = 1.0
        # spread the vehicles' heartbeats over the second
        self.next_due_s[:, hb] = np.arange(n) / max(n, 1)

    def set(self, i: int, msg_id: int, interval_s: float, now_s: float) -> None:
        """Stream ``msg_id`` from vehicle ``i`` every ``interval_s`` (<= 0: stop)."""
        c = STREAM_COLUMN[msg_id]
        if interval_s <= 0:
            self.interval_s[i, c] = np.inf
            self.next_due_s[i, c] = np.inf
        else:
            self.interval_s[i, c] = interval_s
            self.next_due_s[i, c] = now_s

    def interval_us(self, i: int, msg_id: int) -> int:
        iv = self.interval_s[i, STREAM_COLUMN[msg_id]]
        return -1 if not np.isfinite(iv) else int(round(iv * 1e6))

    def take_due(self, now_s: float) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """(vehicle rows, columns) due at ``now_s``; their next times are advanced."""
        rows, cols = np.nonzero(self.next_due_s <= now_s)
        if rows.size:
            nxt = self.next_due_s[rows, cols] + self.interval_s[rows, cols]
            # a vehicle that fell behind (a long pause) resumes its rate rather than bursting
            late = nxt <= now_s
            nxt[late] = now_s + self.interval_s[rows[late], cols[late]]
            self.next_due_s[rows, cols] = nxt
        return rows, cols

    def next_due(self) -> float:
        return float(self.next_due_s.min()) if self.next_due_s.size else math.inf


class Faults:
    """Per-vehicle fault injection, set from tests through :class:`~sitl_mock.swarm.MockSwarm`.

    Attributes
    ----------
    drop_prob:
        Probability that a datagram (either direction) is lost.
    latency_s:
        Wall-clock delay added to every datagram, each way.
    duplicate_prob:
        Probability that a sent datagram is sent twice.
    reject_commands:
        Command id -> MAV_RESULT to answer instead of executing it.
    ignore_messages:
        Message ids the vehicle silently ignores (e.g. PARAM_SET: a vehicle that is alive but never
        confirms a parameter write).
    killed:
        No traffic at all in either direction (the vehicle keeps flying); revive clears it.
    """

    def __init__(self) -> None:
        self.drop_prob = 0.0
        self.latency_s = 0.0
        self.duplicate_prob = 0.0
        self.reject_commands: dict[int, int] = {}
        self.ignore_messages: set[int] = set()
        self.killed = False

    @property
    def active(self) -> bool:
        return self.drop_prob > 0 or self.latency_s > 0 or self.duplicate_prob > 0 or self.killed


class VehicleLink:
    """One vehicle's MAVLink endpoint logic (no sockets: the swarm moves the bytes).

    Parameters
    ----------
    vehicle:
        The vehicle's flight logic.
    geo:
        Callable returning the ``(N, 3)`` (lat_deg, lon_deg, alt_m AMSL) of every vehicle now.
    home_lla:
        ``(lat_deg, lon_deg, alt_m AMSL)`` of the vehicle's home (its EKF origin).
    origin:
        The mission's :class:`~controller.core.frames.GeoOrigin` (used for every geodetic conversion).
    clock:
        The swarm's :class:`Clock` (simulated seconds since boot, Unix time at boot).
    signing_key:
        32-byte key, or None for no signing.
    """

    def __init__(self, vehicle: Vehicle, geo: Callable[[], NDArray[np.float64]], home_lla: NDArray[np.float64],
                 origin: GeoOrigin, clock: Clock, signing_key: bytes | None = None) -> None:
        self.v = vehicle
        self.i = vehicle.index
        self.sysid = vehicle.sysid
        self.params: ParamStore = vehicle.params
        self.geo = geo
        self.origin = origin
        self.clock = clock
        self.home_lla = np.asarray(home_lla, dtype=float)
        self.home_int = (int(round(self.home_lla[0] * 1e7)), int(round(self.home_lla[1] * 1e7)),
                         int(round(self.home_lla[2] * 1000)))
        self.enc = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        self.dec = mavlink.MAVLink(None, srcSystem=self.sysid, srcComponent=1)
        self.dec.robust_parsing = True
        self.checker: SignatureChecker | None = None
        if signing_key is not None:
            self.checker = SignatureChecker(signing_key)
            self.enc.signing.secret_key = signing_key
            self.enc.signing.sign_outgoing = True
            self.enc.signing.link_id = 0
            self.enc.signing.timestamp = self.checker.timestamp
        self.home_alt_m = float(self.home_lla[2])
        self._encoders = {mid: getattr(self, f"_tx_{mavlink.mavlink_map[mid].msgname.lower()}")
                          for mid in STREAM_MSG_IDS}
        self.faults = Faults()
        self.out: list[bytes] = []
        self.param_cursor: int | None = None
        self.streams: StreamTable | None = None
        self.received = 0
        self.rejected = 0
        self.bad_frames = 0
        self.handler_errors = 0
        self.sent = 0
        # set log_rx to count what clients send (by type, command and requested message id) in
        # seen_types: how the MAVSDK connect sequence in the docs was found
        self.seen_types: dict[str, int] = {}
        self.log_rx = False

    # ------------------------------------------------------------------ encode
    def send(self, msg: Any) -> None:
        """Encode ``msg`` with this vehicle's MAVLink object and queue the bytes."""
        enc = self.enc
        self.out.append(msg.pack(enc))
        enc.seq = (enc.seq + 1) & 0xFF
        self.sent += 1

    def tick_signing(self) -> None:
        """Keep the outgoing signing timestamp at least the wall clock (as the spec asks)."""
        if self.checker is not None:
            now = self.checker.tick()
            if self.enc.signing.timestamp < now:
                self.enc.signing.timestamp = now

    def time_boot_ms(self) -> int:
        return int(self.clock.sim_s * 1000.0) & 0xFFFFFFFF

    def time_usec(self) -> int:
        return int(self.clock.sim_s * 1e6)

    def flush_texts(self) -> None:
        v = self.v
        if v.texts:
            for severity, text in v.texts:
                self.send(self.enc.statustext_encode(severity, text.encode("ascii", "replace")))
            v.texts.clear()
        if v.home_changed:
            v.home_changed = False
            self.send_home()

    # ------------------------------------------------------------------ telemetry encoders
    def base_mode(self) -> int:
        mode = self.v.mode
        bm = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
              | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED)
        if mode in (3, 4, 5, 6, 17):
            bm |= M.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.v.armed:
            bm |= M.MAV_MODE_FLAG_SAFETY_ARMED
        return bm

    def telemetry(self, msg_id: int) -> None:
        """Queue one instance of a streamed message (``msg_id`` from :data:`STREAM_MSG_IDS`)."""
        self._encoders[msg_id]()

    def _tx_heartbeat(self) -> None:
        v = self.v
        status = M.MAV_STATE_CRITICAL if v.gcs_failsafe else (M.MAV_STATE_ACTIVE if v.armed else M.MAV_STATE_STANDBY)
        self.send(self.enc.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                            self.base_mode(), v.mode, status, 3))

    def _tx_global_position_int(self) -> None:
        i = self.i
        lat, lon, alt = self.geo()[i].tolist()
        vx, vy, vz = self.v.fleet.vel_m_s[i].tolist()
        self.send(self.enc.global_position_int_encode(
            self.time_boot_ms(), int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
            int(round((alt - self.home_alt_m) * 1000)), _i16(vy * 100), _i16(vx * 100), _i16(-vz * 100),
            self._hdg_cdeg()))

    def _tx_local_position_ned(self) -> None:
        f, i = self.v.fleet, self.i
        dx, dy, dz = (f.pos_m[i] - f.home_m[i]).tolist()
        vx, vy, vz = f.vel_m_s[i].tolist()
        self.send(self.enc.local_position_ned_encode(self.time_boot_ms(), dy, dx, -dz, vy, vx, -vz))

    def _tx_attitude(self) -> None:
        roll, pitch, yaw = self._euler()
        self.send(self.enc.attitude_encode(self.time_boot_ms(), roll, pitch, yaw, 0.0, 0.0, 0.0))

    def _tx_attitude_quaternion(self) -> None:
        q = _quat(*self._euler())
        self.send(self.enc.attitude_quaternion_encode(self.time_boot_ms(), q[0], q[1], q[2], q[3], 0.0, 0.0, 0.0,
                                                      [0.0, 0.0, 0.0, 0.0]))

    def _tx_sys_status(self) -> None:
        v, f, i = self.v, self.v.fleet, self.i
        health = SENSORS if v.ekf_ready else SENSORS_NOT_READY
        self.send(self.enc.sys_status_encode(SENSORS, SENSORS, health, 200, int(f.voltage_v[i] * 1000),
                                             int(f.current_a[i] * 100), int(f.battery_remaining(i) * 100),
                                             0, 0, 0, 0, 0, 0, 0, 0, 0))

    def _tx_battery_status(self) -> None:
        f, i = self.v.fleet, self.i
        voltages = [int(f.voltage_v[i] * 1000)] + [65535] * 9
        consumed_mah = float(f.batt_consumed_mah[i])
        energy_hj = int(consumed_mah * 3.6 * 14.8 / 100)
        self.send(self.enc.battery_status_encode(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 32767,
                                                 voltages, int(f.current_a[i] * 100), int(consumed_mah),
                                                 energy_hj, int(f.battery_remaining(i) * 100)))

    def _tx_gps_raw_int(self) -> None:
        i = self.i
        lat, lon, alt = self.geo()[i].tolist()
        vx, vy, _ = self.v.fleet.vel_m_s[i].tolist()
        gs = math.hypot(vx, vy)
        cog = int(math.degrees(math.atan2(vx, vy)) % 360 * 100) if gs > 0.2 else 65535
        self.send(self.enc.gps_raw_int_encode(self.time_usec(), M.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
                                              int(round(lon * 1e7)), int(round(alt * 1000)), 121, 200,
                                              int(gs * 100), cog, 10))

    def _tx_vfr_hud(self) -> None:
        v, i = self.v, self.i
        alt = float(self.geo()[i, 2])
        vx, vy, vz = v.fleet.vel_m_s[i].tolist()
        gs = math.hypot(vx, vy)
        throttle = 0 if not v.armed else (50 if v.flying else 10)
        self.send(self.enc.vfr_hud_encode(gs, gs, self._hdg_cdeg() // 100, throttle, alt, vz))

    def _tx_system_time(self) -> None:
        self.send(self.enc.system_time_encode(int((self.clock.unix0_s + self.clock.sim_s) * 1e6),
                                              self.time_boot_ms()))

    def _tx_ekf_status_report(self) -> None:
        ready = self.v.ekf_ready
        var = 0.05 if ready else 1.0
        self.send(self.enc.ekf_status_report_encode(EKF_FLAGS_READY if ready else EKF_FLAGS_WARMUP,
                                                    var, var, var, 0.02, 0.0, 0.0))

    def _tx_extended_sys_state(self) -> None:
        self.send(self.enc.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self._landed_state()))

    def _tx_mission_current(self) -> None:
        self.send(self.enc.mission_current_encode(0, 1, M.MISSION_STATE_NO_MISSION, 0))

    def _tx_home_position(self) -> None:
        self.send_home()

    def _tx_gps_global_origin(self) -> None:
        if self.v.ekf_ready:
            self.send(self.enc.gps_global_origin_encode(*self.home_int, self.time_usec()))

    def _tx_named_value_float(self) -> None:
        self.send(self.enc.named_value_float_encode(self.time_boot_ms(), b"RLY_PWR",
                                                    self.params.get("RLY_TX_PWR_DBM")))

    def _target_mask(self) -> int:
        # what the vehicle is following: a position (velocity etc. ignored) or a velocity
        return 0xDC7 if self.v.fleet.kind[self.i] == CTRL_VEL else 0xDF8

    def _tx_position_target_global_int(self) -> None:
        v, f, i = self.v, self.v.fleet, self.i
        if v.mode == GUIDED and v.target_set:
            lat, lon, alt = self.origin.enu_to_global_int(f.target_pos_m[i])
            tvx, tvy, tvz = f.target_vel_m_s[i].tolist()
            self.send(self.enc.position_target_global_int_encode(
                self.time_boot_ms(), M.MAV_FRAME_GLOBAL_INT, self._target_mask(), lat, lon, alt, tvy, tvx, -tvz,
                0.0, 0.0, 0.0, float(f.target_yaw_rad[i]), 0.0))

    def _tx_position_target_local_ned(self) -> None:
        v, f, i = self.v, self.v.fleet, self.i
        if v.mode == GUIDED and v.target_set:
            dx, dy, dz = (f.target_pos_m[i] - f.home_m[i]).tolist()
            tvx, tvy, tvz = f.target_vel_m_s[i].tolist()
            self.send(self.enc.position_target_local_ned_encode(
                self.time_boot_ms(), M.MAV_FRAME_LOCAL_NED, self._target_mask(), dy, dx, -dz, tvy, tvx, -tvz,
                0.0, 0.0, 0.0, float(f.target_yaw_rad[i]), 0.0))

    def send_home(self) -> bool:
        """HOME_POSITION, once home is set (when the EKF has a position); False before."""
        if not self.v.ekf_ready:
            return False
        self.send(self.enc.home_position_encode(*self.home_int, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                0.0, 0.0, 0.0, self.time_usec()))
        return True

    def send_autopilot_version(self) -> None:
        """AUTOPILOT_VERSION as ArduCopter fills it: capabilities, firmware version, a per-vehicle uid."""
        uid = 0x4D4F434B00000000 | self.sysid
        self.send(self.enc.autopilot_version_encode(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, FLIGHT_CUSTOM_VERSION, b"\0" * 8, b"\0" * 8,
            0, 0, uid, [0] * 18))

    def _hdg_cdeg(self) -> int:
        return int(math.degrees(float(self.v.fleet.yaw_rad[self.i])) % 360.0 * 100) % 36000

    def _euler(self) -> tuple[float, float, float]:
        f, i = self.v.fleet, self.i
        yaw = float(f.yaw_rad[i])
        ax, ay, _ = f.acc_m_s2[i].tolist()
        # ENU accel -> body forward/right (NED yaw from north); the tilt that produces it
        a_fwd = ay * math.cos(yaw) + ax * math.sin(yaw)
        a_right = -ay * math.sin(yaw) + ax * math.cos(yaw)
        return math.atan2(a_right, 9.80665), -math.atan2(a_fwd, 9.80665), _wrap_pi(yaw)

    def _landed_state(self) -> int:
        v = self.v
        if not v.armed or not v.flying:
            return M.MAV_LANDED_STATE_ON_GROUND
        f, i = v.fleet, self.i
        if f.kind[i] == CTRL_LAND:
            return M.MAV_LANDED_STATE_LANDING
        if f.pos_m[i, 2] < 0.5 and f.vel_m_s[i, 2] > 0.1:
            return M.MAV_LANDED_STATE_TAKEOFF
        return M.MAV_LANDED_STATE_IN_AIR

    # ------------------------------------------------------------------ decode
    def receive(self, data: bytes) -> bool:
        """Parse one datagram and act on every valid frame.

        Returns True if a frame was accepted and, with signing on, authenticated: only then may the
        sender become the vehicle's telemetry peer.

        Never raises: frames that fail to parse, fail signing, or address another system are dropped.
        """
        dec = self.dec
        dec.buf = bytearray(data)
        dec.buf_index = 0
        dec.expected_length = mavlink.HEADER_LEN_V1 + 2
        dec.have_prefix_error = False
        accepted = False
        guard = len(data) + 2
        while dec.buf_len() > 0 and guard > 0:
            guard -= 1
            try:
                msg = dec.parse_char(b"")
            except Exception:  # noqa: BLE001 - counted in bad_frames
                # resynchronise one byte further on
                self.bad_frames += 1
                dec.buf_index = min(dec.buf_index + 1, len(dec.buf))
                dec.expected_length = mavlink.HEADER_LEN_V1 + 2
                continue
            if msg is None:
                break  # an incomplete (truncated) frame: discard the rest of this datagram
            if msg.get_type() == "BAD_DATA":
                self.bad_frames += 1
                continue
            authenticated = True
            if self.checker is not None:
                act, authenticated = self.checker.accept(msg._msgbuf, msg.get_msgId())
                if not act:
                    self.rejected += 1
                    continue
            try:
                if self.handle(msg) and authenticated:
                    accepted = True
            except Exception:
                # a frame with a valid CRC but unusable field values (NaN where an integer belongs...)
                self.handler_errors += 1
                log.debug("vehicle %d: %s not handled", self.sysid, msg.get_type(), exc_info=True)
        return accepted

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        if ts not in (0, self.sysid):
            return False
        tc = getattr(msg, "target_component", 0)
        return tc in (0, 1)

    def handle(self, msg: Any) -> bool:
        """Act on one decoded, accepted message; False when it was not for this vehicle."""
        mid = msg.get_msgId()
        if self.log_rx:
            name = msg.get_type()
            if mid in (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT):
                name = f"{name}({msg.command})"
                if msg.command in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_SET_MESSAGE_INTERVAL):
                    name = f"{name}[{int(msg.param1)}]"
            self.seen_types[name] = self.seen_types.get(name, 0) + 1
        if not self._for_me(msg) or mid in self.faults.ignore_messages:
            return False
        self.received += 1
        now = self.clock.sim_s
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.get_srcSystem() == int(self.params.get("MAV_GCS_SYSID")) and msg.type == M.MAV_TYPE_GCS:
                self.v.gcs_heartbeat(now)
        elif mid == M.MAVLINK_MSG_ID_COMMAND_LONG:
            self._command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6,
                                        msg.param7), None, msg)
        elif mid == M.MAVLINK_MSG_ID_COMMAND_INT:
            self._command(msg.command, (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z),
                          msg.frame, msg)
        elif mid == M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._setpoint_local(msg)
        elif mid == M.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT:
            self._setpoint_global(msg)
        elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            self._param_read(msg)
        elif mid == M.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            self.param_cursor = 0
        elif mid == M.MAVLINK_MSG_ID_PARAM_SET:
            self._param_set(msg)
        elif mid == M.MAVLINK_MSG_ID_SET_MODE:
            if msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                result = self.v.set_mode(int(msg.custom_mode), now)
            else:
                result = UNSUPPORTED
            # ArduPilot acks SET_MODE with COMMAND_ACK whose command field is the SET_MODE message id
            self._ack(M.MAVLINK_MSG_ID_SET_MODE, result, msg)
        elif mid == M.MAVLINK_MSG_ID_REQUEST_DATA_STREAM:
            self._data_stream(msg)
        elif mid == M.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:
                self.send(self.enc.timesync_encode(int(self.clock.sim_s * 1e9), msg.ts1))
        elif mid == M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            count = 1 if msg.mission_type == M.MAV_MISSION_TYPE_MISSION else 0
            self.send(self.enc.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), count,
                                                    msg.mission_type))
        elif mid in (M.MAVLINK_MSG_ID_MISSION_REQUEST_INT, M.MAVLINK_MSG_ID_MISSION_REQUEST):
            self._mission_item(msg)
        elif mid == M.MAVLINK_MSG_ID_MISSION_COUNT:
            # the mock flies GUIDED only: mission upload is refused, visibly
            self.send(self.enc.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                  M.MAV_MISSION_UNSUPPORTED, msg.mission_type))
        return True

    # ------------------------------------------------------------------ commands
    def _ack(self, command: int, result: int, msg: Any) -> None:
        self.send(self.enc.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))

    def _command(self, cmd: int, p: tuple, frame: int | None, msg: Any) -> None:
        rejected = self.faults.reject_commands.get(cmd)
        if rejected is not None:
            self._ack(cmd, rejected, msg)
            return
        now = self.clock.sim_s
        v = self.v
        after = None  # a reply that ArduPilot sends after the ack
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = v.arm(p[0] == 1.0, p[1] == FORCE_ARM_MAGIC, now)
        elif cmd == M.MAV_CMD_DO_SET_MODE:
            result = v.set_mode(int(p[1]), now) if int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED else UNSUPPORTED
        elif cmd == M.MAV_CMD_NAV_TAKEOFF:
            alt = p[6]
            if frame in _GLOBAL_FRAMES:
                alt = alt - self.home_lla[2]
            result = v.takeoff(float(alt), now)
        elif cmd == M.MAV_CMD_NAV_LAND:
            result = v.set_mode(LAND, now)
        elif cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            result = v.set_mode(RTL, now)
        elif cmd == M.MAV_CMD_DO_CHANGE_SPEED:
            result = v.set_speed(float(p[1]))
        elif cmd == M.MAV_CMD_CONDITION_YAW:
            result = self._condition_yaw(p)
        elif cmd == M.MAV_CMD_DO_REPOSITION and frame is not None:
            result = self._reposition(p, frame)
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), float(p[1]))
        elif cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
            result = ACCEPTED
            after = ("interval", int(p[0]))
        elif cmd == M.MAV_CMD_REQUEST_MESSAGE:
            want = int(p[0])
            if want == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION or want in STREAM_COLUMN:
                result, after = ACCEPTED, ("message", want)
            else:
                result = FAILED
        elif cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result, after = ACCEPTED, ("message", M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        elif cmd == M.MAV_CMD_GET_HOME_POSITION:
            result = ACCEPTED if v.ekf_ready else FAILED
            if v.ekf_ready:
                after = ("message", M.MAVLINK_MSG_ID_HOME_POSITION)
        else:
            result = UNSUPPORTED
        self._ack(cmd, result, msg)
        if after is not None:
            kind, mid = after
            if kind == "interval":
                self.send(self.enc.message_interval_encode(mid, self.interval_us(mid)))
            elif mid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self.send_autopilot_version()
            else:
                self.telemetry(mid)
        self.flush_texts()

    def _condition_yaw(self, p: tuple) -> int:
        v, f = self.v, self.v.fleet
        if v.mode != GUIDED or not v.flying:
            return FAILED
        angle = math.radians(float(p[0]))
        if p[3]:
            angle = f.target_yaw_rad[self.i] + (-angle if p[2] == -1 else angle)
        f.target_yaw_rad[self.i] = _wrap_pi(angle)
        return ACCEPTED

    def _reposition(self, p: tuple, frame: int) -> int:
        target = self._global_to_enu(int(p[4]), int(p[5]), float(p[6]), frame)
        if target is None:
            return FAILED
        return ACCEPTED if self.v.goto(target) else FAILED

    # ------------------------------------------------------------------ streams
    def interval_us(self, msg_id: int) -> int:
        """Current interval of a message for MESSAGE_INTERVAL, microseconds; -1 when off."""
        if self.streams is None or msg_id not in STREAM_COLUMN:
            return -1
        return self.streams.interval_us(self.i, msg_id)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in STREAM_COLUMN or self.streams is None or not math.isfinite(interval_us):
            return FAILED
        if interval_us < 0:
            interval_s = 0.0
        elif interval_us == 0:
            interval_s = 1.0 if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT else 0.0  # ArduCopter's defaults
        else:
            interval_s = interval_us / 1e6
        self.streams.set(self.i, msg_id, interval_s, self.clock.sim_s)
        return ACCEPTED

    def _data_stream(self, msg: Any) -> None:
        if msg.target_system not in (0, self.sysid):
            return
        groups = STREAM_GROUPS if msg.req_stream_id == M.MAV_DATA_STREAM_ALL else {
            msg.req_stream_id: STREAM_GROUPS.get(msg.req_stream_id, ())}
        rate = float(msg.req_message_rate)
        interval_s = 1.0 / rate if msg.start_stop and rate > 0 else 0.0
        if self.streams is None:
            return
        for ids in groups.values():
            for mid in ids:
                self.streams.set(self.i, mid, interval_s, self.clock.sim_s)

    # ------------------------------------------------------------------ parameters
    def _param_value(self, index: int, reply_index: int) -> None:
        spec, value = self.params.by_index(index)
        self.send(self.enc.param_value_encode(self.params.wire_names[index], value, spec.ptype,
                                              self.params.count, reply_index))

    def _param_read(self, msg: Any) -> None:
        if msg.param_index >= 0:
            if msg.param_index < self.params.count:
                self._param_value(msg.param_index, msg.param_index)
            return
        name = _param_name(msg.param_id)
        if name in self.params:
            self._param_value(self.params.index_of[name], 65535)

    def _param_set(self, msg: Any) -> None:
        name = _param_name(msg.param_id)
        if name not in self.params:
            return  # ArduPilot ignores unknown names: no PARAM_VALUE at all
        self.params.set(name, float(msg.param_value))
        # ArduPilot answers a set with param_index -1 (65535)
        self._param_value(self.params.index_of[name], 65535)

    def pump_params(self) -> None:
        """Send the next burst of a PARAM_REQUEST_LIST answer."""
        c = self.param_cursor
        if c is None:
            return
        end = min(c + PARAM_BURST, self.params.count)
        for index in range(c, end):
            self._param_value(index, index)
        self.param_cursor = None if end >= self.params.count else end

    # ------------------------------------------------------------------ missions (read side)
    def _mission_item(self, msg: Any) -> None:
        if msg.mission_type != M.MAV_MISSION_TYPE_MISSION or msg.seq != 0 or not self.v.ekf_ready:
            self.send(self.enc.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(),
                                                  M.MAV_MISSION_INVALID_SEQUENCE, msg.mission_type))
            return
        lat, lon, alt_mm = self.home_int
        self.send(self.enc.mission_item_int_encode(
            msg.get_srcSystem(), msg.get_srcComponent(), 0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
            0.0, 0.0, 0.0, 0.0, lat, lon, alt_mm / 1000.0, M.MAV_MISSION_TYPE_MISSION))

    # ------------------------------------------------------------------ setpoints
    def _global_to_enu(self, lat_e7: int, lon_e7: int, alt_m: float, frame: int) -> NDArray[np.float64] | None:
        if frame in _GLOBAL_FRAMES:
            alt_amsl = alt_m
        elif frame in _RELATIVE_FRAMES:
            alt_amsl = self.home_lla[2] + alt_m
        else:
            return None
        if not (math.isfinite(alt_amsl) and abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000):
            return None
        return self.origin.global_int_to_enu(lat_e7, lon_e7, alt_amsl)

    def _apply_setpoint(self, mask: int, pos_enu: NDArray[np.float64] | None, vel_enu: NDArray[np.float64],
                        yaw: float) -> None:
        v = self.v
        if v.mode != GUIDED:
            return  # ArduCopter drops setpoints outside GUIDED, with no reply
        pos_ok = not (mask & _POS_IGNORE)
        vel_ok = not (mask & _VEL_IGNORE)
        yaw_rad = None if mask & _YAW_IGNORE or not math.isfinite(yaw) else float(yaw)
        if pos_ok and pos_enu is not None and np.all(np.isfinite(pos_enu)):
            v.goto(pos_enu, yaw_rad)
        elif vel_ok and np.all(np.isfinite(vel_enu)):
            v.set_velocity(vel_enu, self.clock.sim_s, yaw_rad)

    def _setpoint_local(self, msg: Any) -> None:
        f, i = self.v.fleet, self.i
        frame = msg.coordinate_frame
        if frame not in _LOCAL_FRAMES:
            return
        ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel_ned = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
            yaw = float(f.yaw_rad[i])
            c, s = math.cos(yaw), math.sin(yaw)
            ned[0], ned[1] = c * ned[0] - s * ned[1], s * ned[0] + c * ned[1]
            vel_ned[0], vel_ned[1] = c * vel_ned[0] - s * vel_ned[1], s * vel_ned[0] + c * vel_ned[1]
        enu_offset = np.array([ned[1], ned[0], -ned[2]])
        pos = (f.home_m[i] if frame == M.MAV_FRAME_LOCAL_NED else f.pos_m[i]) + enu_offset
        self._apply_setpoint(msg.type_mask, pos, np.array([vel_ned[1], vel_ned[0], -vel_ned[2]]), msg.yaw)

    def _setpoint_global(self, msg: Any) -> None:
        mask = msg.type_mask
        pos = None
        if not (mask & _POS_IGNORE):
            pos = self._global_to_enu(msg.lat_int, msg.lon_int, float(msg.alt), msg.coordinate_frame)
            if pos is None:
                return
        elif msg.coordinate_frame not in _GLOBAL_FRAMES + _RELATIVE_FRAMES:
            return
        self._apply_setpoint(mask, pos, np.array([msg.vy, msg.vx, -msg.vz], dtype=float), msg.yaw)


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


def _i16(x: float) -> int:
    return int(max(-32768, min(32767, round(x))))


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)
