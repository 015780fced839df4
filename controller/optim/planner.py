"""Algorithm 1 of the paper: alternate a trajectory step and the power allocation until the flow settles.

One job: from UAV positions (mission ENU metres, chain order) and powers (W), compute the next
targets and powers, and report the iteration (:class:`IterationResult`). ``skyrelay sim`` runs the
loop on the model alone; the mission loop calls :meth:`Planner.step` once per control period with
the measured positions.

One iteration (:meth:`Planner.step`)
------------------------------------
1. **Trajectory step.** The objective is ``lambda_2`` of the node-weighted Laplacian
   (``planner.objective = "lambda2"``, the paper) or a smooth minimum of the chain hop rates
   (``"softmin"``, beyond the paper: ``-T log sum_k exp(-a_k / T)`` with
   ``T = planner.softmin_temperature_bps``), both with exact gradients (:mod:`controller.model.spectral`).
   In a plane mode (``xy``, ``xz``, ``yz``) the third coordinate's gradient is zeroed.
   **Held powers.** Under TDMA the max-min optimum is not unique (UAVs off the bottleneck may sit
   anywhere below their caps), so which optimum the step holds fixed is a choice
   (``Planner(mission, hold_powers=...)``). Measured final max flow (bit/s, ``Planner.run`` with the
   paper mission's settings; ``python benchmarks/planner.py --hold``), for holding (a) the caps,
   i.e. the componentwise-largest max-min optimum, (b) the OSQP stage-1 result, (c) the
   transmitted stage-2 (least total power) result:

   ==============  =======  ======  ======  ======  ======  ======  ======
   SI layout       paper    2       3       4       5       6       mean
   ==============  =======  ======  ======  ======  ======  ======  ======
   initial         1005.5   3070.9  556.8   348.7   1678.2  2921.6
   (a) caps        4786.3   4767.4  2582.2  2940.3  6167.4  5046.3  4381.6
   (b) stage 1     4646.1   4101.7  2067.9  820.1   2551.5  5036.1  3203.9
   (c) stage 2     976.9    1635.8  654.8   445.5   2264.1  1754.4  1288.6
   ==============  =======  ======  ======  ======  ======  ======  ======

   The caps win on every layout, so they are the default (``hold_powers = "caps"``, what
   :meth:`run` and the mission loop pass). Stage 2 levels every hop at the bottleneck rate, which
   hides from the gradient which hops have room (on the paper layout the flow drifts *down*);
   the stage-1 result depends on where OSQP's warm start left the non-bottleneck UAVs, so it
   hides part of the same information.
2. **Step rule.** The paper's fixed step ``x += dt * grad`` does not survive gradients whose scale
   changes by orders of magnitude (largest UAV gradient: 0.13 to 13 per metre along the paper run,
   64 for the softmin objective, 0.006 for the normalized Laplacian at the same placement), so no
   single ``dt`` is both safe and useful. Instead the direction is the gradient scaled so the
   fastest UAV moves ``L`` metres (``delta = L g / max_i |g_i|``: every UAV moves at most ``L``,
   the ascent direction is kept), starting with ``L = planner.max_step_m``. The candidate is
   projected onto the safety box (:func:`controller.optim.safety.project`: altitude, geofence,
   separation, also from the BS and UE; in a plane mode the separation push stays in the plane)
   and accepted if the objective at the held powers does not decrease; otherwise ``L`` is halved,
   at most :data:`MAX_BACKTRACKS` times, after which the UAVs stay where they are.
3. **Power** (:mod:`controller.optim.power`) at the new positions. Stage 1, the max-min allocation under
   ``P_i <= p_cap_w[i] = min(P_max, min_m I_th_m / |h_im|^2)`` (``eqn:unin_pow_opt_2`` / ``_3``),
   by ``PowerAllocator.max_min`` (OSQP sequential convex steps), warm-started from the previous
   iteration's stage-1 powers clipped to the new caps. Its value is cross-checked against the TDMA
   closed form (every UAV at its cap, ``max_min.max_min_closed_form``): a relative miss above
   :data:`STAGE1_RTOL` is a solver failure, counted in :attr:`Planner.stage1_mismatches` and
   reported as an event, and the closed form is used for that iteration (the tests and
   ``benchmarks/planner.py`` require zero such events; there are none along the paper run). Then,
   if ``planner.min_power_stage``, ``PowerAllocator.min_power`` picks the least-total-power
   allocation keeping every hop at ``R* (1 - power.MIN_POWER_RATE_SLACK)``, restarting from the
   previous iteration's stage-2 solution. If that stage misses its target, the stage-1
   allocation is kept and an event says so. On the mesh topology every UAV transmits at its cap:
   each link rate is non-decreasing in every power under TDMA, so the caps maximize the mesh max
   flow, while both stages protect only the chain hops, and the links they let go carry mesh
   flow. Stage 1 still runs there for its cross-check.
4. **Max flow** BS -> UE (:mod:`controller.model.maxflow`) at the new positions and transmitted powers.

Stopping (:meth:`Planner.run`): the paper stops when ``|R(t-1) - R(t-2)| <= epsilon``, starting from
the dummies ``R(-1) = -inf, R(0) = 0``. Here ``R(0)`` is the initial placement's real flow (with its
optimal powers), and because that test fires as soon as the flow stalls for a single iteration
(an accepted step that moves UAVs away from the bottleneck hop can leave ``R`` unchanged while the
objective still rises), the test must hold on two consecutive iterations, unless the step was
rejected outright (nothing moved, so every later iteration would repeat it) which stops at once.
``planner.max_iterations`` caps the loop.

The UAV count may change between calls (a vehicle lost mid-mission: the mission loop passes the
survivors in chain order); per-N structures (topology, exponents, fading draws) are cached by
:class:`controller.model.radio.RadioModel` and rebuilt on the first call with a new N.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.errors import InputError
from controller.core.units import w_to_dbm
from controller.model import maxflow
from controller.model.mission import Mission
from controller.model.radio import LinkState, RadioModel
from controller.model.spectral import ObjectiveValue, lambda2_objective, softmin_objective
from controller.optim import power
from controller.optim.chain_rates import chain_hop_rates_bps
from controller.optim.least_power import FEAS_RTOL
from controller.optim.safety import project

__all__ = [
    "HOLD_POWERS",
    "MAX_BACKTRACKS",
    "STAGE1_RTOL",
    "IterationResult",
    "Planner",
    "json_array",
    "json_float",
    "max_flow_bps",
]

#: Halvings of the step length before a trajectory step is rejected (5 m / 2^12 is about 1 mm).
MAX_BACKTRACKS = 12

#: Largest relative miss of the OSQP max-min value against the TDMA closed form that is not a bug.
STAGE1_RTOL = 1.0e-6

#: Which powers :meth:`Planner.run` holds fixed during the trajectory step (see the module docstring).
HOLD_POWERS = ("caps", "max_min", "min_power")

_PLANE_FROZEN_AXIS = {"3d": None, "xy": 2, "xz": 1, "yz": 0}


def json_float(x: float) -> float | None:
    """JSON has no inf or NaN: those become ``null``."""
    x = float(x)
    return x if math.isfinite(x) else None


def json_array(a: NDArray[np.float64]) -> Any:
    """Nested lists of floats with ``inf``/``NaN`` as ``null``."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim == 0:
        return json_float(float(arr))
    return [json_array(x) for x in arr]


def max_flow_bps(state: LinkState) -> float:
    """BS -> UE max flow (bit/s) of a link state: the minimum chain hop on the line, Dinic on the mesh."""
    topo = state.topology
    if topo.kind == "line":
        return float(maxflow.line_max_flow(state.chain_rates_bps).flow_bps)
    n = topo.n_nodes
    cap = np.zeros((n, n))
    i, j = topo.edges[:, 0], topo.edges[:, 1]
    cap[i, j] = state.rates_bps
    cap[j, i] = state.rates_bps
    return float(maxflow.mesh_max_flow(cap, source=0, sink=n - 1).flow_bps)


@dataclass(frozen=True)
class _Allocation:
    """The power stage's outputs at one placement (W, bit/s)."""

    p_w: NDArray[np.float64]
    p_cap_w: NDArray[np.float64]
    maxmin_total_w: float
    maxmin_p_w: NDArray[np.float64]
    max_min_rate_bps: float
    stage1_rel_error: float
    osqp_iterations: int
    ipm_iterations: int


@dataclass(frozen=True)
class IterationResult:
    """One iteration of Algorithm 1 (positions mission ENU m, powers W unless ``_dbm``).

    Attributes
    ----------
    iteration:
        0 for the evaluation of a placement without a step (the initial placement), then 1, 2, ...
    uav_positions_m:
        ``(N, 3)`` new UAV targets in chain order, mission ENU m.
    uav_power_w, uav_power_dbm:
        ``(N,)`` new UAV transmit powers.
    max_flow_bps:
        BS -> UE max flow at the new positions and powers, bit/s.
    lambda2:
        ``lambda_2`` of the mission's Laplacian variant at the new positions and the caps
        ``p_cap_w`` (the powers the next trajectory step holds fixed by default).
    objective:
        The planner objective (``lambda2`` or the softmin of hop rates) at the same point.
    hop_rates_bps:
        ``(N+1,)`` chain hop rates ``k -> k+1`` at the transmitted powers ``uav_power_w``, bit/s.
    interference_w:
        ``(N, M)`` interference each UAV puts into each SI, W.
    worst_margin_db:
        ``min_m 10 log10(I_th_m / max_i interference_im)``; ``inf`` without caps or SIs.
    p_cap_w:
        ``(N,)`` per-UAV power caps ``min(P_max, min_m I_th_m / |h_im|^2)``, W; under TDMA also the
        componentwise-largest max-min optimal allocation (max_min.max_min_closed_form).
    maxmin_total_power_w:
        Total UAV power of the max-min allocation (``maxmin_power_w``) before the min-power stage, W.
    step_m:
        Largest UAV displacement of this iteration's trajectory step, m.
    backtracks:
        Step halvings used by the acceptance test.
    events:
        Human-readable notes (rejected steps, separation pushes, ...).
    maxmin_power_w:
        ``(N,)`` the OSQP max-min (stage 1) allocation, W; non-bottleneck UAVs may sit below their caps.
    max_min_rate_bps:
        The max-min value R* (bit/s) of stage 1 at the new positions.
    stage1_rel_error:
        ``|R*_closed_form - R*_OSQP| / R*_closed_form``; above :data:`STAGE1_RTOL` it is a solver
        failure (an event says so and the closed form is used).
    power_osqp_iterations:
        OSQP ADMM iterations of both power stages in this iteration.
    power_ipm_iterations:
        Interior-point iterations of the min-power stage (0 when it is off).
    """

    iteration: int
    uav_positions_m: NDArray[np.float64]
    uav_power_w: NDArray[np.float64]
    uav_power_dbm: NDArray[np.float64]
    max_flow_bps: float
    lambda2: float
    objective: float
    hop_rates_bps: NDArray[np.float64]
    interference_w: NDArray[np.float64]
    worst_margin_db: float
    p_cap_w: NDArray[np.float64]
    maxmin_total_power_w: float
    step_m: float
    backtracks: int
    events: tuple[str, ...] = field(default_factory=tuple)
    maxmin_power_w: NDArray[np.float64] | None = None
    max_min_rate_bps: float = math.nan
    stage1_rel_error: float = math.nan
    power_osqp_iterations: int = 0
    power_ipm_iterations: int = 0

    @property
    def total_power_w(self) -> float:
        """Total UAV transmit power, W."""
        return float(np.sum(self.uav_power_w))

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (lists; ``inf`` -> ``null``), the ``history`` entry shape of ``skyrelay sim``."""
        with np.errstate(divide="ignore"):
            interference_dbm = np.asarray(w_to_dbm(self.interference_w))
        return {
            "iteration": int(self.iteration),
            "max_flow_bps": json_float(self.max_flow_bps),
            "lambda2": json_float(self.lambda2),
            "objective": json_float(self.objective),
            "uav_positions_m": json_array(self.uav_positions_m),
            "uav_power_dbm": json_array(self.uav_power_dbm),
            "hop_rates_bps": json_array(self.hop_rates_bps),
            "interference_dbm": json_array(interference_dbm),
            "worst_margin_db": json_float(self.worst_margin_db),
            "p_cap_dbm": json_array(np.asarray(w_to_dbm(self.p_cap_w))),
            "total_power_w": json_float(self.total_power_w),
            "maxmin_total_power_w": json_float(self.maxmin_total_power_w),
            "maxmin_power_dbm": None if self.maxmin_power_w is None else json_array(
                np.asarray(w_to_dbm(self.maxmin_power_w))),
            "max_min_rate_bps": json_float(self.max_min_rate_bps),
            "stage1_rel_error": json_float(self.stage1_rel_error),
            "power_osqp_iterations": int(self.power_osqp_iterations),
            "power_ipm_iterations": int(self.power_ipm_iterations),
            "step_m": json_float(self.step_m),
            "backtracks": int(self.backtracks),
            "events": list(self.events),
        }


class Planner:
    """Algorithm 1 for one mission (see the module docstring).

    Parameters
    ----------
    mission:
        The validated mission; its ``planner``, ``graph`` and ``safety`` sections steer the loop.
    hold_powers:
        Which powers :meth:`run` holds fixed during each trajectory step: ``"caps"`` (default, the
        componentwise-largest max-min optimum), ``"max_min"`` (the OSQP stage-1 result) or
        ``"min_power"`` (the transmitted stage-2 result). The module docstring gives the measurement
        behind the default; the others exist to repeat it (``benchmarks/planner.py --hold``).

    Attributes
    ----------
    stage1_mismatches:
        Power allocations so far whose OSQP max-min value missed the closed form by more than
        :data:`STAGE1_RTOL` (relative); zero unless the solver fails.
    """

    def __init__(self, mission: Mission, hold_powers: str = "caps") -> None:
        if hold_powers not in HOLD_POWERS:
            raise InputError("hold_powers", hold_powers, f"one of {', '.join(HOLD_POWERS)}")
        self.hold_powers = hold_powers
        self.stage1_mismatches = 0
        self.mission = mission
        self.config = mission.planner
        self.graph = mission.graph
        self.box = mission.safety
        self.model = RadioModel(mission)
        self.fixed_m = np.vstack([mission.bs_m, mission.ue_m])
        self.i_th_w = np.asarray(mission.interference.i_th_w, dtype=float)
        self.p_min_w = float(mission.radio.p_min_w)
        self._frozen_axis = _PLANE_FROZEN_AXIS[self.config.mode]
        self._iteration = 0
        #: Whether the last :meth:`run` stopped by the convergence test (not the iteration cap).
        self.converged = False
        # one allocator serves every chain length (it caches its OSQP problems per N)
        self._power = power.PowerAllocator(mission.n_uav, self.model.bandwidth_hz)

    # ------------------------------------------------------------------ pieces
    def objective(self, uav_m: NDArray[np.float64], p_w: NDArray[np.float64], *, gradient: bool,
                  state: LinkState | None = None) -> ObjectiveValue:
        """The planner objective (and its exact gradient) at ``uav_m`` (mission ENU m) and ``p_w`` (W)."""
        if self.config.objective == "softmin":
            return softmin_objective(self.model, uav_m, p_w, self.graph, self.config.softmin_temperature_bps,
                                     gradient=gradient, state=state)
        return lambda2_objective(self.model, uav_m, p_w, self.graph, gradient=gradient, state=state)

    def _allocate(self, state: LinkState, events: list[str]) -> _Allocation:
        """Stage 1 by OSQP (cross-checked against the TDMA closed form), then stage 2 if enabled."""
        caps = self.model.power_caps_w(state)
        solver = self._power
        bs_w, ue_w = self.model.bs_power_w, self.model.ue_power_w
        args = (state.chain_coef_fwd, state.chain_coef_bwd, bs_w, ue_w, self.p_min_w, caps)
        # Stage 1: OSQP sequential convex steps, warm-started by the allocator from the previous
        # iteration's stage-1 log powers clipped to the new caps (the caps move with the UAVs).
        first = solver.max_min(*args)
        # Cross-check against the closed form (every UAV at its cap): under TDMA it is the optimum,
        # so a miss is a solver bug. It is counted (stage1_mismatches; the tests and the benchmark
        # require zero on the paper scenario), reported as an event and the better allocation kept.
        r_closed = float(chain_hop_rates_bps(caps, state.chain_coef_fwd, state.chain_coef_bwd, bs_w, ue_w,
                                             self.model.bandwidth_hz).min())
        rel_err = abs(r_closed - first.min_rate_bps) / r_closed if r_closed > 0 else 0.0
        p1, r_star = first.p_w, first.min_rate_bps
        if rel_err > STAGE1_RTOL:
            self.stage1_mismatches += 1
            events.append(f"power: OSQP max-min stage ended at {first.min_rate_bps:.9g} bit/s, the closed form "
                          f"gives {r_closed:.9g} bit/s (relative miss {rel_err:.2e}); using the closed form")
            if r_closed > first.min_rate_bps:
                p1, r_star = caps.copy(), r_closed
        p = p1
        iterations = first.osqp_iterations
        ipm_iterations = 0
        if self.graph.topology == "mesh":
            # Every link rate is non-decreasing in every power (TDMA), so the caps maximize the mesh
            # max flow; the stages above protect only the chain hops, and lowering the other links
            # can cost the mesh much of its flow (tests/test_planner.py). The mesh transmits the caps.
            p = caps
        elif self.config.min_power_stage:
            target = r_star * (1.0 - power.MIN_POWER_RATE_SLACK)
            # interior point, KKT-certified; should it not certify, the OSQP fallback starts from the
            # previous iteration's stage-2 powers and multipliers if there are any, else the stage-1 powers
            second = solver.min_power(*args, target, None if solver.has_min_power_warm_start(caps.shape[0]) else p1)
            iterations += second.osqp_iterations
            ipm_iterations = second.ipm_iterations
            if second.scp_iterations > 0:
                events.append(f"power: the min-power interior point did not certify in {second.ipm_iterations} "
                              f"iterations; {second.scp_iterations} OSQP fallback steps ran")
            if second.min_rate_bps >= target * (1.0 - FEAS_RTOL):
                p = second.p_w
            else:
                events.append(f"power: min-power stage ended at {second.min_rate_bps:.6g} bit/s below its "
                              f"target {target:.6g} bit/s; keeping the max-min allocation")
        return _Allocation(np.minimum(p, caps), caps, float(np.sum(p1)), np.minimum(p1, caps), r_star, rel_err,
                           iterations, ipm_iterations)

    def _result(self, iteration: int, state: LinkState, uav_m: NDArray[np.float64], alloc: _Allocation,
                step_m: float, backtracks: int, events: list[str],
                at_caps: ObjectiveValue | None = None) -> IterationResult:
        p_w, caps = alloc.p_w, alloc.p_cap_w
        st = self.model.with_powers(state, p_w)
        # lambda_2 and the objective at the max-min powers: the quantity the trajectory step ascends
        # (already known when the step was evaluated at exactly these powers)
        ob = at_caps if at_caps is not None else self.objective(
            uav_m, caps, gradient=False, state=self.model.with_powers(state, caps))
        interference = self.model.uav_interference_w(st)
        if interference.size:
            worst = interference.max(axis=0)
            with np.errstate(divide="ignore"):
                margins = 10.0 * np.log10(self.i_th_w / worst)
            margin = float(np.min(margins))
        else:
            margin = math.inf
        return IterationResult(
            iteration=iteration,
            uav_positions_m=np.array(uav_m, dtype=float),
            uav_power_w=np.array(p_w, dtype=float),
            uav_power_dbm=np.asarray(w_to_dbm(p_w), dtype=float).reshape(-1),
            max_flow_bps=max_flow_bps(st),
            lambda2=ob.lambda2,
            objective=ob.value,
            hop_rates_bps=st.chain_rates_bps.copy(),
            interference_w=interference,
            worst_margin_db=margin,
            p_cap_w=caps,
            maxmin_total_power_w=alloc.maxmin_total_w,
            step_m=step_m,
            backtracks=backtracks,
            events=tuple(events),
            maxmin_power_w=alloc.maxmin_p_w,
            max_min_rate_bps=alloc.max_min_rate_bps,
            stage1_rel_error=alloc.stage1_rel_error,
            power_osqp_iterations=alloc.osqp_iterations,
            power_ipm_iterations=alloc.ipm_iterations,
        )

    # ------------------------------------------------------------------ Algorithm 1
    def evaluate(self, uav_m: NDArray[np.float64], iteration: int = 0) -> IterationResult:
        """Optimal powers and the resulting flow at a placement, without a trajectory step (mission ENU m)."""
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        st = self.model.evaluate(uav, np.full(uav.shape[0], self.model.p_max_w))
        events: list[str] = []
        return self._result(iteration, st, uav, self._allocate(st, events), 0.0, 0, events)

    def gradient(self, uav_m: NDArray[np.float64], p_w: NDArray[np.float64],
                 state: LinkState | None = None) -> ObjectiveValue:
        """The objective with its exact ``(N, 3)`` gradient (mission ENU, per m) restricted to the mode's plane.

        ``state`` is the link state at exactly ``uav_m`` and ``p_w`` if already known.
        """
        here = self.objective(np.asarray(uav_m, dtype=float).reshape(-1, 3), p_w, gradient=True, state=state)
        if self._frozen_axis is None:
            return here
        g = np.array(here.gradient_m, dtype=float)
        g[:, self._frozen_axis] = 0.0
        return ObjectiveValue(here.value, here.lambda2, here.state, g)

    def trajectory_step(self, uav_m: NDArray[np.float64], p_w: NDArray[np.float64],
                        state: LinkState | None = None
                        ) -> tuple[NDArray[np.float64], float, int, list[str], ObjectiveValue]:
        """The normalized, capped, projected and backtracked gradient step (mission ENU m).

        ``state`` is the link state at exactly ``uav_m`` and ``p_w`` if already known.

        Returns
        -------
        new_uav_m, step_m, backtracks, events, objective
            ``objective`` is the objective (with its link state) at ``new_uav_m`` and ``p_w``.
        """
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        p = np.asarray(p_w, dtype=float).reshape(-1)
        events: list[str] = []
        here = self.gradient(uav, p, state)
        value, g = here.value, here.gradient_m
        assert g is not None  # gradient() always computes it
        gmax = float(np.sqrt(np.max(np.einsum("ij,ij->i", g, g)))) if g.size else 0.0
        if not math.isfinite(gmax) or gmax == 0.0:
            events.append("trajectory step skipped: zero or non-finite gradient")
            return uav, 0.0, 0, events, here
        direction = g / gmax
        length = float(self.config.max_step_m)
        for k in range(MAX_BACKTRACKS + 1):
            # in a plane mode the separation push stays in the plane too
            cand = project(uav + length * direction, self.box, self.fixed_m, self._frozen_axis)
            there = self.objective(cand, p, gradient=False)
            if there.value >= value:
                moved = float(np.max(np.linalg.norm(cand - uav, axis=1)))
                return cand, moved, k, events, there
            length *= 0.5
        events.append(f"trajectory step rejected: objective did not increase within {MAX_BACKTRACKS} halvings")
        return uav, 0.0, MAX_BACKTRACKS, events, here

    def step(self, uav_m: NDArray[np.float64], p_w: NDArray[np.float64] | None = None) -> IterationResult:
        """One iteration of Algorithm 1 from the given (measured) positions (mission ENU m).

        Parameters
        ----------
        uav_m:
            ``(N, 3)`` UAV positions in chain order, mission ENU m. N may differ from the previous
            call (lost vehicles).
        p_w:
            ``(N,)`` powers (W) held fixed during the trajectory step. Default: the caps at
            ``uav_m`` (the componentwise-largest max-min optimum, :attr:`IterationResult.p_cap_w`),
            which is what :meth:`run` passes with the default ``hold_powers``. Do not pass the
            transmitted min-power allocation (``uav_power_w``): it levels every hop at the
            bottleneck rate, which hides from the gradient which hops have room, and on the paper
            scenario the flow then falls below the initial value (module docstring).
        """
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        if uav.shape[0] == 0:
            raise ValueError("no UAV positions: the planner needs at least one relay")
        start: LinkState | None = None
        if p_w is None:
            # the caps depend on the positions alone; under TDMA only SIRs and rates change with
            # the powers, so the state at the caps follows from this one without a second evaluation
            at_max = self.model.evaluate(uav, np.full(uav.shape[0], self.model.p_max_w))
            p = self.model.power_caps_w(at_max)
            start = self.model.with_powers(at_max, p)
        else:
            p = np.asarray(p_w, dtype=float).reshape(-1)
        if p.shape[0] != uav.shape[0]:
            raise ValueError(f"{uav.shape[0]} UAV positions but {p.shape[0]} powers")
        new_uav, moved, backtracks, events, there = self.trajectory_step(uav, p, start)
        alloc = self._allocate(there.state, events)
        self._iteration += 1
        at_caps = there if np.array_equal(alloc.p_cap_w, p) else None
        return self._result(self._iteration, there.state, new_uav, alloc, moved, backtracks, events, at_caps)

    def held_powers(self, result: IterationResult) -> NDArray[np.float64]:
        """The powers (W) :meth:`run` holds fixed in the trajectory step after ``result`` (``hold_powers``)."""
        if self.hold_powers == "max_min" and result.maxmin_power_w is not None:
            return result.maxmin_power_w
        if self.hold_powers == "min_power":
            return result.uav_power_w
        return result.p_cap_w

    def run(self, progress: Callable[[IterationResult], None] | None = None) -> list[IterationResult]:
        """Iterate from ``mission.uav_initial_m`` to convergence (see the module docstring).

        Returns the iteration-0 evaluation of the initial placement followed by iterations 1..k;
        ``progress`` is called with each, in order.
        """
        self._iteration = 0
        self.converged = False
        self.stage1_mismatches = 0
        results = [self.evaluate(self.mission.uav_initial_m, iteration=0)]
        if progress is not None:
            progress(results[0])
        eps = float(self.config.epsilon_bps)
        stalled = 0
        while len(results) <= self.config.max_iterations:
            prev = results[-1]
            res = self.step(prev.uav_positions_m, self.held_powers(prev))
            results.append(res)
            if progress is not None:
                progress(res)
            if abs(res.max_flow_bps - prev.max_flow_bps) <= eps:
                stalled += 1
                if stalled >= 2 or res.step_m == 0.0:
                    self.converged = True
                    break
            else:
                stalled = 0
        return results
