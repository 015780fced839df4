"""BS-to-UE maximum flow of the relay network (``fflow``, ``eqn:joint_opt_1``-``3``).

One job: given link rates, the largest data rate the BS (node 0) can push to the UE (node N+1),
with the bottleneck that limits it. Node indexing follows ``docs/ARCHITECTURE.md`` ("Chain
indexing"): ``0 = BS, 1..N = UAVs in chain order, N+1 = UE``.

- Line topology: the flow is the minimum hop rate and the bottleneck is that hop
  (:func:`line_max_flow`).
- Mesh (all pairs, undirected links of capacity ``a_ij = a_ji`` usable in either direction, each
  modelled as two opposite arcs): up to :data:`SMALL_MESH_NODES` nodes, :func:`mesh_max_flow` first
  runs its own shortest-augmenting-path kernel in float64 (:func:`_dense_augment`: the planner's
  10-node mesh cost more in scipy's sparse-matrix set-up than in the solve) and returns it when its
  cut closes the gap to ``rtol``; otherwise, and on larger graphs, ``scipy.sparse.csgraph.maximum_flow``
  (Dinic) on integer capacities. scipy computes in int32 (it silently wraps int64 input), so the
  rates are scaled by ``s = (2^31 - 1) / (2 U)`` where ``U`` is an upper bound on the flow (the
  smaller of the capacity leaving the source and entering the sink), arc capacities are clipped
  at ``U`` (no arc of some maximum flow carries more than the flow value, so clipping changes
  nothing) and floored. Every integer quantity scipy forms (arc flow, residual ``c_ij + c_ji``,
  flow value) then stays below 2^31. Flooring only lowers capacities, so the integer flow divided
  by ``s`` is a feasible flow of the true network (a lower bound); the true capacity of the cut it
  finds is an upper bound, and the two differ by at most ``(number of cut arcs)/s``. The residual
  network is then solved again at a fresh scale (refinement) until the gap is below
  ``rtol * flow``; ``MeshFlow.gap_bps`` reports the certified remaining gap.

:func:`min_cut_edges` gives the subgradient of the max flow with respect to the symmetric rates
``a_ij``: by max-flow/min-cut the flow equals the capacity of a minimum cut, so (where that cut is
unique) ``d flow / d a_ij`` is 1 for the pairs straddling the cut and 0 elsewhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import scipy.sparse as sp
from numba import types as _nt
from numpy.typing import ArrayLike, NDArray
from scipy.sparse.csgraph import maximum_flow

from controller.core.errors import InputError

__all__ = [
    "SMALL_MESH_NODES",
    "LineFlow",
    "MeshFlow",
    "cut_capacity_bps",
    "line_max_flow",
    "mesh_edge_max_flow_bps",
    "mesh_max_flow",
    "min_cut_edges",
]

_INT32_MAX = 2**31 - 1

#: Up to this many nodes :func:`mesh_max_flow` runs its own dense augmenting-path kernel in
#: floating point (:func:`_dense_augment`) before any scipy call.
SMALL_MESH_NODES = 64

#: An arc counts as saturated when its residual is at most this fraction of its own scale
#: ``max(capacity, |flow|)`` (float rounding of ``capacity - flow``, not a tolerance of the model).
_RESIDUAL_RTOL = 1e-12


@dataclass(frozen=True)
class LineFlow:
    """Max flow of the line topology.

    Attributes
    ----------
    flow_bps:
        ``min_k a_k``, bit/s.
    bottleneck_hop:
        Index k of the slowest hop (joins nodes k and k+1); the first one on ties.
    """

    flow_bps: float
    bottleneck_hop: int


@dataclass(frozen=True)
class MeshFlow:
    """Max flow of the mesh.

    Attributes
    ----------
    flow_bps:
        Value of :attr:`flow_matrix_bps`, a feasible flow (a certified lower bound on the max flow).
    flow_matrix_bps:
        ``(n, n)`` net flow, antisymmetric: ``F[i, j] = -F[j, i]``, ``F[i, j] <= a_ij`` (bit/s).
    source_side:
        ``(n,)`` bool, the source side S of the minimum cut found (BS in S, UE not).
    cut_bps:
        True capacity of that cut, ``sum_{i in S, j not in S} a_ij`` (an upper bound on the max flow).
    gap_bps:
        ``cut_bps - flow_bps >= 0``: the true max flow lies in ``[flow_bps, cut_bps]``.
    rounds:
        Integer max-flow solves used (1 + refinements).
    """

    flow_bps: float
    flow_matrix_bps: NDArray[np.float64]
    source_side: NDArray[np.bool_]
    cut_bps: float
    gap_bps: float
    rounds: int


def line_max_flow(hop_rates_bps: ArrayLike) -> LineFlow:
    """Max flow of the BS-UAVs-UE line: the minimum hop rate and its hop index.

    Parameters
    ----------
    hop_rates_bps:
        ``(N+1,)`` hop rates in bit/s; hop k joins nodes k and k+1.
    """
    a = np.asarray(hop_rates_bps, dtype=float).reshape(-1)
    if a.shape[0] < 1 or not np.all(np.isfinite(a)) or np.any(a < 0):
        raise InputError("hop_rates_bps", a, "one or more finite rates >= 0 bit/s")
    k = int(np.argmin(a))
    return LineFlow(float(a[k]), k)


def _check_capacity(capacity_bps: ArrayLike, source: int, sink: int) -> NDArray[np.float64]:
    c = np.array(capacity_bps, dtype=float)
    if c.ndim != 2 or c.shape[0] != c.shape[1] or c.shape[0] < 2:
        raise InputError("capacity_bps", c.shape, "a square (n, n) matrix with n >= 2")
    if not np.all(np.isfinite(c)) or np.any(c < 0):
        raise InputError("capacity_bps", c, "finite rates >= 0 bit/s")
    n = c.shape[0]
    for name, v in (("source", source), ("sink", sink)):
        if not (0 <= v < n):
            raise InputError(name, v, f"a node index in 0..{n - 1}")
    if source == sink:
        raise InputError("sink", sink, "a node other than the source")
    np.fill_diagonal(c, 0.0)
    return c


def cut_capacity_bps(capacity_bps: ArrayLike, source_side: ArrayLike) -> float:
    """Capacity ``sum_{i in S, j not in S} a_ij`` of the cut with source side ``S`` (bool mask)."""
    c = np.asarray(capacity_bps, dtype=float)
    s = np.asarray(source_side, dtype=bool)
    return float(c[np.ix_(s, ~s)].sum())


def _int_max_flow(residual: NDArray[np.float64], source: int, sink: int, bound: float
                  ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """One scaled integer max flow on ``residual``; returns (net flow in bit/s, source side)."""
    n = residual.shape[0]
    scale = _INT32_MAX / (2.0 * bound)
    caps = np.floor(np.minimum(residual, bound) * scale)
    caps_i = caps.astype(np.int32)
    graph = sp.csr_array(caps_i)
    res = maximum_flow(graph, source, sink, method="dinic")
    flow_i = res.flow.toarray().astype(np.int64)
    # source side: reachable from the source through arcs with integer residual left (dense
    # frontier expansion: n is at most a few hundred, and this avoids sparse-matrix overhead)
    open_arc = (caps_i.astype(np.int64) - flow_i) > 0
    side = np.zeros(n, dtype=bool)
    side[source] = True
    frontier = side.copy()
    while frontier.any():
        reached = open_arc[frontier].any(axis=0) & ~side
        side |= reached
        frontier = reached
    return flow_i / scale, side


@numba.njit(_nt.Tuple((_nt.float64[:, ::1], _nt.boolean[::1]))(_nt.float64[:, ::1], _nt.int64, _nt.int64, _nt.float64),
            cache=True, error_model="numpy")
def _dense_augment(cap, source, sink, rtol):  # type: ignore[no-untyped-def]
    """Shortest augmenting paths (Edmonds-Karp) on a dense ``(n, n)`` capacity matrix, in float64.

    Returns the antisymmetric net flow ``F`` (``F[u, v] <= cap[u, v]`` up to one rounding) and the
    nodes reachable from the source in the final residual network (the source side of a minimum
    cut). An arc ``u -> v`` is open while ``cap[u, v] - F[u, v] > rtol * max(cap[u, v], |F[u, v]|)``.
    Every augmentation saturates an arc of a shortest path, so there are at most ``O(n E)`` of them.
    """
    n = cap.shape[0]
    flow = np.zeros((n, n))
    parent = np.empty(n, dtype=np.int64)
    queue = np.empty(n, dtype=np.int64)
    while True:
        parent[:] = -1
        parent[source] = source
        head, tail = 0, 1
        queue[0] = source
        while head < tail and parent[sink] < 0:
            u = queue[head]
            head += 1
            for v in range(n):
                if parent[v] < 0:
                    r = cap[u, v] - flow[u, v]
                    if r > rtol * max(cap[u, v], abs(flow[u, v])) and r > 0.0:
                        parent[v] = u
                        queue[tail] = v
                        tail += 1
        if parent[sink] < 0:
            break
        b = math.inf
        v = sink
        while v != source:
            u = parent[v]
            b = min(b, cap[u, v] - flow[u, v])
            v = u
        v = sink
        while v != source:
            u = parent[v]
            flow[u, v] += b
            flow[v, u] -= b
            v = u
    return flow, parent >= 0


def mesh_max_flow(
    capacity_bps: ArrayLike, source: int = 0, sink: int | None = None, rtol: float = 1e-12, max_rounds: int = 4,
    small_nodes: int = SMALL_MESH_NODES,
) -> MeshFlow:
    """Max flow from ``source`` (default the BS, node 0) to ``sink`` (default the UE, node n-1).

    Parameters
    ----------
    capacity_bps:
        ``(n, n)`` capacities in bit/s; ``capacity[i, j]`` is the arc i->j (pass the symmetric
        ``a_ij`` matrix for the undirected mesh). The diagonal is ignored.
    source, sink:
        Node indices.
    rtol:
        Stop refining once ``gap_bps <= rtol * flow_bps``.
    max_rounds:
        At most this many integer solves.
    small_nodes:
        Graphs of at most this many nodes try the float kernel first (0: scipy alone).
    """
    n = np.shape(capacity_bps)[0] if np.ndim(capacity_bps) == 2 else 0
    sink = n - 1 if sink is None else sink
    return _mesh_max_flow(_check_capacity(capacity_bps, source, sink), source, sink, rtol, max_rounds, small_nodes)


def mesh_edge_max_flow_bps(rates_bps: NDArray[np.float64], edges: NDArray[np.intp], n_nodes: int) -> float:
    """:func:`mesh_max_flow`'s ``flow_bps`` from node 0 to node ``n_nodes - 1`` of an undirected graph.

    ``edges`` are ``(E, 2)`` node pairs ``i != j`` with rates ``rates_bps`` (bit/s), as
    :class:`~controller.model.radio.Topology` lists them. The capacity matrix built from them is
    already what :func:`mesh_max_flow`'s checks would make of it (square, zero diagonal), so with
    finite rates >= 0 the checks' copy and scans are skipped; anything else goes through
    :func:`mesh_max_flow`, which raises its error. The same arithmetic either way, so the same value.
    """
    r = np.asarray(rates_bps, dtype=float)
    e = np.asarray(edges)
    if (n_nodes >= 2 and r.ndim == 1 and e.ndim == 2 and e.shape[1] == 2 and r.shape[0] == e.shape[0]
            and e.dtype == np.intp):
        c, ok = _edge_capacity(np.ascontiguousarray(r), np.ascontiguousarray(e), n_nodes)
        if ok:
            return _mesh_max_flow(c, 0, n_nodes - 1, 1e-12, 4, SMALL_MESH_NODES).flow_bps
    # anything the compiled pass does not vouch for: numpy's assignment and the checked solver
    c = np.zeros((n_nodes, n_nodes))
    i, j = e[:, 0], e[:, 1]
    c[i, j] = r
    c[j, i] = r
    return mesh_max_flow(c, source=0, sink=n_nodes - 1).flow_bps


@numba.njit(_nt.Tuple((_nt.float64[:, ::1], _nt.boolean))(_nt.float64[::1], _nt.intp[:, ::1], _nt.int64),
            cache=True, error_model="numpy")
def _edge_capacity(rates, edges, n_nodes):  # type: ignore[no-untyped-def]
    """The symmetric ``(n, n)`` capacity matrix of undirected ``edges`` (all ``(i, j)`` entries, then
    all ``(j, i)``, as the two numpy assignments write them) and whether it needs no checks: at least
    one edge, every index in range, no self-loop, every rate finite and ``>= 0`` (NaN fails); on
    ``False`` the caller builds it by numpy. Compiled: a dozen numpy calls cost more on the mesh."""
    c = np.zeros((n_nodes, n_nodes))
    ok = edges.shape[0] > 0
    for k in range(edges.shape[0]):
        i, j, v = edges[k, 0], edges[k, 1], rates[k]
        if not (0 <= i < n_nodes and 0 <= j < n_nodes and i != j and v >= 0.0 and v < math.inf):
            return c, False
    for k in range(edges.shape[0]):
        c[edges[k, 0], edges[k, 1]] = rates[k]
    for k in range(edges.shape[0]):
        c[edges[k, 1], edges[k, 0]] = rates[k]
    return c, ok


def _mesh_max_flow(c: NDArray[np.float64], source: int, sink: int, rtol: float, max_rounds: int,
                   small_nodes: int) -> MeshFlow:
    """:func:`mesh_max_flow` on a checked capacity matrix ``c`` (square, finite, >= 0, zero diagonal)."""
    n = c.shape[0]
    if n <= small_nodes:
        # small graphs: one float augmenting-path solve, certified by its cut; the scaled integer
        # solves below run only if the gap were not closed
        flow_m, side_s = _dense_augment(np.ascontiguousarray(c), source, sink, _RESIDUAL_RTOL)
        value = float(flow_m[source].sum())
        cut_s = cut_capacity_bps(c, side_s)
        if not side_s[sink] and max(cut_s - value, 0.0) <= rtol * max(value, 0.0):
            return MeshFlow(value, flow_m, side_s, cut_s, max(cut_s - value, 0.0), 1)
    net = np.zeros_like(c)
    side = np.zeros(n, dtype=bool)
    side[source] = True
    rounds = 0
    upper = min(float(c[source].sum()), float(c[:, sink].sum()))
    cut = upper
    while rounds < max_rounds and upper > 0:
        rounds += 1
        # residual capacities of the true network under the current net flow
        residual = np.maximum(c - net, 0.0)
        np.fill_diagonal(residual, 0.0)
        add, side = _int_max_flow(residual, source, sink, upper)
        net = net + add
        flow = float(net[source].sum())
        cut = cut_capacity_bps(c, side)
        gap = max(cut - flow, 0.0)
        if gap <= rtol * max(flow, 0.0) or gap == 0.0:
            break
        # the remaining max flow of the residual network is at most the gap
        upper = gap
    flow = float(net[source].sum())
    cut = cut_capacity_bps(c, side)
    return MeshFlow(flow, net, side, cut, max(cut - flow, 0.0), rounds)


def min_cut_edges(source_side: ArrayLike) -> NDArray[np.float64]:
    """Subgradient of the max flow with respect to the symmetric rates ``a_ij``.

    Parameters
    ----------
    source_side:
        ``(n,)`` bool mask of a minimum cut's source side (``MeshFlow.source_side``).

    Returns
    -------
    ``(n, n)`` symmetric 0/1 matrix, 1 where exactly one of i, j lies in S: raising a symmetric
    rate ``a_ij = a_ji`` by ``delta`` raises that cut's capacity by ``delta`` (only its arc from S
    to the other side counts), so this is ``d flow / d a_ij`` where the minimum cut is unique and
    a subgradient (of the concave max flow) otherwise.
    """
    s = np.asarray(source_side, dtype=bool).reshape(-1)
    return (s[:, None] != s[None, :]).astype(float)
