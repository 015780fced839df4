"""The stage-2 interior-point method (controller.chain_ipm) against an independent SLSQP solve and
the KKT conditions, on random chains and on the near-degenerate chains the planner produces."""

from __future__ import annotations

import numpy as np
import pytest
from test_power import B_HZ, instance, slsqp_min_power

from controller.chain_ipm import least_power_ipm
from controller.power import FEAS_RTOL, MIN_POWER_RATE_SLACK, chain_hop_rates_bps, max_min_closed_form


def solve(inst: dict, r_target: float):
    lo = np.minimum(np.broadcast_to(inst["p_low_w"], inst["p_cap_w"].shape), inst["p_cap_w"])
    return least_power_ipm(inst["c_fwd_per_w"], inst["c_bwd_per_w"], inst["p_bs_w"], inst["p_ue_w"], lo,
                           inst["p_cap_w"], B_HZ, r_target), lo


def check_kkt(inst: dict, res, lo: np.ndarray, r_target: float) -> None:
    """Primal and dual feasibility, complementary slackness and stationarity, checked by hand."""
    p, mu = res.p_w, res.mu_w_per_bps
    cap, c_f, c_b = inst["p_cap_w"], inst["c_fwd_per_w"], inst["c_bwd_per_w"]
    rates = chain_hop_rates_bps(p, c_f, c_b, inst["p_bs_w"], inst["p_ue_w"], B_HZ)
    assert np.all(p >= lo) and np.all(p <= cap)
    assert rates.min() >= r_target * (1 - FEAS_RTOL)
    assert np.all(mu >= 0)
    # complementary slackness: a hop with slack carries no multiplier
    assert np.all(mu * (rates - r_target) <= 1e-9 * p.sum())
    # stationarity of sum P - sum mu_k (a_k - r): the gradient may only be nonzero at a bound, with
    # the sign that bound allows (positive at the floor, negative at the cap)
    k = 0.5 * B_HZ / np.log(2.0)
    d_b = k * c_b[:-1] / (1 + p * c_b[:-1])
    d_f = k * c_f[1:] / (1 + p * c_f[1:])
    grad = 1.0 - mu[:-1] * d_b - mu[1:] * d_f
    interior = (p > lo * (1 + 1e-6)) & (p < cap * (1 - 1e-6))
    assert np.all(np.abs(grad[interior]) <= 1e-6)
    at_floor = p <= lo * (1 + 1e-6)
    at_cap = p >= cap * (1 - 1e-6)
    assert np.all(grad[at_floor & ~at_cap] >= -1e-6) and np.all(grad[at_cap & ~at_floor] <= 1e-6)


@pytest.mark.parametrize("seed,n,kind", [(s, n, k) for s in range(5) for n, k in ((1, "random"), (2, "tight"),
                                                                                   (5, "fixed"), (8, "random"),
                                                                                   (24, "random"))])
@pytest.mark.parametrize("slack", [MIN_POWER_RATE_SLACK, 0.3])
def test_interior_point_matches_slsqp_and_the_kkt_conditions(seed: int, n: int, kind: str, slack: float) -> None:
    inst = instance(np.random.default_rng(3000 + seed), n, kind)
    r_target = max_min_closed_form(**inst, bandwidth_hz=B_HZ).min_rate_bps * (1 - slack)
    res, lo = solve(inst, r_target)
    assert res.converged and res.iterations <= 40
    check_kkt(inst, res, lo, r_target)
    ref = slsqp_min_power(inst, r_target)
    assert abs(res.p_w.sum() - ref) <= 1e-6 * ref


@pytest.mark.parametrize("seed", range(3))
def test_interior_point_on_a_nearly_uniform_chain_next_to_its_caps(seed: int) -> None:
    # what the planner hands stage 2: hop rates nearly equal, target 1e-4 below the max-min rate, so
    # the feasible set is a sliver next to the caps and many nearly equivalent vertices compete
    rng = np.random.default_rng(4000 + seed)
    n = 48
    c = 2e4 * np.exp(0.02 * rng.standard_normal((2, n + 1)))
    inst = dict(c_fwd_per_w=c[0], c_bwd_per_w=c[1], p_bs_w=0.1, p_ue_w=0.1, p_low_w=1e-6,
                p_cap_w=np.minimum(0.1, 0.1 * np.exp(0.05 * rng.standard_normal(n))))
    r_target = max_min_closed_form(**inst, bandwidth_hz=B_HZ).min_rate_bps * (1 - MIN_POWER_RATE_SLACK)
    res, lo = solve(inst, r_target)
    assert res.converged
    check_kkt(inst, res, lo, r_target)
    ref = slsqp_min_power(inst, r_target)
    assert abs(res.p_w.sum() - ref) <= 1e-6 * ref


def test_fixed_uavs_keep_their_power_and_all_fixed_is_trivial() -> None:
    inst = instance(np.random.default_rng(5), 6, "fixed")
    lo = np.minimum(inst["p_low_w"], inst["p_cap_w"])
    fixed = lo >= inst["p_cap_w"]
    assert fixed.any()
    r_target = 0.5 * max_min_closed_form(**inst, bandwidth_hz=B_HZ).min_rate_bps
    res, _ = solve(inst, r_target)
    assert res.converged
    np.testing.assert_array_equal(res.p_w[fixed], inst["p_cap_w"][fixed])
    everything = dict(inst, p_low_w=inst["p_cap_w"].copy())
    res_all, _ = solve(everything, r_target)
    assert res_all.converged and res_all.iterations == 0
    np.testing.assert_array_equal(res_all.p_w, inst["p_cap_w"])
