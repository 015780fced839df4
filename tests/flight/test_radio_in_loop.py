"""Whole flights in a channel the controller does not know: the mock's world judges the caps.

What a user relies on: with the relays' radio reports and ``radio.estimation = "on"`` the caps hold in
the true world (exponents off, reference loss off, shadowing), where the nominal law breaks them;
a vehicle without reports and a swarm without any still fly, on what evidence there is.
"""

from __future__ import annotations

import asyncio
import dataclasses
from pathlib import Path
from typing import Any

import pytest

from controller.commands.run import fly
from controller.flight.embedded import swarm_links, true_figures
from controller.flight.mission_loop import MissionLoop
from controller.links.base import make_backend
from controller.model.mission import Mission, load_mission
from sitl_mock import MockSwarm
from sitl_mock.world import ChannelTruth, ReportConfig, World

ROOT = Path(__file__).resolve().parents[2]
SPEEDUP = 10.0

pytestmark = pytest.mark.timeout(420)


def _mission(estimation: str = "on", iterations: int = 10) -> Mission:
    m = load_mission(ROOT / "missions" / "paper.toml")
    return m.replace(radio=dataclasses.replace(m.radio, reference_loss="none", estimation=estimation),
                     mock=dataclasses.replace(m.mock, speedup=SPEEDUP, ekf_warmup_s=1.0),
                     planner=dataclasses.replace(m.planner, max_iterations=iterations))


WORLDS = {
    "exponent": ChannelTruth(alpha_a2g=2.12, alpha_a2a=2.2),
    "offset": ChannelTruth(eta_offset_db=-4.0),
    "shadowing": ChannelTruth(shadowing_sigma_db=6.0, shadowing_decorrelation_m=30.0, seed=1),
}


@pytest.mark.parametrize("family", sorted(WORLDS))
def test_caps_hold_in_a_world_the_controller_learns(family: str) -> None:
    m = _mission()
    r = asyncio.run(fly(m, progress=False, world=World(m, WORLDS[family])))
    caps = r["true_caps_in_flight"]
    assert caps["vehicle_s_over_cap_airborne"] == 0.0, caps
    assert caps["worst_excess_airborne_db"] <= 1.0, caps
    est = r["radio_estimate"]
    assert est["applied"] and est["reports"] > 1000 and est["rejected_vehicle_si"] == []
    if family == "exponent":
        assert est["alpha_a2g"] == pytest.approx(2.12, abs=0.05)
    if family == "offset":
        assert est["eta_offset_db"] == pytest.approx(-4.0, abs=1.5)
    assert r["true_max_flow_bps"] > 0 and r["reported_max_flow_bps"] > 0
    assert r["true_world"]["shadowing_sigma_db"] == WORLDS[family].shadowing_sigma_db


def test_with_estimation_off_the_same_world_breaks_the_caps() -> None:
    m = _mission("off")
    r = asyncio.run(fly(m, progress=False, world=World(m, WORLDS["exponent"])))
    assert "radio_estimate" not in r
    assert r["true_caps_in_flight"]["worst_excess_airborne_db"] > 1.0
    assert r["true_caps_in_flight"]["vehicle_s_over_cap_airborne"] > 0.0


def _fly_swarm(m: Mission, world: World, silent: set[int], max_iterations: int = 6) -> dict[str, Any]:
    """Fly ``m`` in ``world`` with the reports of ``silent`` sysids off, at most ``max_iterations``."""
    async def main() -> dict[str, Any]:
        swarm = MockSwarm(mission=m, base_port=None, speedup=SPEEDUP, ekf_warmup_s=1.0, world=world)
        assert swarm.reporter is not None
        swarm.reporter.silent = silent
        swarm.start()
        try:
            b = make_backend("pymavlink", m.origin, ack_timeout_s=0.5, retries=6, gcs_heartbeat_period_s=1.0 / SPEEDUP)
            loop = MissionLoop(m, b, swarm_links(swarm, m.uav_sysids), time_scale=SPEEDUP,
                               max_iterations=max_iterations)
            result = await loop.run()
            for _ in range(300):
                if not any(swarm.fleet.armed):
                    break
                await asyncio.sleep(0.1)
            result.update(true_figures(swarm, result))
            return result
        finally:
            swarm.stop()

    return asyncio.run(main())


def test_a_vehicle_without_reports_flies_on_the_others_evidence() -> None:
    m = _mission()
    world = World(m, WORLDS["exponent"])
    r = _fly_swarm(m, world, silent={3})
    assert r["true_caps_in_flight"]["vehicle_s_over_cap_airborne"] == 0.0
    assert r["true_caps_in_flight"]["worst_excess_airborne_db"] <= 1.0
    assert r["radio_estimate"]["applied"]


def test_no_reports_at_all_is_the_nominal_model_with_a_warning(capsys: pytest.CaptureFixture[str]) -> None:
    m = _mission()
    world = World(m, ChannelTruth(), ReportConfig(enabled=False))
    r = _fly_swarm(m, world, silent=set())
    assert not r["radio_estimate"]["applied"] and r["radio_estimate"]["reports"] == 0
    assert next(e for e in r["events"] if e.get("kind") == "radio_estimation")["status"] == "no_reports"
    err = capsys.readouterr().err
    assert err.count("warning: no radio reports") == 1
    # the world is the mission's own: the caps hold as they always did, and the true flow is the model's
    assert r["true_caps_in_flight"]["vehicle_s_over_cap_airborne"] == 0.0
    assert r["true_max_flow_bps"] == pytest.approx(r["max_flow_bps"], rel=1e-6)


def test_a_converged_learning_flight_listens_then_ends_with_every_cap_held() -> None:
    # listen_s = 24: 12 control periods at the converged placement (a shorter listen than the
    # default 60 s, to keep the test short)
    m = _mission(iterations=60)
    m = m.replace(radio=dataclasses.replace(m.radio, listen_s=24.0))
    r = _fly_swarm(m, World(m, WORLDS["exponent"]), silent=set(), max_iterations=60)
    listens = [e for e in r["events"] if e.get("kind") == "listen"]
    assert len(listens) == 1 and listens[0]["iterations"] == 12, listens
    k = listens[0]["iteration"]
    assert r["iterations_flown"] - k == 12 and r["converged"]
    # what it listened for: every relay's reports of the seven SIs at 1 Hz of vehicle time (half of
    # them at least: a report heard during a power write is dropped), taken into the estimate
    heard = r["radio_estimate"]["reports"] - listens[0]["reports"]
    assert heard >= 0.5 * 24.0 * 8 * 7, heard
    # the caps held in the true world through the listen
    caps = r["true_caps_in_flight"]
    assert caps["vehicle_s_over_cap_airborne"] == 0.0, caps
