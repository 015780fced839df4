"""The OSQP side of both power stages: one problem of fixed sparsity per chain length.

Both stages solve a sequence of quadratic programs in the log-power step ``dx`` whose constraint
rows are the chain's linearized hop rates (UAV j enters hop j backward and hop j+1 forward) plus one
bound row per UAV. The sparsity depends on N alone, so each problem is set up once per chain length
and afterwards only ``update()``-d (``q``, ``l``, ``u``, ``Ax``, ``Px``) and warm-started: osqp-python's
setup/update/solve interface used as it is meant. Each hop row is divided by its largest coefficient
(:func:`row_scale`): OSQP's stopping test compares residuals with the largest row entry, and a strong
hop must not loosen it for the weak bottleneck row.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

__all__ = ["OSQP_SETTINGS", "USABLE", "OsqpProblem", "chain_csc", "row_scale"]

#: bounds to machine precision; both stages check every step on the true problem, so an inexact QP
#: costs iterations, never correctness. The tolerances are then adapted per step (see below).
OSQP_SETTINGS: dict[str, Any] = dict(
    verbose=False,
    polishing=True,
    eps_abs=1e-3,
    eps_rel=1e-3,
    max_iter=4000,
    warm_starting=True,
    check_termination=5,
)
#: Stage-1 OSQP tolerance: loose (the polish gives the exact step), tightened tenfold per step whose
USABLE = (
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
)


def chain_csc(n: int, with_eta: bool) -> sp.csc_matrix:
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


def row_scale(g_bwd: NDArray[np.float64], g_fwd: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per-hop row divisors ``max(1, largest |coefficient|)`` so every hop row of a QP is O(1).

    OSQP's stopping test compares residuals with the largest row entry; a hop far above the
    bottleneck (a high-SIR link when the bottleneck is a weak one) would otherwise inflate that
    tolerance until the bottleneck row itself is not resolved.
    """
    w = np.ones(g_bwd.shape[0] + 1)
    w[:-1] = np.maximum(w[:-1], np.abs(g_bwd))
    w[1:] = np.maximum(w[1:], np.abs(g_fwd))
    return w


class OsqpProblem:
    """An OSQP problem of fixed sparsity whose tolerance is tightened as its stage converges."""

    solver: osqp.OSQP
    eps: float = float(OSQP_SETTINGS["eps_abs"])

    def set_eps(self, eps: float) -> None:
        if eps != self.eps:
            self.eps = eps
            self.solver.update_settings(eps_abs=eps, eps_rel=eps)
