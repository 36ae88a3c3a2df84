"""The privileged oracle of GOI-NAV: occupancy grid, A*, path compression, waypoint follower (paper A.1.5).

An occupancy grid of the job's PHYSICAL boxes (the scoring grid of docs/contracts.md, section
"Scoring": 160 x 160 cells of 0.05 m, 8-connected), inflated by agent radius + planning clearance
(+ a 5 mm margin); A* from start to goal; :func:`compress_path` turns the grid path into world-frame
keypoints by exact line of sight; :class:`WaypointFollower` issues bounded displacements towards them.
Rigid boxes and the curtain block planning, the dynamic obstacle does not. The shortest and the
alternate-side detours are planned separately, one side of the primary barrier closed each time.
:class:`OccupancyGrid` also builds the scorer's variant (``inflate=0.16``, rigid only).

The paper's text and every decision it leaves open (inflation margin, compression, sides):
docs/simulator.md, section "The oracle".
"""

from __future__ import annotations

import functools
import heapq
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from goinav_sim import constants as C

PLAN_BLOCKING = ("rigid", "deformable")
SCORE_BLOCKING = ("rigid",)
CLEARANCE = C.AGENT_RADIUS + C.PLANNER_CLEARANCE  # 0.23 m: what every oracle route keeps
GRID_MARGIN = 0.005
GRID_CELLS = int(round(2 * C.ROOM_HALF / C.GRID_RESOLUTION))  # 160
SQRT2 = math.sqrt(2.0)

Point = tuple[float, float]


def _rects(boxes: Iterable, kinds: Sequence[str] | None) -> np.ndarray:
    """(K, 4) array of (cx, cz, half_x, half_z) for boxes (dicts or Box) whose kind is in ``kinds``."""
    rows = []
    for b in boxes:
        get = b.get if isinstance(b, dict) else lambda k, b=b: getattr(b, k)
        if kinds is None or get("kind") in kinds:
            rows.append((get("cx"), get("cz"), get("size_x") / 2.0, get("size_z") / 2.0))
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


@dataclass
class OccupancyGrid:
    """A boolean occupancy grid over the room interior; ``occupied[i, j]`` is the cell at x index i, z index j."""

    occupied: np.ndarray
    resolution: float = C.GRID_RESOLUTION
    origin: float = -C.ROOM_HALF

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    def centres(self, axis: int = 0) -> np.ndarray:
        return self.origin + self.resolution * (np.arange(self.occupied.shape[axis]) + 0.5)

    def world(self, i: int, j: int) -> Point:
        return (
            float(self.origin + self.resolution * (i + 0.5)),
            float(self.origin + self.resolution * (j + 0.5)),
        )

    def cell(self, x: float, z: float) -> tuple[int, int]:
        """The cell containing (x, z), indices clipped to the grid."""
        n0, n1 = self.occupied.shape
        i = int(np.clip(math.floor((x - self.origin) / self.resolution), 0, n0 - 1))
        j = int(np.clip(math.floor((z - self.origin) / self.resolution), 0, n1 - 1))
        return i, j

    def nearest_free(self, i: int, j: int) -> tuple[int, int] | None:
        """(i, j) if free, else the free cell with the nearest centre (ties: smallest i, then j)."""
        if not self.occupied[i, j]:
            return i, j
        fi, fj = np.nonzero(~self.occupied)  # row-major: sorted by i, then j
        if fi.size == 0:
            return None
        k = int(np.argmin((fi - i) ** 2 + (fj - j) ** 2))  # argmin keeps the first of equal minima
        return int(fi[k]), int(fj[k])

    @classmethod
    def from_boxes(
        cls,
        boxes: Iterable,
        inflate: float = CLEARANCE + GRID_MARGIN,
        blocking: Sequence[str] | None = PLAN_BLOCKING,
        resolution: float = C.GRID_RESOLUTION,
        extra_rects: np.ndarray | None = None,
    ) -> OccupancyGrid:
        """Occupied where a cell centre is within ``inflate`` (<=) of a blocking box footprint, or
        farther than ``ROOM_HALF - inflate`` from the room centre along x or z (the walls).

        ``extra_rects`` (K, 4) of (cx, cz, half_x, half_z) are blocked as well (virtual walls).
        """
        n = int(round(2 * C.ROOM_HALF / resolution))
        c = -C.ROOM_HALF + resolution * (np.arange(n) + 0.5)
        rects = _rects(boxes, blocking)
        if extra_rects is not None:
            rects = np.concatenate([rects, np.asarray(extra_rects, dtype=np.float64).reshape(-1, 4)])
        # Per-axis outside distances are separable: (K, n) along x and (K, n) along z, combined by broadcast.
        dx = np.maximum(np.abs(c[None, :] - rects[:, 0:1]) - rects[:, 2:3], 0.0)
        dz = np.maximum(np.abs(c[None, :] - rects[:, 1:2]) - rects[:, 3:4], 0.0)
        near = (dx[:, :, None] ** 2 + dz[:, None, :] ** 2) <= inflate**2
        occupied = near.any(axis=0) if len(rects) else np.zeros((n, n), dtype=bool)
        wall = np.abs(c) > C.ROOM_HALF - inflate
        occupied = occupied | wall[:, None] | wall[None, :]
        return cls(occupied=occupied, resolution=resolution, origin=-C.ROOM_HALF)


# ---- A* ---------------------------------------------------------------------------------------------

_MOVES = ((1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1))


def astar_cells(
    occupied: np.ndarray, start: tuple[int, int], goal: tuple[int, int], step: float = C.GRID_RESOLUTION
) -> tuple[list[tuple[int, int]], float] | None:
    """A* over an 8-connected grid (orthogonal cost ``step``, diagonal ``step * sqrt 2``, a diagonal
    needs both orthogonal neighbours free) with the octile heuristic (admissible and consistent, so the
    first expansion of the goal is optimal). Returns (cells from start to goal, cost) or None."""
    n0, n1 = occupied.shape
    free = (~occupied).ravel().tolist()
    s, g = start[0] * n1 + start[1], goal[0] * n1 + goal[1]
    if not (free[s] and free[g]):
        return None
    gi, gj = goal
    diag = step * SQRT2

    def h(i: int, j: int) -> float:
        a, b = abs(i - gi), abs(j - gj)
        return step * (a + b) + (diag - 2 * step) * min(a, b)

    cost = [math.inf] * (n0 * n1)
    parent = [-1] * (n0 * n1)
    closed = bytearray(n0 * n1)
    cost[s] = 0.0
    heap = [(h(*start), 0.0, s)]
    while heap:
        _, gu, u = heapq.heappop(heap)
        if closed[u]:
            continue
        if u == g:
            break
        closed[u] = 1
        ui, uj = divmod(u, n1)
        for di, dj in _MOVES:
            vi, vj = ui + di, uj + dj
            if not (0 <= vi < n0 and 0 <= vj < n1):
                continue
            v = vi * n1 + vj
            if not free[v] or closed[v]:
                continue
            if di and dj:
                if not (free[vi * n1 + uj] and free[ui * n1 + vj]):
                    continue
                gv = gu + diag
            else:
                gv = gu + step
            if gv < cost[v]:
                cost[v] = gv
                parent[v] = u
                heapq.heappush(heap, (gv + h(vi, vj), gv, v))
    if math.isinf(cost[g]):
        return None
    path = [g]
    while path[-1] != s:
        path.append(parent[path[-1]])
    return [divmod(k, n1) for k in reversed(path)], cost[g]


def astar(grid: OccupancyGrid, start_xz: Point, goal_xz: Point) -> list[Point] | None:
    """A* from the cell of ``start_xz`` to the cell of ``goal_xz`` (each snapped to the nearest free cell
    when occupied, as the scorer does); the path as world cell centres, or None when unreachable."""
    s = grid.nearest_free(*grid.cell(*start_xz))
    g = grid.nearest_free(*grid.cell(*goal_xz))
    if s is None or g is None:
        return None
    found = astar_cells(grid.occupied, s, g, grid.resolution)
    if found is None:
        return None
    return [grid.world(i, j) for i, j in found[0]]


# ---- exact clearance geometry ---------------------------------------------------------------------


def _segments_rects_distance(p: np.ndarray, q: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """Distance between each segment p[m]-q[m] (M, 2) and each rectangle (K, 4): (M, K).

    Zero where they intersect; otherwise the minimum over the four point-segment / point-rectangle
    pairs (segment endpoints to the rectangle, rectangle corners to the segment), which is exact for a
    segment and a convex polygon that do not intersect.
    """
    p = p[:, None, :]
    q = q[:, None, :]
    c = rects[None, :, :2]
    hw = rects[None, :, 2:]

    def pt_rect(a: np.ndarray) -> np.ndarray:
        d = np.maximum(np.abs(a - c) - hw, 0.0)
        return np.hypot(d[..., 0], d[..., 1])

    best = np.minimum(pt_rect(p), pt_rect(q))
    seg = q - p
    seg_len2 = np.maximum((seg**2).sum(-1), 1e-18)
    for sx, sz in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
        corner = c + hw * np.array([sx, sz], dtype=np.float64)
        t = np.clip(((corner - p) * seg).sum(-1) / seg_len2, 0.0, 1.0)
        closest = p + t[..., None] * seg
        best = np.minimum(best, np.hypot(*(closest - corner).transpose(2, 0, 1)))
    # Slab test for intersection (Liang-Barsky on the rectangle).
    lo = c - hw
    hi = c + hw
    t0 = np.zeros(best.shape)
    t1 = np.ones(best.shape)
    hit = np.ones(best.shape, dtype=bool)
    for ax in (0, 1):
        d = np.broadcast_to(seg[..., ax], best.shape)
        pa = np.broadcast_to(p[..., ax], best.shape)
        parallel = np.abs(d) < 1e-15
        inside = (pa >= lo[..., ax]) & (pa <= hi[..., ax])
        hit &= ~parallel | inside
        with np.errstate(divide="ignore", invalid="ignore"):
            ta = (lo[..., ax] - pa) / d
            tb = (hi[..., ax] - pa) / d
        tmin = np.where(parallel, -np.inf, np.minimum(ta, tb))
        tmax = np.where(parallel, np.inf, np.maximum(ta, tb))
        t0 = np.maximum(t0, tmin)
        t1 = np.minimum(t1, tmax)
    hit &= t0 <= t1
    return np.where(hit, 0.0, best)


def segment_clearance(
    p: Point, q: Point, boxes: Iterable, blocking: Sequence[str] | None = PLAN_BLOCKING
) -> float:
    """Smallest distance from the segment p-q to a blocking box footprint or a wall (inf if none)."""
    rects = _rects(boxes, blocking)
    wall = C.ROOM_HALF - max(abs(p[0]), abs(p[1]), abs(q[0]), abs(q[1]))  # the room is convex
    if len(rects) == 0:
        return float(wall)
    d = _segments_rects_distance(np.asarray([p], float), np.asarray([q], float), rects)
    return float(min(d.min(), wall))


def route_clearance(
    points: Sequence[Point], boxes: Iterable, blocking: Sequence[str] | None = PLAN_BLOCKING
) -> float:
    """Smallest distance from a polyline to blocking geometry and walls."""
    pts = np.asarray(points, dtype=np.float64)
    rects = _rects(boxes, blocking)
    wall = C.ROOM_HALF - float(np.abs(pts).max())
    if len(pts) < 2 or len(rects) == 0:
        if len(rects) and len(pts):
            c = rects[None, :, :2]
            d = np.maximum(np.abs(pts[:, None, :] - c) - rects[None, :, 2:], 0.0)
            return float(min(np.hypot(d[..., 0], d[..., 1]).min(), wall))
        return float(wall)
    d = _segments_rects_distance(pts[:-1], pts[1:], rects)
    return float(min(d.min(), wall))


def route_length(points: Sequence[Point]) -> float:
    pts = np.asarray(points, dtype=np.float64)
    return float(np.hypot(*np.diff(pts, axis=0).T).sum()) if len(pts) > 1 else 0.0


def compress_path(points: Sequence[Point], rects: np.ndarray, clearance: float = CLEARANCE) -> list[Point]:
    """World-frame keypoints of a dense path: greedy farthest line of sight that keeps ``clearance``.

    From the current keypoint, the next is the farthest later path point whose straight segment keeps
    at least ``clearance`` from every rectangle in ``rects`` (K, 4); when not even the next point
    qualifies (only possible if the dense path itself violates the clearance), that point is taken so
    the compression always advances.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) <= 2:
        return [tuple(map(float, p)) for p in pts]
    rects = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
    out = [0]
    k = 0
    while k < len(pts) - 1:
        cand = pts[k + 1 :]
        if len(rects):
            d = _segments_rects_distance(np.repeat(pts[k : k + 1], len(cand), 0), cand, rects).min(axis=1)
            ok = np.nonzero(d >= clearance - 1e-9)[0]
        else:
            ok = np.arange(len(cand))
        k = k + 1 + (int(ok[-1]) if len(ok) else 0)
        out.append(k)
    return [(float(pts[i, 0]), float(pts[i, 1])) for i in out]


# ---- routes around the barrier -------------------------------------------------------------------


def _side_wall(barrier: tuple[float, float, float, float], side: str) -> np.ndarray:
    """A virtual wall closing the room on the *other* side of the barrier, so A* must pass on ``side``."""
    cx, cz, hx, hz = barrier
    if side == "left":  # close from the barrier's right end to the right wall
        a, b = cx + hx, C.ROOM_HALF + 1.0
    else:
        a, b = -C.ROOM_HALF - 1.0, cx - hx
    return np.array([[(a + b) / 2.0, cz, (b - a) / 2.0, hz]], dtype=np.float64)


@functools.lru_cache(maxsize=512)
def _side_route(
    boxes_key: tuple, start: Point, goal: Point, side: str, blocking: tuple
) -> tuple[tuple, tuple]:
    """Compressed keypoints (start .. goal) of the detour on ``side``, and the rects that bound it."""
    boxes = [dict(zip(("kind", "cx", "cz", "size_x", "size_z", "height"), b, strict=True)) for b in boxes_key]
    barrier = tuple(_rects(boxes[:1], None)[0])
    extra = _side_wall(barrier, side)
    grid = OccupancyGrid.from_boxes(boxes, blocking=blocking, extra_rects=extra)
    dense = astar(grid, start, goal)
    if dense is None:
        raise ValueError(f"no collision-free {side} route from {start} to {goal}")
    dense = [start, *dense[1:-1], goal]
    rects = np.concatenate([_rects(boxes, blocking), extra])
    keys = compress_path(dense, rects)
    return tuple(keys), tuple(map(tuple, rects))


def _boxes_key(job: dict) -> tuple:
    return tuple(
        (
            str(b["kind"]),
            float(b["cx"]),
            float(b["cz"]),
            float(b["size_x"]),
            float(b["size_z"]),
            float(b["height"]),
        )
        for b in job["physical_boxes"]
    )


def side_routes(job: dict, blocking: Sequence[str] = PLAN_BLOCKING) -> dict[str, list[Point]]:
    """The unperturbed left and right detours of a job: {"left": keypoints, "right": keypoints}."""
    key = _boxes_key(job)
    start = (float(job["start_x"]), float(job["start_z"]))
    goal = (float(job["goal_x"]), float(job["goal_z"]))
    return {s: list(_side_route(key, start, goal, s, tuple(blocking))[0]) for s in ("left", "right")}


def shortest_side(job: dict, blocking: Sequence[str] = PLAN_BLOCKING) -> str:
    """Which end of the primary barrier the shortest detour passes ("left" on a tie)."""
    r = side_routes(job, blocking)
    return "left" if route_length(r["left"]) <= route_length(r["right"]) else "right"


def plan_route(
    job: dict,
    side: str,
    rng: np.random.Generator | None = None,
    noise_sd: float = 0.0,
    blocking: Sequence[str] = PLAN_BLOCKING,
    max_redraws: int = 10_000,
) -> list[Point]:
    """Keypoints (start first, goal last) of a detour around the job's physical primary barrier.

    ``side``: "shortest" (the shorter of the two end routes), "alternate" (the other end), or "left" /
    "right" explicitly. With ``noise_sd > 0`` every intermediate keypoint gets zero-mean Gaussian noise
    of that sd (A.1.5 uses 0.035 m), redrawn from ``rng`` until every segment keeps the clearance.
    """
    if side in ("shortest", "alternate"):
        best = shortest_side(job, blocking)
        side = best if side == "shortest" else ("right" if best == "left" else "left")
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'shortest', 'alternate', 'left' or 'right', got {side!r}")
    key = _boxes_key(job)
    start = (float(job["start_x"]), float(job["start_z"]))
    goal = (float(job["goal_x"]), float(job["goal_z"]))
    keys, rects = _side_route(key, start, goal, side, tuple(blocking))
    keys = np.asarray(keys, dtype=np.float64)
    if noise_sd <= 0.0 or len(keys) <= 2:
        return [(float(x), float(z)) for x, z in keys]
    if rng is None:
        raise ValueError("a perturbed route needs rng")
    rects = np.asarray(rects, dtype=np.float64)
    wall = C.ROOM_HALF - CLEARANCE
    for _ in range(max_redraws):
        cand = keys.copy()
        cand[1:-1] += rng.normal(0.0, noise_sd, size=(len(keys) - 2, 2))
        if np.abs(cand).max() > wall:
            continue
        d = _segments_rects_distance(cand[:-1], cand[1:], rects)
        if d.min() >= CLEARANCE:
            return [(float(x), float(z)) for x, z in cand]
    raise RuntimeError(f"no collision-free perturbation of the {side} route in {max_redraws} draws")


# ---- following -----------------------------------------------------------------------------------


class WaypointFollower:
    """Closed-loop follower of world-frame keypoints (A.1.5).

    Each call drops the keypoints already reached (within ``tolerance``) and returns the displacement
    to the next one, split into equal steps of at most ``max_step`` (0.4 m) that end on it (the same
    number of blocks as full steps, without a last sliver). It never aims past a keypoint, so the executed
    path does not cut the corners the keypoints keep clear of; from wherever the body actually is after
    a block, it re-aims, so tracking errors do not accumulate.
    """

    def __init__(self, waypoints: Sequence[Point], tolerance: float = 0.03, max_step: float = C.MAX_ACTION):
        if max_step <= 0 or tolerance < 0:
            raise ValueError("max_step must be > 0 and tolerance >= 0")
        self.waypoints = [(float(x), float(z)) for x, z in waypoints]
        self.tolerance = float(tolerance)
        self.max_step = float(max_step)
        self.index = 0

    @property
    def done(self) -> bool:
        return self.index >= len(self.waypoints)

    def _advance(self, position: Point) -> None:
        while not self.done:
            wx, wz = self.waypoints[self.index]
            if math.hypot(wx - position[0], wz - position[1]) > self.tolerance:
                break
            self.index += 1

    def act(self, position: Point) -> np.ndarray:
        self._advance(position)
        if self.done:
            return np.zeros(2, dtype=np.float64)
        wx, wz = self.waypoints[self.index]
        d = np.array([wx - position[0], wz - position[1]], dtype=np.float64)
        n = float(np.hypot(*d))
        if n > self.max_step:
            # Equal steps that land on the keypoint: as few blocks as full 0.4 m steps would take, and
            # no sliver left short of the keypoint that would be skipped (cutting its corner).
            d *= 1.0 / math.ceil(n / self.max_step - 1e-9)
        return d
