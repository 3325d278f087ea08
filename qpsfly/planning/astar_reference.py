"""Algorithm 1 written the straightforward way: pure Python, ``heapq`` and ``dict``.

The baseline of ``tools/bench_planner.py`` and the oracle of the tests. It searches the same
grid with the same rules as :func:`qpsfly.planning.astar.astar` (26 moves in the same order,
no corner cutting, the ceiling, ties broken by (f, h, generation order)), so both return the
same path and the same number of expansions; only the data structures differ.
"""

from __future__ import annotations

import heapq
import math
import time

import numpy as np

from qpsfly.errors import PlanningError
from qpsfly.planning.astar import AStarResult, Weighting, _check_endpoint, neighbour_offsets
from qpsfly.planning.grid import SearchGrid

__all__ = ["astar_reference"]


def astar_reference(
    grid: SearchGrid,
    start_index,
    goal_index,
    *,
    weight: float = 1.0,
    weighting: Weighting | str = Weighting.CONVENTIONAL,
    node_budget: int = 5_000_000,
) -> AStarResult:
    """Same contract as :func:`qpsfly.planning.astar.astar`, in plain Python."""
    weighting = Weighting(weighting)
    start = tuple(int(c) for c in start_index)
    goal = tuple(int(c) for c in goal_index)
    _check_endpoint(grid, start, "start")
    _check_endpoint(grid, goal, "goal")
    D = grid.resolution_m
    step_w = weight if weighting is Weighting.PAPER else 1.0
    heur_scale = weight * D
    moves = [
        (int(o[0]), int(o[1]), int(o[2]), step_w * (D * math.sqrt(float(o @ o))))
        for o in neighbour_offsets()
    ]
    disc = grid.discrete.tolist()  # nested lists: plain Python indexing
    ceil = grid.ceiling_k.tolist()
    ny, nx = grid.shape
    i0, j0 = grid.i0, grid.j0
    gi, gj, gk = goal

    def h_of(i, j, k):
        ei, ej, ek = gi - i, gj - j, gk - k
        return heur_scale * math.sqrt(ei * ei + ej * ej + ek * ek)

    def band(i, j, z2):
        a = disc[j - j0][i - i0]
        return 2 * a + 1 <= z2 <= 2 * ceil[j - j0][i - i0] + 1

    # OpenSet and ClosedSet of Algorithm 1: index -> [parent index, g]; plus generation order.
    g: dict[tuple[int, int, int], float] = {start: 0.0}
    parent: dict[tuple[int, int, int], tuple[int, int, int] | None] = {start: None}
    order: dict[tuple[int, int, int], int] = {start: 0}
    closed: set[tuple[int, int, int]] = set()
    h0 = h_of(*start)
    heap = [(h0, h0, 0, start)]
    expansions = 0
    t0 = time.perf_counter()
    found = False
    while heap:
        _, _, _, u = heapq.heappop(heap)
        if u in closed:
            continue
        closed.add(u)
        expansions += 1
        if u == goal:
            found = True
            break
        i, j, k = u
        gu = g[u]
        for di, dj, dk, cost in moves:
            ni, nj, nk = i + di, j + dj, k + dk
            if not (0 <= ni - i0 < nx and 0 <= nj - j0 < ny):
                continue
            if nk <= disc[nj - j0][ni - i0] or nk > ceil[nj - j0][ni - i0]:
                continue
            if di and dj and not (band(ni, j, 2 * k + dk) and band(i, nj, 2 * k + dk)):
                continue
            v = (ni, nj, nk)
            if v in closed:
                continue
            newg = gu + cost
            if v in g:
                if newg >= g[v]:
                    continue
            else:
                if len(order) >= node_budget:
                    raise PlanningError(f"A* node budget of {node_budget} nodes exhausted")
                order[v] = len(order)
            g[v] = newg
            parent[v] = u
            h = h_of(ni, nj, nk)
            heapq.heappush(heap, (newg + h, h, order[v], v))
    wall = time.perf_counter() - t0
    if not found:
        raise PlanningError(f"goal {goal} unreachable: search exhausted")
    chain = []
    v: tuple[int, int, int] | None = goal
    while v is not None:
        chain.append(v)
        v = parent[v]
    path = np.array(chain[::-1], dtype=np.int64)
    length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum() * D)
    return AStarResult(path, length, expansions, len(order), wall)
