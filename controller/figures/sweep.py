"""Run many independent planner runs (one per mission variant) on local processes or on Dask.

One job: turn a list of :class:`RunSpec` (a fully built mission plus the labels a figure groups
by) into a list of :class:`RunOutcome` (the numbers the figures plot), in the same order, with a
progress bar. Runs are independent, so they go to a ``ProcessPoolExecutor`` by default, or to an
existing Dask distributed scheduler when an address is given (its workers must have skyrelay
installed, as a ``LocalCluster`` started from this environment does).

Mission variants for the sweeps are built here from the base mission with
:func:`make_variant`: the SI layout seed (``controller.model.mission.si_layout`` with the layout box of
the mission file), the planner's mode and objective, the interference cap, the reading of the
reference loss eta, the UE altitude, the iteration cap and the min-power stage. Positions are in
the mission ENU frame, metres.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from controller.core.errors import InputError
from controller.core.files import MAX_MISSION_BYTES
from controller.core.toml_file import read_toml
from controller.model.mission import PLANE_MODES, Mission, si_layout
from controller.optim.reuse_planner import make_planner

__all__ = [
    "RunOutcome",
    "RunSpec",
    "SiLayout",
    "default_workers",
    "make_variant",
    "read_layout",
    "run_spec",
    "run_specs",
]


@dataclass(frozen=True)
class SiLayout:
    """The SI layout box of a mission file's ``[interference] layout`` (mission ENU, m)."""

    count: int
    x_range_m: tuple[float, float]
    y_range_m: tuple[float, float]
    altitude_m: float
    seed: int

    def positions_m(self, seed: int) -> NDArray[np.float64]:
        """The ``(count, 3)`` SI positions of one seeded layout (mission ENU, m)."""
        return si_layout(self.count, seed, self.x_range_m, self.y_range_m, self.altitude_m)


def read_layout(mission_path: str | Path) -> SiLayout:
    """Read the ``interference.layout`` table of a mission file (already validated by ``load_mission``).

    The figures average over seeded SI layouts, so the mission must describe its SIs by a layout
    box rather than by fixed ``si_m`` points.
    """
    path = Path(mission_path)
    data = read_toml(path, "mission file", MAX_MISSION_BYTES)
    lay = data.get("interference", {}).get("layout")
    if not isinstance(lay, dict):
        raise InputError(f"{path}: interference.layout", "<missing>",
                         "a layout table (the figures average over seeded SI layouts)")
    return SiLayout(count=int(lay["count"]), x_range_m=(float(lay["x_range_m"][0]), float(lay["x_range_m"][1])),
                    y_range_m=(float(lay["y_range_m"][0]), float(lay["y_range_m"][1])),
                    altitude_m=float(lay.get("altitude_m", 20.0)), seed=int(lay.get("seed", 0)))


def chain_initial_m(bs_m: NDArray[np.float64], ue_m: NDArray[np.float64], n_uav: int,
                    altitude_min_m: float) -> NDArray[np.float64]:
    """UAVs evenly spaced on the BS-UE segment (mission ENU, m), as ``missions/paper.toml`` places them.

    Altitudes below the safety box's floor (a ground UE) are raised to the floor.
    """
    frac = np.arange(1, n_uav + 1, dtype=float) / (n_uav + 1)
    pts = bs_m[None, :] + frac[:, None] * (ue_m - bs_m)[None, :]
    pts[:, 2] = np.maximum(pts[:, 2], altitude_min_m)
    return pts


def make_variant(base: Mission, layout: SiLayout, *, seed: int | None = None, mode: str | None = None,
                 i_th_dbm: float | None = None, reference_loss: str | None = None,
                 ue_altitude_m: float | None = None, max_iterations: int | None = None,
                 min_power_stage: bool | None = None, objective: str | None = None,
                 altitude_max_m: float | None = None) -> Mission:
    """A copy of ``base`` with the sweep parameters changed (``None`` keeps the base value).

    Parameters
    ----------
    seed:
        SI layout seed: the SIs move to ``layout.positions_m(seed)``.
    mode:
        Planner motion mode, one of ``3d, xy, xz, yz``.
    i_th_dbm:
        The cap at every SI, dBm; ``inf`` for none.
    reference_loss:
        ``"free_space"`` (eta = 20 log10(4 pi f_c / c), Table I as written) or ``"none"`` (eta = 0).
    ue_altitude_m:
        UE altitude in mission ENU metres (x, y kept). At 0 m the UE is a ground node (A2G links),
        above it is aerial; the UAVs start evenly spaced on the new BS-UE segment.
    altitude_max_m:
        Ceiling of the safety box, m (the UE-altitude sweep needs relays above 120 m).
    """
    m = base
    inter = m.interference
    if seed is not None:
        si = layout.positions_m(seed)
        inter = dataclasses.replace(inter, si_m=si,
                                    si_power_dbm=np.resize(np.asarray(inter.si_power_dbm, float), si.shape[0]),
                                    i_th_dbm=np.resize(np.asarray(inter.i_th_dbm, float), si.shape[0]))
    if i_th_dbm is not None:
        if math.isnan(i_th_dbm) or (math.isfinite(i_th_dbm) and i_th_dbm >= m.radio.p_max_dbm):
            raise InputError("i_th_dbm", i_th_dbm, f"a cap below radio.p_max_dbm ({m.radio.p_max_dbm:g}) or inf")
        inter = dataclasses.replace(inter, i_th_dbm=np.full(inter.count, float(i_th_dbm)))
    radio = m.radio
    if reference_loss is not None:
        if reference_loss not in ("free_space", "none"):
            raise InputError("reference_loss", reference_loss, 'one of "free_space", "none"')
        radio = dataclasses.replace(radio, reference_loss=reference_loss)
    planner = m.planner
    if mode is not None:
        if mode not in PLANE_MODES:
            raise InputError("mode", mode, "one of " + ", ".join(PLANE_MODES))
        planner = dataclasses.replace(planner, mode=mode)
    if max_iterations is not None:
        planner = dataclasses.replace(planner, max_iterations=int(max_iterations))
    if min_power_stage is not None:
        planner = dataclasses.replace(planner, min_power_stage=bool(min_power_stage))
    if objective is not None:
        planner = dataclasses.replace(planner, objective=objective)
    safety = m.safety
    if altitude_max_m is not None:
        safety = dataclasses.replace(safety, altitude_max_m=float(altitude_max_m))
    changes: dict[str, Any] = dict(interference=inter, radio=radio, planner=planner, safety=safety)
    if ue_altitude_m is not None:
        if not math.isfinite(ue_altitude_m) or ue_altitude_m < 0:
            raise InputError("ue_altitude_m", ue_altitude_m, "a finite altitude >= 0 m")
        ue = np.array([m.ue_m[0], m.ue_m[1], float(ue_altitude_m)])
        changes.update(ue_m=ue, ue_aerial=bool(ue_altitude_m > 0),
                       uav_initial_m=chain_initial_m(m.bs_m, ue, m.n_uav, safety.altitude_min_m))
    return m.replace(**changes)


@dataclass(frozen=True)
class RunSpec:
    """One planner run: the mission to optimize and the labels its figure groups by."""

    mission: Mission
    labels: dict[str, Any]
    seed: int
    keep_trajectory: bool = False


@dataclass
class RunOutcome:
    """The numbers one planner run contributes to the figures.

    ``flow_bps[t]`` is the max flow after iteration ``t`` (``flow_bps[0]`` the initial placement
    when the planner reports it as iteration 0). ``trajectory_m`` is ``(T, N, 3)`` mission ENU
    metres when the spec asked for it.
    """

    labels: dict[str, Any]
    seed: int
    flow_bps: NDArray[np.float64]
    final_flow_bps: float
    iterations: int
    total_power_w: float
    worst_margin_db: float
    wall_s: float
    trajectory_m: NDArray[np.float64] | None = None
    extra: dict[str, Any] = field(default_factory=dict)


def run_spec(spec: RunSpec) -> RunOutcome:
    """Run the planner to convergence on one mission variant (what a worker executes).

    Always under the paper's step rule (``planner.step_rule = "paper"``, one model iteration per
    iteration) and on its objective (``planner.objective = "flow"`` runs as ``"lambda2"``): the
    figures reproduce the paper's Algorithm 1, whose Fig. 2 counts its iterations;
    the default ``"lookahead"`` rule ends at the same placement in fewer flown iterations
    (docs/RESULTS.md, "Mission time").
    """
    mission = spec.mission
    if mission.planner.step_rule != "paper":
        mission = mission.replace(planner=dataclasses.replace(mission.planner, step_rule="paper"))
    if mission.planner.objective == "flow":
        # the figures reproduce the paper's lambda_2 ascent; the flow search is the default of sim and run
        mission = mission.replace(planner=dataclasses.replace(mission.planner, objective="lambda2"))
    t0 = time.perf_counter()
    results = make_planner(mission).run()
    wall = time.perf_counter() - t0
    if not results:
        raise RuntimeError(f"planner returned no iterations for {spec.labels}")
    last = results[-1]
    flows = np.array([float(r.max_flow_bps) for r in results])
    traj = np.stack([np.asarray(r.uav_positions_m, float) for r in results]) if spec.keep_trajectory else None
    return RunOutcome(labels=dict(spec.labels), seed=spec.seed, flow_bps=flows,
                      final_flow_bps=float(last.max_flow_bps), iterations=int(last.iteration),
                      total_power_w=float(np.sum(last.uav_power_w)), worst_margin_db=float(last.worst_margin_db),
                      wall_s=wall, trajectory_m=traj,
                      extra={"first_iteration": int(results[0].iteration)})


def default_workers() -> int:
    """Local worker processes: one per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _progress(total: int, desc: str, enabled: bool) -> Any:
    return tqdm(total=total, desc=desc, unit="run", disable=not enabled, file=sys.stderr, dynamic_ncols=True)


def run_specs(specs: Sequence[RunSpec], *, dask_address: str | None = None, workers: int | None = None,
              progress: bool = True, desc: str = "runs",
              worker: Callable[[RunSpec], RunOutcome] = run_spec) -> list[RunOutcome]:
    """Run every spec; return the outcomes in the order of ``specs``.

    Parameters
    ----------
    dask_address:
        Address of an existing Dask distributed scheduler (``tcp://host:8786``, or a
        ``LocalCluster``'s ``scheduler_address``). ``None`` runs on local processes.
    workers:
        Local processes (default: one per usable core). ``1`` runs in this process, which is
        what the tests use to keep things simple to debug.
    """
    specs = list(specs)
    if not specs:
        return []
    if dask_address is not None:
        return _run_dask(specs, dask_address, progress, desc, worker)
    n = workers or default_workers()
    out: list[RunOutcome | None] = [None] * len(specs)
    with _progress(len(specs), desc, progress) as bar:
        if n <= 1:
            for k, spec in enumerate(specs):
                out[k] = worker(spec)
                bar.update(1)
        else:
            with ProcessPoolExecutor(max_workers=n) as pool:
                futures = {pool.submit(worker, spec): k for k, spec in enumerate(specs)}
                for fut in as_completed(futures):
                    out[futures[fut]] = fut.result()
                    bar.update(1)
    return [o for o in out if o is not None]


def _run_dask(specs: list[RunSpec], address: str, progress: bool, desc: str,
              worker: Callable[[RunSpec], RunOutcome]) -> list[RunOutcome]:
    # only with a dask scheduler: distributed takes seconds to import
    from distributed import Client
    from distributed import as_completed as dask_as_completed

    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise InputError("--dask", address, f"the address of a running Dask scheduler ({exc})") from None
    try:
        futures = client.map(worker, specs, pure=False)
        index = {f.key: k for k, f in enumerate(futures)}
        out: list[RunOutcome | None] = [None] * len(specs)
        with _progress(len(specs), f"{desc} (dask)", progress) as bar:
            for fut in dask_as_completed(futures):
                out[index[fut.key]] = fut.result()
                bar.update(1)
        return [o for o in out if o is not None]
    finally:
        client.close()


def group_by(outcomes: Iterable[RunOutcome], *keys: str) -> dict[tuple[Any, ...], list[RunOutcome]]:
    """Outcomes grouped by the values of some labels, in first-seen order."""
    groups: dict[tuple[Any, ...], list[RunOutcome]] = {}
    for o in outcomes:
        groups.setdefault(tuple(o.labels[k] for k in keys), []).append(o)
    return groups
