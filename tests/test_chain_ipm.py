"""The stage-2 interior-point method (controller.optim.chain_ipm) against an independent SLSQP solve and
the KKT conditions, on random chains and on the near-degenerate chains the planner produces."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from test_power import B_HZ, instance, slsqp_min_power

from controller.optim.chain_ipm import IpmResult, least_power_ipm
from controller.optim.chain_rates import chain_hop_rates_bps
from controller.optim.least_power import FEAS_RTOL
from controller.optim.max_min import max_min_closed_form
from controller.optim.power import MIN_POWER_RATE_SLACK, PowerAllocator


def solve(inst: dict[str, Any], r_target: float) -> tuple[IpmResult, NDArray[np.float64]]:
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
    # stationarity of sum P - sum mu_k (a_k - r) on the box: the gradient may be nonzero only where
    # the bound it pushes against is (nearly) met, so that grad+ (P - lo) + grad- (cap - P) -- how
    # much lower the Lagrangian could go on the box, a bound on the distance to the optimum -- is
    # negligible against the total power
    k = 0.5 * B_HZ / np.log(2.0)
    d_b = k * c_b[:-1] / (1 + p * c_b[:-1])
    d_f = k * c_f[1:] / (1 + p * c_f[1:])
    grad = 1.0 - mu[:-1] * d_b - mu[1:] * d_f
    off_bound = np.maximum(grad, 0.0) * (p - lo) + np.maximum(-grad, 0.0) * (cap - p)
    assert off_bound.sum() <= 1e-9 * p.sum()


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


def wide_range_chain(rng: np.random.Generator) -> tuple[dict[str, Any], float]:
    """A chain far outside the benchmark's: SIR coefficients over 11 decades (dead and near links in
    one chain), caps over 9, some UAVs fixed (cap below the minimum power), a random target."""
    n = int(rng.integers(1, 40))
    c_f, c_b = 10.0 ** rng.uniform(-2.0, 9.0, (2, n + 1))
    cap = 10.0 ** rng.uniform(-9.0, 0.0, n)
    low = np.minimum(10.0 ** rng.uniform(-12.0, -3.0, n), cap)
    low = np.where(rng.random(n) < 0.1, cap, low)
    inst = dict(c_fwd_per_w=c_f, c_bwd_per_w=c_b, p_bs_w=float(10.0 ** rng.uniform(-3.0, 0.0)),
                p_ue_w=float(10.0 ** rng.uniform(-3.0, 0.0)), p_low_w=low, p_cap_w=cap)
    r_star = max_min_closed_form(**inst, bandwidth_hz=B_HZ).min_rate_bps
    return inst, r_star * (1.0 - 10.0 ** rng.uniform(-6.0, -0.1))


def test_interior_point_survives_chains_over_many_decades() -> None:
    # per-hop constraint scaling: a hop 10^7 times faster than the target must not swamp the
    # bottleneck (before it, about 1 in 6 of these converged); what does not certify falls back
    rng = np.random.default_rng(6000)
    certified = 0
    trials = 60
    for _ in range(trials):
        inst, r_target = wide_range_chain(rng)
        res, lo = solve(inst, r_target)
        if res.converged:
            certified += 1
            check_kkt(inst, res, lo, r_target)
        alloc = PowerAllocator(inst["p_cap_w"].shape[0], B_HZ).min_power(**inst, r_target_bps=r_target)
        assert alloc.converged
        assert alloc.min_rate_bps >= r_target * (1 - FEAS_RTOL)
        assert np.all(alloc.p_w <= inst["p_cap_w"]) and np.all(alloc.p_w >= lo)
    assert certified >= 0.9 * trials


def test_the_compiled_kernel_is_its_python_code(monkeypatch: pytest.MonkeyPatch) -> None:
    """numba compiles the kernel without changing what it computes: the same chains run through the
    kernel's own Python source (every helper uncompiled too) take the same iterations to the same
    powers and multipliers."""
    import controller.optim.chain_ipm as ci

    rng = np.random.default_rng(11)
    chains = [instance(np.random.default_rng(3000 + s), n, k) for s in range(2)
              for n, k in ((1, "random"), (2, "tight"), (5, "fixed"), (8, "random"))]
    cases = [(inst, max_min_closed_form(**inst, bandwidth_hz=B_HZ).min_rate_bps * (1 - MIN_POWER_RATE_SLACK))
             for inst in chains]
    cases += [wide_range_chain(rng) for _ in range(4)]
    compiled = [solve(inst, r) for inst, r in cases]
    for name in ("_hop_constraints", "_step_lengths", "_direction", "_least_power"):
        monkeypatch.setattr(ci, name, getattr(ci, name).py_func)
    for (inst, r), (fast, _) in zip(cases, compiled, strict=True):
        slow, _ = solve(inst, r)
        assert slow.iterations == fast.iterations and slow.converged == fast.converged
        np.testing.assert_allclose(fast.p_w, slow.p_w, rtol=1e-9, atol=0.0)
        np.testing.assert_allclose(fast.mu_w_per_bps, slow.mu_w_per_bps, rtol=1e-6,
                                   atol=1e-12 * fast.mu_w_per_bps.max())
