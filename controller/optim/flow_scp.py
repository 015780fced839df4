"""The local step of the flow objective: sequential convex programming on the epigraph problem, by OSQP.

At a placement ``r`` (mission ENU m, chain order) with every UAV at its cap, one step solves the QP

    max s  over  dr (m), dq (nepers), s
    s.t.  (a_k + J_x,k dr + J_q,k dq) / F >= s          every chain hop k
          q_i + dq_i + ln|h_im|^2 + G_im . dr_i <= ln I_th_m    every capped SI (the cap in dB, linearized)
          q_i + dq_i <= ln P_max,  box and altitude bounds on r + dr,
          u_ij . (dr_i - dr_j) >= d_min - d_ij      separation (pairs near enough to matter), linearized
          |dr| <= Delta (per coordinate), |dq| <= DQ_TRUST

(``F`` the flow at ``r``; the objective also carries ``1/2 [dr dq] B [dr dq]``, a damped-BFGS model of
the Lagrangian's curvature from the QPs' duals, and a small proximal term keeps it strictly convex)
and accepts the step if the true flow at ``r + dr`` (projected onto the safety box, every UAV at
its new cap) rises; the trust radius ``Delta`` grows when the model predicted the gain well and
shrinks otherwise. One OSQP problem per sparsity pattern (chain length, which UAVs each hop's rate
depends on, which pairs may meet), set up once and then ``update()``-d and warm-started at every step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sp
from numpy.typing import NDArray

from controller.model.mission import SafetyBox
from controller.model.radio import LinkState, RadioModel
from controller.optim.flow_objective import FlowLinearization, flow_at, linearize
from controller.optim.safety import project

__all__ = ["DQ_TRUST", "FlowSCP", "ScpResult"]

#: Largest change of a log power in one step, nepers (about 8.7 dB).
DQ_TRUST = 2.0
#: Proximal weights on the position and log-power steps, each scaled to its trust radius (against the
#: objective's O(1)): they keep the QP strictly convex, which OSQP needs to converge (a few hundred
#: iterations where the caps bind); ten times more held steps well inside the radius on caps-bound ridges.
RHO_X = 0.003
RHO_Q = 0.003
#: OSQP's absolute and relative tolerances, and those of a second solve when most of the first's
#: predicted gain was within its tolerance.
EPS = 1e-3
EPS_TIGHT = 1e-5
#: Weight of the cap rows (nepers): their residual is held this much tighter than the hop rows'.
CAP_ROW_WEIGHT = 10.0
#: Up to this many UAVs the QP's objective carries a quasi-Newton model of the Lagrangian's curvature
#: in positions and log powers (dense, damped BFGS): on caps-bound ridges a first-order step is held
#: to a fraction of a metre by the hops' curvature across the ridge. Above, the proximal term alone.
QN_MAX_UAVS = 32
#: The curvature model's first guess in the directions not yet stepped along, as a fraction of the
#: first step's curvature.
QN_INITIAL = 1e-3
#: Up to this many UAVs every pair (and every UAV with BS and UE) has a separation row and every hop
#: row every UAV's columns (one sparsity pattern for good); above, the rows follow the neighbours.
ALL_PAIRS_MAX_UAVS = 32


@dataclass
class ScpResult:
    """Where the local ascent ended: positions (mission ENU m), flow (bit/s), the state at its caps."""

    uav_m: NDArray[np.float64]
    flow_bps: float
    state: LinkState
    iterations: int
    accepted: int
    #: the quasi-Newton curvature model where the ascent ended (``(4N, 4N)`` in m and nepers), to
    #: continue from, or ``None``
    hessian: NDArray[np.float64] | None = None


class _Pattern:
    """One OSQP problem for a fixed sparsity: its index maps and the solver."""

    def __init__(self, n: int, hop_mask: NDArray[np.bool_], capped: NDArray[np.intp],
                 pairs: NDArray[np.intp]) -> None:
        self.n, self.hop_mask, self.capped, self.pairs = n, hop_mask, capped, pairs
        nv = 4 * n + 1
        rows: list[int] = []
        cols: list[int] = []
        r = 0
        # hops: position columns of the UAVs in the mask, the two transmitters' log powers, s;
        # where each entry's value comes from: (hop, UAV, coordinate), (hop, UAV), or -1
        x_src: list[tuple[int, int, int]] = []
        q_src: list[tuple[int, int]] = []
        x_at: list[int] = []
        q_at: list[int] = []
        s_at: list[int] = []
        for k in range(n + 1):
            for i in np.flatnonzero(hop_mask[k]).tolist():
                for c in range(3):
                    x_at.append(len(rows))
                    x_src.append((k, int(i), c))
                    rows.append(r)
                    cols.append(3 * int(i) + c)
            for j in (k - 1, k):
                if 0 <= j < n:
                    q_at.append(len(rows))
                    q_src.append((k, j))
                    rows.append(r)
                    cols.append(3 * n + j)
            s_at.append(len(rows))
            rows.append(r)
            cols.append(nv - 1)
            r += 1
        self.x_at, self.q_at, self.s_at = np.array(x_at, np.intp), np.array(q_at, np.intp), np.array(s_at, np.intp)
        xs = np.array(x_src, dtype=np.intp).reshape(-1, 3)
        qs = np.array(q_src, dtype=np.intp).reshape(-1, 2)
        self.x_src = (xs[:, 0], xs[:, 1], xs[:, 2])
        self.q_src = (qs[:, 0], qs[:, 1])
        self.hop_end = len(rows)
        self.cap_row0 = r
        mc = capped.size
        for u in range(n):
            for _ in range(mc):
                rows += [r] * 4
                cols += [3 * u, 3 * u + 1, 3 * u + 2, 3 * n + u]
                r += 1
        self.sep_row0 = r
        self.cap_end = len(rows)
        for a, b in pairs:
            for i in (a, b):
                if 0 <= i < n:
                    rows += [r] * 3
                    cols += [3 * i, 3 * i + 1, 3 * i + 2]
            r += 1
        self.box_row0 = r
        keep = np.ones((pairs.shape[0], 6), dtype=bool)
        if pairs.size:
            keep[pairs[:, 1] >= n, 3:] = False
        self.sep_keep = keep
        self.sep_end = len(rows)
        self.pair_set = {(int(a), int(b)) for a, b in pairs}
        rows += list(range(r, r + nv))
        cols += list(range(nv))
        self.m = r + nv
        self.nnz = len(rows)
        self.rows, self.cols = np.array(rows), np.array(cols)
        order = sp.csc_matrix((np.arange(1, self.nnz + 1, dtype=float), (self.rows, self.cols)), shape=(self.m, nv))
        self.perm = order.data.astype(np.intp) - 1
        self.col_of = self.cols
        self.indices, self.indptr = order.indices, order.indptr
        # the objective's pattern: the 4N block's upper triangle (dense) with a curvature model, its diagonal without
        nb = 4 * n
        if n <= QN_MAX_UAVS:
            pr, pc = np.triu_indices(nb)
            order_p = np.lexsort((pr, pc))
            self.p_rows, self.p_cols = pr[order_p], pc[order_p]
        else:
            self.p_rows = self.p_cols = np.arange(nb)
        self.p_indptr = np.concatenate([[0], np.cumsum(np.bincount(self.p_cols, minlength=nv))])
        prox = np.concatenate([np.full(3 * n, RHO_X), np.full(n, RHO_Q)])
        self.p_prox = np.where(self.p_rows == self.p_cols, prox[self.p_rows], 0.0)
        self.solver: osqp.OSQP | None = None
        #: whether the solver's P holds a curvature model (else the proximal term alone)
        self.curved = False

    def __getstate__(self) -> dict[str, object]:
        # the solver is set up again on first use (it does not pickle; see PowerAllocator.__getstate__)
        state = dict(self.__dict__)
        state["solver"] = None
        return state

    def matrix(self, values: NDArray[np.float64]) -> sp.csc_matrix:
        return sp.csc_matrix((values[self.perm], self.indices, self.indptr), shape=(self.m, 4 * self.n + 1))

    def objective(self, hessian: NDArray[np.float64] | None, col_scale: NDArray[np.float64]) -> NDArray[np.float64]:
        """The values of the QP's ``P`` (upper triangle, in :meth:`objective_matrix`'s order) in the scaled unknowns."""
        data = self.p_prox
        if hessian is not None:
            data = data + hessian[self.p_rows, self.p_cols] * col_scale[self.p_rows] * col_scale[self.p_cols]
        return data

    def objective_matrix(self, data: NDArray[np.float64]) -> sp.csc_matrix:
        """``P`` with the values ``data``, every pattern entry kept (zeros too: OSQP's pattern is fixed)."""
        nv = 4 * self.n + 1
        return sp.csc_matrix((data, self.p_rows, self.p_indptr), shape=(nv, nv))


class FlowSCP:
    """Trust-region SCP ascent of the line's max flow under the caps (module docstring).

    Parameters
    ----------
    model:
        The radio model (its estimated or nominal channels, stray transmitters).
    box:
        The safety box (altitude, geofence, separation); may be tighter than the mission's.
    fixed_m:
        ``(2, 3)`` BS and UE positions, mission ENU m (kept ``min_separation_m`` away).
    frozen_axis:
        The coordinate a plane mode keeps fixed, or ``None`` in 3D.
    """

    def __init__(self, model: RadioModel, box: SafetyBox, fixed_m: NDArray[np.float64],
                 frozen_axis: int | None = None) -> None:
        self.model, self.box, self.fixed_m, self.frozen_axis = model, box, np.asarray(fixed_m, float), frozen_axis
        i_th = np.asarray(model.i_th_w, dtype=float)
        self.capped = np.flatnonzero(np.isfinite(i_th) & (i_th > 0))
        self.log_i_th = np.log(i_th[self.capped]) if self.capped.size else np.zeros(0)
        self._patterns: dict[int, _Pattern] = {}
        #: OSQP solves since construction (for the benchmarks)
        self.solves = 0
        #: the last QP's epigraph value as OSQP returned it (before the powers were set to their caps)
        self.last_qp_s = math.nan

    def set_box(self, box: SafetyBox) -> None:
        """Plan inside ``box`` from now on (a fence margin tightened it)."""
        self.box = box

    # ------------------------------------------------------------------ pattern
    def _pairs(self, uav: NDArray[np.float64], radius_m: float) -> NDArray[np.intp]:
        """Node pairs with a separation row: UAV indices ``0..N-1``, BS ``-1``, UE ``-2`` (as ``N``, ``N+1``)."""
        n = uav.shape[0]
        nodes = np.vstack([uav, self.fixed_m])
        if n <= ALL_PAIRS_MAX_UAVS:
            a, b = np.triu_indices(n + 2, 1)
            keep = a < n
            return np.stack([a[keep], b[keep]], axis=1)
        from scipy.spatial import cKDTree
        pr = cKDTree(nodes).query_pairs(radius_m, output_type="ndarray")
        pr = pr[pr[:, 0] < n] if pr.size else np.zeros((0, 2), dtype=np.intp)
        return np.asarray(pr, dtype=np.intp).reshape(-1, 2)

    def _pattern(self, n: int, hop_nz: NDArray[np.bool_], pairs: NDArray[np.intp]) -> _Pattern:
        pat = self._patterns.get(n)
        if pat is not None:
            fixed = n <= ALL_PAIRS_MAX_UAVS  # dense hop rows and every pair: nothing can be new
            if fixed or (not (hop_nz & ~pat.hop_mask).any()
                         and all((int(a), int(b)) in pat.pair_set for a, b in pairs)):
                return pat
            hop_nz = hop_nz | pat.hop_mask
            pairs = np.unique(np.vstack([pat.pairs, pairs]), axis=0)
        pat = _Pattern(n, hop_nz, self.capped, pairs)
        self._patterns[n] = pat
        return pat

    # ------------------------------------------------------------------ one QP
    def _qp(self, uav: NDArray[np.float64], lin: FlowLinearization, flow: float, delta_m: float,
            hessian: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """The QP step ``[dr (3N), dq (N), s]`` at ``uav`` and the rows' duals, or ``None`` if OSQP did not
        solve it. ``hessian`` (``(4N, 4N)``, m and nepers) is a curvature model of the Lagrangian."""
        n = uav.shape[0]
        # dense rows at small N: one pattern for good
        dense = n <= ALL_PAIRS_MAX_UAVS
        hop_nz = np.ones((n + 1, n), dtype=bool) if dense else np.any(lin.d_rate_d_x != 0.0, axis=2)
        for k in range(n + 1):  # the hop's own ends always (a rate can be flat in one solve)
            hop_nz[k, max(k - 1, 0):min(k + 1, n)] = True
        radius = self.box.min_separation_m + 4.0 * max(delta_m, 1.0) + 5.0
        pat = self._pattern(n, hop_nz, self._pairs(uav, radius))
        nv = 4 * n + 1
        values = np.ones(pat.nnz)
        lo = np.empty(pat.m)
        hi = np.empty(pat.m)
        scale = 1.0 / flow
        values[pat.x_at] = lin.d_rate_d_x[pat.x_src] * scale
        values[pat.q_at] = lin.d_rate_d_q[pat.q_src] * scale
        values[pat.s_at] = -1.0
        lo[:n + 1], hi[:n + 1] = -lin.rates_bps * scale, np.inf
        mc = self.capped.size
        if mc:
            g = lin.d_log_si_gain[:, self.capped]  # (N, Mc, 3)
            values[pat.hop_end:pat.cap_end] = CAP_ROW_WEIGHT * np.concatenate([g, np.ones((n, mc, 1))], axis=2).ravel()
            rhs = self.log_i_th[None, :] - lin.log_p[:, None] - lin.log_si_gain[:, self.capped]
            lo[pat.cap_row0:pat.sep_row0] = -np.inf
            hi[pat.cap_row0:pat.sep_row0] = CAP_ROW_WEIGHT * rhs.ravel()
        nodes = np.vstack([uav, self.fixed_m])
        dmin = self.box.min_separation_m
        if pat.pairs.size:
            a, b = pat.pairs[:, 0], pat.pairs[:, 1]
            diff = nodes[a] - nodes[b]
            d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            u = diff / np.where(d > 0, d, 1.0)[:, None]
            values[pat.cap_end:pat.sep_end] = np.concatenate([u, -u], axis=1)[pat.sep_keep]
            lo[pat.sep_row0:pat.box_row0], hi[pat.sep_row0:pat.box_row0] = dmin - d, np.inf
        box_lo = np.array([self.box.geofence_min_m[0], self.box.geofence_min_m[1], self.box.altitude_min_m])
        box_hi = np.array([self.box.geofence_max_m[0], self.box.geofence_max_m[1], self.box.altitude_max_m])
        dlo = np.maximum(box_lo[None, :] - uav, -delta_m)
        dhi = np.minimum(box_hi[None, :] - uav, delta_m)
        dlo, dhi = np.minimum(dlo, 0.0), np.maximum(dhi, 0.0)  # a start outside the box may only come back
        if self.frozen_axis is not None:
            dlo[:, self.frozen_axis] = dhi[:, self.frozen_axis] = 0.0
        b0 = pat.box_row0
        lo[b0:b0 + 3 * n], hi[b0:b0 + 3 * n] = dlo.ravel(), dhi.ravel()
        qmax = math.log(self.model.p_max_w) - lin.log_p
        lo[b0 + 3 * n:b0 + 4 * n] = -DQ_TRUST
        hi[b0 + 3 * n:b0 + 4 * n] = np.maximum(np.minimum(DQ_TRUST, qmax), -DQ_TRUST)
        lo[b0 + 4 * n], hi[b0 + 4 * n] = -np.inf, np.inf
        # unknowns scaled to the trust region (dr / Delta, dq / DQ_TRUST): one conditioning at every radius
        col_scale = np.concatenate([np.full(3 * n, delta_m), np.full(n, DQ_TRUST), [1.0]])
        values *= col_scale[pat.col_of]  # the box rows too: their bounds stay in m and nepers
        a_mat = pat.matrix(values)
        q_vec = np.zeros(nv)
        q_vec[-1] = -1.0
        curved = hessian is not None and n <= QN_MAX_UAVS
        if pat.solver is None:
            pat.solver = osqp.OSQP()
            pat.solver.setup(P=pat.objective_matrix(pat.objective(hessian if curved else None, col_scale)), q=q_vec,
                             A=a_mat, l=lo, u=hi, verbose=False,
                             eps_abs=EPS, eps_rel=EPS, max_iter=1000, polish=True, warm_start=True)
        elif curved or pat.curved:
            # P changes only with a curvature model (or back to the proximal term alone)
            pat.solver.update(Px=pat.objective(hessian if curved else None, col_scale), Ax=a_mat.data, l=lo, u=hi)
        else:
            pat.solver.update(Ax=a_mat.data, l=lo, u=hi)
        pat.curved = curved
        dq_hi = hi[b0 + 3 * n:b0 + 4 * n]

        def feasible(x_scaled: NDArray[np.float64]) -> NDArray[np.float64]:
            # ADMM's solution is feasible only to its tolerance, which on a ridge is as large as a
            # step's gain: the log powers are set to their linearized caps at the step's positions
            # (the TDMA optimum: rates rise with their transmitter's power), s to the least hop
            v = np.asarray(x_scaled, dtype=float) * col_scale
            dr = v[:3 * n].reshape(n, 3)
            dq = np.minimum(v[3 * n:4 * n], dq_hi)
            if mc:
                dq = np.minimum(dq, (rhs - np.einsum("imc,ic->im", g, dr)).min(axis=1))
            v[3 * n:4 * n] = np.maximum(dq, -DQ_TRUST)
            v[-1] = float(np.min(lin.rates_bps + np.einsum("kic,ic->k", lin.d_rate_d_x, dr)
                                 + lin.d_rate_d_q @ v[3 * n:4 * n])) * scale
            return v

        res = pat.solver.solve(raise_error=False)
        self.solves += 1
        if res.info.status_val not in (1, 2) or res.x is None or not np.all(np.isfinite(res.x)):
            return None
        raw = float(res.x[-1])
        v = feasible(res.x)
        y = np.asarray(res.y, dtype=float)
        if raw - 1.0 > 0.0 and v[-1] - 1.0 < 0.5 * (raw - 1.0):
            # most of the gain OSQP saw was its tolerance: once more, tighter, from where it ended
            pat.solver.update_settings(eps_abs=EPS_TIGHT, eps_rel=EPS_TIGHT, max_iter=2000)
            tight = pat.solver.solve(raise_error=False)
            pat.solver.update_settings(eps_abs=EPS, eps_rel=EPS, max_iter=1000)
            self.solves += 1
            if tight.info.status_val in (1, 2) and tight.x is not None and np.all(np.isfinite(tight.x)):
                raw = float(tight.x[-1])
                v = feasible(tight.x)
                y = np.asarray(tight.y, dtype=float)
        self.last_qp_s = raw
        return v, y

    def _lagrangian_gradient(self, uav: NDArray[np.float64], lin: FlowLinearization, y: NDArray[np.float64],
                             flow: float) -> NDArray[np.float64]:
        """``sum_r y_r grad c_r`` over the QP's nonlinear rows (hop rates over ``flow``, caps, separation)
        at ``uav`` (mission ENU m): ``(4N,)`` in positions (per m) and log powers (per neper).

        The rows and their duals ``y`` are those of the QP solved at the previous placement; the
        difference of this gradient between two placements is the secant BFGS follows.
        """
        n = uav.shape[0]
        pat = self._patterns[n]
        yh = y[:n + 1] / flow
        gx = np.einsum("k,kic->ic", yh, lin.d_rate_d_x)
        gq = yh @ lin.d_rate_d_q
        mc = self.capped.size
        if mc:
            yc = y[pat.cap_row0:pat.sep_row0].reshape(n, mc) * CAP_ROW_WEIGHT
            gx += np.einsum("im,imc->ic", yc, lin.d_log_si_gain[:, self.capped])
        if pat.pairs.size:
            nodes = np.vstack([uav, self.fixed_m])
            a, b = pat.pairs[:, 0], pat.pairs[:, 1]
            diff = nodes[a] - nodes[b]
            d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
            w = (y[pat.sep_row0:pat.box_row0] / np.where(d > 0, d, 1.0))[:, None] * diff
            full = np.zeros((n + 2, 3))
            np.add.at(full, a, w)
            np.add.at(full, b, -w)
            gx += full[:n]
        return np.concatenate([gx.ravel(), gq])

    # ------------------------------------------------------------------ the ascent
    def ascend(self, uav_m: NDArray[np.float64], max_iterations: int = 60, delta_m: float = 10.0,
               delta_max_m: float = 40.0, rtol: float = 1e-6,
               hessian: NDArray[np.float64] | None = None) -> ScpResult:
        """Trust-region SCP from ``uav_m`` (mission ENU m) until the flow stops rising; never ends below the start.

        ``delta_m`` is the first trust radius (per coordinate, m), at most ``delta_max_m``. Stops
        after ``max_iterations`` QPs, when the radius falls below 1 cm, or when two accepted steps
        in a row gain less than ``rtol`` of the flow. ``hessian`` continues the curvature model of
        an earlier ascent (:attr:`ScpResult.hessian`) that ended at ``uav_m``.
        """
        x = project(np.asarray(uav_m, dtype=float).reshape(-1, 3), self.box, self.fixed_m, self.frozen_axis)
        flow, st = flow_at(self.model, x)
        start_flow, start_x, start_st = flow, x, st
        n = x.shape[0]
        qn = n <= QN_MAX_UAVS
        b_mat = None if not qn or hessian is None or hessian.shape != (4 * n, 4 * n) else hessian.copy()
        lin: FlowLinearization | None = None
        accepted, small, it = 0, 0, 0
        delta = float(delta_m)
        while it < max_iterations and delta >= 0.01 and flow > 0.0:
            it += 1
            if lin is None:
                lin = linearize(self.model, st)
            out = self._qp(x, lin, flow, delta, b_mat)
            if out is None:
                delta *= 0.5
                continue
            v, y = out
            dx = v[:3 * n].reshape(n, 3)
            curv = 0.0 if b_mat is None else 0.5 * float(v[:4 * n] @ b_mat @ v[:4 * n])
            predicted = (float(v[-1]) - 1.0 - curv) * flow
            if predicted <= 0.0 or (self.last_qp_s - 1.0) * flow <= rtol * flow * 1e-3:
                # no gain seen, or one within OSQP's tolerance (which on a ridge is the size of a
                # step's gain): a smaller radius, until it is below 1 cm
                delta *= 0.25
                continue
            cand = project(x + dx, self.box, self.fixed_m, self.frozen_axis)
            f1, st1 = flow_at(self.model, cand)
            if f1 > flow:
                ratio = (f1 - flow) / predicted
                small = small + 1 if f1 - flow < rtol * flow else 0
                lin1 = None  # linearized where the next step needs it (the curvature model at once)
                if qn:
                    lin1 = linearize(self.model, st1)
                    b_mat = _bfgs(b_mat, np.concatenate([(cand - x).ravel(), lin1.log_p - lin.log_p]),
                                  self._lagrangian_gradient(cand, lin1, y, flow)
                                  - self._lagrangian_gradient(x, lin, y, flow))
                    if b_mat is not None:
                        # the QP's rows are relative to the flow where it is set up: so is its curvature
                        b_mat *= flow / f1
                x, flow, st, lin = cand, f1, st1, lin1
                accepted += 1
                if ratio > 0.75:
                    # also when the step stayed inside the radius: the proximal term, scaled to the
                    # radius, held it short, and only a wider radius lets the next one go further
                    delta = min(2.0 * delta, delta_max_m)
                elif ratio < 0.25:
                    delta *= 0.5
                if small >= 2:
                    break
            else:
                delta *= 0.25
        if flow < start_flow:
            x, flow, st = start_x, start_flow, start_st
        return ScpResult(x, flow, st, it, accepted, b_mat)


def _bfgs(b_mat: NDArray[np.float64] | None, step: NDArray[np.float64], secant: NDArray[np.float64]
          ) -> NDArray[np.float64] | None:
    """Powell's damped BFGS update of the curvature model ``b_mat`` by a ``step`` and the change of the
    Lagrangian's gradient along it (``secant``). Stays positive definite (the QP convex). The first
    pair starts from :data:`QN_INITIAL` of its own curvature scale in every direction: a model of
    only the curvature seen (a full scaled identity held every later step to a fraction of a metre
    after a first step up a steep slope)."""
    ss = float(step @ step)
    if ss <= 1e-18:
        return b_mat
    sy = float(step @ secant)
    if b_mat is None:
        if sy <= 0.0:
            return None
        b_mat = np.eye(step.size) * (QN_INITIAL * float(secant @ secant) / sy)
    bs = b_mat @ step
    sbs = float(step @ bs)
    if sbs <= 0.0:
        return b_mat
    if sy < 0.2 * sbs:
        theta = 0.8 * sbs / (sbs - sy)
        secant = theta * secant + (1.0 - theta) * bs
        sy = float(step @ secant)
    return b_mat + np.outer(secant, secant) / sy - np.outer(bs, bs) / sbs
