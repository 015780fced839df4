"""Transmit power of the relay chain: max-min hop rate under interference caps, then least total power.

One job: given the per-hop SIR coefficients of the line topology (``docs/ARCHITECTURE.md``, "Power"
and "Chain indexing"), choose the UAV transmit powers. Nodes are ``0 = BS, 1..N = UAVs in chain
order, N+1 = UE``; hop ``k = 0..N`` joins nodes ``k`` and ``k+1``. Under TDMA every SIR is linear in
its transmitter's power alone,

    SIR_{k->k+1} = P_k c_fwd[k],    SIR_{k+1->k} = P_{k+1} c_bwd[k]        (1/W coefficients),

so the hop rate of ``eq:edge`` is

    a_k(P) = B/2 (log2(1 + P_k c_fwd[k]) + log2(1 + P_{k+1} c_bwd[k])),

with the BS power ``P_0`` and the UE power ``P_{N+1}`` fixed. The constraints ``eqn:joint_opt_4``
(``P_i |h_im|^2 <= I_th_m`` at every SI m) and ``eqn:joint_opt_5`` (``P_i <= P_max``) are one upper
bound per UAV, ``p_cap_w[i] = min(P_max, min_m I_th_m/|h_im|^2)`` (:func:`power_caps_w`), and the
mission's minimum power ``p_low_w`` is a lower bound. When an SI is so close that its cap falls
below ``p_low_w``, the interference cap is the hard constraint and wins: that UAV's lower bound
becomes ``min(p_low_w, p_cap_w)``, so it transmits at or below its cap rather than being silenced
(a silent relay would cut its forward direction entirely) or breaking the cap.

Two stages. Stage 1 is a sequence of OSQP quadratic programs whose sparsity is fixed by N, set up
once per chain length and then only ``update()``-d (``q``, ``l``, ``u``, ``Ax``, ``Px``) and
warm-started from the previous step and the previous tick. Stage 2 is an interior-point method on
the chain with a KKT certificate, with OSQP steps of the same kind as its fallback (see below).

Stage 1, max-min (``eqn:unin_pow_opt_2`` / ``eqn:unin_pow_opt_3``)::

    maximize eta  s.t.  eta <= a_k(P) for every hop k,  lo <= P <= p_cap.

Solved by minorize-maximize sequential convex programming in the log-power ``x = ln P``. Each
term ``log2(1 + c e^x)`` is convex (a softplus) in ``x``, so its tangent at ``x^t`` lies *below* it
everywhere. Replacing each ``a_k`` by its tangent in ``x`` therefore gives an inner approximation:
every point the subproblem accepts is truly feasible and its true min rate is at least the model's
eta. With a proximal term ``rho/2 |x - x^t|^2`` (which makes OSQP's quadratic matrix positive
definite on the power block and the step unique among the many max-min optimal points) the model
value at ``x^t`` itself equals the current min rate, so the true min rate never decreases from
step to step (the classic MM argument); a step whose true min rate does fall (only possible through
solver inaccuracy) is rejected and the proximal weight raised. Linearizing in ``P`` instead would
over-estimate the concave ``a_k`` and need trust-region accept/shrink logic; the log variable makes
that unnecessary. Variables are scaled so OSQP's tolerances mean something: the step is in nepers
of power (``d a_k/d x = P d a_k/d P`` is at most ``B/(2 ln 2)``), eta in units of the current min
rate, each hop row is divided by its largest coefficient (a strong hop must not loosen OSQP's
residual test for the weak bottleneck row), and the proximal weight of UAV i is ``rho (g_i)^2``
with ``g_i`` its weaker hop coefficient, so it is scale-free across link budgets.

The loop stops on a certificate, not on a stall: the P-tangents of the concave rates lie *above*
them and no rate falls when a power rises, so ``eta_ub = min_k [a_k(P) + grad a_k(P) . (cap - P)]``
bounds the optimum from above at every iterate. Iteration ends when ``eta_ub - min_k a_k(P)`` is
at most ``rtol`` (1e-9) of the min rate. OSQP runs loose (tolerance 1e-2) and polished: polishing
solves the QP exactly on the active set ADMM has identified, and a loose ADMM solve identifies it
well enough on these problems, in a fraction of the iterations (an unpolished step is checked on
the true rates like any other, and the certificate decides when to stop). Only a step whose true
min rate fell tightens the tolerance (tenfold per such step, down to 1e-10) for the steps after it in the same
call. Measured along the benchmark runs (``python benchmarks/planner.py``,
``osqp_iterations_mean``; deterministic) against the rule this replaced (a tolerance of a hundredth
of the remaining gap, 1e-3 down to 1e-10, whose tight end paid for digits the polish gives
anyway), commit 829996c: 60 ADMM iterations per planner iteration instead of 477 at N = 512, 91
instead of 928 at N = 64, 12 instead of 24 at N = 8, the same certified values and no stage-1
mismatch; at N = 512 the iteration without stage 2 took 8.9-9.9 ms instead of 14.1-16.9 ms, both
run twice in the same quarter hour. A warm start that is already certified optimal needs no
QP at all.

Stage 2, least total power among the max-min allocations (not in the paper)::

    minimize sum_i P_i  s.t.  a_k(P) >= r_target for every hop k,  lo <= P <= p_cap,

with ``r_target = R* (1 - MIN_POWER_RATE_SLACK)`` in :meth:`PowerAllocator.allocate`. The slack
(1e-4 relative) is needed because at exactly ``R*`` the bottleneck hop forces its UAVs onto their
caps: the feasible set has no interior there (Slater's condition fails, the multipliers blow up).
1e-4 of the rate is far below any difference the planner acts on.

The problem is convex in ``P``, and it is solved by a primal-dual interior-point method on the
chain (:mod:`controller.optim.chain_ipm`: Mehrotra predictor-corrector, one tridiagonal factorization
per iteration, 8-15 iterations from a cold start, a compiled numba kernel). This departs on purpose from the
issue's "again by OSQP steps", by measurement: the planner levels the hop rates, so at
``R* (1 - 1e-4)`` the feasible set is a sliver next to the caps and the problem is nearly an LP
whose active set (which UAVs sit at a bound, which hops are tight) changes from tick to tick, many
elements at once. OSQP's ADMM resolves that only to about 1e-5..1e-7, and the exact active-set
Newton finish this stage used before (commit 40b52ec) paid for every change. Whole planner
iterations, ``python benchmarks/planner.py`` on 40b52ec and on 847f154 (the interior point, before
its compiled kernel) in the same quarter hour: N = 512 280-293 ms against 19-20 ms; N = 64 27-29 against 6.4-6.8 ms; N = 8 3.2-3.4 against 2.7-2.8 ms,
and the slowest N = 8 step 54 against 3.9 ms. The interior-point answer is used only with a KKT
certificate (:func:`_kkt_certified`: primal and dual feasibility, and complementarity plus
stationarity as a duality-gap bound of at most 1e-10 of the total power); the problem is convex,
so a certified point is the global optimum to that gap.

OSQP remains the fallback when the interior point does not certify (never along the benchmark runs;
on 37 of 1000 chains whose SIRs span 11 decades, ``benchmarks/stage2_wide.py``; the tests also force
it with ``ipm_max_iterations``): sequential quadratic programming in
``x = ln P``, with the hop constraints replaced by their (lower) tangents in ``x``, so every step
that meets the linearized rows keeps every hop at ``r_target`` exactly -- iterates never become
infeasible. OSQP's inexact solution is made to meet the linearized rows exactly by a monotone
repair (all row coefficients are >= 0: raising a UAV's step never hurts another hop). The QP's
Hessian is the Lagrangian Hessian in ``x`` (diagonal: each ``a_k`` is separable in ``P_k`` and
``P_{k+1}``), split as ``P^2 H_P`` (PSD, the rates are concave in P) plus the first-order term
``P dL/dP``, kept where it is positive; the latter vanishes at an interior optimum, so near the
solution the model is exact and the steps converge fast. A backtracking line search on the true
total power (with true feasibility checked) globalizes the steps; OSQP's tolerance follows the
decrease the model still promises (1e-5 down to 1e-7), each QP gets at most 400 ADMM iterations (a
truncated solve is still a checked step), and the loop stops when the promised decrease is below
1e-6 of the total. A last step slides every power down the path ``P^(1-t) lo^t`` by bisection until
the first hop meets ``r_target`` (rates are monotone, so this only removes power and keeps
feasibility). The fallback starts from last tick's allocation and multipliers (the UAVs of hops the
move left below the target first raised toward their caps, just enough, by bisection) or from the
given start.

Bounds are constraints of both OSQP problems, and every iterate is additionally clipped to
``[lo, p_cap]`` (a projection onto constraints the true problem has, so it never loses
feasibility): no returned power ever exceeds its cap.

:func:`max_min_closed_form` is the TDMA closed form (every UAV at its cap: each ``a_k`` is
non-decreasing in every power, so the caps maximize every hop at once); the tests check the OSQP
result against it and the planner may use it as a cross-check. It is not used inside the solver.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from controller.core.errors import InputError
from controller.optim.chain_ipm import least_power_ipm

__all__ = [
    "MIN_POWER_RATE_SLACK",
    "FEAS_RTOL",
    "PowerResult",
    "PowerAllocator",
    "power_caps_w",
    "chain_hop_rates_bps",
    "max_min_closed_form",
]

#: Relative rate slack of the min-power stage inside :meth:`PowerAllocator.allocate`:
#: the second stage keeps every hop at ``>= R* (1 - MIN_POWER_RATE_SLACK)``.
MIN_POWER_RATE_SLACK = 1.0e-4

#: Feasibility tolerance of :meth:`PowerAllocator.min_power`: the returned powers satisfy
#: ``min_k a_k >= r_target (1 - FEAS_RTOL)``.
FEAS_RTOL = 1.0e-9

_LN2 = math.log(2.0)
#: OSQP settings. Polishing (an exact solve on the detected active set) often gives the active
#: bounds to machine precision; both stages check every step on the true problem, so an inexact QP
#: costs iterations, never correctness. The tolerances are then adapted per step (see below).
_OSQP_SETTINGS = dict(
    verbose=False,
    polishing=True,
    eps_abs=1e-3,
    eps_rel=1e-3,
    max_iter=4000,
    warm_starting=True,
    check_termination=5,
)
#: Stage-1 OSQP tolerance: loose (the polish gives the exact step), tightened tenfold per step whose
#: true min rate fell, down to the floor.
_EPS_LOOSE = 1.0e-2
_EPS_TIGHT = 1.0e-10
#: Stage 2 stops when a step promises less than this relative decrease of the total power; its
#: OSQP tolerance follows the promised decrease down to the floor ``_EPS_TIGHT_2``.
_STAGE2_RTOL = 1.0e-6
_EPS_LOOSE_2 = 1.0e-5
_EPS_TIGHT_2 = 1.0e-7
#: Proximal weight (relative to the objective curvature) that keeps every stage-2 QP strictly convex.
_STAGE2_PROX = 1.0e-6
#: ADMM iteration cap of a stage-2 QP. Its steps are checked on the true problem (repair + line
#: search), so a truncated solve is still a usable step; near the optimum these QPs are degenerate
#: for ADMM (many hops and bounds active at once) and the next SQP step gains more than more ADMM.
_STAGE2_MAX_ITER = 400
#: A failed stage-2 line search counts as convergence when the QP promised at most this relative
#: decrease: OSQP's step is only accurate to about its tolerance.
_STAGE2_STALL_RTOL = 1.0e-6
_USABLE = (
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
)
#: How many chain lengths keep their OSQP problems cached (the planner uses one N; sweeps a few).
_CACHE_SIZE = 4


# ----------------------------------------------------------------------------------------------
# Chain model: rates, derivatives, caps, closed form
# ----------------------------------------------------------------------------------------------


def power_caps_w(gain_uav_si: ArrayLike, i_th_w: ArrayLike, p_max_w: float) -> NDArray[np.float64]:
    """Per-UAV power caps ``min(P_max, min_m I_th_m / |h_im|^2)`` (``eqn:joint_opt_4``/``5``).

    Parameters
    ----------
    gain_uav_si:
        ``(N, M)`` linear power gains ``|h_im|^2`` from UAV i (chain order) to SI m.
    i_th_w:
        ``(M,)`` interference thresholds in W; ``inf`` means that SI sets no cap.
    p_max_w:
        Maximum UAV transmit power in W.

    Returns
    -------
    ``(N,)`` caps in W. A zero gain sets no cap.
    """
    g = np.asarray(gain_uav_si, dtype=float)
    th = np.asarray(i_th_w, dtype=float).reshape(-1)
    if g.ndim != 2 or g.shape[1] != th.shape[0]:
        raise InputError("gain_uav_si", g.shape, f"an (N, M) array with M = len(i_th_w) = {th.shape[0]}")
    if not np.all(np.isfinite(g)) or np.any(g < 0):
        raise InputError("gain_uav_si", g, "finite gains >= 0")
    if np.any(np.isnan(th)) or np.any(th <= 0):
        raise InputError("i_th_w", th, "thresholds > 0 W (inf = no cap)")
    if not (math.isfinite(p_max_w) and p_max_w > 0):
        raise InputError("p_max_w", p_max_w, "a finite power > 0 W")
    with np.errstate(divide="ignore", invalid="ignore"):
        per_si = np.where(g > 0, th[None, :] / g, np.inf)
    caps = np.minimum(p_max_w, per_si.min(axis=1, initial=np.inf))
    return caps


def chain_hop_rates_bps(
    p_w: ArrayLike,
    c_fwd_per_w: ArrayLike,
    c_bwd_per_w: ArrayLike,
    p_bs_w: float,
    p_ue_w: float,
    bandwidth_hz: float,
) -> NDArray[np.float64]:
    """Hop rates ``a_k`` (bit/s) of the line topology, ``eq:edge`` with TDMA SIRs.

    Parameters
    ----------
    p_w:
        ``(N,)`` UAV powers in W, chain order.
    c_fwd_per_w, c_bwd_per_w:
        ``(N+1,)`` coefficients with ``SIR_{k->k+1} = P_k c_fwd[k]`` and ``SIR_{k+1->k} = P_{k+1} c_bwd[k]``.
    p_bs_w, p_ue_w:
        Fixed BS (node 0) and UE (node N+1) powers in W.
    bandwidth_hz:
        Bandwidth B in Hz.

    Returns
    -------
    ``(N+1,)`` rates, hop k joining nodes k and k+1.
    """
    p_all = np.concatenate(([p_bs_w], np.asarray(p_w, dtype=float), [p_ue_w]))
    return (0.5 * bandwidth_hz / _LN2) * (
        np.log1p(p_all[:-1] * np.asarray(c_fwd_per_w, dtype=float))
        + np.log1p(p_all[1:] * np.asarray(c_bwd_per_w, dtype=float))
    )


def _rate_derivatives(
    p_w: NDArray[np.float64], c_fwd: NDArray[np.float64], c_bwd: NDArray[np.float64], bandwidth_hz: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """First and second derivatives of the hop rates with respect to the UAV powers.

    UAV ``i`` (node ``i``, array index ``i-1``) enters hop ``i-1`` as its receiving end (backward term,
    ``c_bwd[i-1]``) and hop ``i`` as its sending end (forward term, ``c_fwd[i]``). Returns
    ``(d_bwd, d_fwd, dd_bwd, dd_fwd)``, each ``(N,)``: ``d a_{i-1}/d P_i``, ``d a_i/d P_i`` and the
    matching second derivatives (<= 0, the rates are concave).
    """
    k = 0.5 * bandwidth_hz / _LN2
    cb = c_bwd[:-1]
    cf = c_fwd[1:]
    inv_b = 1.0 / (1.0 + p_w * cb)
    inv_f = 1.0 / (1.0 + p_w * cf)
    d_b = k * cb * inv_b
    d_f = k * cf * inv_f
    return d_b, d_f, -d_b * cb * inv_b, -d_f * cf * inv_f


@dataclass(frozen=True)
class _Chain:
    """Validated inputs of one tick (SI units)."""

    c_fwd: NDArray[np.float64]
    c_bwd: NDArray[np.float64]
    p_bs_w: float
    p_ue_w: float
    lo_w: NDArray[np.float64]
    cap_w: NDArray[np.float64]
    bandwidth_hz: float

    @property
    def n(self) -> int:
        return int(self.cap_w.shape[0])

    def rates(self, p_w: NDArray[np.float64]) -> NDArray[np.float64]:
        return chain_hop_rates_bps(p_w, self.c_fwd, self.c_bwd, self.p_bs_w, self.p_ue_w, self.bandwidth_hz)


def _validate_chain(
    c_fwd_per_w: ArrayLike,
    c_bwd_per_w: ArrayLike,
    p_bs_w: float,
    p_ue_w: float,
    p_low_w: ArrayLike,
    p_cap_w: ArrayLike,
    bandwidth_hz: float,
) -> _Chain:
    """Check one tick's inputs (shapes, finiteness, signs) and apply the cap-wins lower bound."""
    # One min and one max per array: a NaN fails every comparison, so `min > 0 and max < inf`
    # rejects NaN, infinities and non-positive values at once (this runs twice per control tick).
    cap = np.asarray(p_cap_w, dtype=float).reshape(-1)
    n = cap.shape[0]
    if n < 1:
        raise InputError("p_cap_w", cap, "one cap per UAV (N >= 1)")
    if not (cap.min() > 0.0 and cap.max() < math.inf):
        raise InputError("p_cap_w", cap, "finite caps > 0 W")
    c_fwd = np.asarray(c_fwd_per_w, dtype=float).reshape(-1)
    c_bwd = np.asarray(c_bwd_per_w, dtype=float).reshape(-1)
    for name, c in (("c_fwd_per_w", c_fwd), ("c_bwd_per_w", c_bwd)):
        if c.shape[0] != n + 1:
            raise InputError(name, f"{c.shape[0]} hops", f"N+1 = {n + 1} hops (one per hop of the chain)")
        if not (c.min() >= 0.0 and c.max() < math.inf):
            raise InputError(name, c, "finite SIR coefficients >= 0 (1/W)")
    for name, v in (("p_bs_w", p_bs_w), ("p_ue_w", p_ue_w)):
        if not (math.isfinite(v) and v >= 0):
            raise InputError(name, v, "a finite power >= 0 W")
    if not (math.isfinite(bandwidth_hz) and bandwidth_hz > 0):
        raise InputError("bandwidth_hz", bandwidth_hz, "a finite bandwidth > 0 Hz")
    low = np.asarray(p_low_w, dtype=float)
    if low.ndim != 0:
        low = low.reshape(-1)
        if low.shape[0] != n:
            raise InputError("p_low_w", f"{low.shape[0]} bounds", f"a scalar or N = {n} bounds")
    if not (low.min() > 0.0 and low.max() < math.inf):
        raise InputError("p_low_w", low, "finite lower bounds > 0 W")
    # The interference cap is the hard constraint: where it sits below p_low it wins.
    lo = np.minimum(low, cap)
    return _Chain(c_fwd, c_bwd, float(p_bs_w), float(p_ue_w), lo, cap, float(bandwidth_hz))


@dataclass(frozen=True)
class PowerResult:
    """One power allocation.

    Attributes
    ----------
    p_w:
        ``(N,)`` UAV transmit powers in W, chain order; ``lo <= p_w <= p_cap_w`` always.
    hop_rates_bps:
        ``(N+1,)`` hop rates at ``p_w``; hop k joins nodes k and k+1.
    min_rate_bps:
        ``min(hop_rates_bps)``, the line topology's max flow.
    bottleneck_hop:
        Index of the slowest hop.
    total_power_w:
        ``sum(p_w)``.
    max_min_rate_bps:
        The stage-1 max-min value R* this allocation was derived from (equals ``min_rate_bps``
        for a stage-1 result; ``nan`` for :meth:`PowerAllocator.min_power` called on its own).
    scp_iterations:
        Sequential convex steps taken (all stages).
    osqp_iterations:
        OSQP ADMM iterations summed over those steps.
    converged:
        Whether every stage met its stopping test.
    stage:
        ``"max_min"`` or ``"min_power"``.
    max_min_gap_bps:
        Certified bound on how far stage 1 is from the true max-min value: the optimum lies in
        ``[max_min_rate_bps, max_min_rate_bps + max_min_gap_bps]`` (``nan`` when stage 1 did not run
        in this call, 0 for the closed form).
    ipm_iterations:
        Interior-point iterations of stage 2 (:mod:`controller.optim.chain_ipm`); 0 for stage 1 alone.
    """

    p_w: NDArray[np.float64]
    hop_rates_bps: NDArray[np.float64]
    min_rate_bps: float
    bottleneck_hop: int
    total_power_w: float
    max_min_rate_bps: float
    scp_iterations: int
    osqp_iterations: int
    converged: bool
    stage: str
    max_min_gap_bps: float = float("nan")
    ipm_iterations: int = 0


def _result(
    chain: _Chain, p_w: NDArray[np.float64], r_star: float, scp: int, admm: int, ok: bool, stage: str,
    gap_bps: float = float("nan"), ipm_iterations: int = 0, rates_bps: NDArray[np.float64] | None = None,
) -> PowerResult:
    """The :class:`PowerResult` of ``p_w``; ``rates_bps`` are its hop rates if already known."""
    rates = chain.rates(p_w) if rates_bps is None else rates_bps
    k = int(np.argmin(rates))
    return PowerResult(
        p_w=p_w.copy(),
        hop_rates_bps=rates,
        min_rate_bps=float(rates[k]),
        bottleneck_hop=k,
        total_power_w=float(p_w.sum()),
        max_min_rate_bps=r_star,
        scp_iterations=scp,
        osqp_iterations=admm,
        converged=ok,
        stage=stage,
        max_min_gap_bps=gap_bps,
        ipm_iterations=ipm_iterations,
    )


def max_min_closed_form(
    c_fwd_per_w: ArrayLike,
    c_bwd_per_w: ArrayLike,
    p_bs_w: float,
    p_ue_w: float,
    p_low_w: ArrayLike,
    p_cap_w: ArrayLike,
    bandwidth_hz: float,
) -> PowerResult:
    """The TDMA max-min allocation in closed form: every UAV at its cap.

    Each hop rate is non-decreasing in every UAV power and no SIR depends on another node's power,
    so the caps maximize all hop rates at once and ``R* = min_k a_k(p_cap)``. ``p_low_w`` is only
    validated (the caps always satisfy ``min(p_low, cap) <= cap``). Same arguments as
    :meth:`PowerAllocator.max_min`.
    """
    chain = _validate_chain(c_fwd_per_w, c_bwd_per_w, p_bs_w, p_ue_w, p_low_w, p_cap_w, bandwidth_hz)
    rates = chain.rates(chain.cap_w)
    return _result(chain, chain.cap_w, float(rates.min()), 0, 0, True, "max_min", gap_bps=0.0, rates_bps=rates)


# ----------------------------------------------------------------------------------------------
# OSQP problems (fixed sparsity per N)
# ----------------------------------------------------------------------------------------------


def _chain_csc(n: int, with_eta: bool) -> sp.csc_matrix:
    """Constraint matrix skeleton: rows 0..N hops, rows N+1..2N the UAV bounds.

    Column j (UAV j+1) has entries in hop rows j (backward term) and j+1 (forward term) and in its
    bound row; the optional eta column has a 1 in every hop row. The initial data are ones, so no
    entry is dropped as an explicit zero; the real values arrive through ``update(Ax=...)``, whose
    order is exactly this CSC data order: ``[bwd_0, fwd_0, 1, bwd_1, fwd_1, 1, ..., (1)*(N+1)]``.
    """
    j = np.arange(n)
    rows = np.stack([j, j + 1, n + 1 + j], axis=1).reshape(-1)
    indptr = np.arange(0, 3 * n + 1, 3)
    if with_eta:
        rows = np.concatenate([rows, np.arange(n + 1)])
        indptr = np.concatenate([indptr, [3 * n + n + 1]])
    data = np.ones(rows.shape[0])
    return sp.csc_matrix((data, rows, indptr), shape=(2 * n + 1, n + 1 if with_eta else n))


def _row_scale(g_bwd: NDArray[np.float64], g_fwd: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-hop row divisors ``max(1, largest |coefficient|)`` so every hop row of a QP is O(1).

    OSQP's stopping test compares residuals with the largest row entry; a hop far above the
    bottleneck (a high-SIR link when the bottleneck is a weak one) would otherwise inflate that
    tolerance until the bottleneck row itself is not resolved.
    """
    w = np.ones(g_bwd.shape[0] + 1)
    w[:-1] = np.maximum(w[:-1], np.abs(g_bwd))
    w[1:] = np.maximum(w[1:], np.abs(g_fwd))
    return w


class _QP:
    """An OSQP problem of fixed sparsity whose tolerance is tightened as its stage converges."""

    solver: osqp.OSQP
    eps: float = float(_OSQP_SETTINGS["eps_abs"])

    def set_eps(self, eps: float) -> None:
        if eps != self.eps:
            self.eps = eps
            self.solver.update_settings(eps_abs=eps, eps_rel=eps)


class _MaxMinQP(_QP):
    """Stage-1 OSQP problem for one N: variables ``[dx_1..dx_N, s]`` (log-power step, eta/r_scale)."""

    def __init__(self, n: int) -> None:
        self.n = n
        # diagonal proximal block on the power steps only; eta has no curvature (empty last column)
        indptr = np.concatenate([np.arange(n + 1), [n]])
        p_mat = sp.csc_matrix((np.ones(n), np.arange(n), indptr), shape=(n + 1, n + 1))
        self._ax = np.ones(3 * n + n + 1)
        self.solver = osqp.OSQP()
        q = np.zeros(n + 1)
        q[n] = -1.0
        a_mat = _chain_csc(n, with_eta=True)
        self.solver.setup(p_mat, q, a_mat, -np.ones(2 * n + 1), np.ones(2 * n + 1), **_OSQP_SETTINGS)

    def solve(
        self, g_bwd: NDArray[np.float64], g_fwd: NDArray[np.float64], u_hop: NDArray[np.float64],
        l_box: NDArray[np.float64], u_box: NDArray[np.float64], prox: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], int, bool]:
        """One MM step: ``(dx, ADMM iterations, usable)``."""
        n = self.n
        w = _row_scale(g_bwd, g_fwd)
        block = self._ax[: 3 * n].reshape(n, 3)
        block[:, 0] = -g_bwd / w[:-1]
        block[:, 1] = -g_fwd / w[1:]
        self._ax[3 * n:] = 1.0 / w
        l = np.concatenate([np.full(n + 1, -np.inf), l_box])
        u = np.concatenate([u_hop / w, u_box])
        self.solver.update(Px=prox, Ax=self._ax, l=l, u=u)
        res = self.solver.solve(raise_error=False)
        ok = bool(res.info.status_val in _USABLE and np.all(np.isfinite(res.x)))
        # the MM step only needs the power step; eta is re-measured on the true rates
        return np.asarray(res.x[:n], dtype=float), int(res.info.iter), ok


class _MinPowerQP(_QP):
    """Stage-2 OSQP problem for one N: variables ``[dx_1..dx_N, t]``, ``P = P^t e^dx``.

    ``t`` is an anchor: cost ``t + t^2/2`` with ``t >= 0``, so its bound is active with multiplier 1
    at every solution and ``t = 0`` leaves the step untouched. It exists because OSQP's polish step
    prints "Polishing not needed - no active set detected" to the process's stdout (ignoring
    ``verbose=False``) whenever nothing is active, which a stage-2 step near the optimum often is;
    polishing is worth keeping for the exact steps it gives when constraints are active.
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self._ax = np.ones(3 * n + 1)
        self._px = np.ones(n + 1)
        self._q = np.ones(n + 1)
        p_mat = sp.identity(n + 1, format="csc")
        base = _chain_csc(n, with_eta=False)
        # anchor column: one entry in an extra last row
        a_mat = sp.csc_matrix(
            (np.ones(3 * n + 1), np.concatenate([base.indices, [2 * n + 1]]),
             np.concatenate([base.indptr, [3 * n + 1]])), shape=(2 * n + 2, n + 1))
        self.solver = osqp.OSQP()
        self.solver.setup(p_mat, self._q, a_mat, -np.ones(2 * n + 2), np.ones(2 * n + 2),
                          **dict(_OSQP_SETTINGS, max_iter=_STAGE2_MAX_ITER))

    def solve(
        self, q: NDArray[np.float64], hess: NDArray[np.float64], g_bwd: NDArray[np.float64],
        g_fwd: NDArray[np.float64], l_hop: NDArray[np.float64], l_box: NDArray[np.float64],
        u_box: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], int, bool]:
        n = self.n
        w = _row_scale(g_bwd, g_fwd)
        block = self._ax[: 3 * n].reshape(n, 3)
        block[:, 0] = g_bwd / w[:-1]
        block[:, 1] = g_fwd / w[1:]
        self._q[:n] = q
        self._px[:n] = hess
        l = np.concatenate([l_hop / w, l_box, [0.0]])
        u = np.concatenate([np.full(n + 1, np.inf), u_box, [np.inf]])
        self.solver.update(q=self._q, Px=self._px, Ax=self._ax, l=l, u=u)
        res = self.solver.solve(raise_error=False)
        ok = bool(res.info.status_val in _USABLE and np.all(np.isfinite(res.x)))
        y = np.asarray(res.y, dtype=float)[: 2 * n + 1].copy()
        y[: n + 1] /= w  # multipliers of the unscaled hop rows
        return np.asarray(res.x[:n], dtype=float), y, int(res.info.iter), ok


@dataclass
class _State:
    """Per-N solver state kept between ticks (the warm start)."""

    maxmin: _MaxMinQP
    minpow: _MinPowerQP | None = None
    last_x: NDArray[np.float64] | None = None  # stage-1 log powers
    last_p2: NDArray[np.float64] | None = None  # stage-2 powers
    last_mu: NDArray[np.float64] | None = None  # stage-2 hop multipliers (QP units)
    lru: int = 0


def _feasible_start(chain: _Chain, p_w: NDArray[np.float64], r_target: float) -> NDArray[np.float64]:
    """Turn last tick's powers into a feasible stage-2 start, raising only the UAVs that must rise.

    For each hop below ``r_target``, its (one or two) UAVs move up their own geometric paths
    ``P^(1-t) cap^t`` by the least common t that lifts the hop to the target (bisection, all hops at
    once). Raising a power never lowers any rate, so each UAV taking the larger t of its two hops
    leaves every hop at or above the target; ``t = 1`` (the caps) always suffices because
    ``r_target`` is at most the all-caps min rate. UAVs on healthy hops keep their warm powers.
    """
    if chain.rates(p_w).min() >= r_target:
        return p_w
    viol = chain.rates(p_w) < r_target
    log_p, log_cap = np.log(p_w), np.log(chain.cap_w)
    span = log_cap - log_p
    k_b = 0.5 * chain.bandwidth_hz / _LN2
    t_lo = np.zeros(chain.n + 1)
    t_hi = np.where(viol, 1.0, 0.0)
    for _ in range(50):
        t = 0.5 * (t_lo + t_hi)
        # hop k raises its sending UAV (index k-1) and its receiving UAV (index k) by t[k]
        p_send = np.exp(log_p + t[1:] * span)
        p_recv = np.exp(log_p + t[:-1] * span)
        hop = k_b * (np.log1p(np.concatenate(([chain.p_bs_w], p_send)) * chain.c_fwd)
                     + np.log1p(np.concatenate((p_recv, [chain.p_ue_w])) * chain.c_bwd))
        ok = hop >= r_target
        t_hi = np.where(viol & ok, t, t_hi)
        t_lo = np.where(viol & ~ok, t, t_lo)
    t_uav = np.maximum(t_hi[:-1], t_hi[1:])
    p_new = np.clip(np.exp(log_p + t_uav * span), chain.lo_w, chain.cap_w)
    # rounding at the bisection's end can leave a hop a hair short: then the caps are the answer
    return p_new if chain.rates(p_new).min() >= r_target else chain.cap_w.copy()


def _hop_rows(dx: NDArray[np.float64], g_b: NDArray[np.float64], g_f: NDArray[np.float64]) -> NDArray[np.float64]:
    """Linearized hop rows ``sum_j G_kj dx_j`` of the chain (UAV j: backward in hop j, forward in j+1)."""
    rows = np.zeros(dx.shape[0] + 1)
    rows[:-1] += g_b * dx
    rows[1:] += g_f * dx
    return rows


def _repair_linear(
    dx: NDArray[np.float64], g_b: NDArray[np.float64], g_f: NDArray[np.float64],
    l_hop: NDArray[np.float64], u_box: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Make an inexact OSQP step satisfy the linearized hop rows ``G dx >= l_hop`` exactly.

    Every coefficient of G is >= 0, so raising a UAV's step never hurts another hop: each violated
    hop raises one of its two UAVs (the one with more headroom to its cap first, then the other)
    just enough. OSQP's primal residual is ~1e-5 of a row, so the raises are that small. Rows that
    no headroom can fix are left to the line search, which checks true feasibility.
    """
    dx = dx.copy()
    n = dx.shape[0]
    for prefer_bwd in (None, True, False):
        need = l_hop - _hop_rows(dx, g_b, g_f)
        if not np.any(need > 0):
            break
        room = np.maximum(u_box - dx, 0.0)
        # UAV k serves hop k through g_b[k]; UAV k-1 serves it through g_f[k-1]
        cap_b = np.zeros(n + 1)
        cap_b[:-1] = g_b * room
        cap_f = np.zeros(n + 1)
        cap_f[1:] = g_f * room
        use_b = cap_b >= cap_f if prefer_bwd is None else np.full(n + 1, prefer_bwd)
        viol = need > 0
        raise_b = np.where(viol[:-1] & use_b[:-1] & (g_b > 0), need[:-1] / np.where(g_b > 0, g_b, 1.0), 0.0)
        raise_f = np.where(viol[1:] & ~use_b[1:] & (g_f > 0), need[1:] / np.where(g_f > 0, g_f, 1.0), 0.0)
        dx += np.minimum(np.maximum(raise_b, raise_f), room)
    return dx


def _shrink_towards_low(chain: _Chain, p_w: NDArray[np.float64], r_target: float) -> NDArray[np.float64]:
    """Final exact step of stage 2: the furthest point on ``p_w^(1-t) lo^t`` keeping every hop >= r_target.

    Moving every power down along this path lowers every hop rate monotonically, so bisection on t
    finds exactly where the first hop meets the target; it hands back the power an inexact last QP
    left above the target. It only removes power and keeps every constraint.
    """
    log_p, log_lo = np.log(p_w), np.log(chain.lo_w)
    t_lo, t_hi = 0.0, 1.0
    if chain.rates(chain.lo_w).min() >= r_target:
        return chain.lo_w.copy()
    for _ in range(50):
        t = 0.5 * (t_lo + t_hi)
        if chain.rates(np.exp(log_p + t * (log_lo - log_p))).min() >= r_target:
            t_lo = t
        else:
            t_hi = t
    return np.clip(np.exp(log_p + t_lo * (log_lo - log_p)), chain.lo_w, chain.cap_w) if t_lo > 0 else p_w


# ----------------------------------------------------------------------------------------------
# Stage 2 certificate
# ----------------------------------------------------------------------------------------------

#: Relative duality-gap bound (of the total power) a stage-2 point must meet to be certified
#: (the interior-point method stops on the same bound at half of it).
_CERT_RTOL = 1.0e-10


def _kkt_certified(chain: _Chain, p_w: NDArray[np.float64], mu: NDArray[np.float64], r_target: float) -> bool:
    """Independent check of every KKT condition of stage 2 at ``(p_w, mu)`` (P space, true problem).

    Primal feasibility: ``lo <= P <= cap`` and every hop at ``>= r (1 - FEAS_RTOL)``. Dual
    feasibility: ``mu >= 0``. Complementary slackness and stationarity are measured together as a
    bound on the duality gap, so the tolerance means "total power within ``_CERT_RTOL`` of the
    optimum": the Lagrangian ``L(P) = sum P - sum_k mu_k (a_k(P) - r)`` is convex on the box, so
    ``min_box L >= L(P) - sum_i [grad_i^+ (P_i - lo_i) + grad_i^- (cap_i - P_i)]`` (its tangent
    bound), and weak duality gives ``OPT >= min_box L``. Hence
    ``sum P - OPT <= sum_k mu_k (a_k - r) + sum_i [...]``; a UAV at its cap with ``grad > 0`` or at its
    floor with ``grad < 0`` (a bound multiplier of the wrong sign) makes that bound large.
    """
    lo, cap = chain.lo_w, chain.cap_w
    # each test is written so that a NaN fails it (every comparison with NaN is False)
    if not ((p_w - lo).min() >= 0.0 and (cap - p_w).min() >= 0.0):
        return False
    if not (mu.min() >= 0.0 and mu.max() < math.inf):
        return False
    rates = chain.rates(p_w)
    if not rates.min() >= r_target * (1.0 - FEAS_RTOL):
        return False
    d_b, d_f, _, _ = _rate_derivatives(p_w, chain.c_fwd, chain.c_bwd, chain.bandwidth_hz)
    grad = 1.0 - mu[:-1] * d_b - mu[1:] * d_f  # d L / d P_i
    slack = float(mu @ (rates - r_target))
    station = float(np.maximum(grad, 0.0) @ (p_w - lo) + np.maximum(-grad, 0.0) @ (cap - p_w))
    total = float(p_w.sum())
    return slack + station <= _CERT_RTOL * total


@dataclass
class PowerAllocator:
    """Max-min and min-power allocation for an N-UAV chain, OSQP problems set up once and reused.

    Parameters
    ----------
    n_uav:
        Chain length N the allocator is first set up for (a call with another N sets up and caches
        that N too; the last few lengths stay cached). Afterwards it holds the N of the last call.
    bandwidth_hz:
        Bandwidth B (Hz) of ``eq:edge``.
    rho_prox:
        Proximal weight of the stage-1 steps on the squared linearized rate change of each UAV's
        weaker hop term (``rho_prox (g_i dx_i)^2``, rates in units of the current min rate). Small
        keeps the steps long (the minorizer makes long steps safe); it only makes each step unique.
    max_scp_iterations:
        Iteration cap of each stage.
    rtol:
        Stage 1 stops when its certified optimality gap is at most ``rtol`` times the min rate.
    warm_start:
        Keep and reuse the previous tick's powers, multipliers and OSQP iterates. ``False`` makes
        every call a cold start (used by the tests to show what warm starting saves).
    ipm_max_iterations:
        Iteration cap of the stage-2 interior-point method; ``0`` skips it, so stage 2 runs its
        OSQP fallback steps alone (the tests use this to check that path).

    Every method takes the same per-tick inputs:

    - ``c_fwd_per_w``, ``c_bwd_per_w``: ``(N+1,)``, ``SIR_{k->k+1} = P_k c_fwd[k]``,
      ``SIR_{k+1->k} = P_{k+1} c_bwd[k]`` (1/W);
    - ``p_bs_w``, ``p_ue_w``: fixed BS / UE powers (W);
    - ``p_low_w``: scalar or ``(N,)`` lower bounds > 0 W (lowered to the cap where the cap is below);
    - ``p_cap_w``: ``(N,)`` caps (W), e.g. from :func:`power_caps_w`.
    """

    n_uav: int
    bandwidth_hz: float
    rho_prox: float = 1.0e-2
    max_scp_iterations: int = 60
    warm_start: bool = True
    rtol: float = 1.0e-9
    ipm_max_iterations: int = 60
    _states: dict[int, _State] = field(default_factory=dict, init=False, repr=False)
    _clock: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        if int(self.n_uav) != self.n_uav or self.n_uav < 1:
            raise InputError("n_uav", self.n_uav, "an integer >= 1")
        if not (math.isfinite(self.bandwidth_hz) and self.bandwidth_hz > 0):
            raise InputError("bandwidth_hz", self.bandwidth_hz, "a finite bandwidth > 0 Hz")
        if not (math.isfinite(self.rtol) and 0 < self.rtol < 1):
            raise InputError("rtol", self.rtol, "a relative tolerance in (0, 1)")
        if not (math.isfinite(self.rho_prox) and self.rho_prox > 0):
            raise InputError("rho_prox", self.rho_prox, "a finite weight > 0")
        if int(self.ipm_max_iterations) != self.ipm_max_iterations or self.ipm_max_iterations < 0:
            raise InputError("ipm_max_iterations", self.ipm_max_iterations, "an integer >= 0")
        self._state(int(self.n_uav))

    # -- state ---------------------------------------------------------------------------------

    def _state(self, n: int) -> _State:
        self._clock += 1
        st = self._states.get(n)
        if st is None or not self.warm_start:
            if st is None and len(self._states) >= _CACHE_SIZE:
                oldest = min(self._states, key=lambda k: self._states[k].lru)
                del self._states[oldest]
            st = _State(maxmin=_MaxMinQP(n))
            self._states[n] = st
        st.lru = self._clock
        self.n_uav = n
        return st

    def _chain(self, c_fwd_per_w: ArrayLike, c_bwd_per_w: ArrayLike, p_bs_w: float, p_ue_w: float,
               p_low_w: ArrayLike, p_cap_w: ArrayLike) -> _Chain:
        return _validate_chain(c_fwd_per_w, c_bwd_per_w, p_bs_w, p_ue_w, p_low_w, p_cap_w, self.bandwidth_hz)

    # -- stage 1 -------------------------------------------------------------------------------

    def max_min(
        self,
        c_fwd_per_w: ArrayLike,
        c_bwd_per_w: ArrayLike,
        p_bs_w: float,
        p_ue_w: float,
        p_low_w: ArrayLike,
        p_cap_w: ArrayLike,
    ) -> PowerResult:
        """Stage 1: maximize the minimum hop rate (``eqn:unin_pow_opt_3``) by OSQP MM steps.

        Returns a :class:`PowerResult` with ``stage = "max_min"``; its ``min_rate_bps`` is R*.
        Non-bottleneck UAVs may stay below their caps (every such allocation is max-min optimal).
        """
        chain = self._chain(c_fwd_per_w, c_bwd_per_w, p_bs_w, p_ue_w, p_low_w, p_cap_w)
        return self._max_min(chain, self._state(chain.n))

    def _max_min(self, chain: _Chain, st: _State) -> PowerResult:
        qp = st.maxmin
        x_lo, x_hi = np.log(chain.lo_w), np.log(chain.cap_w)
        if self.warm_start and st.last_x is not None:
            x = np.clip(st.last_x, x_lo, x_hi)
        else:
            # cold start half-way (in dB) between the bounds: neither quiet nor at the caps
            x = 0.5 * (x_lo + x_hi)
        p = np.clip(np.exp(x), chain.lo_w, chain.cap_w)
        rates = chain.rates(p)
        m = float(rates.min())
        scp = admm = 0
        converged = False
        rho = self.rho_prox
        eps = _EPS_LOOSE
        while True:
            d_b, d_f, _, _ = _rate_derivatives(p, chain.c_fwd, chain.c_bwd, chain.bandwidth_hz)
            # Certified upper bound on the optimum: a concave rate lies below its tangent in P and
            # no rate falls when a power rises, so every feasible P' <= cap has
            # a_k(P') <= a_k(P) + grad a_k(P) . (cap - P). Stop once the min rate is within rtol of it.
            eta_ub = float((rates + _hop_rows(chain.cap_w - p, d_b, d_f)).min())
            gap = max(eta_ub - m, 0.0)
            if gap <= self.rtol * m:
                converged = True
                break
            if scp >= self.max_scp_iterations:
                break
            scp += 1
            r_scale = max(m, 1e-300)
            qp.set_eps(eps)
            # d a / d x = P d a / d P: bounded by B/(2 ln 2) per term, so the rows are O(1) in eta units
            g_b, g_f = p * d_b / r_scale, p * d_f / r_scale
            # proximal weight on the squared linearized rate change rho (g_i dx_i)^2 through the UAV's
            # weaker hop term: a fixed weight in nepers would crawl where that term is tiny (low SIR),
            # and the stronger term would freeze a UAV that links a weak hop to a strong one
            prox = rho * np.minimum(g_b, g_f) ** 2 + 1e-12
            dx, it, ok = qp.solve(
                g_bwd=g_b, g_fwd=g_f, u_hop=rates / r_scale, l_box=x_lo - x, u_box=x_hi - x, prox=prox,
            )
            admm += it
            if not ok:
                break
            x_new = np.clip(x + dx, x_lo, x_hi)
            p_new = np.clip(np.exp(x_new), chain.lo_w, chain.cap_w)
            rates_new = chain.rates(p_new)
            m_new = float(rates_new.min())
            if m_new < m * (1.0 - 1e-12):
                # only solver inaccuracy can lose rate under the minorizer: shorten the step and
                # resolve it more finely
                rho *= 10.0
                eps = max(_EPS_TIGHT, 0.1 * eps)
                continue
            x, p, rates, m = x_new, p_new, rates_new, m_new
        if self.warm_start:
            st.last_x = x
        return _result(chain, p, m, scp, admm, converged, "max_min", gap_bps=gap, rates_bps=rates)

    # -- stage 2 -------------------------------------------------------------------------------

    def min_power(
        self,
        c_fwd_per_w: ArrayLike,
        c_bwd_per_w: ArrayLike,
        p_bs_w: float,
        p_ue_w: float,
        p_low_w: ArrayLike,
        p_cap_w: ArrayLike,
        r_target_bps: float,
        p_start_w: ArrayLike | None = None,
    ) -> PowerResult:
        """Stage 2: least total power with every hop at ``>= r_target_bps``.

        The chain interior-point method (:func:`controller.optim.chain_ipm.least_power_ipm`), accepted
        with a KKT certificate (duality gap <= 1e-10 of the total); if it does not certify, OSQP SQP
        steps from ``p_start_w``, the previous tick's allocation or the caps.

        Parameters
        ----------
        r_target_bps:
            Rate every hop must keep; at most the max-min value (the all-caps min hop rate), else
            :class:`~controller.core.errors.InputError`. The result satisfies
            ``min_rate_bps >= r_target_bps (1 - FEAS_RTOL)``.
        p_start_w:
            Optional ``(N,)`` starting powers (e.g. a stage-1 result) for the OSQP fallback; default
            the previous tick's stage-2 allocation and multipliers, or the caps on a cold start.
        """
        chain = self._chain(c_fwd_per_w, c_bwd_per_w, p_bs_w, p_ue_w, p_low_w, p_cap_w)
        start = None if p_start_w is None else np.asarray(p_start_w, dtype=float).reshape(-1)
        if start is not None and (start.shape[0] != chain.n or not np.all(np.isfinite(start))):
            raise InputError("p_start_w", start, f"{chain.n} finite powers in W")
        return self._min_power(chain, self._state(chain.n), float(r_target_bps), start, float("nan"), 0, 0, True)

    def _min_power(
        self, chain: _Chain, st: _State, r_target: float, start: NDArray[np.float64] | None,
        r_star: float, scp0: int, admm0: int, ok0: bool,
    ) -> PowerResult:
        if not (math.isfinite(r_target) and r_target > 0):
            raise InputError("r_target_bps", r_target, "a finite rate > 0 bit/s")
        cap, lo = chain.cap_w, chain.lo_w
        r_cap = float(chain.rates(cap).min())
        if r_target > r_cap:
            raise InputError("r_target_bps", r_target, f"a rate <= the max-min rate {r_cap:.9g} bit/s")
        n = chain.n
        p_ref = float(cap.max())
        ipm_iterations = 0
        if self.ipm_max_iterations > 0:
            # Primary path: the chain interior-point method, accepted only with a KKT certificate.
            ipm = least_power_ipm(chain.c_fwd, chain.c_bwd, chain.p_bs_w, chain.p_ue_w, lo, cap,
                                  chain.bandwidth_hz, r_target, max_iterations=self.ipm_max_iterations)
            ipm_iterations = ipm.iterations
            if _kkt_certified(chain, ipm.p_w, ipm.mu_w_per_bps, r_target):
                if self.warm_start:
                    st.last_p2, st.last_mu = ipm.p_w.copy(), ipm.mu_w_per_bps * r_target / p_ref
                return _result(chain, ipm.p_w, r_star, scp0, admm0, ok0, "min_power", ipm_iterations=ipm_iterations)
        # Fallback: OSQP SQP steps (from the given start, last tick's allocation, or the caps).
        if st.minpow is None:
            st.minpow = _MinPowerQP(n)
        qp = st.minpow
        if start is None:
            start = st.last_p2 if (self.warm_start and st.last_p2 is not None) else cap
        p = _feasible_start(chain, np.clip(start, lo, cap), r_target)
        x_lo, x_hi = np.log(lo), np.log(cap)
        x = np.log(p)
        scp, admm = scp0, admm0
        converged = False
        # hop multipliers of the last tick give the first step its constraint curvature
        mu = st.last_mu.copy() if (self.warm_start and st.last_mu is not None) else np.zeros(n + 1)
        rates = chain.rates(p)
        total = float(p.sum())
        qp.set_eps(_EPS_LOOSE_2)
        for _ in range(self.max_scp_iterations):
            scp += 1
            d_b, d_f, dd_b, dd_f = _rate_derivatives(p, chain.c_fwd, chain.c_bwd, chain.bandwidth_hz)
            # rows in units of r_target, columns in nepers: d a/d x = P d a/d P is O(B)
            g_b = p * d_b / r_target
            g_f = p * d_f / r_target
            q = p / p_ref
            # Lagrangian Hessian in x, split as P^2 H_P (PSD: the rates are concave in P) plus the
            # first-order term P dL/dP, which vanishes at an interior optimum and is kept only where
            # it is positive (UAVs pinned at a cap want more power, making it negative there). So
            # every QP is convex and, at the solution, the model is the exact Hessian (fast tail).
            curv_p = (mu[:-1] * -(p * p * dd_b) + mu[1:] * -(p * p * dd_f)) / r_target
            first = q - (mu[:-1] * g_b + mu[1:] * g_f)
            hess = curv_p + np.maximum(first, 0.0) + _STAGE2_PROX * q
            l_hop = 1.0 - rates / r_target
            dx, y, it, ok = qp.solve(
                q=q, hess=hess, g_bwd=g_b, g_fwd=g_f, l_hop=l_hop, l_box=x_lo - x, u_box=x_hi - x,
            )
            admm += it
            if not ok:
                break
            mu = np.maximum(-y[: n + 1], 0.0)
            dx = np.clip(_repair_linear(dx, g_b, g_f, l_hop, x_hi - x), x_lo - x, x_hi - x)
            # the tangent of a convex function lies below it, so x + alpha*dx keeps every hop at
            # r_target for every alpha in [0, 1] (x and x + dx both satisfy the linearized rows)
            slope = float(q @ dx)
            predicted = -slope * p_ref / total  # relative decrease the model promises (a KKT measure)
            alpha = 1.0
            accepted = False
            for _ls in range(30):
                x_try = np.clip(x + alpha * dx, x_lo, x_hi)
                p_try = np.clip(np.exp(x_try), lo, cap)
                r_try = chain.rates(p_try)
                t_try = float(p_try.sum())
                # accept only what the tangent argument guarantees (exact up to rounding), which
                # keeps the returned allocation well inside FEAS_RTOL
                if (r_try.min() >= r_target * (1.0 - 1e-12)
                        and t_try <= total + 1e-4 * alpha * min(slope, 0.0) * p_ref + 1e-15 * total):
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                if qp.eps > _EPS_TIGHT_2:
                    # the step is only as good as OSQP's tolerance: tighten it and try again
                    qp.set_eps(max(_EPS_TIGHT_2, 0.01 * qp.eps))
                    continue
                converged = predicted <= _STAGE2_STALL_RTOL
                break
            step = float(np.max(np.abs(x_try - x)))
            x, p, rates, total = x_try, p_try, r_try, t_try
            if step <= 1e-10 or predicted <= _STAGE2_RTOL:
                converged = True
                break
            # resolve the decrease still on offer: OSQP tolerance a fraction of it
            qp.set_eps(min(_EPS_LOOSE_2, max(_EPS_TIGHT_2, 0.01 * predicted)))
        p = _shrink_towards_low(chain, p, r_target)
        if self.warm_start:
            st.last_p2, st.last_mu = p.copy(), mu
        return _result(chain, p, r_star, scp, admm, ok0 and converged, "min_power", ipm_iterations=ipm_iterations)

    def has_min_power_warm_start(self, n_uav: int) -> bool:
        """Whether a stage-2 state of an earlier call exists for chain length ``n_uav``.

        With one, :meth:`min_power` called with ``p_start_w=None`` starts its OSQP fallback from it
        (last allocation and multipliers); without one a caller should pass a start (the stage-1
        powers). The interior-point path needs no start.
        """
        st = self._states.get(int(n_uav))
        return bool(self.warm_start and st is not None and st.last_p2 is not None)

    # -- both ------------------------------------------------------------------------------------

    def allocate(
        self,
        c_fwd_per_w: ArrayLike,
        c_bwd_per_w: ArrayLike,
        p_bs_w: float,
        p_ue_w: float,
        p_low_w: ArrayLike,
        p_cap_w: ArrayLike,
        min_power_stage: bool = True,
    ) -> PowerResult:
        """Stage 1, then (``min_power_stage``) stage 2 at ``r_target = R* (1 - MIN_POWER_RATE_SLACK)``.

        The returned result carries ``max_min_rate_bps = R*`` and the iteration counts of both
        stages; with the second stage its powers are the least-total-power ones.
        """
        chain = self._chain(c_fwd_per_w, c_bwd_per_w, p_bs_w, p_ue_w, p_low_w, p_cap_w)
        st = self._state(chain.n)
        first = self._max_min(chain, st)
        if not min_power_stage:
            return first
        r_target = first.min_rate_bps * (1.0 - MIN_POWER_RATE_SLACK)
        start = None if (self.warm_start and st.last_p2 is not None) else first.p_w
        return self._min_power(
            chain, st, r_target, start, first.min_rate_bps, first.scp_iterations, first.osqp_iterations,
            first.converged,
        )
