"""Least total transmit power on the relay chain by a primal-dual interior-point method.

One job: solve stage 2 of the power allocation (``controller.power``, "Stage 2")::

    minimize sum_i P_i   s.t.  a_k(P) >= r  for every hop k = 0..N,   lo <= P <= cap,

with the TDMA hop rates ``a_k(P) = B/2 (log2(1 + P_k c_fwd[k]) + log2(1 + P_{k+1} c_bwd[k]))`` of
the line topology (node 0 = BS and node N+1 = UE at fixed powers, UAV i = node i). The problem is
convex (each ``a_k`` is concave) and its structure is a chain: hop k involves only UAVs k and k+1.

Why an interior-point method. The planner drives the chain toward equal hop rates and stage 2 runs
at ``r = R* (1 - 1e-4)``, so the feasible set is a thin sliver next to the caps and the problem is
nearly a linear program on a chain: its optimum sits next to a vertex, and which vertex (which UAVs
sit at a bound, which hops are tight) changes from tick to tick as the UAVs move -- on the stretched
benchmark chains hundreds of the 1025 bounds and hops of N = 512 change between two iterations.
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
per iteration. Variables are scaled to ``y = P / cap`` (every UAV's range is ``[lo/cap, 1]``), the
hop constraints to ``a_k / r - 1``, the objective weights to mean 1. A UAV whose bounds coincide
(``lo == cap``: the interference cap below the mission's minimum power) is fixed: its rate terms
become hop constants and its variable is decoupled.

Stopping test and safeguards. The iteration stops on the same duality-gap bound the caller
certifies (``controller.power._kkt_certified``: complementarity plus a linear bound on the
stationarity error over the box), at 5e-11 of the total power, with no hop short of the target by
more than 1e-11 of it. The centring target never falls below 1e-4 of the remaining infeasibility:
complementarity that shrinks faster than the residuals drives slacks to rounding level (``lam/s``
near 1e20) before the point is feasible, and the directions turn to noise. A step shorter than
1e-8 of its direction ends the iteration where it stands.

The returned point is strictly inside the bounds; the caller still certifies it independently
before using it.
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
        Whether the stopping test was met (duality gap <= 1e-11 of the total, residuals tiny).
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
    k_rate = 0.5 * bandwidth_hz / _LN2 / r_target_bps  # hop rate in units of r per unit log1p
    c_b = c_bwd_per_w[:-1] * cap_w  # UAV j's receiving term on hop j, per unit y
    c_f = c_fwd_per_w[1:] * cap_w  # UAV j's sending term on hop j+1, per unit y
    const = np.full(n + 1, -1.0)  # hop constants: a_k / r - 1 = k (log1p + log1p) + const
    const[0] += k_rate * math.log1p(p_bs_w * float(c_fwd_per_w[0]))
    const[-1] += k_rate * math.log1p(p_ue_w * float(c_bwd_per_w[-1]))
    w = cap_w / float(cap_w.mean())
    y_lo = lo_w / cap_w
    fixed = lo_w >= cap_w
    if fixed.all():  # nothing to choose
        return IpmResult(p_w=lo_w.copy(), mu_w_per_bps=np.zeros(n + 1), iterations=0, converged=True)
    if fixed.any():
        # A fixed UAV's terms become hop constants; its variable is decoupled (no rate terms, no
        # cost, an artificial box [0, 1]) and converges to the box centre; its power is lo = cap.
        const[:-1] += np.where(fixed, k_rate * np.log1p(c_b), 0.0)
        const[1:] += np.where(fixed, k_rate * np.log1p(c_f), 0.0)
        c_b, c_f = np.where(fixed, 0.0, c_b), np.where(fixed, 0.0, c_f)
        w, y_lo = np.where(fixed, 0.0, w), np.where(fixed, 0.0, y_lo)
    kc_b, kc_f = k_rate * c_b, k_rate * c_f
    m_hop = n + 1
    m = m_hop + 2 * n
    hop, lo_rows, up_rows = slice(0, m_hop), slice(m_hop, m_hop + n), slice(m_hop + n, m)

    def hop_values(y: NDArray[np.float64]) -> NDArray[np.float64]:
        g = const.copy()
        g[:-1] += k_rate * np.log1p(c_b * y)
        g[1:] += k_rate * np.log1p(c_f * y)
        return g

    # z[0] = slacks s, z[1] = multipliers lam, rows [hops, lower bounds, upper bounds]. The bound
    # rows are linear and start exact (s = y - y_lo, 1 - y), so every step keeps y inside the box.
    z = np.empty((2, m))
    # A fixed cold start: y nine tenths up every box (stage-2 solutions lie next to the caps: 8.5
    # iterations on average on the 8-UAV benchmark chain against 10.0 from half-way), hop slacks at
    # least 1e-2, multipliers 1. The previous tick's solution was measured as a warm start and saves
    # nothing (benchmark chains, 8..512 UAVs): the active set it carries is exactly what changes.
    y = y_lo + 0.9 * (1.0 - y_lo)
    g_hop = hop_values(y)
    z[0, hop] = np.maximum(g_hop, 1e-2)
    z[0, lo_rows], z[0, up_rows] = y - y_lo, 1.0 - y
    z[1] = 1.0
    s, lam = z[0], z[1]
    s_hop, lam_hop = s[hop], lam[hop]
    dz = np.empty((2, m))
    ds, dlam = dz[0], dz[1]
    ds_hop = ds[hop]
    ratio = np.empty((2, m))

    iterations = 0
    converged = False
    while True:
        inv_b = 1.0 / (1.0 + c_b * y)
        inv_f = 1.0 / (1.0 + c_f * y)
        j_b = kc_b * inv_b  # d g_j / d y_j (hop j)
        j_f = kc_f * inv_f  # d g_{j+1} / d y_j (hop j+1)
        grad = w - lam_hop[:-1] * j_b - lam_hop[1:] * j_f  # gradient of the hop Lagrangian in y
        r_d = grad - lam[lo_rows] + lam[up_rows]
        r_p = g_hop - s_hop
        comp = float(s @ lam)
        objective = float(w @ y)
        infeasibility = max(float(np.abs(r_d).max()), float(np.abs(r_p).max()))
        # Stop on the duality-gap bound the caller certifies: the hop Lagrangian is convex on the
        # box, so its minimum is at least its value minus the linear bound below, and the optimum
        # is at least that minimum (weak duality). The bound mixes complementarity and stationarity
        # the way the objective weighs them (a UAV far below its cap must be stationary to more
        # digits than one at its cap).
        gap_bound = float(lam_hop @ g_hop) + float(
            np.maximum(grad, 0.0) @ (y - y_lo) + np.maximum(-grad, 0.0) @ (1.0 - y))
        if gap_bound <= _GAP_RTOL * objective and float(g_hop.min()) >= -_PRIMAL_TOL:
            converged = True
            break
        if iterations >= max_iterations or not (math.isfinite(comp) and math.isfinite(objective)):
            break
        iterations += 1
        d = lam / s
        d_hop = d[hop]
        diag = (lam_hop[:-1] * c_b * inv_b + d_hop[:-1] * j_b) * j_b
        diag += (lam_hop[1:] * c_f * inv_f + d_hop[1:] * j_f) * j_f
        diag += d[lo_rows] + d[up_rows]
        off = d_hop[1:-1] * j_f[:-1] * j_b[1:]
        if n > 2:
            dl, dd, du, du2, ipiv, info = _dgttrf(off, diag, off)
            if info != 0:
                break
            solve = lambda b: _dgttrs(dl, dd, du, du2, ipiv, b)[0]  # noqa: E731
        else:  # scipy's dgttrf wrapper rejects N = 2 (its du2 has N - 2 = 0 entries): dense 1x1 / 2x2
            mat = np.diag(diag) + np.diag(off, 1) + np.diag(off, -1)
            solve = lambda b: np.linalg.solve(mat, b)  # noqa: E731

        def direction(r_c: NDArray[np.float64]) -> NDArray[np.float64]:
            """Fill ``dz`` for the complementarity target ``s lam -> s lam - r_c``; returns dy."""
            v = r_c / s
            v[hop] += d_hop * r_p
            v_hop = v[hop]
            rhs = v_hop[:-1] * j_b
            rhs += v_hop[1:] * j_f
            rhs += v[lo_rows]
            rhs -= v[up_rows]
            rhs += r_d
            dy = solve(-rhs)
            np.multiply(j_b, dy, out=ds_hop[:-1])
            ds_hop[-1] = 0.0
            ds_hop[1:] += j_f * dy
            np.add(ds_hop, r_p, out=ds_hop)
            ds[lo_rows] = dy
            ds[up_rows] = -dy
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
        g_hop = hop_values(y)

    p_w = np.where(fixed, lo_w, np.clip(y * cap_w, lo_w, cap_w))
    mu = lam[hop] / r_target_bps * float(cap_w.mean())
    return IpmResult(p_w=p_w, mu_w_per_bps=mu, iterations=iterations, converged=converged)
