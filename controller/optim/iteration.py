"""What one iteration of Algorithm 1 reports: :class:`IterationResult`, and the power stage's :class:`Allocation`.

:class:`IterationResult` is the record the planner returns from every model iteration and every
flown one (:meth:`controller.optim.planner.Planner.step`, :meth:`~controller.optim.planner.Planner.advance`):
the new UAV targets (mission ENU metres, chain order), the powers, the max flow and ``lambda_2``,
the hop rates, the interference each UAV puts into each SI and its margin, and the power stages'
solver figures. Its :meth:`IterationResult.to_json` is the ``history`` entry of ``skyrelay sim``'s
result JSON, so its keys are part of that file's format. :class:`Allocation` is the power stage's
output at one placement, which the planners (and :class:`~controller.optim.reuse_planner.SchedulePlanner`)
turn into an :class:`IterationResult`. Both are frozen: a result is never changed after it is made.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.jsonable import json_array, json_float
from controller.core.units import w_to_dbm

__all__ = ["Allocation", "IterationResult"]


@dataclass(frozen=True)
class Allocation:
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
    interference_of:
        ``(uav_positions_m, uav_power_w) -> (N, M)`` interference each UAV puts into each SI (W):
        :attr:`interference_w` is formed from it on first use, so a result keeps no ``(N, M)`` array
        (a lookahead plans up to 64 results; at N = 16384 with 1792 SIs one such array is 235 MB).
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
    stray_interference_w:
        ``(N+2,)`` interference of the stray transmitters (vehicles out of the chain that may
        still transmit, :meth:`~controller.optim.model_step.ModelStep.set_extra_transmitters`) at
        the BS, each UAV and the UE at the new positions, W; ``None`` when there are none (then
        :meth:`to_json` has no such key).
    """

    iteration: int
    uav_positions_m: NDArray[np.float64]
    uav_power_w: NDArray[np.float64]
    uav_power_dbm: NDArray[np.float64]
    max_flow_bps: float
    lambda2: float
    objective: float
    hop_rates_bps: NDArray[np.float64]
    interference_of: Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]] = field(
        repr=False, compare=False)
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
    stray_interference_w: NDArray[np.float64] | None = None

    @cached_property
    def interference_w(self) -> NDArray[np.float64]:
        """``(N, M)`` interference each UAV puts into each SI at this result's positions and powers, W."""
        return self.interference_of(self.uav_positions_m, self.uav_power_w)

    @property
    def total_power_w(self) -> float:
        """Total UAV transmit power, W."""
        return float(np.sum(self.uav_power_w))

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (lists; ``inf`` -> ``null``), the ``history`` entry shape of ``skyrelay sim``."""
        with np.errstate(divide="ignore"):
            interference_dbm = np.asarray(w_to_dbm(self.interference_w))
        out = {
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
        if self.stray_interference_w is not None:
            with np.errstate(divide="ignore"):
                out["stray_interference_dbm"] = json_array(np.asarray(w_to_dbm(self.stray_interference_w)))
        return out
