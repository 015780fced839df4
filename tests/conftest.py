"""The suite's tiers and shared fixtures.

A test's tier is its folder: ``tests/unit`` (no sockets, no subprocess), ``tests/integration`` (UDP,
subprocesses, MAVProxy and MAVSDK against the mock) and ``tests/flight`` (whole flights). The folder
gives the marker (``-m unit``), and a test outside the three folders is a collection error, so no
test escapes the tiers. The suite runs on pytest-xdist workers (``-n auto``: :data:`WORKERS`, or
none for the unit tier alone). Under ``--dist loadgroup`` each integration file's tests run on one
worker in file order (module fixtures built once, module-level generators drawn in order), and the
flights are dealt test by test into ``SKYRELAY_FLIGHT_WORKERS`` groups (default :data:`WORKERS`).
A flight spends much of its wall time waiting on the mock's scaled clock, so six at once fit
two cores (measured in docs/ARCHITECTURE.md, "Tests"); the controller's CPU-heavy work runs in its
own worker process (:mod:`controller.flight.worker_process`), off the event loop that the timing
depends on.
"""

from __future__ import annotations

import itertools
import os
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from support.missions import BASE, PAPER, mission_file

from controller.model.mission import Mission, load_mission
from sitl_mock import MockSwarm

TESTS = Path(__file__).resolve().parent
TIERS = ("unit", "integration", "flight")
#: pytest-xdist workers for ``-n auto`` (``PYTEST_XDIST_AUTO_NUM_WORKERS`` overrides)
WORKERS = 6
FLIGHT_GROUPS = max(1, int(os.environ.get("SKYRELAY_FLIGHT_WORKERS", str(WORKERS))))
_flights = itertools.count()
#: reruns of a failed flight test (pytest-rerunfailures); 0 makes every flight strict
FLIGHT_RERUNS = int(os.environ.get("SKYRELAY_FLIGHT_RERUNS", "1"))


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto`` (the default, ``addopts``): :data:`WORKERS`, or none when only tests/unit is asked for.

    One process collects and runs the unit tier faster than two that each collect all of it;
    ``PYTEST_XDIST_AUTO_NUM_WORKERS`` still decides when set.
    """
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return int(os.environ["PYTEST_XDIST_AUTO_NUM_WORKERS"])
    unit = TESTS / "unit"
    paths = [Path(str(a).split("::")[0]).resolve() for a in config.args] or [TESTS]
    return 0 if all(p == unit or unit in p.parents for p in paths) else WORKERS


def pytest_configure(config: pytest.Config) -> None:
    """In the main process, before xdist starts its workers: the numba kernels compiled into their disk
    cache once, which every worker and its forkserver then load.

    In a fresh clone that is 20 s of one core, so it runs on two: the radio model's kernels (the
    longest, imported by most of the rest) in a child process while this one compiles those that do
    not import them (the stage-2 interior point, the mock's physics and ground truth).
    """
    if hasattr(config, "workerinput"):
        return
    child = subprocess.Popen([sys.executable, "-c", "import controller.model.link_kernels"])
    import controller.optim.chain_ipm
    import sitl_mock.kinematics
    import sitl_mock.truth_kernels  # noqa: F401
    child.wait()
    import controller.optim.flow_search  # noqa: F401 - imports every other numba kernel


def pytest_itemcollected(item: pytest.Item) -> None:
    """Mark every test with its folder's tier; one xdist group per file, and one for every flight.

    (At collection, so that every later hook sees them; xdist reads the groups once collection ends.)
    """
    parts = item.path.resolve().relative_to(TESTS).parts
    tier = parts[0] if len(parts) > 1 else None
    if tier not in TIERS:
        raise pytest.UsageError(f"{item.nodeid}: a test belongs in tests/unit, tests/integration or tests/flight")
    item.add_marker(getattr(pytest.mark, tier))
    if tier == "flight":
        # a whole flight runs on the mock's scaled clock (SPEEDUP vehicle seconds per wall second), and
        # on the 2-core machine one scheduler stall can cost it a parameter answer or a heartbeat
        # (seen on MAVSDK flights, each of which passes alone): one rerun, named in the summary by
        # -raR (-ra alone only counts it)
        item.add_marker(pytest.mark.flaky(reruns=FLIGHT_RERUNS))
        group = "flight" if FLIGHT_GROUPS == 1 else f"flight-{next(_flights) % FLIGHT_GROUPS}"
    else:
        group = "/".join(parts)
    item.add_marker(pytest.mark.xdist_group(group))


@pytest.fixture(autouse=True)
def _unit_tests_stay_in_process(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> None:
    """In tests/unit, an IP socket's bind, connect or send and a subprocess fail the test (the tier's rule).

    Local socket pairs (asyncio's self-pipe) stay allowed.
    """
    if request.node.get_closest_marker("unit") is None:
        return

    def refuse(what: str) -> AssertionError:
        return AssertionError(f"{what} in a unit test: a test that needs it belongs in tests/integration")

    def popen(self: subprocess.Popen[Any], args: Any, *a: Any, **k: Any) -> None:
        raise refuse(f"subprocess {args!r}")

    def guard(name: str) -> Callable[..., Any]:
        original = getattr(socket.socket, name)

        def guarded(self: socket.socket, *a: Any, **k: Any) -> Any:
            if self.family in (socket.AF_INET, socket.AF_INET6):
                raise refuse(f"socket.{name}{a!r}")
            return original(self, *a, **k)

        return guarded

    monkeypatch.setattr(subprocess.Popen, "__init__", popen)
    for name in ("bind", "connect", "connect_ex", "sendto"):
        monkeypatch.setattr(socket.socket, name, guard(name))


@pytest.fixture
def free_udp_port() -> int:
    """A loopback UDP port nobody listened on a moment ago (for a link that must stay silent)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def mock_swarm() -> Iterator[Callable[..., MockSwarm]]:
    """Start mock swarms on ephemeral loopback ports: ``mock_swarm(mission=m, speedup=10.0, ...)`` takes
    :class:`sitl_mock.MockSwarm`'s arguments; every swarm started is stopped after the test."""
    started: list[MockSwarm] = []

    def start(**kwargs: Any) -> MockSwarm:
        swarm = MockSwarm(base_port=None, **kwargs).start()
        started.append(swarm)
        return swarm

    yield start
    for swarm in reversed(started):
        swarm.stop()


@pytest.fixture
def paper_mission() -> Mission:
    """The paper's scenario, missions/paper.toml (8 UAVs, 7 SIs)."""
    return load_mission(PAPER)


@pytest.fixture
def base_mission_file(tmp_path: Path) -> Callable[..., Path]:
    """Write :data:`support.missions.BASE` with one textual edit into the test's tmp dir:
    ``base_mission_file(old, new)`` (the edit must apply) or ``base_mission_file(text=...)``; returns
    the file's path."""

    def write(old: str | None = None, new: str = "", text: str | None = None) -> Path:
        return tmp_path / mission_file(tmp_path, old, new, BASE if text is None else text)

    return write
