"""How much the rerun visual log slows the planner loop: iterations per second with and without it.

Runs Algorithm 1 on the paper mission (``missions/paper.toml``) to convergence, alternately without
a logger and with a :class:`controller.record.viz.RerunLogger` fed by ``planner.run(progress=...)``, in the
same process, ``--repeats`` times each, and prints one JSON line per logging setting:

    {"case": "rrd_file", "iterations": k, "ips_without": a, "ips_with": b, "slowdown_percent": s,
     "slowdown_percent_end_to_end": e, ...}

``slowdown_percent = 100 * (median loop time with / median time without - 1)``: the loop time
with logging covers ``planner.run`` with every ``log_iteration`` plus the flush of the last batch;
``slowdown_percent_end_to_end`` also counts opening the recording (the static scene) and closing
it (the file footer), which happen once, outside the control loop. Wall times depend on how busy
the machine is; ``cpu_overhead_percent_end_to_end`` (process CPU time, every thread counted) and
``logging_cpu_ms_per_iteration`` do not, and are the figures to quote from a shared machine. Cases:
``rrd_file`` (the default batched logger writing an .rrd, what ``--rrd`` does), ``memory``
(rerun's in-memory sink, no disk) and ``rrd_file_every_iteration`` (``flush_interval_s = 0``: one
``send_columns`` batch per iteration, the mission loop's situation, where the control period is
seconds rather than milliseconds). A tqdm bar of the pairs of runs on stderr, updated between timings.

Usage: ``python benchmarks/viz_overhead.py [--repeats 7] [--mission missions/paper.toml]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from controller.model.mission import load_mission
from controller.optim.planner import Planner
from controller.record.viz import RerunLogger

ROOT = Path(__file__).resolve().parents[1]


def _time_plain(mission: Any) -> tuple[float, float, int]:
    """(wall seconds, process CPU seconds, iterations) of one run without logging."""
    c0, t0 = time.process_time(), time.perf_counter()
    results = Planner(mission).run()
    return time.perf_counter() - t0, time.process_time() - c0, len(results)


def _time_logged(mission: Any, make_logger: Callable[[], RerunLogger]) -> tuple[float, float, float, int]:
    """(loop wall s, end-to-end wall s, end-to-end process CPU s, iterations) of one logged run.

    The loop time covers ``planner.run`` with every ``log_iteration`` and the flush of the last
    batch; end to end adds opening the recording (static scene) and closing it (file footer).
    Process CPU time counts every thread, rerun's encoder and file writer included, and does not
    depend on how busy the machine is, which the wall times do.
    """
    c0, t0 = time.process_time(), time.perf_counter()
    logger = make_logger()
    t1 = time.perf_counter()
    results = Planner(mission).run(progress=logger.log_iteration)
    logger.flush()
    t2 = time.perf_counter()
    logger.close()
    t3 = time.perf_counter()
    return t2 - t1, t3 - t0, time.process_time() - c0, len(results)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--mission", type=Path, default=ROOT / "missions" / "paper.toml")
    args = parser.parse_args()
    mission = load_mission(args.mission)
    tmp = Path(tempfile.mkdtemp(prefix="skyrelay-viz-bench-"))
    cases: dict[str, Callable[[], RerunLogger]] = {
        "rrd_file": lambda: RerunLogger(mission, rrd_path=tmp / "bench.rrd"),
        "memory": lambda: RerunLogger(mission, memory=True),
        "rrd_file_every_iteration": lambda: RerunLogger(mission, rrd_path=tmp / "bench_each.rrd",
                                                        flush_interval_s=0.0),
    }
    _time_plain(mission)  # warm caches and imports
    for make in cases.values():
        _time_logged(mission, make)
    bar = tqdm(total=len(cases) * args.repeats, desc="viz_overhead", unit="pair", file=sys.stderr, dynamic_ncols=True)
    for name, make in cases.items():
        plain, plain_cpu, loop, whole, whole_cpu = [], [], [], [], []
        n_it = 0
        for _ in range(args.repeats):
            # interleave, so drift in machine load affects both sides alike
            t, c, n_it = _time_plain(mission)
            plain.append(t)
            plain_cpu.append(c)
            tl, tw, cw, _ = _time_logged(mission, make)
            loop.append(tl)
            whole.append(tw)
            whole_cpu.append(cw)
            bar.update(1)   # between pairs: nothing of the bar's inside a timing
        tp, tl, tw = statistics.median(plain), statistics.median(loop), statistics.median(whole)
        cp, cw = statistics.median(plain_cpu), statistics.median(whole_cpu)
        print(json.dumps({"case": name, "iterations": n_it, "ips_without": round(n_it / tp, 1),
                          "ips_with": round(n_it / tl, 1), "slowdown_percent": round(100.0 * (tl / tp - 1.0), 2),
                          "slowdown_percent_end_to_end": round(100.0 * (tw / tp - 1.0), 2),
                          "cpu_overhead_percent_end_to_end": round(100.0 * (cw / cp - 1.0), 2),
                          "logging_cpu_ms_per_iteration": round(1e3 * (cw - cp) / n_it, 3),
                          "ms_per_iteration_without": round(1e3 * tp / n_it, 3),
                          "ms_per_iteration_with": round(1e3 * tl / n_it, 3)}), flush=True)
    bar.close()


if __name__ == "__main__":
    main()
