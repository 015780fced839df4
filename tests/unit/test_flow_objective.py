"""The flow objective's derivatives against central differences, and the local step against SLSQP."""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from controller.figures.sweep import chain_initial_m
from controller.model.mission import InterferenceConfig, Mission, load_mission, si_layout
from controller.model.radio import RadioModel
from controller.optim.flow_objective import flow_at, linearize
from controller.optim.flow_scp import CAP_ROW_WEIGHT, FlowSCP, _bfgs

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "missions" / "paper.toml"


def small_mission(n_uav: int, n_si: int, *, ground_ue: bool = False, i_th_dbm: float = -30.0,
                  reading: str = "free_space", seed: int = 11) -> Mission:
    """A mission the benchmark does not hold: its own chain length, SI draw, cap and UE."""
    m = load_mission(PAPER)
    ue = np.array([160.0, 30.0, 0.0 if ground_ue else 30.0])
    si = si_layout(n_si, seed, (0.0, 160.0), (-80.0, 100.0), 20.0)
    inter = InterferenceConfig(si_m=si, si_power_dbm=np.full(n_si, 30.0), i_th_dbm=np.full(n_si, i_th_dbm))
    return m.replace(ue_m=ue, ue_aerial=not ground_ue, interference=inter,
                     uav_initial_m=chain_initial_m(m.bs_m, ue, n_uav, m.safety.altitude_min_m),
                     uav_sysids=tuple(range(1, n_uav + 1)),
                     radio=dataclasses.replace(m.radio, reference_loss=reading))


CASES = [
    pytest.param(lambda: load_mission(PAPER), id="paper"),
    pytest.param(lambda: small_mission(3, 4, ground_ue=True), id="n3-ground-ue"),
    pytest.param(lambda: small_mission(5, 9, i_th_dbm=-45.0, reading="none"), id="n5-tight-caps-no-eta"),
]


def perturbed(m: Mission, seed: int = 0) -> np.ndarray:
    """The mission's chain moved off its line (so no coordinate sits at a symmetric point)."""
    rng = np.random.default_rng(seed)
    return np.asarray(m.uav_initial_m, float) + rng.normal(0.0, 4.0, m.uav_initial_m.shape) + [0.0, 0.0, 10.0]


@pytest.mark.parametrize("make", CASES)
def test_hop_rate_jacobians_match_central_differences(make: Callable[[], Mission]) -> None:
    m = make()
    model = RadioModel(m)
    x = perturbed(m)
    _, st = flow_at(model, x)
    lin = linearize(model, st)
    p = st.p_node_w[1:-1]
    n = x.shape[0]
    h = 1e-4
    for i in range(n):
        for c in range(3):
            e = np.zeros_like(x)
            e[i, c] = h
            fd = (model.evaluate(x + e, p).chain_rates_bps - model.evaluate(x - e, p).chain_rates_bps) / (2 * h)
            np.testing.assert_allclose(lin.d_rate_d_x[:, i, c], fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max() + 1e-9)
        dq = np.zeros(n)
        dq[i] = 1e-6
        up = model.evaluate(x, p * np.exp(dq)).chain_rates_bps
        dn = model.evaluate(x, p * np.exp(-dq)).chain_rates_bps
        np.testing.assert_allclose(lin.d_rate_d_q[:, i], (up - dn) / 2e-6, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("make", CASES)
def test_log_si_gain_gradient_matches_central_differences(make: Callable[[], Mission]) -> None:
    m = make()
    model = RadioModel(m)
    x = perturbed(m, 1)
    lin = linearize(model, flow_at(model, x)[1])
    h = 1e-5
    for i in range(x.shape[0]):
        for c in range(3):
            e = np.zeros_like(x)
            e[i, c] = h
            up = np.log(model.evaluate(x + e, np.ones(x.shape[0])).uav_si_gain)
            dn = np.log(model.evaluate(x - e, np.ones(x.shape[0])).uav_si_gain)
            np.testing.assert_allclose(lin.d_log_si_gain[i, :, c], ((up - dn) / (2 * h))[i], rtol=1e-6, atol=1e-9)
    # the log of the caps: every UAV at min(P_max, min_m I_th / |h_im|^2)
    caps = np.minimum(m.radio.p_max_w, (m.interference.i_th_w[None, :] / np.exp(lin.log_si_gain)).min(axis=1))
    np.testing.assert_allclose(np.exp(lin.log_p), caps, rtol=1e-12)


@pytest.mark.parametrize("make", CASES)
def test_the_curvature_model_s_lagrangian_gradient_matches_central_differences(make: Callable[[], Mission]) -> None:
    """The secant the local step's BFGS model follows is the change of ``sum_r y_r grad c_r`` over the
    QP's nonlinear rows (hop rates over the flow, caps in dB, separation distances): that gradient,
    for any duals ``y``, against central differences of ``sum_r y_r c_r`` (powers held, as the rows)."""
    m = make()
    model = RadioModel(m)
    scp = FlowSCP(model, m.safety, np.vstack([m.bs_m, m.ue_m]))
    x = perturbed(m, 5)
    flow, st = flow_at(model, x)
    lin = linearize(model, st)
    scp._qp(x, lin, flow, 4.0)  # sets the QP's rows up at this chain length
    pat = scp._patterns[x.shape[0]]
    y = np.random.default_rng(6).normal(0.0, 1.0, pat.m)
    n = x.shape[0]
    p = st.p_node_w[1:-1]
    capped = scp.capped
    nodes_fixed = np.vstack([m.bs_m, m.ue_m])

    def rows(xx: np.ndarray) -> float:
        rates = model.evaluate(xx, p).chain_rates_bps / flow
        val = float(y[:n + 1] @ rates)
        if capped.size:
            lg = np.log(model.evaluate(xx, p).uav_si_gain[:, capped])
            val += CAP_ROW_WEIGHT * float(y[pat.cap_row0:pat.sep_row0] @ lg.ravel())
        nodes = np.vstack([xx, nodes_fixed])
        d = np.linalg.norm(nodes[pat.pairs[:, 0]] - nodes[pat.pairs[:, 1]], axis=1)
        return val + float(y[pat.sep_row0:pat.box_row0] @ d)

    grad = scp._lagrangian_gradient(x, lin, y, flow)
    h = 1e-4
    fd = np.zeros(3 * n)
    for i in range(n):
        for c in range(3):
            e = np.zeros_like(x)
            e[i, c] = h
            fd[3 * i + c] = (rows(x + e) - rows(x - e)) / (2 * h)
    np.testing.assert_allclose(grad[:3 * n], fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
    # in the log powers only the hop rows are nonlinear (the caps are linear in q)
    fdq = np.zeros(n)
    for i in range(n):
        dq = np.zeros(n)
        dq[i] = 1e-6
        up = model.evaluate(x, p * np.exp(dq)).chain_rates_bps / flow
        dn = model.evaluate(x, p * np.exp(-dq)).chain_rates_bps / flow
        fdq[i] = float(y[:n + 1] @ (up - dn)) / 2e-6
    np.testing.assert_allclose(grad[3 * n:], fdq, rtol=1e-5, atol=1e-7 * np.abs(fdq).max())


def test_the_curvature_model_keeps_the_secant_and_stays_positive_definite() -> None:
    """Damped BFGS: a step with positive curvature is reproduced exactly (``B s = y``); one with
    negative curvature (a ridge's other side) is damped and leaves the model positive definite."""
    rng = np.random.default_rng(8)
    k = 12
    a = rng.normal(size=(k, k))
    hess = a @ a.T + 0.1 * np.eye(k)
    s1 = rng.normal(size=k)
    b1 = _bfgs(None, s1, hess @ s1)
    assert b1 is not None
    np.testing.assert_allclose(b1 @ s1, hess @ s1, rtol=1e-10)
    s2 = rng.normal(size=k)
    b2 = _bfgs(b1, s2, hess @ s2)
    assert b2 is not None
    np.testing.assert_allclose(b2 @ s2, hess @ s2, rtol=1e-9)
    s3 = rng.normal(size=k)
    b3 = _bfgs(b2, s3, -(hess @ s3))
    assert b3 is not None
    assert np.linalg.eigvalsh(b3).min() > 0.0
    assert _bfgs(None, s3, -(hess @ s3)) is None  # no model from a first step with negative curvature


def box_and_separation_ok(m: Mission, x: np.ndarray) -> bool:
    b = m.safety
    inside = (np.all(x[:, 2] >= b.altitude_min_m - 1e-6) and np.all(x[:, 2] <= b.altitude_max_m + 1e-6)
              and np.all(x[:, :2] >= np.array(b.geofence_min_m) - 1e-6)
              and np.all(x[:, :2] <= np.array(b.geofence_max_m) + 1e-6))
    nodes = np.vstack([m.bs_m, x, m.ue_m])
    d = np.linalg.norm(nodes[:, None] - nodes[None], axis=2)
    np.fill_diagonal(d, np.inf)
    d[0, -1] = d[-1, 0] = np.inf
    return bool(inside and d.min() >= b.min_separation_m * (1 - 1e-6))


@pytest.mark.parametrize("make", CASES)
def test_local_step_raises_the_flow_and_keeps_the_box(make: Callable[[], Mission]) -> None:
    m = make()
    model = RadioModel(m)
    scp = FlowSCP(model, m.safety, np.vstack([m.bs_m, m.ue_m]))
    x0 = perturbed(m, 2)
    f0 = flow_at(model, x0)[0]
    res = scp.ascend(x0, max_iterations=40)
    assert res.flow_bps > f0
    assert res.flow_bps == pytest.approx(flow_at(model, res.uav_m)[0], rel=1e-12)
    assert box_and_separation_ok(m, res.uav_m)
    # every cap holds at the caps' powers
    st = res.state
    assert np.all(st.p_node_w[1:-1, None] * st.uav_si_gain <= m.interference.i_th_w[None, :] * (1 + 1e-9))


@pytest.mark.parametrize("make", CASES[1:])
def test_local_optimum_agrees_with_slsqp_started_there(make: Callable[[], Mission]) -> None:
    """SLSQP on the independent epigraph form (benchmarks/optimality.py), started where the local step
    ends, finds no placement more than 1% better nearby: the local step ends at a local optimum."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from optimality import Reference

    m = make()
    model = RadioModel(m)
    scp = FlowSCP(model, m.safety, np.vstack([m.bs_m, m.ue_m]))
    res = scp.ascend(perturbed(m, 3), max_iterations=300, delta_m=4.0, rtol=1e-7)
    ref = Reference(m)
    _, polished = ref.solve(res.uav_m, maxiter=300)
    assert polished <= res.flow_bps * 1.01
    assert not math.isnan(polished)


@pytest.mark.parametrize("make", CASES)
def test_caps_under_a_hold_margin_are_the_flight_rule_s_and_their_log_gain_gradient_is_exact(
        make: Callable[[], Mission]) -> None:
    """With a hold margin the caps are what the flight's power rule allows at a point widened by that
    margin (PowerPolicy, an independent implementation), and the log of the held SI gain the local
    step linearizes matches central differences."""
    from controller.flight.power_policy import PowerPolicy

    m = make()
    model = RadioModel(m)
    model.hold_margin_m = 1.5
    x = perturbed(m, 4)
    _, st = flow_at(model, x)
    policy = PowerPolicy(m)
    rule = np.array([policy.path_power_w(x[k:k + 1], 1.5)[0] for k in range(x.shape[0])])
    np.testing.assert_allclose(model.power_caps_w(st), rule, rtol=1e-9)
    np.testing.assert_allclose(st.p_node_w[1:-1], rule, rtol=1e-9)
    lin = linearize(model, st)
    np.testing.assert_allclose(np.exp(lin.log_p), rule, rtol=1e-9)
    h = 1e-5
    ones = np.ones(x.shape[0])
    for i in range(x.shape[0]):
        for c in range(3):
            e = np.zeros_like(x)
            e[i, c] = h
            up = np.log(model.held_si_gain(model.evaluate(x + e, ones)))
            dn = np.log(model.held_si_gain(model.evaluate(x - e, ones)))
            np.testing.assert_allclose(lin.d_log_si_gain[i, :, c], ((up - dn) / (2 * h))[i], rtol=1e-6, atol=1e-9)
    # the caps are lower than at the point, and hold anywhere within the margin (toward each SI)
    model.hold_margin_m = 0.0
    assert np.all(rule <= model.power_caps_w(st) * (1 + 1e-12))
    si = np.asarray(m.interference.si_m, float)
    i_th = np.asarray(m.interference.i_th_w, float)
    for k in range(x.shape[0]):
        for j in range(si.shape[0]):
            moved = x.copy()
            moved[k] += 1.5 * (si[j] - x[k]) / np.linalg.norm(si[j] - x[k])  # the margin's worst point for SI j
            gain = model.evaluate(moved, ones).uav_si_gain[k, j]
            assert rule[k] * gain <= i_th[j] * (1 + 1e-9)


@pytest.mark.parametrize(("n_uav", "n_si", "i_th_dbm", "seed"), [(7, 12, -40.0, 3), (6, 10, -35.0, 7)])
@pytest.mark.parametrize("start", ["loop -1.00 overhang 0.00 skew 0.55", "arch 0.33", "detour +0.67 ceiling"])
def test_the_local_step_climbs_the_caps_bound_ridges_to_where_slsqp_finds_no_more(
        n_uav: int, n_si: int, i_th_dbm: float, seed: int, start: str) -> None:
    """Without eta the caps bind everywhere and the best placements lie on narrow ridges: from the
    search's own starts the local step must reach the top within 100 steps (SLSQP on the independent
    epigraph form, started where it ends, gains less than 0.5%; a radius-bound step once stopped at
    half the flow SLSQP then found, and a first-order one, without the curvature model, ended 2% and
    4% short on two of these after 80)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from optimality import Reference

    from controller.optim.flow_search import start_placements

    m = small_mission(n_uav, n_si, i_th_dbm=i_th_dbm, reading="none", seed=seed)
    scp = FlowSCP(RadioModel(m), m.safety, np.vstack([m.bs_m, m.ue_m]))
    b = m.safety
    lo = np.array([*b.geofence_min_m, b.altitude_min_m])
    hi = np.array([*b.geofence_max_m, b.altitude_max_m])
    x0 = dict(start_placements(m.bs_m, m.ue_m, n_uav, lo, hi))[start]
    res = scp.ascend(x0, max_iterations=100, delta_m=4.0, rtol=1e-7)
    assert box_and_separation_ok(m, res.uav_m)
    _, polished = Reference(m).solve(res.uav_m, maxiter=300)
    assert polished <= res.flow_bps * 1.005
