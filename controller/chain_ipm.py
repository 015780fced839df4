"""Least total transmit power on the relay chain by a primal-dual interior-point method.

One job: solve stage 2 of the power allocation (``controller.power``, "Stage 2")::

    minimize sum_i P_i   s.t.  a_k(P) >= r  for every hop k = 0..N,   lo <= P <= cap,

with the TDMA hop rates ``a_k(P) = B/2 (log2(1 + P_k c_fwd[k]) + log2(1 + P_{k+1} c_bwd[k]))`` of
the line topology (node 0 = BS and node N+1 = UE at fixed powers, UAV i = node i). The problem is
convex (each ``a_k`` is concave) and its structure is a chain: hop k involves only UAVs k and k+1.

Why an interior-point method. The planner drives the chain toward equal hop rates and stage 2 runs
at ``r = R* (1 - 1e-4)``, so the feasible set is a thin sliver next to the caps and the problem is
nearly a linear program on a chain: its optimum sits next to a vertex, and which vertex (which UAVs
sit at a bound, which hops are tight) changes from tick to tick as the UAVs move, on the stretched
benchmark chains many bounds and hops at once between two iterations.
Active-set methods (the exact Newton finish ``controller.power`` used before this module) pay for
every change; ADMM (OSQP) resolves such near-degenerate problems only slowly to high accuracy. An
interior-point method does not care which constraints end up active: Mehrotra's
predictor-corrector needs 10-15 iterations on average from a fixed cold start (at most 52 over
445 problems: random chains of 1 to 64 UAVs with SIR coefficients over six decades, and every
stage-2 problem along the benchmark runs of 8, 64 and 512 UAVs and the paper mission), each O(N).
Warm starts from the previous tick were measured and save nothing here: the active set they carry
is exactly what changes.

The Newton system. With slacks ``s`` for all ``m = 3N + 1`` constraints ``g(y) - s = 0`` (hops,
then the lower and upper bounds) and multipliers ``lam``, eliminating ``ds`` and ``dlam`` leaves

    (H + J^T diag(lam/s) J) dy = -(w - J^T lam) - J^T (r_c/s + diag(lam/s) r_p),

where ``H = -sum_k lam_k grad^2 g_k`` is diagonal (each hop rate is separable in its two powers)
and ``J`` has two entries per hop row (UAVs k and k+1) and one per bound row, so ``J^T D J`` is
tridiagonal: one LAPACK ``dgttrf`` factorization and two ``dgttrs`` solves (predictor, corrector)
per iteration. Variables are scaled to ``y = P / cap`` (every UAV's range is ``[lo/cap, 1]``), hop
k's constraint to ``(a_k - r) / max(r, a_k(caps))`` (O(1) on the bottleneck and on a link 10^7
times faster alike: scaling every hop by ``r`` alone let the fast hops' residuals swamp the
iteration, and with that version, ``controller/chain_ipm.py`` of commit 4e1f61a,
``benchmarks/stage2_wide.py --chains 1000`` certifies 179 chains instead of 963), the objective
weights to mean 1. A UAV whose bounds coincide (``lo == cap``: the interference cap below the
mission's minimum power) is fixed: its rate terms become hop constants and its variable is
decoupled.

Stopping test and safeguards. The iteration stops on the same duality-gap bound the caller
certifies (``controller.power._kkt_certified``: complementarity plus a linear bound on the
stationarity error over the box), at 5e-11 of the total power, with no hop short of the target by
more than 1e-11 of it. The centring target never falls below 1e-4 of the remaining infeasibility:
complementarity that shrinks faster than the residuals drives slacks to rounding level (``lam/s``
near 1e20) before the point is feasible, and the directions turn to noise. A step shorter than
1e-8 of its direction ends the iteration where it stands.

The returned point is inside the bounds; a lower bound the iteration holds active is met exactly
(``y`` cannot come closer to ``y_lo`` than its own rounding, which for a UAV at 1e-12 W can be 1e-5
of its power). The caller still certifies the point independently before using it. On 1000 chains
far outside the benchmark's (SIR coefficients over 11 decades, caps over 9, some UAVs fixed) 963
certify; the rest take ``controller.power``'s OSQP fallback, which returned a feasible allocation
within the caps on every one (``python benchmarks/stage2_wide.py --chains 1000``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg.lapack import dgttrf as _dgttrf, dgttrs as _dgttrs

__all__ = ["IpmResult", "least_power_ipm"]

_LN2 = math.log(2.0)
#: Fraction of the distance to the boundary a step may cover (keeps iterates strictly interior).
_TAU = 0.995
#: Stopping test: a bound on the duality gap at most this fraction of the objective and no hop
#: below its target by more than ``_PRIMAL_TOL`` (in units of the target).
_GAP_RTOL = 5.0e-11
_PRIMAL_TOL = 1.0e-11
#: A step shorter than this fraction of the Newton direction means the iteration has stalled.
_STALL_STEP = 1.0e-8
#: The centring target never falls below this fraction of the largest residual (per row, in units of
#: the objective).
_CENTRE_FLOOR = 1.0e-4
#: A lower bound whose slack is below this fraction of the UAV's range is returned exactly.
_SNAP = 1.0e-9


@dataclass(frozen=True)
class IpmResult:
    """Outcome of :func:`least_power_ipm`.

    Attributes
    ----------
    p_w:
        ``(N,)`` UAV powers in W, chain order, within ``[lo, cap]``.
    mu_w_per_bps:
        ``(N+1,)`` hop multipliers in W per bit/s (the sensitivity of the least total power to the
        target rate; ``mu_k (a_k - r) = 0`` at the optimum).
    iterations:
        Interior-point iterations taken.
    converged:
        Whether the stopping test was met (duality-gap bound <= 5e-11 of the total power, no hop
        short of the target by more than 1e-11 of it).
    """

    p_w: NDArray[np.float64]
    mu_w_per_bps: NDArray[np.float64]
    iterations: int
    converged: bool


def least_power_ipm(
    c_fwd_per_w: NDArray[np.float64],
    c_bwd_per_w: NDArray[np.float64],
    p_bs_w: float,
    p_ue_w: float,
    lo_w: NDArray[np.float64],
    cap_w: NDArray[np.float64],
    bandwidth_hz: float,
    r_target_bps: float,
    max_iterations: int = 60,
) -> IpmResult:
    """Least total power with every hop at ``>= r_target_bps``, by Mehrotra's predictor-corrector.

    Parameters
    ----------
    c_fwd_per_w, c_bwd_per_w:
        ``(N+1,)`` per-hop SIR coefficients (1/W): ``SIR_{k->k+1} = P_k c_fwd[k]``,
        ``SIR_{k+1->k} = P_{k+1} c_bwd[k]``.
    p_bs_w, p_ue_w:
        Fixed BS and UE powers (W).
    lo_w, cap_w:
        ``(N,)`` bounds (W), ``0 < lo <= cap`` (validated by the caller).
    bandwidth_hz:
        Bandwidth B (Hz).
    r_target_bps:
        Rate every hop must reach (bit/s), at most the all-caps min rate (validated by the caller).
    max_iterations:
        Iteration cap.
    """
    n = cap_w.shape[0]
    c_b = c_bwd_per_w[:-1] * cap_w  # UAV j's receiving term on hop j, per unit y
    c_f = c_fwd_per_w[1:] * cap_w  # UAV j's sending term on hop j+1, per unit y
    w = cap_w / float(cap_w.mean())
    y_lo = lo_w / cap_w
    fixed = lo_w >= cap_w
    if fixed.all():  # nothing to choose
        return IpmResult(p_w=lo_w.copy(), mu_w_per_bps=np.zeros(n + 1), iterations=0, converged=True)
    # Hop k's constraint is (a_k - r) / scale_k >= 0 with scale_k = max(r, a_k(caps)): O(1) on
    # every hop, whether it is the bottleneck or a short link 10^7 times faster than the target.
    log_bs = math.log1p(p_bs_w * float(c_fwd_per_w[0]))
    log_ue = math.log1p(p_ue_w * float(c_bwd_per_w[-1]))
    k_bits = 0.5 * bandwidth_hz / _LN2  # bit/s per unit log1p
    at_caps = np.empty(n + 1)
    at_caps[:-1] = np.log1p(c_b)
    at_caps[-1] = log_ue
    at_caps[1:] += np.log1p(c_f)
    at_caps[0] += log_bs
    scale_bps = np.maximum(r_target_bps, k_bits * at_caps)
    k_hop = k_bits / scale_bps  # per hop: constraint units per unit log1p
    scale_over_r = scale_bps / r_target_bps
    const = -r_target_bps / scale_bps  # hop constants: g_k = k_hop (log1p + log1p) + const
    const[0] += k_hop[0] * log_bs
    const[-1] += k_hop[-1] * log_ue
    if fixed.any():
        # A fixed UAV's terms become hop constants; its variable is decoupled (no rate terms, no
        # cost, an artificial box [0, 1]) and converges to the box centre; its power is lo = cap.
        const[:-1] += np.where(fixed, k_hop[:-1] * np.log1p(c_b), 0.0)
        const[1:] += np.where(fixed, k_hop[1:] * np.log1p(c_f), 0.0)
        c_b, c_f = np.where(fixed, 0.0, c_b), np.where(fixed, 0.0, c_f)
        w, y_lo = np.where(fixed, 0.0, w), np.where(fixed, 0.0, y_lo)
    k_b, k_f = k_hop[:-1], k_hop[1:]  # per term
    kc_b, kc_f = k_b * c_b, k_f * c_f
    m_hop = n + 1
    m = m_hop + 2 * n
    hop, lo_rows, up_rows = slice(0, m_hop), slice(m_hop, m_hop + n), slice(m_hop + n, m)

    # One buffer per quantity, with fixed views of its hop and bound rows, and few temporaries: at
    # small N an iteration's cost is numpy's per-call overhead (about 10% saved at N = 8 and 512).
    z = np.empty((2, m))  # z[0] = slacks s, z[1] = multipliers lam
    dz = np.empty((2, m))
    ratio = np.empty((2, m))
    d = np.empty(m)  # lam / s
    v = np.empty(m)
    s, lam = z[0], z[1]
    ds, dlam = dz[0], dz[1]
    s_hop, s_lo, s_up = s[hop], s[lo_rows], s[up_rows]
    lam_hop, lam_lo, lam_up = lam[hop], lam[lo_rows], lam[up_rows]
    ds_hop, ds_lo, ds_up = ds[hop], ds[lo_rows], ds[up_rows]
    d_hop, d_lo, d_up = d[hop], d[lo_rows], d[up_rows]
    d_b, d_f = d_hop[:-1], d_hop[1:]
    v_hop, v_lo, v_up = v[hop], v[lo_rows], v[up_rows]
    v_b, v_f = v_hop[:-1], v_hop[1:]
    lam_b, lam_f = lam_hop[:-1], lam_hop[1:]
    g_hop = np.empty(m_hop)

    def hop_values_at(y_new: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Hop constraints at ``y_new`` (a new array) and the per-term SIRs ``c * y``."""
        u_b, u_f = c_b * y_new, c_f * y_new
        g = const.copy()
        g[:-1] += k_b * np.log1p(u_b)
        g[1:] += k_f * np.log1p(u_f)
        return g, u_b, u_f

    def set_point(y_new: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Move to ``y_new``: its hop constraints into ``g_hop``; returns the per-term SIRs."""
        g, u_b, u_f = hop_values_at(y_new)
        g_hop[:] = g
        return u_b, u_f

    # A fixed cold start: y nine tenths up every box (stage-2 solutions lie next to the caps; chosen
    # by measurement: 8.5 iterations on average along the 8-UAV benchmark run against 10.0 from
    # half-way, ``stage2_ipm_iterations_mean`` of ``benchmarks/planner.py``), hop slacks at
    # least 1e-2, multipliers 1. The bound rows are linear and start exact (s = y - y_lo, 1 - y), so
    # every step keeps y inside the box. The previous tick's solution was measured as a warm start
    # and saves nothing (benchmark chains, 8..512 UAVs): the active set it carries is exactly what
    # changes.
    y = y_lo + 0.9 * (1.0 - y_lo)
    u_b, u_f = set_point(y)
    np.maximum(g_hop, 1e-2, out=s_hop)
    s_lo[:] = y - y_lo
    s_up[:] = 1.0 - y
    lam.fill(1.0)

    factors: tuple[NDArray[np.float64], ...] = ()

    def factor(diag: NDArray[np.float64], off: NDArray[np.float64]) -> bool:
        """Factor the tridiagonal Newton matrix; False if LAPACK finds it singular."""
        nonlocal factors
        if n > 2:
            factors = _dgttrf(off, diag, off)
            return factors[-1] == 0
        # scipy's dgttrf wrapper rejects N = 2 (its du2 has N - 2 = 0 entries): dense 1x1 / 2x2
        factors = (np.diag(diag) + np.diag(off, 1) + np.diag(off, -1),)
        return True

    def solve(b: NDArray[np.float64]) -> NDArray[np.float64]:
        """Solve with the last factorization."""
        if n > 2:
            return _dgttrs(*factors[:5], b)[0]
        return np.linalg.solve(factors[0], b)

    def direction(r_c: NDArray[np.float64]) -> NDArray[np.float64]:
        """Fill ``dz`` for the complementarity target ``s lam -> s lam - r_c``; returns dy."""
        np.divide(r_c, s, out=v)
        np.add(v_hop, d_hop * r_p, out=v_hop)
        rhs = v_b * j_b
        rhs += v_f * j_f
        rhs += v_lo
        rhs -= v_up
        rhs += r_d
        np.negative(rhs, out=rhs)
        dy = solve(rhs)
        np.multiply(j_b, dy, out=ds_hop[:-1])
        ds_hop[-1] = 0.0
        ds_hop[1:] += j_f * dy
        np.add(ds_hop, r_p, out=ds_hop)
        ds_lo[:] = dy
        np.negative(dy, out=ds_up)
        np.multiply(lam, ds, out=dlam)
        np.add(dlam, r_c, out=dlam)
        np.divide(dlam, s, out=dlam)
        np.negative(dlam, out=dlam)
        return dy

    def step_lengths() -> NDArray[np.float64]:
        """Largest primal and dual steps in (0, 1] that keep ``s`` and ``lam`` >= 0."""
        ratio.fill(-1.0)  # a full step where nothing decreases
        np.divide(z, dz, out=ratio, where=dz < 0.0)  # -(step to zero) where something does
        return -ratio.max(axis=1)

    iterations = 0
    converged = False
    while True:
        inv_b = 1.0 / (1.0 + u_b)
        inv_f = 1.0 / (1.0 + u_f)
        j_b = kc_b * inv_b  # d g_j / d y_j (hop j)
        j_f = kc_f * inv_f  # d g_{j+1} / d y_j (hop j+1)
        lj_b = lam_b * j_b
        lj_f = lam_f * j_f
        grad = w - lj_b  # gradient of the hop Lagrangian in y
        grad -= lj_f
        r_d = grad - lam_lo
        r_d += lam_up
        r_p = g_hop - s_hop
        comp = float(s @ lam)
        objective = float(w @ y)
        # Stop on the duality-gap bound the caller certifies: the hop Lagrangian is convex on the
        # box, so its minimum is at least its value minus the linear bound below, and the optimum
        # is at least that minimum (weak duality). The bound mixes complementarity and stationarity
        # the way the objective weighs them (a UAV far below its cap must be stationary to more
        # digits than one at its cap).
        gap_bound = float(lam_hop @ g_hop) + float(np.abs(grad) @ np.where(grad > 0.0, s_lo, s_up))
        # feasibility in units of the target rate r on every hop, whatever its scale
        if gap_bound <= _GAP_RTOL * objective and float((g_hop * scale_over_r).min()) >= -_PRIMAL_TOL:
            converged = True
            break
        if iterations >= max_iterations or not (math.isfinite(comp) and math.isfinite(objective)):
            break
        iterations += 1
        infeasibility = max(float(np.abs(r_d).max()), float(np.abs(r_p).max()))
        np.divide(lam, s, out=d)
        # H + J^T D J: the Lagrangian curvature (lam * c * inv * j = lam_j * j / k per term) plus the
        # hop rows' D j^2, then the bound rows' D
        diag = (lj_b / k_b + d_b * j_b) * j_b
        diag += (lj_f / k_f + d_f * j_f) * j_f
        diag += d_lo
        diag += d_up
        off = d_hop[1:-1] * j_f[:-1] * j_b[1:]
        if not factor(diag, off):
            break
        r_c = s * lam
        direction(r_c)
        a = step_lengths()
        comp_aff = float((s + a[0] * ds) @ (lam + a[1] * dlam))
        sigma = min(1.0, (comp_aff / comp) ** 3)
        r_c += ds * dlam
        # centring target sigma nu, but not below the remaining infeasibility: complementarity that
        # falls faster than the residuals leaves slacks near rounding before the point is feasible
        r_c -= max(sigma * comp / m, _CENTRE_FLOOR * infeasibility * objective / m)
        dy = direction(r_c)
        a = np.minimum(1.0, _TAU * step_lengths())
        if float(a.min()) < _STALL_STEP:
            # the direction is numerical noise (slacks near 1e-16 make lam/s huge): keep this iterate
            break
        y = y + a[0] * dy
        z += a[:, None] * dz
        u_b, u_f = set_point(y)

    p_w = np.where(fixed, lo_w, np.clip(y * cap_w, lo_w, cap_w))
    # A lower bound the iteration holds active (slack at rounding level, multiplier above it) is
    # met exactly where that keeps every hop feasible: y can sit no closer to y_lo than its own
    # rounding, which for a tiny power can be 1e-8 of it, while the certificate measures the
    # stationarity error relative to the total power.
    at_lo = (s_lo <= _SNAP * (1.0 - y_lo)) & (lam_lo > s_lo) & ~fixed
    if at_lo.any():
        snapped = np.where(at_lo, lo_w, p_w)
        if float((hop_values_at(snapped / cap_w)[0] * scale_over_r).min()) >= -_PRIMAL_TOL:
            p_w = snapped
    mu = lam_hop / scale_bps * float(cap_w.mean())
    return IpmResult(p_w=p_w, mu_w_per_bps=mu, iterations=iterations, converged=converged)
