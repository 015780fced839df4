"""How far from the optimum: the default planner and the paper's rule against an independent search.

Run ``nice python benchmarks/optimality.py`` (``--quick``: fewer starts and layouts; not part of
the tests). For the paper mission (SI layout seed 1) and the SI layouts redrawn with seeds 2..8
(as ``benchmarks/mission_time.py`` draws them), under both readings of eta
(``radio.reference_loss = "free_space" | "none"``), it prints one JSON line per case::

    {"layout", "reading", "planner_flow_bps", "reference_flow_bps", "ratio", "plan_time_s",
     "paper_rule_flow_bps", ...}

and a summary line (mean and worst ratio). The reference shares no code with the planner: the
paper's model (``eq:sir``, ``eq:smooth_step``, ``eq:edge``, the A2A/A2G path loss, the caps
``eqn:joint_opt_4/5``) is written out again below in dense numpy with its exact gradient, and
the epigraph problem ``max t s.t. a_k(r, q) >= t, q_i <= ln P_max, q_i + ln|h_im|^2 <= ln I_th_m``
(``q = ln P``) under the mission's altitude bounds, geofence and separation is solved by scipy's
SLSQP from many starts (straight chains, arches, lateral detours, random chains). Every point is
re-checked by the other side's evaluation: the reference's best by the project's ``RadioModel``
(powers clipped to its caps, flow by its max flow), the planner's by this file's model.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controller.model.mission import Mission, load_mission
from controller.model.radio import RadioModel
from controller.optim.planner import Planner
from controller.optim.reuse_planner import make_planner

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mission_time import layout_mission

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"
LN2 = math.log(2.0)


class PaperModel:
    """The paper's chain model for one mission, written from the paper (not from ``controller.model``).

    Nodes ``0 = BS, 1..N = UAVs, N+1 = UE`` (mission ENU m); powers W; rates bit/s.
    """

    def __init__(self, m: Mission) -> None:
        r = m.radio
        self.g0 = 10.0 ** (-r.eta_db / 10.0)  # 1 / PL at 1 m
        self.a_air, self.a_gnd = r.alpha_a2a, r.alpha_a2g
        self.bw = r.bandwidth_hz
        self.p_max = r.p_max_w
        self.p_bs, self.p_ue = r.bs_power_w, r.ue_power_w
        st = m.safety_term
        self.chi, self.zeta, self.kappa, self.y0, self.r_int = st.chi_w, st.zeta, st.kappa, st.y0, st.r_int_m
        self.bs, self.ue = np.asarray(m.bs_m, float), np.asarray(m.ue_m, float)
        self.ue_aerial = m.ue_aerial
        self.si = np.asarray(m.interference.si_m, float).reshape(-1, 3)
        self.p_si = np.asarray(m.interference.si_power_w, float)
        self.i_th = np.asarray(m.interference.i_th_w, float)
        self.n = m.n_uav

    def alpha(self) -> NDArray[np.float64]:
        """``(N+2, N+2)`` path-loss exponent: A2A between two aerial nodes, A2G otherwise."""
        aerial = np.ones(self.n + 2, bool)
        aerial[0] = False
        aerial[-1] = self.ue_aerial
        return np.where(aerial[:, None] & aerial[None, :], self.a_air, self.a_gnd)

    def u(self, d: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``chi u(d / r_int)`` (W) and its derivative in ``d`` (W/m), ``eq:smooth_step``."""
        e = -self.kappa * d / self.r_int - math.log(self.y0)
        s = 1.0 / (1.0 + np.exp(-e))
        return self.chi * self.zeta * s, self.chi * self.zeta * s * (1.0 - s) * (-self.kappa / self.r_int)

    def rates(self, x: NDArray[np.float64], q: NDArray[np.float64], grad: bool = False
              ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """Chain hop rates ``(N+1,)`` at UAV positions ``x`` and log powers ``q``; with ``grad`` also
        ``d a / d x`` ``(N+1, N, 3)`` and ``d a / d q`` ``(N+1, N)``."""
        with np.errstate(all="ignore"):  # SLSQP may try coincident nodes; their rows come out inf/NaN
            return self._rates(x, q, grad)

    def _rates(self, x: NDArray[np.float64], q: NDArray[np.float64], grad: bool
               ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None, NDArray[np.float64] | None]:
        n = self.n
        nodes = np.vstack([self.bs, x, self.ue])
        p = np.concatenate([[self.p_bs], np.exp(q), [self.p_ue]])
        diff = nodes[:, None, :] - nodes[None, :, :]
        d = np.sqrt((diff ** 2).sum(-1))
        np.fill_diagonal(d, 1.0)
        al = self.alpha()
        gain = self.g0 * d ** (-al)
        dsi = nodes[:, None, :] - self.si[None, :, :]
        dm = np.sqrt((dsi ** 2).sum(-1))
        i_si = (self.p_si[None, :] * self.g0 * dm ** (-self.a_gnd)).sum(1)
        uu, du = self.u(d)
        np.fill_diagonal(uu, 0.0)
        np.fill_diagonal(du, 0.0)
        s_sum = uu.sum(1)
        a = np.zeros(n + 1)
        ga = np.zeros((n + 1, n + 2, 3)) if grad else None
        gq = np.zeros((n + 1, n + 2)) if grad else None
        for k in range(n + 1):
            for i, j in ((k, k + 1), (k + 1, k)):
                den = i_si[j] + s_sum[j] - uu[j, i]
                sir = p[i] * gain[i, j] / den
                a[k] += 0.5 * self.bw * math.log1p(sir) / LN2
                if not grad:
                    continue
                assert ga is not None and gq is not None
                w = 0.5 * self.bw / LN2 * sir / (1.0 + sir)
                gq[k, i] += w
                # d ln SIR = d ln gain_ij - d den / den
                dl = np.zeros((n + 2, 3))
                gdir = -al[i, j] * diff[j, i] / d[i, j] ** 2  # d ln gain / d r_j
                dl[j] += gdir
                dl[i] -= gdir
                dden_j = (self.p_si * self.g0 * (-self.a_gnd) * dm[j] ** (-self.a_gnd - 2.0))[:, None] * dsi[j]
                dden = np.zeros((n + 2, 3))
                dden[j] += dden_j.sum(0)
                v = (du[j] / d[j])[:, None] * diff[j]
                v[i] = v[j] = 0.0
                dden[j] += v.sum(0)
                dden -= v
                dl -= dden / den
                ga[k] += w * dl
        if not grad:
            return a, None, None
        assert ga is not None and gq is not None
        return a, ga[:, 1:-1], gq[:, 1:-1]

    def log_si_gain(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``ln |h_im|^2`` ``(N, M)`` and its gradient in ``x_i`` ``(N, M, 3)``."""
        dsi = x[:, None, :] - self.si[None, :, :]
        d2 = (dsi ** 2).sum(-1)
        return math.log(self.g0) - 0.5 * self.a_gnd * np.log(d2), -self.a_gnd * dsi / d2[..., None]


def _neg_last(z: NDArray[np.float64]) -> float:
    """SLSQP's objective: ``-t`` (the epigraph variable is the last unknown)."""
    return -float(z[-1])


class Reference:
    """Multi-start SLSQP on the epigraph problem (module docstring) for one mission."""

    def __init__(self, m: Mission) -> None:
        self.m = m
        self.pm = PaperModel(m)
        self.n = m.n_uav
        box = m.safety
        self.lo = np.array([box.geofence_min_m[0], box.geofence_min_m[1], box.altitude_min_m])
        self.hi = np.array([box.geofence_max_m[0], box.geofence_max_m[1], box.altitude_max_m])
        self.sep = box.min_separation_m
        self.capped = np.isfinite(self.pm.i_th) & (self.pm.i_th > 0)
        self.scale_m = 100.0
        self.t_scale = 1.0e3

    def split(self, z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        n = self.n
        return z[:3 * n].reshape(n, 3) * self.scale_m, z[3 * n:4 * n], float(z[-1]) * self.t_scale

    def cons(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        x, q, t = self.split(z)
        a, _, _ = self.pm.rates(x, q)
        out = [(a - t) / self.t_scale]
        lg, _ = self.pm.log_si_gain(x)
        if self.capped.any():
            out.append((np.log(self.pm.i_th[self.capped])[None, :] - q[:, None] - lg[:, self.capped]).ravel())
        out.append(self._sep(x)[0])
        return np.concatenate(out)

    def _pairs(self) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        nn = self.n + 2
        iu, ju = np.triu_indices(nn, 1)
        keep = ~((iu == 0) & (ju == nn - 1))
        return iu[keep], ju[keep]

    def _sep(self, x: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        nodes = np.vstack([self.pm.bs, x, self.pm.ue])
        iu, ju = self._pairs()
        diff = nodes[iu] - nodes[ju]
        val = ((diff ** 2).sum(1) - self.sep ** 2) / self.sep ** 2
        jac = np.zeros((iu.size, self.n + 2, 3))
        jac[np.arange(iu.size), iu] = 2 * diff / self.sep ** 2
        jac[np.arange(iu.size), ju] = -2 * diff / self.sep ** 2
        return val, jac[:, 1:-1]

    def cons_jac(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        n = self.n
        x, q, _ = self.split(z)
        _, ga, gq = self.pm.rates(x, q, grad=True)
        assert ga is not None and gq is not None
        rows = []
        r = np.zeros((n + 1, 4 * n + 1))
        r[:, :3 * n] = ga.reshape(n + 1, -1) * self.scale_m / self.t_scale
        r[:, 3 * n:4 * n] = gq / self.t_scale
        r[:, -1] = -1.0
        rows.append(r)
        if self.capped.any():
            _, dlg = self.pm.log_si_gain(x)
            mc = int(self.capped.sum())
            c = np.zeros((n, mc, 4 * n + 1))
            for i in range(n):
                c[i, :, 3 * i:3 * i + 3] = -dlg[i, self.capped] * self.scale_m
                c[i, :, 3 * n + i] = -1.0
            rows.append(c.reshape(n * mc, -1))
        _, sj = self._sep(x)
        s = np.zeros((sj.shape[0], 4 * n + 1))
        s[:, :3 * n] = sj.reshape(sj.shape[0], -1) * self.scale_m
        rows.append(s)
        return np.vstack(rows)

    def solve(self, x0: NDArray[np.float64], maxiter: int = 200) -> tuple[NDArray[np.float64], float]:
        """SLSQP from the placement ``x0`` (mission ENU m); returns the placement and its re-checked flow."""
        n = self.n
        x0 = np.clip(x0, self.lo, self.hi)
        lg, _ = self.pm.log_si_gain(x0)
        cap = np.full(n, math.log(self.pm.p_max))
        if self.capped.any():
            cap = np.minimum(cap, (np.log(self.pm.i_th[self.capped])[None, :] - lg[:, self.capped]).min(1))
        a, _, _ = self.pm.rates(x0, cap)
        z0 = np.concatenate([(x0 / self.scale_m).ravel(), cap, [a.min() / self.t_scale]])
        bounds = [(lo / self.scale_m, hi / self.scale_m)
                  for _ in range(n) for lo, hi in zip(self.lo, self.hi, strict=True)]
        bounds += [(math.log(1e-15), math.log(self.pm.p_max))] * n + [(0.0, None)]
        grad_t = np.zeros(z0.size)
        grad_t[-1] = -1.0
        cons = {"type": "ineq", "fun": self.cons, "jac": self.cons_jac}
        res = minimize(_neg_last, z0, jac=lambda z: grad_t, bounds=bounds,  # type: ignore[call-overload]
                       constraints=[cons], method="SLSQP", options={"maxiter": maxiter, "ftol": 1e-10})
        x, _, _ = self.split(res.x)
        return x, self.recheck(x)[0]

    def recheck(self, x: NDArray[np.float64]) -> tuple[float, bool]:
        """The project's RadioModel at ``x`` with every UAV at its cap (the TDMA optimum at a placement):
        flow (bit/s) and whether the placement is in the box and separated."""
        model = RadioModel(self.m)
        st = model.evaluate(x, np.full(self.n, model.p_max_w))
        st = model.with_powers(st, model.power_caps_w(st))
        iu, ju = self._pairs()
        nodes = np.vstack([self.pm.bs, x, self.pm.ue])
        sep_ok = bool(np.all(np.linalg.norm(nodes[iu] - nodes[ju], axis=1) >= self.sep * (1 - 1e-6)))
        box_ok = bool(np.all(x >= self.lo - 1e-6) and np.all(x <= self.hi + 1e-6))
        flow = float(st.chain_rates_bps.min())
        return (flow if sep_ok and box_ok else 0.0), sep_ok and box_ok

    def starts(self, count: int, seed: int) -> list[NDArray[np.float64]]:
        """Straight chains, arches of several heights, lateral detours (both sides), random chains."""
        n = self.n
        bs, ue = self.pm.bs, self.pm.ue
        f = np.arange(1, n + 1) / (n + 1)
        line = bs[None] + f[:, None] * (ue - bs)[None]
        bump = np.sin(np.pi * f)
        out = [line.copy()]
        for h in (30.0, 60.0, 90.0, self.hi[2]):
            a = line.copy()
            a[:, 2] = np.maximum(a[:, 2], h * bump + (1 - bump) * a[:, 2])
            out.append(a)
        for y in (40.0, 80.0, 140.0):
            for sgn in (1.0, -1.0):
                for h in (25.0, self.hi[2]):
                    a = line.copy()
                    a[:, 1] += sgn * y * bump
                    a[:, 2] = h * bump + (1 - bump) * a[:, 2]
                    out.append(a)
        rng = np.random.default_rng(seed)
        while len(out) < count:
            a = line + rng.normal(0.0, 1.0, (1, 3)) * np.array([30.0, 60.0, 40.0]) * bump[:, None]
            a += rng.normal(0.0, 5.0, a.shape)
            out.append(a)
        return [np.clip(a, self.lo, self.hi) for a in out[:count]]

    def search(self, count: int, seed: int = 0) -> tuple[NDArray[np.float64], float]:
        best_x, best = self.starts(1, seed)[0], -1.0
        for x0 in self.starts(count, seed):
            x, flow = self.solve(x0)
            if flow > best:
                best_x, best = x, flow
        return best_x, best


def check_gradient(m: Mission) -> float:
    """Largest relative miss of the reference's analytic gradient against central differences."""
    ref = Reference(m)
    rng = np.random.default_rng(3)
    x = ref.starts(12, 0)[11] + rng.normal(0, 3.0, (ref.n, 3))
    q = np.log(np.full(ref.n, 0.05))
    _, ga, gq = ref.pm.rates(x, q, grad=True)
    assert ga is not None and gq is not None
    worst, h = 0.0, 1e-5
    for i in range(ref.n):
        for c in range(3):
            e = np.zeros_like(x)
            e[i, c] = h
            fd = (ref.pm.rates(x + e, q)[0] - ref.pm.rates(x - e, q)[0]) / (2 * h)
            worst = max(worst, float(np.max(np.abs(fd - ga[:, i, c]) / (np.abs(fd).max() + 1e-12))))
        e = np.zeros(ref.n)
        e[i] = h
        fd = (ref.pm.rates(x, q + e)[0] - ref.pm.rates(x, q - e)[0]) / (2 * h)
        worst = max(worst, float(np.max(np.abs(fd - gq[:, i]) / (np.abs(fd).max() + 1e-12))))
    return worst


def case(m: Mission, starts: int) -> dict[str, Any]:
    """One mission: the default planner's flow and planning time, the paper rule's, the reference's."""
    t0, c0 = time.perf_counter(), time.process_time()
    planner = make_planner(m)
    res = planner.run()
    plan_time, plan_cpu = time.perf_counter() - t0, time.process_time() - c0
    mine = res[-1]
    paper_cfg = dataclasses.replace(m.planner, objective="lambda2", step_rule="paper")
    paper = Planner(m.replace(planner=paper_cfg)).run()[-1]
    ref = Reference(m)
    x_ref, flow_ref = ref.search(starts)
    # cross-checks: the planner's placement by this file's model, the reference's by RadioModel (done in search)
    a, _, _ = ref.pm.rates(mine.uav_positions_m, np.log(mine.p_cap_w))
    model_gap = abs(float(a.min()) - mine.max_flow_bps) / max(mine.max_flow_bps, 1e-12)
    mine_flow, mine_ok = ref.recheck(mine.uav_positions_m)
    caps_ok = bool(mine.worst_margin_db >= -1e-9)
    best = max(flow_ref, mine_flow)
    return {"planner_flow_bps": round(mine.max_flow_bps, 3), "reference_flow_bps": round(flow_ref, 3),
            "ratio": round(mine.max_flow_bps / flow_ref, 4) if flow_ref > 0 else None,
            "ratio_to_best_found": round(mine.max_flow_bps / best, 4) if best > 0 else None,
            "plan_time_s": round(plan_time, 3), "plan_cpu_s": round(plan_cpu, 3),
            "paper_rule_flow_bps": round(paper.max_flow_bps, 3),
            "paper_rule_ratio": round(paper.max_flow_bps / flow_ref, 4) if flow_ref > 0 else None,
            "planner_in_box_and_separated": mine_ok, "planner_caps_held": caps_ok,
            "model_cross_check_rel": float(f"{model_gap:.3g}"),
            "reference_positions_m": np.round(x_ref, 2).tolist()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layouts", type=int, nargs="*", default=list(range(1, 9)))
    parser.add_argument("--readings", nargs="*", default=["free_space", "none"], choices=["free_space", "none"])
    parser.add_argument("--starts", type=int, default=24, help="SLSQP starts per case")
    parser.add_argument("--quick", action="store_true", help="8 starts per case")
    parser.add_argument("--positions", action="store_true", help="print the reference placements")
    args = parser.parse_args(argv)
    starts = 8 if args.quick else args.starts
    base = load_mission(PAPER)
    print(json.dumps({"gradient_check_rel": float(f"{check_gradient(base):.3g}")}), flush=True)
    rows = []
    bar = tqdm(total=len(args.readings) * len(args.layouts), desc="optimality", unit="case", file=sys.stderr,
               dynamic_ncols=True)  # stdout keeps the JSON lines
    for reading in args.readings:
        for seed in args.layouts:
            m = layout_mission(base, seed).replace(radio=dataclasses.replace(base.radio, reference_loss=reading))
            row = {"layout": seed, "reading": reading, **case(m, starts)}
            if not args.positions:
                row.pop("reference_positions_m")
            rows.append(row)
            print(json.dumps(row), flush=True)
            bar.update(1)
    bar.close()
    ratios = [r["ratio"] for r in rows if r["ratio"] is not None]
    paper = [r["paper_rule_ratio"] for r in rows if r["paper_rule_ratio"] is not None]
    print(json.dumps({"summary": "all", "cases": len(rows), "ratio_mean": round(statistics.mean(ratios), 4),
                      "ratio_worst": round(min(ratios), 4),
                      "paper_rule_ratio_mean": round(statistics.mean(paper), 4),
                      "paper_rule_ratio_worst": round(min(paper), 4),
                      "never_below_paper_rule": all(r["planner_flow_bps"] >= r["paper_rule_flow_bps"] * (1 - 1e-9)
                                                    for r in rows),
                      "plan_time_s_max": max(r["plan_time_s"] for r in rows),
                      "target_met": min(ratios) >= 0.98}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
