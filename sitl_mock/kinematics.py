"""One physics step of every mock vehicle's point mass, as one compiled loop over the vehicles.

:meth:`sitl_mock.vehicle.Fleet.step` runs 50 times a simulated second for every swarm, so its cost
is the mock's (at ten vehicle seconds per wall second, most of a flight test's CPU). Written with
numpy over eight vehicles it spent its time in some sixty small-array calls; this loop does the
same arithmetic, in the same order, vehicle by vehicle (tests/unit/test_mock_kinematics.py holds it
to the array form). All positions are mission ENU metres, speeds m/s, accelerations m/s/s.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

#: control kinds (a vehicle's ``Fleet.kind``): motors off, position, velocity, land, attitude target
CTRL_OFF, CTRL_POS, CTRL_VEL, CTRL_LAND, CTRL_ACC = 0, 1, 2, 3, 4
#: sqrt_controller gains (1/s), horizontal and vertical
KP_XY = 1.0
KP_Z = 1.0
GRAVITY_M_S2 = 9.80665
#: the electrical model: cells, hover current, current per m/s of speed, avionics, the radio's
#: power amplifier efficiency and the battery's internal resistance
BATT_CELLS = 4
HOVER_CURRENT_A = 12.0
CURRENT_PER_SPEED_A = 0.8
AVIONICS_CURRENT_A = 0.6
RADIO_PA_EFFICIENCY = 0.25
BATT_RESISTANCE_OHM = 0.015

_f = _nt.float64
_vec = _nt.float64[::1]
_mat = _nt.float64[:, ::1]


@numba.njit(_f(_f, _f, _f), cache=True, error_model="numpy")
def sqrt_speed(dist_m: float, accel_m_s2: float, kp: float) -> float:
    """ArduPilot's sqrt_controller speed for a distance: kp*d near, sqrt(2 a (d - a/(2 kp^2))) far."""
    linear_m = accel_m_s2 / (kp * kp)
    if dist_m > linear_m:
        return math.sqrt(max(2.0 * accel_m_s2 * (dist_m - 0.5 * linear_m), 0.0))
    return kp * dist_m


@numba.njit(_f(_f, _f, _f), cache=True, error_model="numpy")
def _clip(x: float, lo: float, hi: float) -> float:
    """``numpy.clip`` of one float: ``min(max(x, lo), hi)``."""
    return min(max(x, lo), hi)


@numba.njit(_nt.void(_f, _f, _f, _mat, _mat, _mat, _vec, _nt.int8[::1], _mat, _mat, _mat, _vec,
                     _nt.boolean[::1], _vec, _vec, _vec, _vec, _vec, _vec, _vec, _vec, _vec, _vec,
                     _vec, _vec, _vec, _vec), cache=True, error_model="numpy")
def step(dt_s: float, curv_e: float, curv_n: float, pos_m: NDArray[np.float64], vel_m_s: NDArray[np.float64],
         acc_m_s2: NDArray[np.float64], yaw_rad: NDArray[np.float64], kind: NDArray[np.int8],
         target_pos_m: NDArray[np.float64], target_vel_m_s: NDArray[np.float64],
         target_acc_m_s2: NDArray[np.float64], target_yaw_rad: NDArray[np.float64],
         armed: NDArray[np.bool_], vxy_max: NDArray[np.float64], vup_max: NDArray[np.float64],
         vdn_max: NDArray[np.float64], axy_max: NDArray[np.float64], az_max: NDArray[np.float64],
         land_low_m_s: NDArray[np.float64], land_high_m_s: NDArray[np.float64],
         land_alt_low_m: NDArray[np.float64], batt_capacity_mah: NDArray[np.float64],
         batt_consumed_mah: NDArray[np.float64], current_a: NDArray[np.float64],
         voltage_v: NDArray[np.float64], tx_power_w: NDArray[np.float64],
         ground_m: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """Advance every vehicle by ``dt_s`` simulated seconds, in place (the arrays of ``Fleet``).

    The ground is ``z = -(curv_e x^2 + curv_n y^2)`` (ENU m); a vehicle at or below it rests on it.
    """
    for i in range(pos_m.shape[0]):
        ex = target_pos_m[i, 0] - pos_m[i, 0]
        ey = target_pos_m[i, 1] - pos_m[i, 1]
        ez = target_pos_m[i, 2] - pos_m[i, 2]
        # position control: horizontal speed along the error, vertical by its own sqrt_controller
        dxy = math.hypot(ex, ey)
        sp = min(sqrt_speed(dxy, axy_max[i], KP_XY), vxy_max[i])
        scale = sp / dxy if dxy > 1e-9 else 0.0
        vdx, vdy = ex * scale, ey * scale
        sign = 1.0 if ez > 0.0 else (-1.0 if ez < 0.0 else 0.0)
        vdz = _clip(sign * sqrt_speed(abs(ez), az_max[i], KP_Z), -vdn_max[i], vup_max[i])
        k = kind[i]
        if k == CTRL_VEL:
            tx, ty = target_vel_m_s[i, 0], target_vel_m_s[i, 1]
            txy = math.hypot(tx, ty)
            lim = min(1.0, vxy_max[i] / txy if txy > 1e-9 else 1.0)
            vdx, vdy = tx * lim, ty * lim
            vdz = _clip(target_vel_m_s[i, 2], -vdn_max[i], vup_max[i])
        elif k == CTRL_ACC:
            # an attitude target: the tilt accelerates, the thrust is a climb rate
            vdx = vel_m_s[i, 0] + target_acc_m_s2[i, 0] * dt_s
            vdy = vel_m_s[i, 1] + target_acc_m_s2[i, 1] * dt_s
            sp = math.hypot(vdx, vdy)
            lim = min(1.0, vxy_max[i] / sp if sp > 1e-9 else 1.0)
            vdx *= lim
            vdy *= lim
            vdz = _clip(target_vel_m_s[i, 2], -vdn_max[i], vup_max[i])
        elif k == CTRL_LAND:
            vdz = -(land_high_m_s[i] if pos_m[i, 2] > land_alt_low_m[i] else land_low_m_s[i])

        # the acceleration limits
        dvx, dvy, dvz = vdx - vel_m_s[i, 0], vdy - vel_m_s[i, 1], vdz - vel_m_s[i, 2]
        dvxy = math.hypot(dvx, dvy)
        max_dxy = axy_max[i] * dt_s
        r = min(1.0, max_dxy / dvxy if dvxy > 1e-12 else 1.0)
        dvx *= r
        dvy *= r
        max_dz = az_max[i] * dt_s
        dvz = _clip(dvz, -max_dz, max_dz)
        if k == CTRL_OFF:
            # no thrust: free fall, with air drag bleeding off horizontal speed
            drag = min(1.0, 0.5 * dt_s)
            dvx = -vel_m_s[i, 0] * drag
            dvy = -vel_m_s[i, 1] * drag
            dvz = -GRAVITY_M_S2 * dt_s
        vx = vel_m_s[i, 0] + dvx
        vy = vel_m_s[i, 1] + dvy
        vz = vel_m_s[i, 2] + dvz
        acc_m_s2[i, 0], acc_m_s2[i, 1], acc_m_s2[i, 2] = dvx / dt_s, dvy / dt_s, dvz / dt_s
        x = pos_m[i, 0] + vx * dt_s
        y = pos_m[i, 1] + vy * dt_s
        z = pos_m[i, 2] + vz * dt_s

        gz = -(curv_e * x * x + curv_n * y * y)
        ground_m[i] = gz
        if z <= gz:
            z = gz
            vz = max(vz, 0.0)
            if vdz <= 0.0:
                # friction: a vehicle resting on the ground does not slide
                vx = 0.0
                vy = 0.0
        pos_m[i, 0], pos_m[i, 1], pos_m[i, 2] = x, y, z
        vel_m_s[i, 0], vel_m_s[i, 1], vel_m_s[i, 2] = vx, vy, vz

        yaw_err = (target_yaw_rad[i] - yaw_rad[i] + math.pi) % (2 * math.pi) - math.pi
        # ArduCopter's default yaw rate limit is about 90 deg/s
        yaw_rad[i] += _clip(yaw_err, -math.pi / 2 * dt_s, math.pi / 2 * dt_s)

        speed = math.sqrt(vx * vx + vy * vy + vz * vz)
        remaining = _clip(1.0 - batt_consumed_mah[i] / batt_capacity_mah[i], 0.0, 1.0)
        v_nominal = BATT_CELLS * (3.5 + 0.7 * remaining)
        radio_a = tx_power_w[i] / RADIO_PA_EFFICIENCY / v_nominal
        flying_a = (HOVER_CURRENT_A + CURRENT_PER_SPEED_A * speed) if armed[i] else 0.0
        current_a[i] = AVIONICS_CURRENT_A + radio_a + flying_a
        batt_consumed_mah[i] += current_a[i] * dt_s / 3.6
        voltage_v[i] = v_nominal - current_a[i] * BATT_RESISTANCE_OHM
