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
   ``T = planner.softmin_temperature_bps``), both with exact gradients (:mod:`controller.spectral`).
   In a plane mode (``xy``, ``xz``, ``yz``) the third coordinate's gradient is zeroed. The powers
   are held fixed at the max-min allocation of the current positions (under TDMA: every UAV at its
   cap), not at the transmitted min-power allocation, which levels every hop at the bottleneck rate
   and hides from the gradient which hops have room (on the paper scenario the flow then drifts
   from 1006 down to about 970 bit/s in 60 iterations instead of rising to 4786 bit/s).
2. **Step rule.** The paper's fixed step ``x += dt * grad`` does not survive gradients whose scale
   changes by orders of magnitude (largest UAV gradient: 0.13 to 13 per metre along the paper run,
   64 for the softmin objective, 0.006 for the normalized Laplacian at the same placement), so no
   single ``dt`` is both safe and useful. Instead the direction is the gradient scaled so the
   fastest UAV moves ``L`` metres (``delta = L g / max_i |g_i|``: every UAV moves at most ``L``,
   the ascent direction is kept), starting with ``L = planner.max_step_m``. The candidate is
   projected onto the safety box (:func:`controller.safety.project`: altitude, geofence,
   separation, also from the BS and UE; in a plane mode the separation push stays in the plane)
   and accepted if the objective at the held powers does not decrease; otherwise ``L`` is halved,
   at most :data:`MAX_BACKTRACKS` times, after which the UAVs stay where they are.
3. **Power** (:mod:`controller.power`) at the new positions: the max-min allocation under
   ``P_i <= p_cap_w[i] = min(P_max, min_m I_th_m / |h_im|^2)`` (``eqn:unin_pow_opt_2`` / ``_3``),
   which under TDMA is exactly every UAV at its cap (``power.max_min_closed_form``); then, if
   ``planner.min_power_stage``, ``PowerAllocator.min_power`` (OSQP) picks the least-total-power
   allocation keeping every hop at ``R* (1 - power.MIN_POWER_RATE_SLACK)``. If that stage misses
   its target, the max-min allocation is kept and an event says so.
4. **Max flow** BS -> UE (:mod:`controller.maxflow`) at the new positions and transmitted powers.

Stopping (:meth:`Planner.run`): the paper stops when ``|R(t-1) - R(t-2)| <= epsilon``, starting from
the dummies ``R(-1) = -inf, R(0) = 0``. Here ``R(0)`` is the initial placement's real flow (with its
optimal powers), and because that test fires as soon as the flow stalls for a single iteration
(an accepted step that moves UAVs away from the bottleneck hop can leave ``R`` unchanged while the
objective still rises), the test must hold on two consecutive iterations, unless the step was
rejected outright (nothing moved, so every later iteration would repeat it) which stops at once.
``planner.max_iterations`` caps the loop.

The UAV count may change between calls (a vehicle lost mid-mission: the mission loop passes the
survivors in chain order); per-N structures (topology, exponents, fading draws) are cached by
:class:`controller.radio.RadioModel` and rebuilt on the first call with a new N.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from controller import maxflow, power
from controller.mission import Mission
from controller.radio import LinkState, RadioModel
from controller.safety import project
from controller.spectral import ObjectiveValue, lambda2_objective, softmin_objective
from controller.units import w_to_dbm

__all__ = ["MAX_BACKTRACKS", "IterationResult", "Planner", "max_flow_bps", "json_float", "json_array"]

#: Halvings of the step length before a trajectory step is rejected (5 m / 2^12 is about 1 mm).
MAX_BACKTRACKS = 12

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
        ``lambda_2`` of the mission's Laplacian variant at the new positions and the max-min powers
        ``p_cap_w`` (the powers the next trajectory step holds fixed).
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
        max-min optimal allocation (power.max_min_closed_form).
    maxmin_total_power_w:
        Total UAV power of the max-min allocation before the min-power stage, W.
    step_m:
        Largest UAV displacement of this iteration's trajectory step, m.
    backtracks:
        Step halvings used by the acceptance test.
    events:
        Human-readable notes (rejected steps, separation pushes, ...).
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
    """

    def __init__(self, mission: Mission) -> None:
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

    def allocate_power(self, state: LinkState, events: list[str]) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
        """Max-min powers (then least total power) at the positions of ``state``; notes go to ``events``.

        Returns
        -------
        p_w, p_cap_w, maxmin_total_w:
            The allocation (W), the per-UAV caps (W) and the max-min allocation's total power (W).
        """
        caps = self.model.power_caps_w(state)
        solver = self._power
        args = (state.chain_coef_fwd, state.chain_coef_bwd, self.model.bs_power_w, self.model.ue_power_w,
                self.p_min_w, caps)
        # Under TDMA no SIR depends on another node's power and every hop rate is non-decreasing in
        # both of its powers, so the max-min optimum is exactly "every UAV at its cap"
        # (power.max_min_closed_form; computed inline here, it is one line and that function's
        # argument validation would cost more than the rest of the power stage). It is used for
        # stage 1 instead of the OSQP iteration (PowerAllocator.max_min), which reaches the same
        # value more slowly; the min-power stage then chooses among the max-min optimal allocations.
        p = caps
        if self.config.min_power_stage:
            r_star = float(self.model.with_powers(state, caps).chain_rates_bps.min())
            target = r_star * (1.0 - power.MIN_POWER_RATE_SLACK)
            second = solver.min_power(*args, target, caps)
            if second.min_rate_bps >= target * (1.0 - power.FEAS_RTOL):
                p = second.p_w
            else:
                events.append(f"power: min-power stage ended at {second.min_rate_bps:.6g} bit/s below its "
                              f"target {target:.6g} bit/s; keeping the max-min allocation")
        return np.minimum(p, caps), caps, float(np.sum(caps))

    def _result(self, iteration: int, state: LinkState, uav_m: NDArray[np.float64], p_w: NDArray[np.float64],
                caps: NDArray[np.float64], maxmin_total_w: float, step_m: float, backtracks: int,
                events: list[str], at_caps: ObjectiveValue | None = None) -> IterationResult:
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
            maxmin_total_power_w=maxmin_total_w,
            step_m=step_m,
            backtracks=backtracks,
            events=tuple(events),
        )

    # ------------------------------------------------------------------ Algorithm 1
    def evaluate(self, uav_m: NDArray[np.float64], iteration: int = 0) -> IterationResult:
        """Optimal powers and the resulting flow at a placement, without a trajectory step (mission ENU m)."""
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        st = self.model.evaluate(uav, np.full(uav.shape[0], self.model.p_max_w))
        events: list[str] = []
        p, caps, total = self.allocate_power(st, events)
        return self._result(iteration, st, uav, p, caps, total, 0.0, 0, events)

    def gradient(self, uav_m: NDArray[np.float64], p_w: NDArray[np.float64]) -> ObjectiveValue:
        """The objective with its exact ``(N, 3)`` gradient (mission ENU, per m) restricted to the mode's plane."""
        here = self.objective(np.asarray(uav_m, dtype=float).reshape(-1, 3), p_w, gradient=True)
        g = np.array(here.gradient_m, dtype=float)
        if self._frozen_axis is not None:
            g[:, self._frozen_axis] = 0.0
        return dataclasses.replace(here, gradient_m=g)

    def trajectory_step(self, uav_m: NDArray[np.float64], p_w: NDArray[np.float64]
                        ) -> tuple[NDArray[np.float64], float, int, list[str], ObjectiveValue]:
        """The normalized, capped, projected and backtracked gradient step (mission ENU m).

        Returns
        -------
        new_uav_m, step_m, backtracks, events, objective
            ``objective`` is the objective (with its link state) at ``new_uav_m`` and ``p_w``.
        """
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        p = np.asarray(p_w, dtype=float).reshape(-1)
        events: list[str] = []
        here = self.gradient(uav, p)
        value, g = here.value, here.gradient_m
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
            ``(N,)`` powers (W) held fixed during the trajectory step. Default: the max-min
            allocation at ``uav_m`` (every UAV at its cap, :attr:`IterationResult.p_cap_w`), which is
            what :meth:`run` passes. Do not pass the transmitted min-power allocation
            (``uav_power_w``): it levels every hop at the bottleneck rate, which hides from the
            gradient which hops have room, and on the paper scenario the flow then never rises above
            the initial value.
        """
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        if uav.shape[0] == 0:
            raise ValueError("no UAV positions: the planner needs at least one relay")
        if p_w is None:
            p = self.model.power_caps_w(self.model.evaluate(uav, np.full(uav.shape[0], self.model.p_max_w)))
        else:
            p = np.asarray(p_w, dtype=float).reshape(-1)
        if p.shape[0] != uav.shape[0]:
            raise ValueError(f"{uav.shape[0]} UAV positions but {p.shape[0]} powers")
        new_uav, moved, backtracks, events, there = self.trajectory_step(uav, p)
        p_new, caps, total = self.allocate_power(there.state, events)
        self._iteration += 1
        at_caps = there if np.array_equal(caps, p) else None
        return self._result(self._iteration, there.state, new_uav, p_new, caps, total, moved, backtracks,
                            events, at_caps)

    def run(self, progress: Callable[[IterationResult], None] | None = None) -> list[IterationResult]:
        """Iterate from ``mission.uav_initial_m`` to convergence (see the module docstring).

        Returns the iteration-0 evaluation of the initial placement followed by iterations 1..k;
        ``progress`` is called with each, in order.
        """
        self._iteration = 0
        self.converged = False
        results = [self.evaluate(self.mission.uav_initial_m, iteration=0)]
        if progress is not None:
            progress(results[0])
        eps = float(self.config.epsilon_bps)
        stalled = 0
        while len(results) <= self.config.max_iterations:
            prev = results[-1]
            res = self.step(prev.uav_positions_m, prev.p_cap_w)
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
