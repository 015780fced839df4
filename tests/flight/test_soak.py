"""Soak: 16 vehicles, 10 simulated minutes, 20% packet loss, random vehicle restarts, then ``kill -9``.

A mock swarm of 16 ArduCopters runs in this process at a high speedup with 20% of the packets
dropped in both directions and random kill/revive faults (a vehicle falls silent for 40 to 100
simulated seconds, then comes back with its state kept, as a vehicle whose radio or companion
restarts). ``python -m controller run`` flies a generated 16-UAV mission against it in a subprocess
with an iteration cap it cannot reach, and is ended with SIGKILL after 10 simulated minutes.

Checks: no traceback on the controller's stderr and it was still flying when killed; its resident
memory stays flat once flying (see :data:`RSS_GROWTH_BOUND_MB`); every vehicle is accounted for (in
the last iteration's chain, or reported lost in the events after its last re-attachment); and the
JSON-lines flight log survives the ``kill -9``: every line before the last parses and
:func:`controller.record.flight_log.read_flight_log` reads it back up to the last finished iteration.

The mission's vehicle timings are wall seconds (the controller does not know the external
swarm's speedup), chosen so one control period is 2 simulated seconds at the swarm's speedup.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from controller.model.mission import load_mission
from controller.record.flight_log import read_flight_log
from sitl_mock.swarm import MockSwarm

REPO = Path(__file__).resolve().parents[2]
N = 16
SPEEDUP = 25.0
SIM_DURATION_S = 600.0
DROP = 0.2
#: the mission's ack timeout (wall s: acks are not scaled) and resends: one operation's retry budget
ACK_TIMEOUT_S = 0.5
RETRIES = 8
#: Wall-clock budget of the whole soak (the swarm's clock may slip behind wall * SPEEDUP on a busy
#: machine; the test then ends at this bound with fewer simulated minutes, and says so).
WALL_BUDGET_S = 60.0
#: Resident memory the controller may gain between the start of the flying phase and the kill.
#: Per wall second it handles ~16 x 30 messages x SPEEDUP / 1 s (about 10^4 messages): a leak of one
#: small object per message (~100 B) would add ~1 MB/s, 30+ MB over the soak. What it keeps on
#: purpose is small: the events list and iteration records (a few hundred, < 2 MB). 12 MB leaves
#: room for allocator noise (arena growth is a few MB) and still catches any per-message leak.
RSS_GROWTH_BOUND_MB = 12.0

pytestmark = pytest.mark.timeout(150)


def _mission_text(ports: list[int] | None) -> str:
    """The soak mission (mission ENU metres); without ports, without links (for the swarm's homes)."""
    xs = np.linspace(20.0, 180.0, N)
    initial = ", ".join(f"[{x:.1f}, 0.0, {16.0 + 0.5 * i:.1f}]" for i, x in enumerate(xs))
    links = ", ".join(f'{{ url = "udpout:127.0.0.1:{p}", sysid = {i + 1} }}' for i, p in enumerate(ports or []))
    wall_s = 1.0 / SPEEDUP  # one simulated second, in wall seconds
    return f"""\
[mission]
name = "soak-16"
origin = {{ lat_deg = 35.7275, lon_deg = -78.6960, alt_m = 100.0 }}

[nodes]
bs_m = [0.0, 0.0, 15.0]
ue_m = [200.0, 0.0, 25.0]

[interference]
si_power_dbm = 30.0
i_th_dbm = -30.0
layout = {{ count = 7, seed = 1, x_range_m = [0.0, 200.0], y_range_m = [-100.0, 100.0], altitude_m = 20.0 }}

[uavs]
initial_m = [{initial}]

[planner]
# the paper's ascent: the soak is about the links over ten simulated minutes, and the flow search at
# N = 16 takes about 10 s of wall time before the first leg (250 of the swarm's simulated seconds)
objective = "lambda2"
max_iterations = 100000
epsilon_bps = 0.0

[vehicles]
{f"links = [{links}]" if ports else ""}
control_period_s = {2.0 * wall_s:.4f}
heartbeat_timeout_s = {20.0 * wall_s:.4f}
ack_timeout_s = {ACK_TIMEOUT_S}
retries = {RETRIES}
arm_timeout_s = 20.0
loss_policy = "replan"
"""


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _phase_started(log: Path, phase: str) -> bool:
    try:
        text = log.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return False
    return f'"phase": "{phase}"' in text


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="RSS sampling reads /proc")
def test_soak_16_vehicles_lossy_restarts_then_kill_9(tmp_path: Path) -> None:
    rng = random.Random(16)
    mission = tmp_path / "soak.toml"
    mission.write_text(_mission_text(None), encoding="utf-8")
    # the swarm takes its geodetic origin and homes from the mission, as the embedded one does
    swarm = MockSwarm(mission=load_mission(mission), base_port=None, speedup=SPEEDUP, ekf_warmup_s=1.0, seed=16)
    swarm.start()
    mission.write_text(_mission_text(swarm.ports), encoding="utf-8")
    log = tmp_path / "flight.jsonl"
    stderr_path = tmp_path / "stderr.txt"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    with stderr_path.open("w") as stderr_file:
        proc = subprocess.Popen([sys.executable, "-m", "controller", "run", str(mission), "--log", str(log),
                                 "--out", str(tmp_path / "result.json")], cwd=tmp_path, env=env,
                                stdout=subprocess.DEVNULL, stderr=stderr_file)
    wall0 = time.monotonic()
    rss: list[tuple[float, float]] = []  # (sim_s, MB) while iterating
    killed: dict[int, float] = {}  # vehicle index -> simulated time it revives
    restarts = 0
    faults_on = False
    try:
        while swarm.clock.sim_s < SIM_DURATION_S and time.monotonic() - wall0 < WALL_BUDGET_S:
            assert proc.poll() is None, f"controller exited early ({proc.returncode}): " \
                                        f"{stderr_path.read_text()[-1500:]}"
            now = swarm.clock.sim_s
            if not faults_on and _phase_started(log, "iterate"):
                # loss and restarts once flying: arming and take-off with loss are covered elsewhere
                for i in range(N):
                    swarm.faults.set(i, drop_prob=DROP)
                faults_on = True
            if faults_on:
                m = _rss_mb(proc.pid)
                if m is not None:
                    rss.append((now, m))
                for i, until in list(killed.items()):
                    if now >= until:
                        swarm.faults.revive(i)
                        del killed[i]
                if len(killed) < 3 and rng.random() < 0.08:
                    i = rng.randrange(N)
                    if i not in killed:
                        swarm.faults.kill(i)
                        killed[i] = now + rng.uniform(40.0, 100.0)
                        restarts += 1
            time.sleep(0.1)
        sim_reached_s = swarm.clock.sim_s
        assert proc.poll() is None, f"controller exited early ({proc.returncode}): {stderr_path.read_text()[-1500:]}"
        killed_at_s = time.monotonic() - wall0  # wall seconds since the controller was started
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        swarm.stop()

    stderr = stderr_path.read_text(errors="replace")
    assert "Traceback" not in stderr, stderr[-3000:]
    assert proc.returncode == -signal.SIGKILL
    assert faults_on and restarts >= 3, (faults_on, restarts)
    print(f"soak: {sim_reached_s:.0f} simulated s in {time.monotonic() - wall0:.1f} wall s, "
          f"{restarts} restarts, RSS {rss[0][1]:.1f} -> {rss[-1][1]:.1f} MB over {len(rss)} samples")
    # the swarm's clock may slip on a loaded machine; insist on most of the 10 minutes
    assert sim_reached_s >= 0.6 * SIM_DURATION_S, sim_reached_s

    # the flight log after kill -9: every line but the last is whole JSON
    lines = log.read_text(encoding="utf-8").split("\n")
    complete = [ln for ln in lines[:-1] if ln.strip()]
    for k, line in enumerate(complete):
        assert isinstance(json.loads(line), dict), f"line {k + 1} is not a JSON object"
    records = read_flight_log(log)
    assert len(records) >= len(complete)
    iterations = [r for r in records if r["kind"] == "iteration"]
    # with 20% loss each way an iteration waits for 16 parameter round trips, a lost one costing an
    # ack timeout of ACK_TIMEOUT_S wall (at most RETRIES + 1 tries): 2 to 4 s of wall, 5 to 8 iterations in the
    # soak's 24 s (and fewer when a loaded machine adds its own delays). The controller must keep
    # iterating to the kill, not reach a count: no gap between iterations longer than two retry
    # budgets, nor from the last one to the kill (its log's clock starts after the imports, so
    # the kill, timed from the start of the process, is given 3 s more)
    ends = [float(r["wall_s"]) for r in iterations]
    budget_s = 2 * (RETRIES + 1) * ACK_TIMEOUT_S
    assert len(ends) >= 3, ends
    assert max(np.diff(ends), default=0.0) <= budget_s, ends
    assert killed_at_s - ends[-1] <= budget_s + 3.0, (ends, killed_at_s)
    assert [r["iteration"] for r in iterations] == list(range(1, len(iterations) + 1))

    # every vehicle accounted for. Replaying the log in order: vehicle_lost takes a vehicle out,
    # rejoined brings it back. An iteration record is written when the iteration ends, after the
    # events that happened during it, and lists the chain it flew: a vehicle lost during it is still
    # listed, but one lost before the previous record, and not rejoined since, must not be.
    state = dict.fromkeys(range(1, N + 1), "alive")
    at_previous_record = dict(state)
    rejoined_since: set[int] = set()
    last_chain = set(range(1, N + 1))
    lost_events = rejoined_events = 0
    for r in records:
        if r["kind"] == "event" and r.get("event") == "vehicle_lost":
            state[r["sysid"]] = "lost"
            lost_events += 1
        elif r["kind"] == "event" and r.get("event") == "rejoined":
            state[r["sysid"]] = "alive"
            rejoined_since.add(r["sysid"])
            rejoined_events += 1
        elif r["kind"] == "iteration":
            stale = [s for s in r["sysids"] if at_previous_record[s] == "lost" and s not in rejoined_since]
            assert not stale, f"iteration {r['iteration']} flies vehicles reported lost earlier: {stale}"
            at_previous_record, rejoined_since, last_chain = dict(state), set(), set(r["sysids"])
    assert lost_events >= 1 and rejoined_events >= 1, (lost_events, rejoined_events)
    for sysid, st in state.items():
        assert st == "lost" or sysid in last_chain or sysid in rejoined_since, \
            f"vehicle {sysid}: neither in the final chain nor reported lost"

    # memory: flat once flying (first 20% of the flying samples are the warm-up)
    mb = np.array([m for _, m in rss])
    assert len(mb) >= 20, len(mb)
    start = float(np.median(mb[len(mb) // 5: len(mb) // 5 + max(3, len(mb) // 10)]))
    end = float(np.median(mb[-max(3, len(mb) // 10):]))
    assert end - start < RSS_GROWTH_BOUND_MB, f"controller RSS grew {end - start:.1f} MB ({start:.1f} -> {end:.1f})"
