"""The mock's true world: the paper's law written independently, a reciprocal seeded shadowing field
with the stated correlation length, WORLD.toml validation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from controller.core.errors import InputError
from controller.model.mission import load_mission
from controller.model.radio import RadioModel
from controller.record.report import evaluate_configuration
from sitl_mock.world import ChannelTruth, ShadowField, World, load_world, parse_world

PAPER = Path(__file__).resolve().parents[2] / "missions" / "paper.toml"


@pytest.fixture(scope="module")
def mission():
    return load_mission(PAPER)


def test_default_world_is_the_missions_law(mission) -> None:
    w = World(mission)
    u = np.asarray(mission.uav_initial_m, dtype=float)
    p = np.full(u.shape[0], 0.01)
    state = RadioModel(mission).evaluate(u, p)
    np.testing.assert_allclose(w.si_gain(u), state.uav_si_gain, rtol=1e-12)
    assert w.true_max_flow_bps(u, p) == pytest.approx(evaluate_configuration(mission, u, p)["max_flow_bps"], rel=1e-9)
    assert w.is_mission


def test_exponent_and_offset_move_the_gain_as_the_law_says(mission) -> None:
    base = World(mission)
    w = World(mission, ChannelTruth(alpha_a2g=2.12, eta_offset_db=3.0))
    x = np.array([[50.0, 10.0, 20.0]])
    d = np.linalg.norm(x[:, None, :] - base.si_m[None], axis=-1)
    ratio_db = 10 * np.log10(w.si_gain(x) / base.si_gain(x))
    np.testing.assert_allclose(ratio_db, 10 * (2.32 - 2.12) * np.log10(d) - 3.0, atol=1e-9)


def test_shadowing_is_reciprocal_and_seeded() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.uniform(-100, 100, (50, 3)), rng.uniform(-100, 100, (50, 3))
    f = ShadowField(6.0, 30.0, seed=4)
    np.testing.assert_array_equal(f.db(a, b), f.db(b, a))
    np.testing.assert_array_equal(f.db(a, b), ShadowField(6.0, 30.0, seed=4).db(a, b))
    assert not np.allclose(f.db(a, b), ShadowField(6.0, 30.0, seed=5).db(a, b))


def test_shadowing_has_its_sigma_and_correlation_length() -> None:
    d_m, sigma = 30.0, 6.0
    b = np.array([500.0, 0.0, 20.0])  # the other end far away, fixed
    x = np.array([0.0, 0.0, 20.0])
    seeds = range(400)
    at0 = np.array([ShadowField(sigma, d_m, s).db(x, b) for s in seeds])
    at_d = np.array([ShadowField(sigma, d_m, s).db(x + np.array([d_m, 0, 0]), b) for s in seeds])
    at_3d = np.array([ShadowField(sigma, d_m, s).db(x + np.array([3 * d_m, 0, 0]), b) for s in seeds])
    assert at0.std() == pytest.approx(sigma, rel=0.12)
    assert np.corrcoef(at0, at_d)[0, 1] == pytest.approx(math.exp(-1.0), abs=0.1)
    assert abs(np.corrcoef(at0, at_3d)[0, 1]) < 0.15


def test_world_file_keys_and_errors(mission, tmp_path: Path) -> None:
    p = tmp_path / "w.toml"
    p.write_text("[channel]\nalpha_a2g = 2.1\nseed = 3\n[reports]\nrate_hz = 2.0\n")
    w = load_world(p, mission)
    assert (w.alpha_a2g, w.alpha_a2a, w.channel.seed, w.reports.rate_hz) == (2.1, 2.05, 3, 2.0)
    for data, field in (({"channel": {"alpha_a2g": -1}}, "channel.alpha_a2g"),
                        ({"channel": {"sigma": 1}}, "channel.sigma"),
                        ({"fading": {}}, "[fading]"),
                        ({"reports": {"enabled": 1}}, "reports.enabled")):
        with pytest.raises(InputError, match=field.replace("[", r"\[").replace("]", r"\]")):
            parse_world(data, mission)


@pytest.mark.parametrize(("text", "field"), [
    ("[channel]\nseed = 1" + "0" * 5000 + "\n", "TOML value"),
    ("[channel]\nx = " + "[" * 5000 + "]" * 5000 + "\n", "TOML nesting"),
    ("[channel]\nx = " + "{a = " * 3000 + "1" + "}" * 3000 + "\n", "TOML nesting"),
    ("[channel\n", "TOML syntax"),
], ids=["5000-digit-integer", "arrays-nested-5000-deep", "tables-nested-3000-deep", "syntax"])
def test_a_hostile_world_file_is_one_input_error(mission, tmp_path: Path, text: str, field: str) -> None:
    """tomllib alone raises RecursionError or ValueError on these: a traceback instead of one line."""
    p = tmp_path / "w.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=f"^{p}: {field} = "):
        load_world(p, mission)
