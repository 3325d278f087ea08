"""Weighted A* over the dynamically generated 26-connected grid of Eq. F (Algorithm 1).

Only the nodes the search touches are stored: an open-addressing hash table (linear
probing, load <= 1/4) maps the int64-packed key ``column << kshift | k-layer`` of (i, j, k)
to a node slot in growable arrays (g, parent, closed flag), and the open set is an array
4-ary heap of (f, h, node) rows with lazy deletion (a node is pushed again when its g
improves; stale entries are skipped when popped because the node is already closed).
Memory is bounded by the node budget: roughly 150-250 bytes per stored node, growth
slack included.

Ordering is ``f = g + w h`` with Euclidean step costs and heuristic in index units times D
(``weighting="conventional"``, bounded suboptimality w), or Algorithm 1 as printed
(``weighting="paper"``: step cost and heuristic both times w, which orders exactly like plain
A*; DESIGN.md "Known traps"). Ties in f are broken by the smaller heuristic, then by the
earlier generated node, identically in :mod:`qpsfly.planning.astar_reference`.

A neighbour (i', j', k') is kept only where ``M_E'(i', j') < k' <= ceiling(i', j')``. A move
that changes both i and j passes exactly through the corner shared with the columns
(i + di, j) and (i, j + dj), at height (k + dk/2) D; those columns must hold that point in
their allowed band too (no corner cutting), which makes every edge of the search
``connectable`` in the exact sense of :mod:`qpsfly.planning.simplify`.

The search runs in chunks of expansions so the caller can show progress; the node budget
(nodes stored, i.e. memory) turns an unreachable goal into :class:`PlanningError`. A search
that reaches the budget raises :class:`BudgetExhausted`, one line with its figures: nodes and
expansions used, the budget, and how far it got (the closest expanded node's straight
distance to the goal, against the start's).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

import numba
import numpy as np

from qpsfly.errors import PlanningError
from qpsfly.planning.grid import SearchGrid

__all__ = ["AStarResult", "BudgetExhausted", "Weighting", "astar", "neighbour_offsets"]


class Weighting(str, Enum):
    """How the weight w enters the ordering."""

    CONVENTIONAL = "conventional"  # f = g + w h
    PAPER = "paper"  # Algorithm 1 as printed: f = w g + w h (orders like plain A*)


@dataclass(frozen=True)
class AStarResult:
    """A grid path and what the search cost.

    Attributes
    ----------
    path : ndarray of int64, shape (N, 3)
        Grid indices (i, j, k) from the start index to the goal index.
    length_m : float
        Euclidean length of the grid path, metres.
    expansions : int
        Nodes closed.
    nodes : int
        Nodes generated (stored in the hash).
    wall_s : float
        Wall time of the search.
    """

    path: np.ndarray
    length_m: float
    expansions: int
    nodes: int
    wall_s: float

    @property
    def expansions_per_s(self) -> float:
        return self.expansions / self.wall_s if self.wall_s > 0 else float("inf")


class BudgetExhausted(PlanningError):
    """The search stored ``node_budget`` nodes without reaching the goal.

    Attributes
    ----------
    node_budget : int
    nodes : int
        Nodes stored when the search stopped.
    expansions : int
        Nodes closed.
    closest_m : float
        Straight distance from the expanded node nearest the goal to the goal, metres.
    straight_m : float
        Straight distance from the start node to the goal node, metres.
    """

    def __init__(self, node_budget: int, nodes: int, expansions: int, closest_m: float,
                 straight_m: float) -> None:
        self.node_budget = node_budget
        self.nodes = nodes
        self.expansions = expansions
        self.closest_m = closest_m
        self.straight_m = straight_m
        done = 1.0 - closest_m / straight_m if straight_m > 0 else 1.0
        super().__init__(
            f"A* node budget of {node_budget} nodes exhausted after {expansions} expansions: "
            f"the closest node expanded is {closest_m:.1f} m from the goal, which is "
            f"{straight_m:.1f} m in a straight line from the start ({100 * done:.0f}% of the "
            f"way); raise [planner] node_budget or weight, or the goal is unreachable"
        )

    def __reduce__(self):
        # Rebuilt from its figures (a process pool pickles it), not from the message.
        return (type(self), (self.node_budget, self.nodes, self.expansions, self.closest_m,
                             self.straight_m))


def neighbour_offsets() -> np.ndarray:
    """The 26 moves (di, dj, dk), shape (26, 3), in the order both implementations use."""
    out = [
        (di, dj, dk)
        for di in (-1, 0, 1)
        for dj in (-1, 0, 1)
        for dk in (-1, 0, 1)
        if (di, dj, dk) != (0, 0, 0)
    ]
    return np.array(out, dtype=np.int64)


_OFFSETS = neighbour_offsets()

# Kernel return codes.
_RUNNING, _GROW, _FOUND, _EXHAUSTED, _BUDGET = 0, 1, 2, 3, 4
# counters[] slots.
_N_NODES, _HEAP_SIZE, _EXPANSIONS, _GOAL_NODE = 0, 1, 2, 3

_HASH_MULT = np.uint64(11400714819323198485)  # 2^64 / golden ratio (Fibonacci hashing)


@numba.njit(cache=True, inline="always")
def _slot(key, bits, kshift):
    # key = column << kshift | k-layer. Columns are scattered by Fibonacci hashing; the
    # layers of one column stay in consecutive slots, so the 9 probes of a neighbour column
    # share a cache line or two, while distinct columns do not pile up into long runs.
    col = np.uint64(key) >> np.uint64(kshift)
    layer = np.uint64(key) & np.uint64((1 << kshift) - 1)
    mixed = (col * _HASH_MULT) >> np.uint64(64 - bits)
    return np.int64((mixed + layer) & np.uint64((1 << bits) - 1))


@numba.njit(cache=True)
def _hash_find(hkeys, hvals, bits, kshift, key):
    mask = hkeys.shape[0] - 1
    s = _slot(key, bits, kshift)
    while True:
        k = hkeys[s]
        if k == key:
            return hvals[s]
        if k == -1:
            return -1
        s = (s + 1) & mask


# One explicit signature: the start node's int32 value and the int64 node numbers of a
# rehash would otherwise compile (and cache) this function twice.
@numba.njit("void(int64[::1], int32[::1], int64, int64, int64, int64)", cache=True)
def _hash_insert(hkeys, hvals, bits, kshift, key, val):
    mask = hkeys.shape[0] - 1
    s = _slot(key, bits, kshift)
    while hkeys[s] != -1:
        s = (s + 1) & mask
    hkeys[s] = key
    hvals[s] = val


@numba.njit(cache=True)
def _rehash(nkey, n_nodes, bits, kshift):
    hkeys = np.full(1 << bits, -1, dtype=np.int64)
    hvals = np.empty(1 << bits, dtype=np.int32)
    for v in range(n_nodes):
        _hash_insert(hkeys, hvals, bits, kshift, nkey[v], v)
    return hkeys, hvals


@numba.njit(cache=True, inline="always")
def _before(heap, a, f, h, node):
    """Heap row a orders before the entry (f, h, node): ties in f go to the smaller h."""
    if heap[a, 0] != f:
        return heap[a, 0] < f
    if heap[a, 1] != h:
        return heap[a, 1] < h
    return heap[a, 2] < node


@numba.njit(cache=True)
def _heap_push(heap, size, f, h, node):
    """Sift a hole up from the end of the 4-ary heap; returns the new size."""
    pos = size
    while pos > 0:
        parent = (pos - 1) >> 2
        if _before(heap, parent, f, h, node):
            break
        heap[pos, 0] = heap[parent, 0]
        heap[pos, 1] = heap[parent, 1]
        heap[pos, 2] = heap[parent, 2]
        pos = parent
    heap[pos, 0] = f
    heap[pos, 1] = h
    heap[pos, 2] = node
    return size + 1


@numba.njit(cache=True)
def _heap_pop(heap, size):
    """Remove the root (read it before calling); returns the new size."""
    size -= 1
    f = heap[size, 0]
    h = heap[size, 1]
    node = heap[size, 2]
    pos = 0
    while True:
        first = 4 * pos + 1
        if first >= size:
            break
        best = first
        last = min(first + 4, size)
        for c in range(first + 1, last):
            if _before(heap, c, heap[best, 0], heap[best, 1], heap[best, 2]):
                best = c
        if not _before(heap, best, f, h, node):
            break
        heap[pos, 0] = heap[best, 0]
        heap[pos, 1] = heap[best, 1]
        heap[pos, 2] = heap[best, 2]
        pos = best
    heap[pos, 0] = f
    heap[pos, 1] = h
    heap[pos, 2] = node
    return size


@numba.njit(cache=True)
def _in_band_corner(discrete, ceiling, cj, ci, z2):
    """Column (ci, cj) holds the doubled height z2 = 2 z / D in its allowed band."""
    return 2 * discrete[cj, ci] + 1 <= z2 <= 2 * ceiling[cj, ci] + 1


@numba.njit(cache=True)
def _search(
    discrete,
    ceiling,
    kbase,
    kshift,
    gi,
    gj,
    gk,
    offsets,
    step_cost,
    heur_scale,
    budget,
    max_expansions,
    hkeys,
    hvals,
    bits,
    nkey,
    ng,
    nparent,
    nclosed,
    heap,
    counters,
    hmin,
):
    ny, nx = discrete.shape
    n_nodes = counters[_N_NODES]
    size = counters[_HEAP_SIZE]
    expansions = counters[_EXPANSIONS]
    kmask = (np.int64(1) << kshift) - 1
    done = 0
    status = _EXHAUSTED
    while size > 0:
        if done >= max_expansions:
            status = _RUNNING
            break
        if (
            n_nodes + 26 > nkey.shape[0]
            or size + 26 > heap.shape[0]
            or 4 * (n_nodes + 26) > hkeys.shape[0]
        ):
            status = _GROW
            break
        u = np.int64(heap[0, 2])
        heap_h_u = heap[0, 1]
        size = _heap_pop(heap, size)
        if nclosed[u]:
            continue  # a stale entry of a node already expanded with a smaller f
        nclosed[u] = 1
        expansions += 1
        done += 1
        key = nkey[u]
        col = key >> kshift
        kk = key & kmask
        jj = col // nx
        ii = col - jj * nx
        k = kk + kbase
        if ii == gi and jj == gj and k == gk:
            counters[_GOAL_NODE] = u
            status = _FOUND
            break
        hmin[0] = min(hmin[0], heap_h_u)
        gu = ng[u]
        for d in range(26):
            di = offsets[d, 0]
            dj = offsets[d, 1]
            dk = offsets[d, 2]
            ni = ii + di
            nj = jj + dj
            nk = k + dk
            if ni < 0 or nj < 0 or ni >= nx or nj >= ny:
                continue
            if nk <= discrete[nj, ni] or nk > ceiling[nj, ni]:
                continue
            if di != 0 and dj != 0:
                z2 = 2 * k + dk
                if not _in_band_corner(discrete, ceiling, jj, ni, z2):
                    continue
                if not _in_band_corner(discrete, ceiling, nj, ii, z2):
                    continue
            nkey_v = ((nj * nx + ni) << kshift) | (nk - kbase)
            v = _hash_find(hkeys, hvals, bits, kshift, nkey_v)
            newg = gu + step_cost[d]
            if v >= 0:
                if nclosed[v] or newg >= ng[v]:
                    continue
                ng[v] = newg
                nparent[v] = u
            else:
                if n_nodes >= budget:
                    status = _BUDGET
                    break
                v = n_nodes
                n_nodes += 1
                nkey[v] = nkey_v
                ng[v] = newg
                nparent[v] = u
                nclosed[v] = 0
                _hash_insert(hkeys, hvals, bits, kshift, nkey_v, v)
            ei = gi - ni
            ej = gj - nj
            ek = gk - nk
            h = heur_scale * math.sqrt(ei * ei + ej * ej + ek * ek)
            size = _heap_push(heap, size, newg + h, h, np.float64(v))
        if status == _BUDGET:
            break
    counters[_N_NODES] = n_nodes
    counters[_HEAP_SIZE] = size
    counters[_EXPANSIONS] = expansions
    return status


def _grown(a: np.ndarray, n: int, fill=0) -> np.ndarray:
    out = np.full(n, fill, dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


def _check_endpoint(grid: SearchGrid, index, what: str) -> None:
    i, j, k = index
    if not grid.contains(i, j):
        ny, nx = grid.shape
        raise PlanningError(
            f"{what} index ({i}, {j}) is outside the map (i in [{grid.i0}, {grid.i0 + nx - 1}],"
            f" j in [{grid.j0}, {grid.j0 + ny - 1}])"
        )
    c = (j - grid.j0, i - grid.i0)
    floor_k, top_k = int(grid.discrete[c]), int(grid.ceiling_k[c])
    if k <= floor_k:
        raise PlanningError(
            f"{what} ({i}, {j}, {k}) is in expanded obstacle space: k must be > M_E' = "
            f"{floor_k} there (z >= {(floor_k + 0.5) * grid.resolution_m:.2f} m)"
        )
    if k > top_k:
        raise PlanningError(
            f"{what} ({i}, {j}, {k}) is above the max_altitude_agl ceiling (k <= {top_k} there)"
        )


def astar(
    grid: SearchGrid,
    start_index,
    goal_index,
    *,
    weight: float = 1.0,
    weighting: Weighting | str = Weighting.CONVENTIONAL,
    node_budget: int = 5_000_000,
    progress: Callable[[int, int, float], None] | None = None,
    chunk_expansions: int = 200_000,
) -> AStarResult:
    """Weighted A* from ``start_index`` to ``goal_index`` (grid indices (i, j, k)).

    Parameters
    ----------
    grid : SearchGrid
    start_index, goal_index : tuple of 3 int
        F(start), F(goal); both must be free nodes.
    weight : float
        w >= 1.
    weighting : Weighting or str
        ``"conventional"`` (f = g + w h) or ``"paper"`` (Algorithm 1: both terms times w).
    node_budget : int
        Most nodes the search may store; reaching it raises :class:`PlanningError`.
    progress : callable(expansions, nodes, fraction), optional
        Called between chunks of ``chunk_expansions`` expansions; ``fraction`` is
        1 - (smallest heuristic closed) / (heuristic of the start), a rough done-ness.

    Returns
    -------
    AStarResult

    Raises
    ------
    BudgetExhausted
        ``node_budget`` nodes stored without reaching the goal (a :class:`PlanningError`).
    PlanningError
        Endpoint outside the map / in obstacle space / above the ceiling, goal unreachable.
    """
    weighting = Weighting(weighting)
    if not (math.isfinite(weight) and weight >= 1.0):
        raise PlanningError(f"A* weight must be >= 1, got {weight!r}")
    if node_budget < 1:
        raise PlanningError(f"node budget must be >= 1, got {node_budget}")
    start = tuple(int(c) for c in start_index)
    goal = tuple(int(c) for c in goal_index)
    _check_endpoint(grid, start, "start")
    _check_endpoint(grid, goal, "goal")

    D = grid.resolution_m
    step_w = weight if weighting is Weighting.PAPER else 1.0
    step_cost = np.array(
        [step_w * (D * math.sqrt(float(o @ o))) for o in _OFFSETS], dtype=np.float64
    )
    heur_scale = weight * D
    ny, nx = grid.shape
    kbase = int(grid.discrete.min()) + 1
    top = int(grid.ceiling_k.max())
    kshift = max(1, int(top - kbase + 1).bit_length())  # bits of the k-layer in a key
    if (nx * ny) << kshift >= 2**62:
        raise PlanningError("grid too large to index")
    gi, gj, gk = goal[0] - grid.i0, goal[1] - grid.j0, goal[2]
    si, sj, sk = start[0] - grid.i0, start[1] - grid.j0, start[2]

    cap = 1 << 16
    bits = 17
    hkeys = np.full(1 << bits, -1, dtype=np.int64)
    hvals = np.empty(1 << bits, dtype=np.int32)
    nkey = np.empty(cap, dtype=np.int64)
    ng = np.empty(cap, dtype=np.float64)
    nparent = np.empty(cap, dtype=np.int32)
    nclosed = np.zeros(cap, dtype=np.uint8)
    heap = np.empty((cap, 3), dtype=np.float64)  # rows (f, h, node)

    skey = ((sj * nx + si) << kshift) | (sk - kbase)
    nkey[0], ng[0], nparent[0] = skey, 0.0, -1
    _hash_insert(hkeys, hvals, bits, kshift, np.int64(skey), np.int32(0))
    eh = heur_scale * math.sqrt((gi - si) ** 2 + (gj - sj) ** 2 + (gk - sk) ** 2)
    heap[0] = (eh, eh, 0.0)
    counters = np.array([1, 1, 0, -1], dtype=np.int64)
    hmin = np.array([eh])  # smallest heuristic closed so far, for progress
    budget = min(int(node_budget), 2**31 - 1)

    t0 = time.perf_counter()
    while True:
        status = _search(
            grid.discrete,
            grid.ceiling_k,
            kbase,
            kshift,
            gi,
            gj,
            gk,
            _OFFSETS,
            step_cost,
            heur_scale,
            budget,
            chunk_expansions,
            hkeys,
            hvals,
            bits,
            nkey,
            ng,
            nparent,
            nclosed,
            heap,
            counters,
            hmin,
        )
        if status == _RUNNING:
            if progress is not None:
                frac = 1.0 - float(hmin[0]) / eh if eh > 0 else 1.0
                progress(int(counters[_EXPANSIONS]), int(counters[_N_NODES]), frac)
            continue
        if status == _GROW:
            n_nodes, size = int(counters[_N_NODES]), int(counters[_HEAP_SIZE])
            if n_nodes + 26 > nkey.shape[0]:
                new = 2 * nkey.shape[0]
                nkey, ng = _grown(nkey, new), _grown(ng, new)
                nparent, nclosed = _grown(nparent, new), _grown(nclosed, new)
            if size + 26 > heap.shape[0]:
                grown = np.empty((2 * heap.shape[0], 3), dtype=np.float64)
                grown[:size] = heap[:size]
                heap = grown
            while 4 * (n_nodes + 26) > (1 << bits):
                bits += 1
                hkeys, hvals = _rehash(nkey, n_nodes, bits, kshift)
            continue
        break
    wall = time.perf_counter() - t0
    expansions, n_nodes = int(counters[_EXPANSIONS]), int(counters[_N_NODES])
    # hmin is in heuristic units, weight * D * (index distance): back to metres.
    closest_m, straight_m = float(hmin[0]) / weight, eh / weight
    if status == _BUDGET:
        raise BudgetExhausted(node_budget=int(node_budget), nodes=n_nodes,
                              expansions=expansions, closest_m=closest_m,
                              straight_m=straight_m)
    if status == _EXHAUSTED:
        ceiling = " under the max_altitude_agl ceiling" if grid.has_ceiling else ""
        raise PlanningError(
            f"goal {goal} unreachable{ceiling}: search exhausted after {expansions} expansions"
            f" (the closest node expanded is {closest_m:.1f} m from the goal)"
        )
    # Walk parents back from the goal.
    chain = []
    v = int(counters[_GOAL_NODE])
    while v >= 0:
        chain.append(int(nkey[v]))
        v = int(nparent[v])
    keys = np.array(chain[::-1], dtype=np.int64)
    col, kk = keys >> kshift, keys & ((1 << kshift) - 1)
    jj, ii = np.divmod(col, nx)
    path = np.stack([ii + grid.i0, jj + grid.j0, kk + kbase], axis=1).astype(np.int64)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum() * D)
    return AStarResult(path, length, expansions, n_nodes, wall)
