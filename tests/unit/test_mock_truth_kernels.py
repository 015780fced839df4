"""The mock's compiled ground-truth loops against the array forms they replaced (:mod:`sitl_mock.truth_kernels`)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl_mock.truth_kernels import a2g_gains, judge


def _gains_reference(uav, si, alpha, eta_db):
    diff = uav[:, None, :] - si[None, :, :]
    d = np.sqrt(np.einsum("...k,...k->...", diff, diff))
    with np.errstate(divide="ignore"):
        loss_db = 10.0 * alpha * np.log10(d) + eta_db
    return 10.0 ** (-loss_db / 10.0)


def _judge_reference(p_w, gain, inv, ph, dt_s, worst_ratio, worst_sysid, sysids, time_over_s):
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = p_w[:, None] * gain * inv
    over = (ratio > 1.0).any(axis=1)  # a NaN (0 x inf) exceeds nothing and hides nothing
    if over.any():
        np.add.at(time_over_s, ph[over], dt_s)
    better = ratio > worst_ratio[ph]
    for v, m in zip(*np.nonzero(better), strict=True):
        k = ph[v]
        if ratio[v, m] > worst_ratio[k, m]:
            worst_ratio[k, m] = ratio[v, m]
            worst_sysid[k, m] = sysids[v]


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 10), m=st.integers(1, 8))
def test_the_a2g_gains_are_the_array_law(seed: int, n: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    si = np.column_stack([rng.uniform(-300, 300, (m, 2)), rng.uniform(0, 30, m)])
    uav = np.column_stack([rng.uniform(-300, 300, (n, 2)), rng.uniform(0, 120, n)])
    uav[0] = si[0]  # a UAV on an SI: an infinite gain, in both
    alpha, eta = rng.uniform(1.8, 4.0), rng.uniform(0.0, 60.0)
    np.testing.assert_allclose(a2g_gains(uav, si, alpha, eta), _gains_reference(uav, si, alpha, eta), rtol=1e-12)


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 10), m=st.integers(1, 8), ticks=st.integers(1, 30))
def test_one_ticks_judgement_is_the_array_form(seed: int, n: int, m: int, ticks: int) -> None:
    rng = np.random.default_rng(seed)
    inv = np.where(rng.random(m) < 0.2, 0.0, 1.0 / 10.0 ** rng.uniform(-9.0, -6.0, m))  # some SIs uncapped
    sysids = np.arange(1, n + 1, dtype=np.int64)
    worst, worst_sysid, time_over = np.zeros((8, m)), np.zeros((8, m), dtype=np.int64), np.zeros(8)
    ref = [worst.copy(), worst_sysid.copy(), time_over.copy()]
    for _ in range(ticks):
        p_w = 10.0 ** rng.uniform(-6.0, -1.0, n)
        gain = 10.0 ** rng.uniform(-8.0, -2.0, (n, m))
        gain[rng.random((n, m)) < 0.05] = np.inf  # on an SI: NaN against no cap, over against a cap
        ph = rng.integers(0, 8, n).astype(np.intp)
        judge(p_w, gain, inv, ph, 0.02, worst, worst_sysid, sysids, time_over)
        _judge_reference(p_w, gain, inv, ph, 0.02, ref[0], ref[1], sysids, ref[2])
    for a, b in zip((worst, worst_sysid, time_over), ref, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_vehicle_on_an_uncapped_si_still_counts_its_breach_of_a_capped_one() -> None:
    # SI 0 uncapped with the vehicle on it (0 x inf = NaN), SI 1 capped and exceeded 10 times over
    p_w, gain, inv = np.array([0.1]), np.array([[np.inf, 1e-4]]), np.array([0.0, 1e6])
    worst, worst_sysid, time_over = np.zeros((2, 2)), np.zeros((2, 2), dtype=np.int64), np.zeros(2)
    judge(p_w, gain, inv, np.array([1], dtype=np.intp), 0.02, worst, worst_sysid, np.array([7], dtype=np.int64),
          time_over)
    assert time_over.tolist() == [0.0, 0.02]
    assert worst[1].tolist() == [0.0, 0.1 * 1e-4 * 1e6] and worst_sysid[1].tolist() == [0, 7]
