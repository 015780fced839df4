"""The default planner: fly to the best max flow the caps allow, found by a multi-start search in the model.

The flow under the caps is not concave in the placement: on the paper's layouts its best lies
sometimes near where the paper's lambda_2 ascent ends, sometimes in another configuration (a high
arch, a detour around an SI cluster, the ceiling at the fence). :class:`FlowPlanner` therefore
ranks several starts before flying (the paper trajectory's end from where the vehicles are, so the
result is never below the paper rule's; the placement itself; arches at several heights; lateral
detours to either side up to the fence, low and at the ceiling), climbs each a little by the local
step (:class:`controller.optim.flow_scp.FlowSCP`), climbs the best few to convergence and keeps
the best. It then flies straight legs toward that placement, each within one control period's
reach, re-planned from the measured positions every period (the target re-polished by a few warm
local steps). Positions are mission ENU metres, powers W, rates bit/s. Line topology under the
paper's TDMA only; :func:`controller.optim.reuse_planner.make_planner` says what falls back.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.model.mission import Mission
from controller.optim import lookahead
from controller.optim.flow_objective import flow_at
from controller.optim.flow_scp import FlowSCP
from controller.optim.iteration import IterationResult
from controller.optim.planner import Planner
from controller.optim.safety import project

__all__ = ["ROUNDS", "FlowPlanner", "SearchResult", "start_placements"]

#: The search's rounds (successive halving): how many starts go on (all in the first) and how many
#: more local steps each gets at most; a start stops early once converged (two steps in a row
#: gaining less than POLISH_RTOL of the flow, or a trust radius below 1 cm). Where the caps bind
#: the best placements lie on narrow ridges; the local step's curvature model, carried from round
#: to round, climbs them in some tens of steps, and the last round polishes the best two (and the
#: paper trajectory's end).
ROUNDS = ((0, 6), (18, 16), (6, 40), (3, 120))
POLISH_RTOL = 1e-5
#: Local steps the target gets, warm, from each period's measurements (in flight).
REPLAN_ITERATIONS = 4
#: Fractions of the room to the fence a lateral detour bends out by, and arch heights as fractions
#: of the way from the straight chain to the ceiling.
DETOUR_FRACTIONS = (0.33, 0.67, 1.0)
ARCH_FRACTIONS = (0.33, 0.67, 1.0)
#: Loops out to the fence side at the ceiling: how far out (fraction of the room to the fence) and
#: how far past the BS and the UE (fraction of their distance) the loop's corners lie.
LOOP_FRACTIONS = (0.35, 0.7, 1.0)
LOOP_OVERHANGS = (0.0, 0.15, 0.3)
#: Arc-length skews of the widest loops' relays (``f ** skew``): crowded toward the UE, toward the BS.
LOOP_SKEWS = (0.55, 1.8)


@dataclass(frozen=True)
class SearchResult:
    """The chosen placement (mission ENU m) and what the search saw."""

    uav_m: NDArray[np.float64]
    flow_bps: float
    label: str
    paper_end_flow_bps: float
    candidates: int
    seconds: float
    #: placements (mission ENU m) to fly through first, on the paper trajectory (time counts)
    via_m: list[NDArray[np.float64]] = dataclasses.field(default_factory=list)


def start_placements(bs_m: NDArray[np.float64], ue_m: NDArray[np.float64], n_uav: int,
                     lo_m: NDArray[np.float64], hi_m: NDArray[np.float64]) -> list[tuple[str, NDArray[np.float64]]]:
    """Starts of the search: the straight chain, arches and lateral detours (mission ENU m, chain order).

    The chain's UAVs sit at fractions ``f_i = i / (N + 1)`` of the BS-UE path; a start bends that
    path by ``sin(pi f)`` (zero at the ends) up toward the ceiling and sideways, perpendicular to
    the BS-UE direction in the horizontal plane, out to the fence ``lo_m``/``hi_m`` (the box's
    corners). Nothing here depends on where the SIs are: the local step moves each start.
    """
    f = np.arange(1, n_uav + 1, dtype=float) / (n_uav + 1)
    line = bs_m[None, :] + f[:, None] * (ue_m - bs_m)[None, :]
    line = np.clip(line, lo_m, hi_m)
    bump = np.sin(np.pi * f)[:, None]
    axis = (ue_m - bs_m)[:2]
    norm = float(np.hypot(*axis))
    side = np.array([-axis[1], axis[0]]) / norm if norm > 0 else np.array([0.0, 1.0])
    out: list[tuple[str, NDArray[np.float64]]] = [("straight", line)]
    ceiling = float(hi_m[2])
    for a in ARCH_FRACTIONS:
        arch = line.copy()
        arch[:, 2] += (bump[:, 0] * a) * (ceiling - arch[:, 2])
        out.append((f"arch {a:.2f}", arch))
    mid = line[n_uav // 2, :2] if n_uav else bs_m[:2]
    length = float(np.linalg.norm(ue_m - bs_m))
    for sgn in (1.0, -1.0):
        direction = sgn * side
        room = _room_m(mid, direction, lo_m, hi_m)
        tag = "+" if sgn > 0 else "-"
        for frac in DETOUR_FRACTIONS:
            for up in (0.0, 1.0):
                d = line.copy()
                d[:, :2] += bump * (frac * room) * direction[None, :]
                d[:, 2] += (bump[:, 0] * up) * (ceiling - d[:, 2])
                out.append((f"detour {tag}{frac:.2f}{' ceiling' if up else ''}", np.clip(d, lo_m, hi_m)))
        # a loop: out sideways (and back past the ends), along the fence side, in again, at the ceiling
        for frac in LOOP_FRACTIONS:
            for over in LOOP_OVERHANGS:
                back = (ue_m - bs_m) / max(length, 1e-9) * (over * length)
                corner_a = bs_m - back
                corner_b = ue_m + back
                corner_a[:2] += direction * frac * room
                corner_b[:2] += direction * frac * room
                corner_a[2] = corner_b[2] = ceiling
                poly = np.stack([bs_m, corner_a, corner_b, ue_m])
                out.append((f"loop {tag}{frac:.2f} overhang {over:.2f}", np.clip(_along(poly, n_uav), lo_m, hi_m)))
                if frac == LOOP_FRACTIONS[-1] and over != LOOP_OVERHANGS[1]:
                    # the same loop with the relays crowded toward one end (short hops where the
                    # interference at the receivers is strong)
                    for skew in LOOP_SKEWS:
                        out.append((f"loop {tag}{frac:.2f} overhang {over:.2f} skew {skew:g}",
                                    np.clip(_along(poly, n_uav, skew), lo_m, hi_m)))
    return out


def _room_m(from_xy: NDArray[np.float64], direction: NDArray[np.float64], lo_m: NDArray[np.float64],
            hi_m: NDArray[np.float64]) -> float:
    """Horizontal distance from ``from_xy`` along the unit ``direction`` to the fence box, m."""
    t = math.inf
    for k in range(2):
        if direction[k] > 0:
            t = min(t, (hi_m[k] - from_xy[k]) / direction[k])
        elif direction[k] < 0:
            t = min(t, (lo_m[k] - from_xy[k]) / direction[k])
    return max(t, 0.0) if math.isfinite(t) else 0.0


def _along(polyline_m: NDArray[np.float64], n_uav: int, skew: float = 1.0) -> NDArray[np.float64]:
    """``n_uav`` points strictly inside a polyline (mission ENU m) at arc-length fractions ``f_i ** skew``
    (``f_i = i / (N + 1)``: evenly spaced at ``skew = 1``, crowded toward the far end above 1)."""
    seg = np.linalg.norm(np.diff(polyline_m, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = (np.arange(1, n_uav + 1, dtype=float) / (n_uav + 1)) ** skew * cum[-1]
    return np.stack([np.interp(s, cum, polyline_m[:, k]) for k in range(3)], axis=1)


class FlowPlanner(Planner):
    """``planner.objective = "flow"`` on the line under TDMA (module docstring).

    :meth:`advance` (what the mission loop calls each period with the measured positions) and
    :meth:`run` (``skyrelay sim``) fly to the placement :meth:`search` found; the paper's
    Fiedler ascent (the inherited :meth:`Planner.step`) is one of its candidates.
    """

    def __init__(self, mission: Mission, hold_powers: str = "caps", lookahead_pick: str = "good_first") -> None:
        super().__init__(mission, hold_powers=hold_powers, lookahead_pick=lookahead_pick)
        self.scp = FlowSCP(self.model, self.box, self.fixed_m, self._frozen_axis)
        self._target: NDArray[np.float64] | None = None
        self._target_strays: tuple[bytes, bytes] | None = None
        self._via_m: list[NDArray[np.float64]] = []
        self._via_aimed = False
        #: Whether the last :meth:`advance` sent the vehicles toward a placement they have not reached
        #: (the mission loop does not count a repeated plan as convergence then).
        self.en_route = False
        #: The last :meth:`search`'s outcome (None before the first).
        self.last_search: SearchResult | None = None

    def set_box(self, box: object) -> None:
        """Plan inside a tighter safety box from now on (the vehicles' own fences less a margin)."""
        from controller.model.mission import SafetyBox
        assert isinstance(box, SafetyBox)
        self.box = box
        self.scp.set_box(box)
        self._target = None

    def set_hold_margin(self, margin_m: float) -> None:
        """Plan every cap to hold within ``margin_m`` (m, a flight's tracking margin) plus twice the
        arrival tolerance of each placement from now on.

        A flight's power rule keeps each cap over the leg from where a vehicle is to its setpoint,
        widened by the tracking margin and the vehicle's stopping allowance, and so transmits below
        the cap at the point where the caps bind (and leaves a cap-limited power up to
        ``vehicles.power_deadband_db`` under it). An arrived vehicle is within the arrival tolerance
        of its setpoint and its stopping allowance is at most the tolerance left to fly plus a
        settling vehicle's braking, so a placement whose caps hold that much further out is a hold
        the rule flies at the planned powers: the flow flown is the flow planned. The target is
        re-polished under the margin at the next :meth:`advance`.
        """
        tol = float(self.mission.vehicles.arrival_tolerance_m)
        self.model.hold_margin_m = max(float(margin_m), 0.0) + 2.0 * tol

    # ------------------------------------------------------------------ the search
    def _corners(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        b = self.box
        return (np.array([b.geofence_min_m[0], b.geofence_min_m[1], b.altitude_min_m]),
                np.array([b.geofence_max_m[0], b.geofence_max_m[1], b.altitude_max_m]))

    def search(self, uav_m: NDArray[np.float64]) -> SearchResult:
        """The best placement found from the vehicles at ``uav_m`` (mission ENU m; see the module docstring)."""
        t0 = time.perf_counter()
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        n = uav.shape[0]
        plan, _ = self._plan_model(uav, None, None, 0, int(self.config.max_iterations))
        flows = [r.max_flow_bps for r in plan]
        k_end = int(np.argmax(flows)) if self.lookahead_end == "best" else len(plan) - 1
        paper_end = plan[k_end].uav_positions_m
        paper_flow = float(flows[k_end])
        lo, hi = self._corners()
        starts = [("paper trajectory's end", paper_end), ("where the vehicles are", uav)]
        starts += start_placements(self.mission.bs_m, self.mission.ue_m, n, lo, hi)
        if self._frozen_axis is not None:
            for _, s in starts:
                s[:, self._frozen_axis] = uav[:, self._frozen_axis]
        # successive halving: every start a few local steps, the better half more, the best few to convergence
        pool = [(self.scp.ascend(s, max_iterations=ROUNDS[0][1]), label) for label, s in starts]
        for keep, steps in ROUNDS[1:]:
            pool.sort(key=lambda c: -c[0].flow_bps)
            # the paper trajectory's end stays in every round: the result never ends below it
            paper = [c for c in pool if c[1] == starts[0][0]]
            pool = (paper + [c for c in pool if c[1] != starts[0][0]])[:keep]
            pool = [(self.scp.ascend(r.uav_m, max_iterations=steps, delta_m=4.0, rtol=POLISH_RTOL,
                                     hessian=r.hessian), label) for r, label in pool]
        top, label = max(pool, key=lambda c: c[0].flow_bps)
        best = (top.flow_bps, label, top.uav_m)
        via = self._via(uav, plan, paper_flow, best[2])
        out = SearchResult(best[2], best[0], best[1], paper_flow, len(starts), time.perf_counter() - t0, via)
        self.last_search = out
        return out

    def _straight(self, uav: NDArray[np.float64], target: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """The placements one reach apart on the straight legs from ``uav`` to ``target`` (mission ENU m)."""
        out: list[NDArray[np.float64]] = []
        x = uav
        while len(out) <= self.config.max_iterations:
            y, d = self._waypoint(x, target)
            if d == 0.0:
                break
            out.append(y)
            x = y
            if np.array_equal(y, target):
                break
        return out

    def _via(self, uav: NDArray[np.float64], plan: list[IterationResult], paper_flow: float,
             target: NDArray[np.float64]) -> list[NDArray[np.float64]]:
        """The paper trajectory's first waypoints to fly before the straight legs, or none.

        Time counts: when the lookahead's waypoints on the paper trajectory reach
        :data:`~controller.optim.lookahead.LOOKAHEAD_GOOD_FRACTION` of the paper rule's flow in fewer
        periods than the straight legs toward the target do, the flights go through them first.
        """
        bar = lookahead.LOOKAHEAD_GOOD_FRACTION * paper_flow

        def periods_to_bar(points: list[NDArray[np.float64]], flows: list[float]) -> int:
            return next((k + 1 for k, f in enumerate(flows) if f >= bar), len(points) + 1)

        straight = self._straight(uav, target)
        k_straight = periods_to_bar(straight, [flow_at(self.model, y)[0] for y in straight])
        wps = self._waypoints(uav, plan, math.nan)
        if not wps:
            return []
        # the lookahead's first flight may be one reach straight toward a later iterate (Planner._partial_flight)
        partial = self._partial_flight(uav, plan, wps[0])
        if partial is not None and partial.max_flow_bps >= bar:
            return [partial.uav_positions_m] if k_straight > 1 else []
        prefix: list[NDArray[np.float64]] = []
        for j in wps:
            prefix.append(plan[j - 1].uav_positions_m)
            if plan[j - 1].max_flow_bps >= bar:
                break
        else:
            return []
        return prefix if len(prefix) < k_straight else []

    @property
    def needs_prepare(self) -> bool:
        """Whether the next :meth:`advance` would run the search (no target for this chain yet)."""
        return self._target is None

    def needs_search(self, uav_m: NDArray[np.float64]) -> bool:
        """Whether :meth:`advance` from ``uav_m`` (mission ENU m) would run the whole search (no target
        yet, the chain changed, or the stray transmitters did): the flight layer then runs
        :meth:`prepare` off its event loop first."""
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        return self._target is None or self._target.shape != uav.shape or self._target_strays != self._strays_key()

    def prepare(self, uav_m: NDArray[np.float64]) -> NDArray[np.float64]:
        """Run :meth:`search` from ``uav_m`` (mission ENU m) before flying and keep its placement as the target.

        The first :meth:`advance` then only re-polishes it. Returns the placement (mission ENU m).
        """
        return self.adopt(self.search(uav_m))

    def adopt(self, found: SearchResult) -> NDArray[np.float64]:
        """Take a :meth:`search` result as the target (what :meth:`prepare` does with its own search;
        the flight layer runs the search in a worker process on a pickled copy of this planner and
        hands the result back here). Returns the placement (mission ENU m)."""
        self.last_search = found
        self._target, self._target_strays = found.uav_m, self._strays_key()
        self._via_m, self._via_aimed = list(found.via_m), False
        return found.uav_m

    # ------------------------------------------------------------------ flying to it
    def _strays_key(self) -> tuple[bytes, bytes]:
        return self.model.extra_m.tobytes(), self.model.extra_power_w.tobytes()

    def _waypoint(self, uav: NDArray[np.float64], target: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
        """One reach along the straight legs from ``uav`` toward ``target`` (mission ENU m), in the box."""
        d = lookahead.max_displacement_m(target, uav)
        reach = self.reach_m
        if d <= reach * (1.0 + lookahead.REACH_RTOL):
            return target, d
        y = project(uav + (target - uav) * (reach / d), self.box, self.fixed_m, self._frozen_axis)
        return y, lookahead.max_displacement_m(y, uav)

    def advance(self, uav_m: NDArray[np.float64], p_w: NDArray[np.float64] | None = None) -> IterationResult:
        """One flown iteration from the measured positions ``uav_m`` (mission ENU m).

        The first call (and any after the chain or the stray transmitters changed) runs
        :meth:`search`; later ones re-polish the target by :data:`REPLAN_ITERATIONS` warm local
        steps. The result is the placement one reach toward the target (its flow, powers,
        interference), ``step_m`` its largest displacement; ``0.0`` once the vehicles are within
        the arrival tolerance of a target no local step improves.
        """
        uav = np.asarray(uav_m, dtype=float).reshape(-1, 3)
        if self.needs_search(uav):
            found = self.search(uav)
            self.adopt(found)
            events: tuple[str, ...] = (f"flow search: {found.candidates} starts, best from the {found.label} "
                                       f"({found.flow_bps:.1f} bit/s; the paper trajectory ends at "
                                       f"{found.paper_end_flow_bps:.1f}) in {found.seconds:.2f} s",)
        else:
            assert self._target is not None  # needs_search is False: a target for this chain exists
            res = self.scp.ascend(self._target, max_iterations=REPLAN_ITERATIONS, delta_m=1.0, delta_max_m=1.0)
            self._target = res.uav_m
            events = ()
        self.last_model_iterations = self.last_planned_iterations = 1
        tol = float(self.mission.vehicles.arrival_tolerance_m)
        # one period per via placement, as the model run flies them: once aimed at, the next one (or the
        # target) is aimed at from wherever the vehicles got to
        if self._via_m and self._via_aimed:
            self._via_m.pop(0)
        self._via_aimed = bool(self._via_m)
        if self._via_m:
            y, d = self._waypoint(uav, self._via_m[0])
            out = self.evaluate(y, iteration=self._iteration + 1)
            self._iteration += 1
            self.en_route = True
            return dataclasses.replace(out, step_m=d, events=events + out.events)
        assert self._target is not None  # set by adopt() or kept from the last call
        y, d = self._waypoint(uav, self._target)
        out = self.evaluate(y, iteration=self._iteration + 1)
        self._iteration += 1
        step = 0.0 if d <= tol else d
        self.en_route = step > 0.0
        return dataclasses.replace(out, step_m=step, events=events + out.events)

    def run(self, progress: Callable[[IterationResult], None] | None = None) -> list[IterationResult]:
        """From ``mission.uav_initial_m``: iteration 0, then legs within the reach to :meth:`search`'s placement."""
        self._iteration = 0
        self.converged = False
        self.stage1_mismatches = 0
        self.flown_model_iterations = []
        self.planned_model_iterations = 0
        first = self.evaluate(self.mission.uav_initial_m, iteration=0)
        results = [first]
        if progress is not None:
            progress(first)
        found = self.search(first.uav_positions_m)
        self._target = found.uav_m
        x = first.uav_positions_m
        events: tuple[str, ...] = (f"flow search: {found.candidates} starts, best from the {found.label} "
                                   f"({found.flow_bps:.1f} bit/s; the paper trajectory ends at "
                                   f"{found.paper_end_flow_bps:.1f}) in {found.seconds:.2f} s",)
        # through the paper trajectory's first waypoints when that is quicker (SearchResult.via_m), then straight
        legs = [*found.via_m, *self._straight(found.via_m[-1] if found.via_m else x, found.uav_m)]
        for y in legs[: int(self.config.max_iterations)]:
            d = lookahead.max_displacement_m(y, x)
            res = self.evaluate(y, iteration=len(results))
            res = dataclasses.replace(res, step_m=d, events=events + res.events)
            events = ()
            results.append(res)
            self.flown_model_iterations.append(1)
            self.planned_model_iterations += 1
            if progress is not None:
                progress(res)
            x = y
        self.converged = True
        return results
