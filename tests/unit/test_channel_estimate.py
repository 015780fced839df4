"""The channel estimate: recovers known parameters and a shadowing field, rejects a broken radio,
widens its margin away from the measurements; RadioModel on a learned channel."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.model.channel_estimate import ChannelEstimate, EstimateConfig
from controller.model.mission import load_mission
from controller.model.radio import RadioModel
from sitl_mock.world import ChannelTruth, World

PAPER = Path(__file__).resolve().parents[2] / "missions" / "paper.toml"


@pytest.fixture(scope="module")
def mission():
    return load_mission(PAPER)


def _fly(mission, world: World, est: ChannelEstimate, *, broken: int | None = None, steps: int = 30,
         offset_db: float = -30.0, seed: int = 0) -> None:
    """Eight relays each fly 1 m steps north of their start, reporting every SI, their neighbours, the BS."""
    rng = np.random.default_rng(seed)
    start = np.asarray(mission.uav_initial_m, dtype=float)
    for t in range(steps):
        pos = start + np.array([0.0, float(t), 0.0])
        g_si = 10 * np.log10(world.si_gain(pos))
        for v in range(pos.shape[0]):
            for j in range(g_si.shape[1]):
                y = g_si[v, j] + rng.normal(0, 1.0)
                if broken == v + 1:
                    y += offset_db
                est.add_si(j, v + 1, pos[v], float(np.round(y)))
            if v + 1 < pos.shape[0]:
                g = 10 * np.log10(world.gain(pos[v], pos[v + 1], True))
                est.add_link(True, (v + 1, v + 2), pos[v], pos[v + 1], float(g + rng.normal(0, 1.0)))
            g = 10 * np.log10(world.gain(world.bs_m, pos[v], False))
            est.add_link(False, (0, v + 1), world.bs_m, pos[v], float(g + rng.normal(0, 1.0)))


def test_recovers_known_exponents_and_offset(mission) -> None:
    world = World(mission, ChannelTruth(alpha_a2a=2.2, alpha_a2g=2.15, eta_offset_db=4.0))
    est = ChannelEstimate(mission)
    _fly(mission, world, est)
    est.fit()
    assert est.alpha_a2a == pytest.approx(2.2, abs=0.05)
    assert est.alpha_a2g == pytest.approx(2.15, abs=0.03)
    assert est.eta_db - mission.radio.eta_db == pytest.approx(4.0, abs=0.8)
    assert est.rejected_bins == 0 and not est.rejected_vehicles
    # no shadowing: the residual's spread is the floor, the bound a fraction of a dB where measured
    mean, sd = est.si_residual(np.asarray(mission.uav_initial_m) + np.array([0.0, 10.0, 0.0]))
    assert np.abs(mean).max() < 0.5 and sd.max() < 0.6


def test_shadowing_field_is_learned_where_measured_and_uncertain_elsewhere(mission) -> None:
    world = World(mission, ChannelTruth(shadowing_sigma_db=6.0, shadowing_decorrelation_m=30.0, seed=2))
    est = ChannelEstimate(mission, EstimateConfig(decorrelation_m=30.0))
    _fly(mission, world, est)
    est.fit()
    assert est.sigma_db == pytest.approx(6.0, rel=0.35)
    measured = np.asarray(mission.uav_initial_m) + np.array([0.0, 12.0, 0.0])
    far = np.asarray(mission.uav_initial_m) + np.array([0.0, -90.0, 0.0])
    law_db = -(10 * est.alpha_a2g * np.log10(np.linalg.norm(measured[:, None] - world.si_m[None], axis=-1))
               + est.eta_db)
    truth_res = 10 * np.log10(world.si_gain(measured)) - law_db
    mean, sd = est.si_residual(measured)
    assert np.abs(mean - truth_res).max() < 2.5
    _, sd_far = est.si_residual(far)
    assert sd.max() < 2.0 < 0.8 * est.sigma_db < sd_far.min()
    # the chance constraint: the bound covers the truth where measured, and its margin grows away
    assert np.all(est.si_upper_db(measured) >= truth_res)
    assert est.path_upper_db(far[:1], 1.0).min() > est.path_upper_db(measured[:1], 1.0).min()


def test_listening_at_a_place_narrows_the_bound_there(mission) -> None:
    # what radio.listen_s is for: reports heard where a relay hovers narrow its caps' margin there
    world = World(mission, ChannelTruth(alpha_a2a=2.2, alpha_a2g=2.15, eta_offset_db=4.0))
    est = ChannelEstimate(mission)
    _fly(mission, world, est)
    est.fit()
    place = np.asarray(mission.uav_initial_m)[3:4] + np.array([0.0, 29.0, 0.0])  # where the relay stopped
    rng = np.random.default_rng(5)
    margins_db = []
    for _ in range(3):
        _, sd = est.si_residual(place)
        margins_db.append(float((est.z * sd).max()))
        g_si = 10 * np.log10(world.si_gain(place))[0]
        for _ in range(30):  # 30 s of hovering at 1 Hz: 30 more reports of every SI
            for j in range(g_si.shape[0]):
                est.add_si(j, 4, place[0], float(np.round(g_si[j] + rng.normal(0, 1.0))))
        est.fit()
    assert margins_db[0] > margins_db[1] > margins_db[2], margins_db
    # about as 1 / sqrt(reports): the last 30 reports narrow it less than the 30 before
    assert margins_db[0] - margins_db[1] > margins_db[1] - margins_db[2] > 0.0, margins_db


def test_a_hold_is_widened_by_its_margin_and_a_leg_by_its_sample_spacing(mission) -> None:
    world = World(mission, ChannelTruth(shadowing_sigma_db=6.0, shadowing_decorrelation_m=30.0, seed=2))
    est = ChannelEstimate(mission, EstimateConfig(decorrelation_m=30.0))
    _fly(mission, world, est)
    est.fit()
    place = np.asarray(mission.uav_initial_m)[2] + np.array([0.0, 6.0, 0.0])

    def widening_db(reach_m: float) -> float:
        return est.z * est.sigma_db * float(np.sqrt(2.0 * (1.0 - np.exp(-(reach_m / 30.0) ** 2))))

    # a point: its own bound and the field's change within the margin, no sample spacing
    for margin_m in (0.0, 1.5):
        np.testing.assert_allclose(est.path_upper_db(place[None], margin_m),
                                   est.si_upper_db(place[None])[0] + widening_db(margin_m), rtol=0, atol=1e-9)
    # a leg of 12 m sampled every D / 6 = 5 m gives 3 spacings of 4 m: widened by half of 4 m
    leg = np.array([place, place + np.array([12.0, 0.0, 0.0])])
    samples = place + np.linspace(0.0, 1.0, 4)[:, None] * np.array([12.0, 0.0, 0.0])
    np.testing.assert_allclose(est.path_upper_db(leg, 1.5),
                               est.si_upper_db(samples).max(axis=0) + widening_db(2.0 + 1.5), rtol=0, atol=1e-9)
    # and the widened bound covers the bound anywhere on the leg, between the samples too
    dense = place + np.linspace(0.0, 1.0, 241)[:, None] * np.array([12.0, 0.0, 0.0])
    assert np.all(est.path_upper_db(leg, 0.0) >= est.si_upper_db(dense).max(axis=0))

@pytest.mark.parametrize("sigma_db", [0.0, 6.0])
def test_a_radio_30_db_off_is_rejected_and_does_not_raise_a_cap(mission, sigma_db: float) -> None:
    truth = ChannelTruth(shadowing_sigma_db=sigma_db, shadowing_decorrelation_m=40.0, seed=3)
    world = World(mission, truth)
    clean = ChannelEstimate(mission)
    _fly(mission, world, clean)
    clean.fit()
    spoofed = ChannelEstimate(mission)
    _fly(mission, world, spoofed, broken=4)
    spoofed.fit()
    broken = {(4, m) for m in range(world.si_m.shape[0])}
    assert broken <= spoofed.rejected_vehicles
    # a relay whose shadowing differs from its neighbours' may be rejected for an SI too: cautious
    # (its cap falls back to the others' evidence and the prior), and rare
    assert len(spoofed.rejected_vehicles - broken) <= 1
    here = np.asarray(mission.uav_initial_m)[3:4] + np.array([0.0, 10.0, 0.0])
    # the broken radio's own position: its bound is no lower (no higher power) than without its reports
    # plus what the other vehicles' evidence gives
    assert np.all(spoofed.si_upper_db(here) >= clean.si_upper_db(here) - 0.5)
    assert spoofed.alpha_a2g == pytest.approx(clean.alpha_a2g, abs=0.1)


def test_a_single_outlier_bin_is_rejected(mission) -> None:
    world = World(mission)
    est = ChannelEstimate(mission)
    _fly(mission, world, est)
    x = np.asarray(mission.uav_initial_m)[2] + [0.0, 60.0, 0.0]  # a voxel of its own
    g = 10 * np.log10(world.si_gain(x[None])[0, 1])
    est.add_si(1, 3, x, float(g - 30.0))
    est.fit()
    assert est.rejected_bins == 1
    assert est.si_upper_db(x[None])[0, 1] > -3.0  # the lie (30 dB less gain) moved nothing


def test_radio_model_on_a_learned_channel(mission) -> None:
    u = np.asarray(mission.uav_initial_m, dtype=float)
    p = np.full(u.shape[0], 0.01)
    plain = RadioModel(mission)
    ref = plain.evaluate(u, p)
    model = RadioModel(mission)
    model.set_channel(mission.radio.alpha_a2a, mission.radio.alpha_a2g, mission.radio.eta_db, None)
    np.testing.assert_allclose(model.evaluate(u, p).rates_bps, ref.rates_bps, rtol=1e-12)
    g2 = np.random.default_rng(0).uniform(0.5, 3.0, size=(u.shape[0], ref.si_h2.shape[1]))
    model.set_channel(2.1, 2.2, mission.radio.eta_db + 2.0, g2)
    st = model.evaluate(u, p)
    d = np.linalg.norm(u[:, None] - model.si_m[None], axis=-1)
    np.testing.assert_allclose(st.uav_si_gain, g2 * 10 ** (-(mission.radio.eta_db + 2.0) / 10) * d ** -2.2, rtol=1e-10)
    caps = model.power_caps_w(st)
    np.testing.assert_allclose(caps, np.minimum(mission.radio.p_max_w,
                                                (mission.interference.i_th_w / st.uav_si_gain).min(axis=1)), rtol=1e-12)
    # the rate gradient on the learned channel (multipliers constant) against central differences
    gw = np.random.default_rng(1).normal(size=st.topology.n_edges)
    grad = model.rate_vjp(st, gw)
    h = 1e-5
    for i, k in ((0, 0), (3, 1), (7, 2)):
        up, dn = u.copy(), u.copy()
        up[i, k] += h
        dn[i, k] -= h
        fd = (gw @ model.evaluate(up, p).rates_bps - gw @ model.evaluate(dn, p).rates_bps) / (2 * h)
        assert grad[i, k] == pytest.approx(fd, rel=1e-5, abs=1e-9)


def test_the_gain_bound_is_the_joint_gaussian_posterior_of_law_and_field(mission) -> None:
    """Universal kriging checked by another road: the posterior of (law parameters, field at the bins,
    field at the query points) conditioned on the residuals as one Gaussian vector, then the gain
    about the fitted law at the query points, against :meth:`ChannelEstimate.si_residual`."""
    world = World(mission, ChannelTruth(shadowing_sigma_db=5.0, shadowing_decorrelation_m=30.0, seed=4))
    est = ChannelEstimate(mission, EstimateConfig(decorrelation_m=30.0))
    _fly(mission, world, est, steps=12)
    est.fit()
    si, _, x, y, n, ld = est._si_arrays()
    res = y + (rows := np.column_stack([np.ones(si.size), np.zeros(si.size), ld])) @ est.theta + est.eta0_db
    c = est.theta_cov[np.ix_((0, 2), (0, 2))]
    length = est.cfg.decorrelation_m / np.sqrt(2.0)
    queries = np.asarray(mission.uav_initial_m, dtype=float)[[1, 5]] + np.array([[0.0, 6.0, 3.0], [20.0, -40.0, 0.0]])
    mean, sd = est.si_residual(queries)
    for m in (0, 3):
        sel = si == m
        xs, r, noise = x[sel], res[sel], est._noise_var(n[sel])
        pts = np.vstack([xs, queries])
        k_f = est.sigma_db ** 2 * np.exp(-0.5 * ((pts[:, None] - pts[None]) ** 2).sum(-1) / length ** 2)
        h = np.column_stack([np.ones(len(pts)), 10 * np.log10(np.linalg.norm(pts - est.si_m[m], axis=1))])
        # latent z = (beta [2], field at pts); the residual at a bin is -(h beta) + field + noise (the
        # gain falls as delta + alpha L grow), the query gain about the law -(h beta) + field
        cov_z = np.block([[c, np.zeros((2, len(pts)))], [np.zeros((len(pts), 2)), k_f]])
        a = np.hstack([-h, np.eye(len(pts))])  # gains about the law at every point, from z
        cov_g = a @ cov_z @ a.T
        b, q = slice(0, len(xs)), slice(len(xs), None)
        k_obs = cov_g[b, b] + np.diag(noise)
        w = np.linalg.solve(k_obs, cov_g[b, q])
        np.testing.assert_allclose(mean[:, m], w.T @ r, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(sd[:, m] ** 2, np.diag(cov_g[q, q] - cov_g[q, b] @ w), rtol=1e-8, atol=1e-9)
    assert rows.shape[0] == si.size


def test_a_measured_place_pins_its_gain_whatever_the_law_parameters(mission) -> None:
    """Where a relay has hovered and reported, the bound's margin is the measurement's (a fraction of
    the field's sigma); where nobody has been, it is the field and the law together."""
    world = World(mission, ChannelTruth(shadowing_sigma_db=6.0, shadowing_decorrelation_m=30.0, seed=2))
    est = ChannelEstimate(mission, EstimateConfig(decorrelation_m=30.0, cap_risk=0.001))
    _fly(mission, world, est)
    est.fit()
    start = np.asarray(mission.uav_initial_m, dtype=float)
    _, sd_here = est.si_residual(start + np.array([0.0, 20.0, 0.0]))
    _, sd_far = est.si_residual(start + np.array([0.0, -200.0, 0.0]))
    assert np.median(sd_here) < 0.5 * est.sigma_db
    # 200 m from every bin the field is all unknown (its whole variance stays); the law's part is
    # what the bins left of it (they bear on the parameters wherever they were taken)
    far = start + np.array([0.0, -200.0, 0.0])
    c = est.theta_cov[np.ix_((0, 2), (0, 2))]
    for m in range(est.si_m.shape[0]):
        h = np.column_stack([np.ones(len(far)), 10 * np.log10(np.linalg.norm(far - est.si_m[m], axis=1))])
        assert np.all(sd_far[:, m] ** 2 >= 0.999 * est.sigma_db ** 2)
        assert np.all(sd_far[:, m] ** 2 <= est.sigma_db ** 2 + np.einsum("pi,ij,pj->p", h, c, h) + 1e-9)
