"""The worker process: the flow search's placement and the channel fit as in-process, and a loop that keeps running."""

from __future__ import annotations

import asyncio
import pickle
import threading
import time
from typing import Any

import numpy as np
import pytest
from support.flight import flight_mission

from controller.flight.worker_process import WorkerProcess
from controller.optim.flow_search import FlowPlanner
from controller.optim.reuse_planner import make_planner

pytestmark = pytest.mark.timeout(120)


def _planner() -> tuple[FlowPlanner, np.ndarray]:
    m = flight_mission()
    planner = make_planner(m)
    assert isinstance(planner, FlowPlanner)
    return planner, np.asarray(m.uav_initial_m, dtype=float)


async def _with_ticker(job: Any) -> tuple[Any, float, int]:
    """``await job`` while a 5 ms ticker runs on the loop: (result, the ticker's longest gap s, ticks)."""
    gaps: list[float] = []
    done = asyncio.Event()

    async def tick() -> None:
        last = time.perf_counter()
        while not done.is_set():
            await asyncio.sleep(0.005)
            now = time.perf_counter()
            gaps.append(now - last)
            last = now

    ticker = asyncio.create_task(tick())
    try:
        out = await job
    finally:
        done.set()
        await ticker
    return out, max(gaps, default=0.0), len(gaps)


def test_the_worker_finds_what_the_planner_finds_in_process_and_the_target_is_adopted() -> None:
    reference, x = _planner()
    expected = reference.prepare(x)
    planner, _ = _planner()
    offload = WorkerProcess()

    async def main() -> Any:
        offload.start()
        try:
            return await offload.prepare(planner, x)
        finally:
            offload.close()

    target = asyncio.run(main())
    assert offload.fallback is None and offload.calls_in_process == 1
    np.testing.assert_allclose(target, expected, rtol=0, atol=1e-9)
    assert planner.last_search is not None and reference.last_search is not None
    assert planner.last_search.flow_bps == pytest.approx(reference.last_search.flow_bps, rel=1e-12)
    # adopted: the planner flies to it without searching again
    assert not planner.needs_search(x)
    assert planner.advance(x).events == ()


def test_the_event_loop_keeps_its_pace_while_a_search_holds_a_cpu_in_the_worker() -> None:
    planner, x = _planner()
    offload = WorkerProcess()
    # a second Python thread that wants the GIL, as the MAVSDK forwarder and an in-process mock do
    stop = threading.Event()
    spins = [0]

    def spin() -> None:
        while not stop.is_set():
            spins[0] += 1
            time.sleep(0.001)

    cpu_share = [1.0]  # this process's CPU seconds per wall second during the warm search
    other = threading.Thread(target=spin, daemon=True)
    other.start()

    async def main() -> tuple[Any, float, int]:
        offload.start()
        await asyncio.get_running_loop().run_in_executor(None, time.sleep, 0)  # the loop is up
        try:
            await offload.prepare(planner, x)  # the worker's imports: not what is timed
            planner._target = None  # search again, now with the worker warm
            cpu0, wall0 = time.process_time(), time.perf_counter()
            out = await _with_ticker(offload.prepare(planner, x))
            cpu_share[0] = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
            return out
        finally:
            offload.close()

    try:
        _, longest_gap_s, ticks = asyncio.run(main())
    finally:
        stop.set()
        other.join()
    assert offload.fallback is None and offload.calls_in_process == 2
    # the search is a second or more of CPU; in a thread it takes the loop's GIL for 5 ms slices
    assert ticks >= 50
    # a search that held the GIL stalled the loop for seconds (10 s in one CI run); the bound leaves
    # room for the OS scheduler on a loaded 2-core machine (0.108 s seen while three xdist workers,
    # their flights and a mypy run shared it), the CPU share below is the sharp test
    assert longest_gap_s < 0.5
    # the search's CPU is spent in the worker: in a thread this process would burn a core (share ~1)
    assert cpu_share[0] < 0.4, cpu_share


class _Unpicklable(FlowPlanner):
    def __reduce__(self) -> Any:
        raise pickle.PicklingError("this planner stays in its process")


def test_a_planner_that_does_not_pickle_is_searched_in_a_thread_and_says_why() -> None:
    m = flight_mission()
    planner = _Unpicklable(m)
    offload = WorkerProcess()

    async def main() -> Any:
        try:
            return await offload.prepare(planner, m.uav_initial_m)
        finally:
            offload.close()

    target = asyncio.run(main())
    assert offload.fallback is not None and "PicklingError" in offload.fallback
    assert offload.calls_in_process == 0
    assert planner.last_search is not None
    np.testing.assert_array_equal(target, planner.last_search.uav_m)


def test_the_channel_fit_in_the_worker_comes_back_fitted_as_in_process() -> None:
    from controller.flight.radio_estimation import _fit
    from controller.model.channel_estimate import ChannelEstimate

    m = flight_mission()
    si_m = np.asarray(m.interference.si_m, dtype=float).reshape(-1, 3)

    def estimate() -> ChannelEstimate:
        """Reports of every SI along a climb, the truth 2 dB worse than nominal (seeded noise)."""
        rng = np.random.default_rng(3)
        est = ChannelEstimate(m)
        x0 = np.asarray(m.uav_initial_m, dtype=float)[0]
        for k in range(40):
            here = x0 + np.array([0.0, 0.0, 2.0 * k])
            for j in range(si_m.shape[0]):
                d_m = float(np.linalg.norm(here - si_m[j]))
                gain_db = -(est.eta0_db + 2.0 + est.nominal[2] * 10.0 * np.log10(d_m)) + rng.normal(0.0, 0.5)
                est.add_si(j, 1, here, gain_db)
        return est

    local = estimate()
    local.fit()
    worker = WorkerProcess()

    async def main() -> tuple[ChannelEstimate, float]:
        try:
            return await worker.call(_fit, estimate())
        finally:
            worker.close()

    fitted, seconds = asyncio.run(main())
    assert worker.fallback is None and worker.calls_in_process == 1
    assert fitted.fitted and seconds > 0
    assert abs(fitted.eta_db - fitted.eta0_db) > 1.0  # the fit moved: the test compares a real fit
    np.testing.assert_allclose(fitted.theta, local.theta, rtol=1e-9, atol=1e-12)
    assert fitted.eta_db == pytest.approx(local.eta_db, abs=1e-9)


_CONTROLLER = """
import asyncio, os, sys
from controller.flight.worker_process import WorkerProcess

async def main():
    worker = WorkerProcess()
    print(await worker.call(os.getpid), flush=True)
    assert worker.fallback is None, worker.fallback
    os._exit(0)  # as `skyrelay run` ends after a signal: no close(), no atexit

asyncio.run(main())
"""


def test_the_worker_and_its_forkserver_end_with_a_controller_that_exits_without_closing_it() -> None:
    import os
    import subprocess
    import sys

    started = time.monotonic()
    proc = subprocess.run([sys.executable, "-c", _CONTROLLER], capture_output=True, text=True, timeout=90)
    # the run returns only when nothing holds the controller's stdout and stderr any more: the worker
    # and the forkserver (which inherit them) have exited too
    assert proc.returncode == 0, proc.stderr
    worker_pid = int(proc.stdout.split()[0])
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        try:
            os.kill(worker_pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        pytest.fail(f"the worker {worker_pid} outlived its controller by 10 s")
    assert time.monotonic() - started < 90
