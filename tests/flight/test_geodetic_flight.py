"""A mission written in latitude/longitude flies on the mock as its ENU twin does.

``missions/field_geodetic.toml`` (BS, UE and UAVs as lat/lon tables, SIs from
``missions/field_sites.geojson``) and ``missions/field_enu.toml`` both fly the embedded mock swarm
through ``skyrelay run``, under the default objective (the max flow, the learned channel off) and
under lambda2 (the learned channel on, as by default). Two flights of one mission never match to
the centimetre (telemetry timing: two flights of the ENU twin itself differ by decimetres after
take-off and metres after a few lookahead steps), so "the same result" is checked where it is
deterministic:

- both results carry the same mission geometry (BS, UE, SIs and their caps, initial UAVs) within 1 cm;
- every iteration each flight flew is what the *other* mission's planner plans from the same
  measured positions (for the flow planner: its search from where the flight's started, each
  period's hold margin, all from the flight log), within 1 cm (and, for the flow planner, what the
  flight's own mission plans from its log exactly): the geodetic mission is, for the controller,
  its ENU twin.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.__main__ import main
from controller.model.mission import Mission, load_mission
from controller.optim.flow_search import FlowPlanner
from controller.optim.reuse_planner import make_planner
from controller.record.flight_log import read_flight_log

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = ROOT / "missions"
ITERATIONS = 2

pytestmark = pytest.mark.timeout(300)


def _fly(tmp_path: Path, name: str, objective: str) -> tuple[Mission, dict[str, Any], list[dict[str, Any]]]:
    """Fly ``missions/field_<name>.toml`` (ending in a hold, to be quick) and return its result and log."""
    folder = tmp_path / name
    folder.mkdir()
    shutil.copy(MISSIONS / "field_sites.geojson", folder)
    mission = folder / "mission.toml"
    text = (MISSIONS / f"field_{name}.toml").read_text().replace('end_action = "land"', 'end_action = "hold"')
    if objective == "flow":
        # the default objective; the learned channel off, as the log does not hold what the estimate
        # handed the planner (the flow planner's caps bind, so a replay without it would differ)
        text = text.replace("[radio]\n", '[radio]\nestimation = "off"\n')
    mission.write_text(text.replace("[planner]\n", f'[planner]\nobjective = "{objective}"\n'))
    out, log = folder / "result.json", folder / "flight.jsonl"
    code = main(["run", str(mission), "--out", str(out), "--log", str(log), "--max-iterations", str(ITERATIONS)])
    assert code == 0
    return load_mission(mission), json.loads(out.read_text()), read_flight_log(log)


def _replay(mission: Mission, log: list[dict[str, Any]]) -> float:
    """Largest distance (m) between each flown iteration's targets and ``mission``'s plan from its
    measurements (the flow planner: its search from where the flight's started, each period's margin)."""
    planner = make_planner(mission)
    planner.evaluate(np.asarray(mission.uav_initial_m, dtype=float), iteration=0)
    searches = [r for r in log if r["kind"] == "event" and r["event"] == "search_from"]
    if isinstance(planner, FlowPlanner):
        (search,) = searches  # one chain all flight: one search, before the first leg
        planner.set_hold_margin(search["hold_margin_m"])
        planner.prepare(np.asarray(search["from_m"], dtype=float))
    else:
        assert not searches
    worst = 0.0
    for rec in log:
        if rec["kind"] != "iteration":
            continue
        if isinstance(planner, FlowPlanner):
            planner.set_hold_margin(rec["hold_margin_m"])
        planned = planner.advance(np.asarray(rec["measured_m"], dtype=float)).uav_positions_m
        worst = max(worst, float(np.linalg.norm(planned - np.asarray(rec["target_m"]), axis=1).max()))
    return worst


@pytest.mark.parametrize("objective", ["flow", "lambda2"])
def test_geodetic_mission_flies_as_its_enu_twin(tmp_path: Path, objective: str) -> None:
    geo_mission, geo, geo_log = _fly(tmp_path, "geodetic", objective)
    enu_mission, enu, enu_log = _fly(tmp_path, "enu", objective)
    assert geo_mission.planner.objective == enu_mission.planner.objective == objective
    for result in (geo, enu):
        assert result["iterations_flown"] == ITERATIONS and result["caps_hold"] is True
        assert len(result["measured_uav_positions_m"]) == 4 and not result["lost_sysids"]
    for key in ("bs", "ue", "si", "initial_uav_positions_m"):
        np.testing.assert_allclose(geo[key], enu[key], atol=0.01, err_msg=key)
    assert geo["i_th_dbm"] == enu["i_th_dbm"] == [-30.0, -30.0, -35.0, -30.0, -40.0]
    geo_its = [r for r in geo_log if r["kind"] == "iteration"]
    enu_its = [r for r in enu_log if r["kind"] == "iteration"]
    assert len(geo_its) == len(enu_its) == ITERATIONS
    assert _replay(enu_mission, geo_log) < 0.01
    assert _replay(geo_mission, enu_log) < 0.01
    if objective == "flow":  # the learned channel off: the log holds everything the planner used
        assert _replay(geo_mission, geo_log) < 1e-9
    # and the flights did what a relay flight does: the measured max flow rose from the first placement
    for result in (geo, enu):
        assert result["max_flow_bps"] > result["initial_measured"]["max_flow_bps"]
