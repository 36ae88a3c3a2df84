"""Slow, obviously-correct reference for the geodesic oracle: heapq Dijkstra over the contract
grid (docs/contracts.md).

Used by tests/test_geodesic.py to check eval.geodesic's vectorised fields and by bench/score.py for
the naive-vs-fast ratio. One Python loop iteration per settled cell: about 0.1-0.3 s per field here.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

N = 160


def reference_occupancy(rigid_boxes) -> np.ndarray:
    """Occupancy by the contract's words, one cell at a time (rigid boxes as cx, cz, size_x, size_z)."""
    occ = np.zeros((N, N), dtype=bool)
    for i in range(N):
        x = -3.975 + 0.05 * i
        for j in range(N):
            z = -3.975 + 0.05 * j
            if abs(x) > 3.84 or abs(z) > 3.84:
                occ[i, j] = True
                continue
            for cx, cz, sx, sz in rigid_boxes:
                dx = max(abs(x - cx) - sx / 2.0, 0.0)
                dz = max(abs(z - cz) - sz / 2.0, 0.0)
                if math.sqrt(dx * dx + dz * dz) <= 0.16:
                    occ[i, j] = True
                    break
    return occ


def dijkstra_field(occ: np.ndarray, goal: tuple[int, int]) -> np.ndarray:
    """Shortest-path cost from every cell to ``goal`` (heapq Dijkstra, 8-connected, no corner cutting)."""
    step, diag = 0.05, 0.05 * math.sqrt(2.0)
    free = ~occ
    dist = np.full((N, N), math.inf)
    gi, gj = int(goal[0]), int(goal[1])
    dist[gi, gj] = 0.0
    heap = [(0.0, gi, gj)]
    done = np.zeros((N, N), dtype=bool)
    moves = [(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)]
    while heap:
        d, i, j = heapq.heappop(heap)
        if done[i, j]:
            continue
        done[i, j] = True
        for di, dj in moves:
            a, b = i + di, j + dj
            if not (0 <= a < N and 0 <= b < N) or not free[a, b]:
                continue
            if di and dj:
                if not (free[i + di, j] and free[i, j + dj]):
                    continue
                nd = d + diag
            else:
                nd = d + step
            if nd < dist[a, b]:
                dist[a, b] = nd
                heapq.heappush(heap, (nd, a, b))
    return dist


def reference_point_cell(x: float, z: float, occ: np.ndarray) -> tuple[int, int]:
    """The contract's point -> cell rule, written out loop by loop."""
    i = min(max(math.floor((x + 4.0) / 0.05), 0), N - 1)
    j = min(max(math.floor((z + 4.0) / 0.05), 0), N - 1)
    if not occ[i, j]:
        return i, j
    best = None
    for a in range(N):
        for b in range(N):
            if occ[a, b]:
                continue
            cxa = -3.975 + 0.05 * a
            czb = -3.975 + 0.05 * b
            d2 = (x - cxa) ** 2 + (z - czb) ** 2
            if best is None or d2 < best[0]:
                best = (d2, a, b)
    assert best is not None
    return best[1], best[2]
