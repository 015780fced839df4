"""Keep the relays inside the mission's safety box (altitude, geofence, separation, speed).

One job: make UAV positions (mission ENU metres, ``(N, 3)``, chain order) admissible for the
:class:`~controller.model.mission.SafetyBox`:

- :func:`project` moves planner candidates onto the box: altitude bounds, the xy geofence box,
  and the minimum separation between UAVs (and from fixed nodes such as the BS and UE) by
  iterative pairwise push-apart over a ``cKDTree`` neighbour search (for a few dozen nodes a
  compiled scan of every pair first says whether any pair is near at all: the usual answer for a
  planner candidate is no, and then the search is skipped);
- :func:`clip_setpoint` is the mission loop's last line of defence before a setpoint goes out: it
  limits each vehicle's displacement to ``max_speed_m_s * period_s``, applies the box, and says in
  plain words which limit acted on which vehicle and by how much.

Order of the limits: box, then speed, then separation (with the box re-applied). Separation is
last because it prevents collisions; a push-apart can therefore exceed the speed limit by at most
half the separation deficit, which :func:`clip_setpoint` reports.
"""

from __future__ import annotations

import functools

import numba
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from controller.model.mission import SafetyBox

__all__ = ["clip_setpoint", "clip_to_box", "project", "separate"]

#: Push-apart aims this far beyond the minimum separation so round-off never leaves a pair at
#: ``min_separation_m - 1e-15``.
_SEPARATION_SLACK = 1.0 + 1e-6


@functools.lru_cache(maxsize=8)
def _corners(lo_m: tuple[float, float, float], hi_m: tuple[float, float, float]
             ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The box corners as read-only arrays (built once per box: this runs several times a tick)."""
    lo, hi = np.array(lo_m), np.array(hi_m)
    lo.flags.writeable = hi.flags.writeable = False
    return lo, hi


def clip_to_box(positions_m: NDArray[np.float64], box: SafetyBox) -> NDArray[np.float64]:
    """Clip ``(N, 3)`` positions (mission ENU, m) to the geofence box and altitude bounds (a copy)."""
    lo, hi = _corners((box.geofence_min_m[0], box.geofence_min_m[1], box.altitude_min_m),
                      (box.geofence_max_m[0], box.geofence_max_m[1], box.altitude_max_m))
    return _clip3(np.ascontiguousarray(np.asarray(positions_m, dtype=float).reshape(-1, 3)), lo, hi)


_RO_VEC = _nt.Array(_nt.float64, 1, "C", readonly=True)


@numba.njit([_nt.float64[:, ::1](_nt.float64[:, ::1], _RO_VEC, _RO_VEC),
             _nt.float64[:, ::1](_nt.Array(_nt.float64, 2, "C", readonly=True), _RO_VEC, _RO_VEC)], cache=True)
def _clip3(p, lo, hi):  # type: ignore[no-untyped-def]
    """``numpy.clip(p, lo, hi)`` row by row, bit for bit: numpy's float rule ``max(x, lo)`` then
    ``min(., hi)`` with a NaN kept and ``a > b ? a : b`` (``a < b ? a : b``), so ``-0.0`` against a
    bound ``0.0`` gives the bound, as numpy does. Compiled: numpy's ``clip`` costs a few microseconds
    per call, and the trajectory step projects every backtracking trial. ``lo`` and ``hi`` are the
    read-only corners of :func:`_corners`."""
    out = np.empty_like(p)
    for i in range(p.shape[0]):
        for k in range(3):
            x = p[i, k]
            if x == x:
                x = x if x > lo[k] else lo[k]
                if x == x:
                    x = x if x < hi[k] else hi[k]
            out[i, k] = x
    return out


#: Up to this many UAVs plus fixed nodes, :func:`separate` first asks :func:`_clear_of` whether any
#: pair could violate (a compiled scan of every pair, cheaper than the vectorized search it skips).
CLEAR_SCAN_MAX_NODES = 64

#: :func:`_clear_of`'s margin: a pair counts as clear only with ``d^2 >= sep^2 (1 + margin)``, far
#: above the few roundings by which its ``d^2`` may differ from the search's.
_CLEAR_MARGIN = 1.0e-9


@numba.njit(_nt.boolean(_nt.float64[:, ::1], _nt.float64[:, ::1], _nt.float64), cache=True, error_model="numpy")
def _clear_of(p, fixed, d2_min):  # type: ignore[no-untyped-def]
    """Whether every UAV-UAV and UAV-fixed pair has squared distance ``>= d2_min`` (m^2)."""
    n = p.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            dx = p[i, 0] - p[j, 0]
            dy = p[i, 1] - p[j, 1]
            dz = p[i, 2] - p[j, 2]
            if not (dx * dx + dy * dy + dz * dz >= d2_min):
                return False
        for k in range(fixed.shape[0]):
            dx = p[i, 0] - fixed[k, 0]
            dy = p[i, 1] - fixed[k, 1]
            dz = p[i, 2] - fixed[k, 2]
            if not (dx * dx + dy * dy + dz * dz >= d2_min):
                return False
    return True


@functools.lru_cache(maxsize=8)
def _upper_pairs(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    iu, ju = np.triu_indices(n, k=1)
    return iu, ju


def _violating_pairs(p: NDArray[np.float64], sep: float) -> NDArray[np.intp]:
    if p.shape[0] < 2:
        return np.zeros((0, 2), dtype=np.intp)
    if p.shape[0] <= 32:
        iu, ju = _upper_pairs(p.shape[0])
        diff = p[iu] - p[ju]
        keep = np.einsum("ij,ij->i", diff, diff) < sep * sep
        return np.column_stack([iu[keep], ju[keep]])
    pairs = cKDTree(p).query_pairs(sep, output_type="ndarray")
    if pairs.size == 0:
        return pairs.reshape(0, 2)
    d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
    return pairs[d < sep]


def separate(positions_m: NDArray[np.float64], box: SafetyBox,
             fixed_m: NDArray[np.float64] | None = None, max_rounds: int = 200,
             frozen_axis: int | None = None) -> tuple[NDArray[np.float64], list[tuple[int, int, float]]]:
    """Push UAVs apart until every pair is at least ``box.min_separation_m`` apart (mission ENU, m).

    Each round finds the violating pairs and moves both members apart along their connecting line by
    half the deficit each (a UAV too close to a fixed node moves the whole deficit), then clips to
    the box. With ``frozen_axis`` the push stays in the plane of the other two axes (planar
    planner modes). Coincident points (or pairs stacked along the frozen axis) are split along east,
    or north when east is frozen, so the result is deterministic. Rounds repeat until no pair
    violates or ``max_rounds`` is reached.

    Parameters
    ----------
    positions_m:
        ``(N, 3)`` UAV positions, mission ENU m.
    box:
        The safety box.
    fixed_m:
        ``(K, 3)`` nodes that never move (BS, UE), mission ENU m; UAVs keep the separation from them too.
    max_rounds:
        Bound on the push-apart rounds.
    frozen_axis:
        0, 1 or 2 to keep that coordinate (x, y or z) out of the push, or ``None``.

    Returns
    -------
    positions, events:
        The separated positions and, for every pair that was pushed, ``(i, j, distance_before_m)``
        with ``j >= N`` naming fixed node ``j - N``.
    """
    p = clip_to_box(positions_m, box)
    sep = float(box.min_separation_m)
    n = p.shape[0]
    fixed = np.zeros((0, 3)) if fixed_m is None else np.asarray(fixed_m, dtype=float).reshape(-1, 3)
    pushed: dict[tuple[int, int], float] = {}
    if sep <= 0.0 or n == 0:
        return p, []
    if (n + fixed.shape[0] <= CLEAR_SCAN_MAX_NODES
            and _clear_of(np.ascontiguousarray(p), np.ascontiguousarray(fixed), sep * sep * (1.0 + _CLEAR_MARGIN))):
        # no pair within the separation (with a margin over rounding): the search below would
        # find none and return the clipped positions as they are
        return p, []
    for _ in range(max_rounds):
        allp = np.vstack([p, fixed])
        pairs = _violating_pairs(allp, sep)
        # pairs of two fixed nodes are not ours to fix
        pairs = pairs[(pairs[:, 0] < n) | (pairs[:, 1] < n)]
        if pairs.shape[0] == 0:
            break
        i, j = pairs[:, 0], pairs[:, 1]
        diff = allp[i] - allp[j]
        d = np.linalg.norm(diff, axis=1)
        push = diff.copy()
        if frozen_axis is not None:
            push[:, frozen_axis] = 0.0
        dp = np.linalg.norm(push, axis=1)
        for k in range(pairs.shape[0]):
            pushed.setdefault((int(i[k]), int(j[k])), float(d[k]))
        unit = np.zeros_like(diff)
        ok = dp > 1e-9
        unit[ok] = push[ok] / dp[ok, None]
        # no usable connecting line: split along east (north if east is frozen), deterministically
        unit[~ok] = np.array([0.0, 1.0, 0.0]) if frozen_axis == 0 else np.array([1.0, 0.0, 0.0])
        # the offset along a frozen axis cannot change, so the in-plane distance must reach
        # sqrt(sep^2 - offset^2) (in 3D dp = d and this is just sep)
        target_dp = np.sqrt(np.maximum((sep * _SEPARATION_SLACK) ** 2 - (d ** 2 - dp ** 2), 0.0))
        deficit = np.maximum(target_dp - dp, 0.0)
        move_i = np.where(j < n, 0.5, 1.0) * deficit
        move_j = np.where(i < n, 0.5, 1.0) * deficit
        delta = np.zeros((n + fixed.shape[0], 3))
        np.add.at(delta, i, unit * move_i[:, None])
        np.add.at(delta, j, -unit * move_j[:, None])
        p = clip_to_box(p + delta[:n], box)
    events = [(a, b, dist) for (a, b), dist in sorted(pushed.items())]
    return p, events


def project(positions_m: NDArray[np.float64], box: SafetyBox,
            fixed_m: NDArray[np.float64] | None = None, frozen_axis: int | None = None) -> NDArray[np.float64]:
    """Project ``(N, 3)`` UAV positions (mission ENU, m) onto the safety box: altitude, geofence, separation.

    ``fixed_m`` are nodes to keep the separation from (BS, UE); ``frozen_axis`` keeps the
    separation push in a plane (see :func:`separate`).
    """
    p, _ = separate(positions_m, box, fixed_m, frozen_axis=frozen_axis)
    return p


def clip_setpoint(current_m: NDArray[np.float64], target_m: NDArray[np.float64], box: SafetyBox,
                  period_s: float) -> tuple[NDArray[np.float64], list[str]]:
    """Clip the next setpoints of the mission loop to the speed limit and the safety box.

    Parameters
    ----------
    current_m:
        ``(N, 3)`` measured vehicle positions, mission ENU m.
    target_m:
        ``(N, 3)`` setpoints the planner asks for, mission ENU m.
    box:
        The mission's safety box (``max_speed_m_s`` included).
    period_s:
        Control period: a vehicle may move at most ``box.max_speed_m_s * period_s`` metres.

    Returns
    -------
    clipped, events:
        The setpoints to send (mission ENU m) and one human-readable line per limit that acted,
        naming the limit, the vehicle index (chain order) and the amount.
    """
    cur = np.asarray(current_m, dtype=float).reshape(-1, 3)
    tgt = np.asarray(target_m, dtype=float).reshape(-1, 3)
    if cur.shape != tgt.shape:
        raise ValueError(f"current {cur.shape} and target {tgt.shape} positions differ in shape")
    events: list[str] = []

    boxed = clip_to_box(tgt, box)
    names = ("x", "y", "altitude")
    limits = (("geofence_min_m[0]", "geofence_max_m[0]"), ("geofence_min_m[1]", "geofence_max_m[1]"),
              ("altitude_min_m", "altitude_max_m"))
    changed = np.argwhere(np.abs(boxed - tgt) > 1e-9)
    for i, axis in changed:
        key = limits[axis][0] if tgt[i, axis] < boxed[i, axis] else limits[axis][1]
        events.append(f"vehicle {i}: {names[axis]} {tgt[i, axis]:.2f} m clipped to {boxed[i, axis]:.2f} m "
                      f"(safety.{key}), by {abs(tgt[i, axis] - boxed[i, axis]):.2f} m")

    max_move = float(box.max_speed_m_s) * float(period_s)
    step = boxed - cur
    dist = np.linalg.norm(step, axis=1)
    over = dist > max_move
    limited = boxed.copy()
    if np.any(over):
        limited[over] = cur[over] + step[over] * (max_move / dist[over])[:, None]
        for i in np.flatnonzero(over):
            events.append(f"vehicle {i}: move {dist[i]:.2f} m limited to {max_move:.2f} m "
                          f"(safety.max_speed_m_s {box.max_speed_m_s:g} m/s x {period_s:g} s), "
                          f"by {dist[i] - max_move:.2f} m")
        # a speed-limited move from outside the box must not leave the box
        limited = clip_to_box(limited, box)

    out, pushes = separate(limited, box)
    for i, j, d in pushes:
        events.append(f"vehicles {i} and {j}: separation {d:.2f} m raised to {box.min_separation_m:g} m "
                      f"(safety.min_separation_m), by {box.min_separation_m - d:.2f} m")
    return out, events
