"""Powers and speeds written by someone else, over UDP on both backends (mock swarm, 127.0.0.1).

- a second controller that refuses (``other_gcs = "refuse"``, the default) writes nothing before its
  listen window is over: with its ``p_min`` at 25 dBm, no vehicle of the first controller's flight
  ever gets that power, and the mock's ground truth shows 0 vehicle-seconds over a cap;
- the flying controller re-reads every power and speed it relies on at each period's end: a value
  it did not set is an ``outside_write`` event, the power found is the one the caps are judged
  with, and the speed is set back.
"""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from typing import Any

import pytest

from controller.flight.embedded import swarm_links
from controller.flight.mission_loop import MissionLoop
from controller.links.base import MissionAbort, make_backend
from controller.model.mission import load_mission
from sitl_mock.swarm import MockSwarm

pytestmark = pytest.mark.timeout(240)

BACKENDS = ["pymavlink", "mavsdk"]
SPEEDUP = 20.0


def _mission(tmp_path: Path, name: str, extra_radio: str = "", iterations: int = 6, p_max_dbm: float = 20.0) -> Any:
    from support.missions import BASE

    path = tmp_path / f"{name}.toml"
    path.write_text(BASE.replace("[vehicles]\n", "[vehicles]\nmock_ekf_warmup_s = 0.5\n")
                    .replace("p_max_dbm = 20.0\n", f"p_max_dbm = {p_max_dbm}\n{extra_radio}")
                    .replace("max_iterations = 3", f"max_iterations = {iterations}"), encoding="utf-8")
    return load_mission(path)


def _record_writes(swarm: MockSwarm) -> list[tuple[int, str, float]]:
    """Every parameter write the mock vehicles take: (vehicle index, name, value)."""
    writes: list[tuple[int, str, float]] = []
    for i, veh in enumerate(swarm.vehicles):
        store = veh.params
        original = store.set

        def logged(name: str, value: float, i: int = i, original: Any = original) -> float:
            writes.append((i, name, float(value)))
            return float(original(name, value))

        store.set = logged  # type: ignore[method-assign]
    return writes


@pytest.mark.parametrize("second_backend", BACKENDS)
def test_a_refusing_second_controller_writes_nothing(tmp_path: Path, second_backend: str) -> None:
    first_mission = _mission(tmp_path, "first", iterations=8)
    # the second station's radio range starts at 25 dBm: its "lowest setting" breaks the caps
    second_mission = _mission(tmp_path, "second", "p_min_dbm = 25.0\n", p_max_dbm=30.0)
    assert second_mission.vehicles.other_gcs == "refuse"

    async def main() -> tuple[dict[str, Any], MissionLoop, MockSwarm, list[tuple[int, str, float]]]:
        swarm = MockSwarm(mission=first_mission, base_port=None, speedup=SPEEDUP, ekf_warmup_s=0.5).start()
        writes = _record_writes(swarm)
        try:
            links = swarm_links(swarm, first_mission.uav_sysids)
            first = MissionLoop(first_mission, make_backend("pymavlink", first_mission.origin, ack_timeout_s=0.3,
                                                            retries=5, gcs_heartbeat_period_s=0.05, gcs_sysid=255),
                                links, time_scale=SPEEDUP)
            second = MissionLoop(second_mission, make_backend(second_backend, second_mission.origin, ack_timeout_s=0.3,
                                                              retries=5, gcs_heartbeat_period_s=0.05, gcs_sysid=254),
                                 links, time_scale=SPEEDUP)
            flight = asyncio.create_task(first.run())
            while not first.iterations and not flight.done():
                await asyncio.sleep(0.02)
            assert not flight.done(), "the first flight ended before the second controller started"
            n_before = len(writes)
            with pytest.raises(MissionAbort, match="another ground station"):
                await second.run()
            second_writes = writes[n_before:]
            return await flight, second, swarm, second_writes
        finally:
            swarm.stop()

    result, second, swarm, during_second = asyncio.run(main())
    power = first_mission.vehicles.power_param
    wrote = [w for w in during_second if w[1] == power and w[2] >= 24.9]
    assert not wrote, f"the refusing controller wrote: {wrote}"
    assert not [e for e in second.events if e["kind"] in ("speed_set", "preflight_power")]
    assert swarm.monitor is not None
    truth = swarm.monitor.summary()
    assert truth["time_over_s"] == 0.0, swarm.monitor.summary_line()
    assert result["caps_in_flight"]["caps_hold"]
    assert not [e for e in result["events"] if e["kind"] == "outside_write"]


@pytest.mark.parametrize("backend_name", BACKENDS)
def test_values_written_by_someone_else_are_found_and_judged(tmp_path: Path, backend_name: str) -> None:
    mission = _mission(tmp_path, "m", iterations=8)
    power = mission.vehicles.power_param

    async def main() -> tuple[dict[str, Any], MissionLoop]:
        swarm = MockSwarm(mission=mission, base_port=None, speedup=SPEEDUP, ekf_warmup_s=0.5).start()
        try:
            loop = MissionLoop(mission, make_backend(backend_name, mission.origin, ack_timeout_s=0.3, retries=5,
                                                     gcs_heartbeat_period_s=0.05),
                               swarm_links(swarm, mission.uav_sysids), time_scale=SPEEDUP)
            flight = asyncio.create_task(loop.run())
            while not loop.iterations and not flight.done():
                await asyncio.sleep(0.02)
            # another writer: vehicle 1's radio to 26 dBm (above the mission's p_max), vehicle 2's speed to 15 m/s
            swarm.faults.inject(0, lambda v, t: v.params.set(power, 26.0))
            swarm.faults.inject(1, lambda v, t: v.params.set("WPNAV_SPEED", 1500.0))
            result = await flight
            result["final_speed_cm_s"] = swarm.param(1, "WPNAV_SPEED")
            return result, loop
        finally:
            swarm.stop()

    result, loop = asyncio.run(main())
    found = [e for e in result["events"] if e["kind"] == "outside_write"]
    sysids = list(mission.uav_sysids)
    powers = [e for e in found if e["param"] == power]
    speeds = [e for e in found if e["param"] == "WPNAV_SPEED"]
    assert powers and powers[0]["sysid"] == sysids[0] and powers[0]["found_dbm"] == pytest.approx(26.0)
    assert speeds and speeds[0]["sysid"] == sysids[1] and speeds[0]["found_cm_s"] == pytest.approx(1500.0)
    assert result["final_speed_cm_s"] == pytest.approx(100.0 * mission.safety.max_speed_m_s)
    # the power found was the one in force: the caps were judged with it from then on
    assert any(10 * math.log10(w * 1e3) == pytest.approx(26.0) for _, w, _ in loop.caps.power_log[sysids[0]])
