"""The relay chain's hop rates and power caps under TDMA, and the result type of both power stages.

Nodes are ``0 = BS, 1..N = UAVs in chain order, N+1 = UE``; hop ``k = 0..N`` joins nodes ``k`` and
``k+1`` (``docs/ARCHITECTURE.md``, "Chain indexing"). Under TDMA every SIR is linear in its
transmitter's power alone,

    SIR_{k->k+1} = P_k c_fwd[k],    SIR_{k+1->k} = P_{k+1} c_bwd[k]        (1/W coefficients),

so the hop rate of ``eq:edge`` is

    a_k(P) = B/2 (log2(1 + P_k c_fwd[k]) + log2(1 + P_{k+1} c_bwd[k])),

with the BS power ``P_0`` and the UE power ``P_{N+1}`` fixed. Each ``a_k`` is concave and
non-decreasing in every power. The constraints ``eqn:joint_opt_4`` (``P_i |h_im|^2 <= I_th_m`` at
every SI m) and ``eqn:joint_opt_5`` (``P_i <= P_max``) are one upper bound per UAV,
``p_cap_w[i] = min(P_max, min_m I_th_m/|h_im|^2)`` (:func:`power_caps_w`); the mission's minimum
power ``p_low_w`` is a lower bound. When an SI is so close that its cap falls below ``p_low_w``,
the interference cap is the hard constraint and wins: that UAV's lower bound becomes
``min(p_low_w, p_cap_w)`` (:func:`validate_chain`), so it transmits at or below its cap rather than
being silenced (a silent relay would cut its forward direction entirely) or breaking the cap.

This module is the model both stages share (:mod:`controller.optim.max_min`,
:mod:`controller.optim.least_power`); it has no solver in it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numba import types as _nt
from numpy.typing import ArrayLike, NDArray

from controller.core.errors import InputError

__all__ = [
    "Chain",
    "PowerResult",
    "chain_hop_rates_bps",
    "hop_rows",
    "power_caps_w",
    "power_result",
    "rate_derivatives",
    "validate_chain",
]

_LN2 = math.log(2.0)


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


def rate_derivatives(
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


def hop_rows(dx: NDArray[np.float64], g_b: NDArray[np.float64], g_f: NDArray[np.float64]) -> NDArray[np.float64]:
    """Linearized hop rows ``sum_j G_kj dx_j`` of the chain (UAV j: backward in hop j, forward in j+1)."""
    rows = np.zeros(dx.shape[0] + 1)
    rows[:-1] += g_b * dx
    rows[1:] += g_f * dx
    return rows


@dataclass(frozen=True)
class Chain:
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


@numba.njit(_nt.boolean(_nt.float64[::1], _nt.float64, _nt.boolean), cache=True)
def _in_range(x, low, strict):  # type: ignore[no-untyped-def]
    """Whether every ``x`` is finite and ``> low`` (``strict``) or ``>= low``: numpy's ``x.min() > low
    and x.max() < inf`` (or ``>=``), NaN failing as it fails every comparison, in one compiled pass."""
    for v in x:  # noqa: SIM110 (a plain loop: numba compiles it, all() over a generator it does not)
        if not ((v > low if strict else v >= low) and v < math.inf):
            return False
    return True


def _check_range(x: NDArray[np.float64], low: float, strict: bool) -> bool:
    return bool(_in_range(np.ascontiguousarray(x), low, strict))


def validate_chain(
    c_fwd_per_w: ArrayLike,
    c_bwd_per_w: ArrayLike,
    p_bs_w: float,
    p_ue_w: float,
    p_low_w: ArrayLike,
    p_cap_w: ArrayLike,
    bandwidth_hz: float,
) -> Chain:
    """Check one tick's inputs (shapes, finiteness, signs) and apply the cap-wins lower bound."""
    # One compiled pass per array (_in_range): a NaN fails every comparison, so `> 0 and < inf`
    # rejects NaN, infinities and non-positive values at once (this runs twice per control tick,
    # and eight numpy reductions cost more than the rest of the check).
    cap = np.asarray(p_cap_w, dtype=float).reshape(-1)
    n = cap.shape[0]
    if n < 1:
        raise InputError("p_cap_w", cap, "one cap per UAV (N >= 1)")
    if not _check_range(cap, 0.0, True):
        raise InputError("p_cap_w", cap, "finite caps > 0 W")
    c_fwd = np.asarray(c_fwd_per_w, dtype=float).reshape(-1)
    c_bwd = np.asarray(c_bwd_per_w, dtype=float).reshape(-1)
    for name, c in (("c_fwd_per_w", c_fwd), ("c_bwd_per_w", c_bwd)):
        if c.shape[0] != n + 1:
            raise InputError(name, f"{c.shape[0]} hops", f"N+1 = {n + 1} hops (one per hop of the chain)")
        if not _check_range(c, 0.0, False):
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
    if not (low.min() > 0.0 and low.max() < math.inf if low.ndim == 0 else _check_range(low, 0.0, True)):
        raise InputError("p_low_w", low, "finite lower bounds > 0 W")
    # The interference cap is the hard constraint: where it sits below p_low it wins.
    lo = np.minimum(low, cap)
    return Chain(c_fwd, c_bwd, float(p_bs_w), float(p_ue_w), lo, cap, float(bandwidth_hz))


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


def power_result(
    chain: Chain, p_w: NDArray[np.float64], r_star: float, scp: int, admm: int, ok: bool, stage: str,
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
