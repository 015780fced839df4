"""A safety pilot's MAVProxy on the same mock vehicles while skyrelay flies (``vehicles.allowed_gcs``).

MAVProxy 1.8.75 (the real program in a subprocess, one ``--master`` per vehicle port, its own
``--source-system``) is connected to every vehicle of a mock swarm and heartbeating before the
controller starts, as a pilot's station is on the field:

- with its system id in ``vehicles.allowed_gcs`` the flight completes with every vehicle, the
  station recorded as ``known_gcs`` and never as ``other_gcs`` (on both backends, pymavlink and MAVSDK);
- with an id the mission does not know, ``other_gcs = "refuse"`` (the default) refuses the swarm
  before any mode change or arming, one line naming the station (parameters: see the test), on both
  backends;
- the pilot's mode change (MAVProxy's ``mode LOITER`` on one vehicle) still takes that vehicle out of
  the chain, as it does without the key, and the flight goes on with the others.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from controller.flight.embedded import swarm_links
from controller.flight.mission_loop import MissionLoop
from controller.links.base import MissionAbort, make_backend
from controller.model.mission import Mission, load_mission
from sitl_mock.swarm import MockSwarm

try:
    import MAVProxy  # noqa: F401
except ImportError as exc:  # pragma: no cover - the test extra installs MAVProxy
    pytest.skip(f"MAVProxy is not installed ({exc}); pip install '.[test]'", allow_module_level=True)

pytestmark = pytest.mark.timeout(240)

ROOT = Path(__file__).resolve().parents[2]
SPEEDUP = 5.0
PILOT_SYSID = 200
#: MAVProxy heartbeats once a wall second; the listen window (vehicle seconds) must span two of them.
LISTEN_S = 2.5 * SPEEDUP


def _mission(tmp_path: Path, allowed: str) -> Mission:
    text = (ROOT / "missions" / "field_enu.toml").read_text()
    text = text.replace("max_iterations = 40", "max_iterations = 3").replace('end_action = "land"',
                                                                              'end_action = "hold"')
    text = text.replace("[vehicles]\n", f"[vehicles]\nallowed_gcs = {allowed}\nother_gcs_listen_s = {LISTEN_S}\n")
    path = tmp_path / "mission.toml"
    path.write_text(text)
    return load_mission(path)


class Pilot:
    """``mavproxy.py`` on every vehicle port with its own system id; console lines read back."""

    def __init__(self, ports: list[int], sysid: int, workdir: Path) -> None:
        script = next((d / "mavproxy.py" for d in [Path(sys.executable).parent,
                                                  *map(Path, os.environ.get("PATH", "").split(os.pathsep))]
                       if (d / "mavproxy.py").is_file()), None)
        assert script is not None, "MAVProxy is installed but its mavproxy.py script is not on the PATH"
        masters = [f"--master=udpout:127.0.0.1:{p}" for p in ports]
        self.proc = subprocess.Popen(
            [sys.executable, str(script), *masters, f"--source-system={sysid}", "--no-state",
             "--default-modules=mode,cmdlong"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
            cwd=workdir, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put(line.rstrip())

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout_s: float = 30.0) -> str:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.2)
            except queue.Empty:
                continue
            if rx.search(line):
                return line
        pytest.fail(f"MAVProxy never printed {pattern!r}")

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _params(vehicle: Any) -> dict[str, float]:
    return {spec.name: value for _, spec, value in vehicle.params.items()}


def _with_pilot(mission: Mission, tmp_path: Path, scenario: Any, backend_name: str = "pymavlink"
                ) -> tuple[Any, MockSwarm]:
    swarm = MockSwarm(mission=mission, base_port=None, speedup=SPEEDUP, ekf_warmup_s=0.5).start()
    pilot = Pilot(list(swarm.ports), PILOT_SYSID, tmp_path)
    try:
        pilot.expect(r"Detected vehicle \d+:1")  # connected and heartbeating before the controller starts
        backend = make_backend(backend_name, mission.origin, ack_timeout_s=0.3, retries=5,
                               gcs_heartbeat_period_s=0.2)
        loop = MissionLoop(mission, backend, swarm_links(swarm, mission.uav_sysids), time_scale=SPEEDUP)
        return asyncio.run(scenario(loop, pilot, swarm)), swarm
    finally:
        pilot.close()
        swarm.stop()


@pytest.mark.parametrize("backend_name", ["pymavlink", "mavsdk"])
def test_a_flight_with_an_allowed_mavproxy_station_completes(tmp_path: Path, backend_name: str) -> None:
    mission = _mission(tmp_path, f"[[{PILOT_SYSID}, 230]]")  # MAVProxy's default component id

    async def scenario(loop: MissionLoop, pilot: Pilot, swarm: MockSwarm) -> tuple[dict[str, Any], MissionLoop]:
        return await loop.run(), loop

    (result, loop), _ = _with_pilot(mission, tmp_path, scenario, backend_name)
    assert result["iterations_flown"] >= 1 and sorted(result["sysids"]) == sorted(mission.uav_sysids)
    assert not result["lost_sysids"]
    kinds = [e["kind"] for e in loop.events]
    assert "other_gcs" not in kinds and "refused_controlled" not in kinds
    known = [e for e in loop.events if e["kind"] == "known_gcs"]
    assert known and {(e["other_sysid"], e["other_compid"]) for e in known} == {(PILOT_SYSID, 230)}


@pytest.mark.parametrize("backend_name", ["pymavlink", "mavsdk"])
def test_an_unknown_station_is_refused_before_anything_is_written(tmp_path: Path, backend_name: str) -> None:
    # the mission knows a station, but not this one (another system id; and a component of the same id
    # that is not MAVProxy's would not match either)
    mission = _mission(tmp_path, f"[{PILOT_SYSID + 1}, [{PILOT_SYSID}, 190]]")

    before: list[dict[str, float]] = []

    async def scenario(loop: MissionLoop, pilot: Pilot, swarm: MockSwarm) -> tuple[str, MissionLoop]:
        before.extend(_params(v) for v in swarm.vehicles)
        with pytest.raises(MissionAbort) as info:
            await loop.run()
        return str(info.value), loop

    (line, loop), swarm = _with_pilot(mission, tmp_path, scenario, backend_name)
    assert f"another ground station (system id {PILOT_SYSID})" in line and "\n" not in line
    phases = [e.get("phase") for e in loop.events if e["kind"] == "phase"]
    assert "guided" not in phases and "arm_and_takeoff" not in phases and "adopt" not in phases
    assert not any(v.armed for v in swarm.vehicles)
    # Parameters: nothing written at all (under other_gcs = "refuse" the listen window comes first)
    for v, old in zip(swarm.vehicles, before, strict=True):
        changed = {k: x for k, x in _params(v).items() if x != old[k]}
        assert not changed, changed
    assert all(v.mode == 0 for v in swarm.vehicles)  # STABILIZE, as they started


def test_the_pilots_mode_change_still_takes_a_vehicle_out_of_the_chain(tmp_path: Path) -> None:
    mission = _mission(tmp_path, f"[{PILOT_SYSID}]").replace(
        planner=dataclasses.replace(load_mission(ROOT / "missions" / "field_enu.toml").planner, max_iterations=5))

    async def scenario(loop: MissionLoop, pilot: Pilot, swarm: MockSwarm) -> tuple[dict[str, Any], MissionLoop]:
        flight = asyncio.create_task(loop.run())
        while not loop.iterations and not flight.done():
            await asyncio.sleep(0.05)
        pilot.send("mode LOITER")  # MAVProxy's first master: vehicle 1, the BS end of the chain
        return await flight, loop

    (result, loop), swarm = _with_pilot(mission, tmp_path, scenario)
    left = [e for e in loop.events if e["kind"] == "left_chain"]
    assert [(e["sysid"], e["mode"]) for e in left] == [(1, "LOITER")]
    assert swarm.vehicles[0].mode == 5 and swarm.vehicles[0].armed  # LOITER, still flying: the pilot has it
    assert result["iterations_flown"] > len([r for r in loop.iterations if 1 not in r.sysids]) >= 1
    assert [e for e in loop.events if e["kind"] == "known_gcs"] and "other_gcs" not in [e["kind"] for e in loop.events]
