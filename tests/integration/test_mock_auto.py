"""AUTO flies an uploaded mission on the mock as ArduCopter does, driven by a pymavlink ground station.

The GCS uploads a mission (MISSION_COUNT / MISSION_REQUEST_INT / MISSION_ITEM_INT), arms in GUIDED
and sends MISSION_START, as MAVProxy's ``mode auto`` + ``arm throttle`` + MISSION_START does on SITL:
the vehicle takes off (NAV_TAKEOFF), flies the waypoints (NAV_WAYPOINT, DO_CHANGE_SPEED in between),
pauses and continues on DO_PAUSE_CONTINUE, and lands at the NAV_LAND position, reporting
MISSION_CURRENT and MISSION_ITEM_REACHED on the way; a second vehicle's mission ends in
NAV_RETURN_TO_LAUNCH. Then DO_SET_MISSION_CURRENT, DO_SET_HOME, LOG_REQUEST_LIST (no logs), the
RC_CHANNELS / SERVO_OUTPUT_RAW / VIBRATION streams of ArduCopter's stream groups, a reboot, and a
SET_ATTITUDE_TARGET that tilts a GUIDED vehicle.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from sitl_mock.client import Client, M, wait_until
from sitl_mock.swarm import MockSwarm

pytestmark = pytest.mark.timeout(150)

SPEEDUP = 8.0


@pytest.fixture()
def swarm():
    sw = MockSwarm(count=2, base_port=None, speedup=SPEEDUP, ekf_warmup_s=0.0, spacing_m=20.0).start()
    yield sw
    sw.stop()
    assert sw.errors == 0 and not any(link.handler_errors for link in sw.links)


def _upload(c: Client, sw: MockSwarm, i: int, rows: list[tuple[int, tuple[float, float, float, float],
                                                              tuple[float, float] | None, float]]) -> None:
    """Upload home + ``rows`` of (command, params 1-4, ENU offset from home or None, alt above home)."""
    home = sw.home_enu_m(i)
    items = [(0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0.0, 0.0, 0.0, 0.0,
              *sw.origin.enu_to_global_int(home)[:2], 0.0)]
    for k, (cmd, params, offset, alt) in enumerate(rows, start=1):
        lat = lon = 0
        if offset is not None:
            lat, lon, _ = sw.origin.enu_to_global_int(home + np.array([offset[0], offset[1], 0.0]))
        items.append((k, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, 0, 1, *params, lat, lon, alt))
    assert c.upload(items) == M.MAV_MISSION_ACCEPTED


def _start(c: Client) -> None:
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 4).result == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_MISSION_START, 1, 0).result == M.MAV_RESULT_DENIED   # first item: not supported
    assert c.command(M.MAV_CMD_MISSION_START).result == M.MAV_RESULT_ACCEPTED


def test_auto_flies_the_mission_with_pause_land_and_rtl(swarm: MockSwarm) -> None:
    c1, c2 = Client(swarm.ports[0], 1), Client(swarm.ports[1], 2)
    try:
        for c in (c1, c2):
            c.heartbeat()
        z4 = (0.0, 0.0, 0.0, 0.0)
        _upload(c1, swarm, 0, [
            (M.MAV_CMD_NAV_TAKEOFF, z4, None, 10.0),
            (M.MAV_CMD_NAV_WAYPOINT, z4, (40.0, 0.0), 12.0),
            (M.MAV_CMD_DO_CHANGE_SPEED, (1.0, 3.0, -1.0, 0.0), None, 0.0),
            (M.MAV_CMD_NAV_WAYPOINT, (2.0, 0.0, 0.0, 0.0), (40.0, 30.0), 12.0),
            (M.MAV_CMD_NAV_LAND, z4, (20.0, 30.0), 0.0),
        ])
        _upload(c2, swarm, 1, [
            (M.MAV_CMD_NAV_TAKEOFF, z4, None, 8.0),
            (M.MAV_CMD_NAV_WAYPOINT, z4, (-25.0, 10.0), 8.0),
            (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, z4, None, 0.0),
        ])
        assert c2.param_set("RTL_ALT", 1000, M.MAV_PARAM_TYPE_INT32).param_value == 1000
        assert c2.param_set("RTL_LOIT_TIME", 0, M.MAV_PARAM_TYPE_INT32).param_value == 0
        c1.drain()
        _start(c1)
        _start(c2)
        assert swarm.mode(0) == "AUTO" and swarm.mode(1) == "AUTO"
        home1, home2 = swarm.home_enu_m(0), swarm.home_enu_m(1)

        reached: list[int] = []
        currents: list[int] = []

        def watch(pred, timeout_s: float) -> bool:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                m = c1.wait(["MISSION_ITEM_REACHED", "MISSION_CURRENT"], timeout_s=0.2)
                if m is not None and m.get_type() == "MISSION_ITEM_REACHED":
                    reached.append(m.seq)
                elif m is not None and (not currents or currents[-1] != m.seq):
                    currents.append(m.seq)
                if pred():
                    return True
            return False

        # the first leg: pause half-way, the vehicle stops; continue, it goes on
        assert watch(lambda: swarm.position_enu_m(0)[0] - home1[0] > 15.0, 40)
        assert c1.command(M.MAV_CMD_DO_PAUSE_CONTINUE, 0).result == M.MAV_RESULT_ACCEPTED
        time.sleep(8.0 / SPEEDUP)
        x_paused = swarm.position_enu_m(0)[0]
        time.sleep(4.0 / SPEEDUP)
        assert abs(swarm.position_enu_m(0)[0] - x_paused) < 0.3 and swarm.mode(0) == "AUTO"
        assert c1.command(M.MAV_CMD_DO_PAUSE_CONTINUE, 1).result == M.MAV_RESULT_ACCEPTED
        # DO_CHANGE_SPEED after waypoint 2: the second leg at 3 m/s
        assert watch(lambda: swarm.position_enu_m(0)[1] - home1[1] > 10.0, 40)
        assert float(np.hypot(*swarm.fleet.vel_m_s[0, :2])) <= 3.05
        # NAV_LAND at its position, then disarmed: the mission is complete
        assert watch(lambda: not swarm.armed(0), 60)
        # the land item is reached at the disarm: its MISSION_ITEM_REACHED and MISSION_CURRENT may
        # still be on the wire when the mock's state says disarmed
        watch(lambda: reached[-1:] == [5] and currents[-1:] == [5], 5.0)
        assert np.linalg.norm(swarm.position_enu_m(0)[:2] - (home1[:2] + np.array([20.0, 30.0]))) < 1.0
        assert reached == [1, 2, 4, 5] and currents[:1] == [1] and 4 in currents and currents[-1] == 5
        assert c1.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_MISSION_CURRENT).result == M.MAV_RESULT_ACCEPTED
        mc = c1.wait("MISSION_CURRENT")
        assert mc.seq == 5 and mc.total == 5 and mc.mission_state == M.MISSION_STATE_COMPLETE

        # vehicle 2: NAV_RETURN_TO_LAUNCH brings it home and lands it
        assert wait_until(lambda: not swarm.armed(1), 60)
        assert np.linalg.norm(swarm.position_enu_m(1)[:2] - home2[:2]) < 1.0

        # DO_SET_MISSION_CURRENT: the next start begins at item 2; past the end DENIED
        assert c1.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 2, 1).result == M.MAV_RESULT_ACCEPTED
        assert c1.wait("MISSION_CURRENT", lambda m: m.seq == 2) is not None
        assert c1.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 9).result == M.MAV_RESULT_DENIED
    finally:
        c1.close()
        c2.close()


def test_set_home_logs_streams_reboot_and_attitude_targets(swarm: MockSwarm) -> None:
    c = Client(swarm.ports[0], 1)
    try:
        c.heartbeat()
        # LOG_REQUEST_LIST with no logs: ArduPilot's one LOG_ENTRY of id 0
        c.mav.log_request_list_send(1, 1, 0, 0xFFFF)
        le = c.wait("LOG_ENTRY")
        assert le is not None and (le.id, le.num_logs, le.last_log_num, le.size) == (0, 0, 0, 0)
        # ArduCopter's stream groups: RC_CHANNELS brings RC_CHANNELS and SERVO_OUTPUT_RAW, EXTRA3 VIBRATION
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_RC_CHANNELS, 4, 1)
        c.mav.request_data_stream_send(1, 1, M.MAV_DATA_STREAM_EXTRA3, 4, 1)
        rc = c.wait("RC_CHANNELS")
        assert rc is not None and rc.chancount == 16 and rc.chan3_raw == 1000 and rc.chan1_raw == 1500
        so = c.wait("SERVO_OUTPUT_RAW")
        assert so is not None and so.servo1_raw == 1000            # disarmed: MOT_PWM_MIN
        vib = c.wait("VIBRATION")
        assert vib is not None and vib.clipping_0 == 0 and 0 <= vib.vibration_x < 30

        # DO_SET_HOME 20 m east of where it is (COMMAND_INT with a position), HOME_POSITION follows
        goal = swarm.home_enu_m(0) + np.array([20.0, 0.0, 0.0])
        lat, lon, alt = swarm.origin.enu_to_global_int(goal)
        ack = c.command_int(M.MAV_CMD_DO_SET_HOME, M.MAV_FRAME_GLOBAL_INT, 0, 0, 0, 0, lat, lon, alt)
        assert ack.result == M.MAV_RESULT_ACCEPTED
        hp = c.wait("HOME_POSITION", lambda m: m.latitude == lat and m.longitude == lon)
        assert hp is not None
        assert c.command(M.MAV_CMD_DO_SET_HOME, 1).result == M.MAV_RESULT_ACCEPTED   # back to here
        assert c.wait("HOME_POSITION", lambda m: m.longitude != lon) is not None

        # a reboot: refused armed, accepted disarmed (then the EKF warms up again)
        assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 4).result == M.MAV_RESULT_ACCEPTED
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == M.MAV_RESULT_ACCEPTED
        assert c.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == M.MAV_RESULT_FAILED
        assert c.wait("SERVO_OUTPUT_RAW", lambda m: m.servo1_raw == 1100) is not None   # armed: spin
        # SET_ATTITUDE_TARGET in GUIDED: 10 degrees nose down accelerates north (yaw 0)
        assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10.0).result == M.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: swarm.position_enu_m(0)[2] > 9.5, 20)
        y0 = swarm.position_enu_m(0)[1]
        pitch = math.radians(-10.0)
        q = [math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]
        for _ in range(int(3.0 * SPEEDUP)):
            c.mav.set_attitude_target_send(0, 1, 1, 0b00000111, q, 0, 0, 0, 0.5)
            time.sleep(0.1 / SPEEDUP * 2)
        assert swarm.position_enu_m(0)[1] - y0 > 3.0
        assert abs(swarm.position_enu_m(0)[2] - 10.0) < 1.0            # thrust 0.5: altitude held
        assert c.command(M.MAV_CMD_NAV_LAND).result == M.MAV_RESULT_ACCEPTED
        assert wait_until(lambda: not swarm.armed(0), 60)
        assert c.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1).result == M.MAV_RESULT_ACCEPTED
        st = c.wait("STATUSTEXT", lambda m: m.text == "Rebooting")
        assert st is not None and swarm.mode(0) == "STABILIZE"
    finally:
        c.close()
