"""The mock's compiled physics step against the array form it replaced (:mod:`sitl_mock.kinematics`).

The reference below is ``Fleet.step`` as it was written with numpy over all vehicles at once; the
compiled loop must move every vehicle the same way, in every control kind, on a curved ground, at
rest on it and in free fall.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_mock.kinematics import (
    AVIONICS_CURRENT_A,
    BATT_CELLS,
    BATT_RESISTANCE_OHM,
    CTRL_ACC,
    CTRL_LAND,
    CTRL_OFF,
    CTRL_VEL,
    CURRENT_PER_SPEED_A,
    GRAVITY_M_S2,
    HOVER_CURRENT_A,
    KP_XY,
    KP_Z,
    RADIO_PA_EFFICIENCY,
)
from sitl_mock.vehicle import PHYSICS_DT_S, Fleet, ground_curvature


def _sqrt_speed(dist_m, accel_m_s2, kp):
    linear_m = accel_m_s2 / (kp * kp)
    far = np.sqrt(np.maximum(2.0 * accel_m_s2 * (dist_m - 0.5 * linear_m), 0.0))
    return np.where(dist_m > linear_m, far, kp * dist_m)


def reference_step(f: Fleet, dt_s: float) -> None:
    """The numpy step (every vehicle at once), on the fleet's own arrays."""
    p, v = f.pos_m, f.vel_m_s
    err = f.target_pos_m - p
    dxy = np.hypot(err[:, 0], err[:, 1])
    sp = np.minimum(_sqrt_speed(dxy, f.axy_max, KP_XY), f.vxy_max)
    scale = np.divide(sp, dxy, out=np.zeros_like(dxy), where=dxy > 1e-9)
    vdes = np.empty_like(v)
    vdes[:, 0] = err[:, 0] * scale
    vdes[:, 1] = err[:, 1] * scale
    vz = np.sign(err[:, 2]) * _sqrt_speed(np.abs(err[:, 2]), f.az_max, KP_Z)
    vdes[:, 2] = np.clip(vz, -f.vdn_max, f.vup_max)
    kind = f.kind
    vel_mode = kind == CTRL_VEL
    if vel_mode.any():
        tv = f.target_vel_m_s[vel_mode]
        txy = np.hypot(tv[:, 0], tv[:, 1])
        lim = np.minimum(1.0, np.divide(f.vxy_max[vel_mode], txy, out=np.ones_like(txy), where=txy > 1e-9))
        vdes[vel_mode, 0] = tv[:, 0] * lim
        vdes[vel_mode, 1] = tv[:, 1] * lim
        vdes[vel_mode, 2] = np.clip(tv[:, 2], -f.vdn_max[vel_mode], f.vup_max[vel_mode])
    acc = kind == CTRL_ACC
    if acc.any():
        vdes[acc, 0:2] = v[acc, 0:2] + f.target_acc_m_s2[acc, 0:2] * dt_s
        sp = np.hypot(vdes[acc, 0], vdes[acc, 1])
        lim = np.minimum(1.0, np.divide(f.vxy_max[acc], sp, out=np.ones_like(sp), where=sp > 1e-9))
        vdes[acc, 0] *= lim
        vdes[acc, 1] *= lim
        vdes[acc, 2] = np.clip(f.target_vel_m_s[acc, 2], -f.vdn_max[acc], f.vup_max[acc])
    land = kind == CTRL_LAND
    if land.any():
        high = p[land, 2] > f.land_alt_low_m[land]
        vdes[land, 2] = -np.where(high, f.land_high_m_s[land], f.land_low_m_s[land])
    dv = vdes - v
    dvxy = np.hypot(dv[:, 0], dv[:, 1])
    k = np.minimum(1.0, np.divide(f.axy_max * dt_s, dvxy, out=np.ones_like(dvxy), where=dvxy > 1e-12))
    dv[:, 0] *= k
    dv[:, 1] *= k
    max_dz = f.az_max * dt_s
    np.clip(dv[:, 2], -max_dz, max_dz, out=dv[:, 2])
    off = kind == CTRL_OFF
    if off.any():
        dv[off, 0] = -v[off, 0] * min(1.0, 0.5 * dt_s)
        dv[off, 1] = -v[off, 1] * min(1.0, 0.5 * dt_s)
        dv[off, 2] = -GRAVITY_M_S2 * dt_s
    v += dv
    f.acc_m_s2[:] = dv / dt_s
    p += v * dt_s
    gz = -(f.curv_e * p[:, 0] * p[:, 0] + f.curv_n * p[:, 1] * p[:, 1])
    f.ground_m[:] = gz
    ground = p[:, 2] <= gz
    if ground.any():
        p[ground, 2] = gz[ground]
        v[ground, 2] = np.maximum(v[ground, 2], 0.0)
        resting = ground & (vdes[:, 2] <= 0.0)
        v[resting, 0] = 0.0
        v[resting, 1] = 0.0
    yaw_err = (f.target_yaw_rad - f.yaw_rad + math.pi) % (2 * math.pi) - math.pi
    f.yaw_rad += np.clip(yaw_err, -math.pi / 2 * dt_s, math.pi / 2 * dt_s)
    speed = np.sqrt(np.einsum("ij,ij->i", v, v))
    remaining = np.clip(1.0 - f.batt_consumed_mah / f.batt_capacity_mah, 0.0, 1.0)
    v_nominal = BATT_CELLS * (3.5 + 0.7 * remaining)
    radio_a = f.tx_power_w / RADIO_PA_EFFICIENCY / v_nominal
    f.current_a[:] = AVIONICS_CURRENT_A + radio_a + f.armed * (HOVER_CURRENT_A + CURRENT_PER_SPEED_A * speed)
    f.batt_consumed_mah += f.current_a * dt_s / 3.6
    f.voltage_v[:] = v_nominal - f.current_a * BATT_RESISTANCE_OHM


STATE = ("pos_m", "vel_m_s", "acc_m_s2", "yaw_rad", "ground_m", "current_a", "voltage_v", "batt_consumed_mah")


def _fleet(seed: int, n: int, curved: bool) -> Fleet:
    rng = np.random.default_rng(seed)
    home = np.column_stack([rng.uniform(-2000, 2000, n), rng.uniform(-2000, 2000, n), np.zeros(n)])
    f = Fleet(home, ground_curvature(35.7, 100.0) if curved else (0.0, 0.0))
    f.pos_m[:, 2] += rng.choice([0.0, 0.0, 5.0, 40.0], n) * rng.uniform(0, 1, n)
    f.vel_m_s[:] = rng.normal(0.0, 3.0, (n, 3)) * rng.integers(0, 2, (n, 1))
    f.kind[:] = rng.integers(0, 5, n)
    # targets near (within the linear zone), far and exactly where the vehicle is
    reach = rng.choice([0.0, 0.3, 4.0, 300.0], (n, 3))
    f.target_pos_m[:] = f.pos_m + rng.normal(0.0, 1.0, (n, 3)) * reach
    f.target_vel_m_s[:] = rng.normal(0.0, 6.0, (n, 3)) * rng.integers(0, 2, (n, 1))
    f.target_acc_m_s2[:] = rng.normal(0.0, 3.0, (n, 3))
    f.target_yaw_rad[:] = rng.uniform(-4.0, 4.0, n)
    f.yaw_rad[:] = rng.uniform(-math.pi, math.pi, n)
    f.armed[:] = rng.integers(0, 2, n).astype(bool)
    f.batt_consumed_mah[:] = rng.uniform(0.0, 4000.0, n)
    f.tx_power_w[:] = rng.uniform(1e-6, 0.1, n)
    return f


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 12), curved=st.booleans(), steps=st.integers(1, 40))
def test_the_compiled_step_moves_every_vehicle_as_the_array_form(seed: int, n: int, curved: bool, steps: int) -> None:
    compiled, reference = _fleet(seed, n, curved), _fleet(seed, n, curved)
    for _ in range(steps):
        compiled.step(PHYSICS_DT_S)
        reference_step(reference, PHYSICS_DT_S)
    for name in STATE:
        np.testing.assert_allclose(getattr(compiled, name), getattr(reference, name), rtol=1e-12, atol=1e-9,
                                   err_msg=name)


@pytest.mark.parametrize("kind", [CTRL_OFF, CTRL_LAND])
def test_a_falling_or_landing_vehicle_comes_to_rest_on_the_ground(kind: int) -> None:
    f = Fleet(np.array([[100.0, -50.0, 0.0]]), ground_curvature(35.7, 100.0))
    f.pos_m[0, 2] += 12.0
    f.kind[0] = kind
    f.target_pos_m[:] = f.pos_m
    for _ in range(3000):
        f.step(PHYSICS_DT_S)
    assert f.pos_m[0, 2] == f.ground_m[0] == pytest.approx(-(f.curv_e * 100.0**2 + f.curv_n * 50.0**2), abs=1e-9)
    assert f.vel_m_s[0].tolist() == [0.0, 0.0, 0.0]
