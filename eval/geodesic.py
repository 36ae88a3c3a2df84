"""The geodesic oracle of the GOI-NAV score: occupancy grid and shortest-path distance fields.

Implements docs/contracts.md, section "Scoring", to the letter: the 160 x 160 grid of 0.05 m cells,
cells within 0.16 m of a ``rigid`` physical box or beyond |x|, |z| > 3.84 occupied, 8-connected moves
(a diagonal needs both orthogonal neighbours free), points mapped to their cell or the nearest free
one. Distance fields are exact shortest paths by batched fast sweeps of Bellman-Ford relaxation until
every edge satisfies the triangle inequality, the same float values heapq Dijkstra gives
(tests/test_geodesic.py). numpy only, so anyone can score without the simulator.

Why the fixed point equals Dijkstra's and how the sweeps are vectorised: docs/evaluation.md,
section "Geodesic oracle".
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

# Mirrors of goinav_sim.constants (tests/test_geodesic.py asserts they agree): eval.score must not
# import goinav_sim, whose package may import SAPIEN.
ROOM_HALF = 4.0  # A.1.1: the interior is x, z in [-4, 4]
AGENT_RADIUS = 0.16  # A.1.1
GRID_RESOLUTION = 0.05  # A.1.5
GRID_N = 160  # 8 m / 0.05 m
CELL_ORIGIN = -3.975  # centre of cell 0 (docs/contracts.md)
WALL_LIMIT = 3.84  # |x| > 3.84 or |z| > 3.84 is occupied (docs/contracts.md): ROOM_HALF - AGENT_RADIUS
STEP_COST = 0.05
DIAG_COST = 0.05 * np.sqrt(2.0)

#: Cell centre coordinates along either axis, exactly as docs/contracts.md writes them.
CELL_CENTRES = CELL_ORIGIN + GRID_RESOLUTION * np.arange(GRID_N, dtype=np.float64)

# Fields computed together in one sweep batch: (160, 160, 64) float64 is 13 MB, small enough to stay
# friendly to a shared machine and large enough that numpy call overhead is amortised.
_BATCH = 64


def rigid_box_array(boxes: Iterable[dict]) -> np.ndarray:
    """The ``rigid`` boxes of a physical box list as an (n, 4) float64 array of cx, cz, size_x, size_z.

    ``deformable`` and ``dynamic`` boxes are free space for the oracle (docs/contracts.md), so they are
    dropped here; the rows are sorted so the same set of boxes always gives the same array (cache key).
    """
    rows = [
        (float(b["cx"]), float(b["cz"]), float(b["size_x"]), float(b["size_z"]))
        for b in boxes
        if b["kind"] == "rigid"
    ]
    rows.sort()
    return np.asarray(rows, dtype=np.float64).reshape(-1, 4)


def occupancy(rigid_boxes: np.ndarray) -> np.ndarray:
    """Occupied cells (160, 160) bool for rigid boxes given as rows of cx, cz, size_x, size_z."""
    xs = CELL_CENTRES[:, None]
    zs = CELL_CENTRES[None, :]
    occ = (np.abs(xs) > WALL_LIMIT) | (np.abs(zs) > WALL_LIMIT)
    for cx, cz, sx, sz in np.asarray(rigid_boxes, dtype=np.float64).reshape(-1, 4):
        # Euclidean distance from the cell centre to the footprint rectangle (0 inside it).
        dx = np.maximum(np.abs(xs - cx) - sx / 2.0, 0.0)
        dz = np.maximum(np.abs(zs - cz) - sz / 2.0, 0.0)
        occ |= np.sqrt(dx * dx + dz * dz) <= AGENT_RADIUS
    return occ


def containing_cells(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (i, j) of the cells containing points (n, 2) of (x, z), clipped to 0..159."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    idx = np.floor((p + ROOM_HALF) / GRID_RESOLUTION)
    idx = np.clip(idx, 0, GRID_N - 1).astype(np.int64)
    return idx[:, 0], idx[:, 1]


def point_cells(points: np.ndarray, occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cells of points (n, 2) under mapping of docs/contracts.md, occupied cells moved to the nearest free one.

    The nearest free cell is the one whose centre has the smallest squared distance to the point;
    ``argmin`` over the i-major flattened grid returns the first minimum, which is the contract's
    tie rule (smallest i, then smallest j). Raises ValueError if the grid has no free cell.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    i, j = containing_cells(p)
    bad = np.flatnonzero(occ[i, j])
    if bad.size:
        free_i, free_j = np.nonzero(~occ)  # i-major order, as argmin's tie rule needs
        if free_i.size == 0:
            raise ValueError("the occupancy grid has no free cell")
        fx = CELL_CENTRES[free_i]
        fz = CELL_CENTRES[free_j]
        # Chunks keep the (points x free cells) distance matrix to a few MB.
        for start in range(0, bad.size, 64):
            sel = bad[start : start + 64]
            d2 = (p[sel, 0:1] - fx[None, :]) ** 2 + (p[sel, 1:2] - fz[None, :]) ** 2
            k = np.argmin(d2, axis=1)
            i[sel] = free_i[k]
            j[sel] = free_j[k]
    return i, j


def _edge_costs(free: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Edge cost arrays (cost or inf) of a batch of free masks shaped (160, 160, F).

    cV[k, l]: (k, l)-(k+1, l); cH[k, l]: (k, l)-(k, l+1); cDM[k, l]: (k, l)-(k+1, l+1);
    cDA[k, l]: (k, l+1)-(k+1, l). A diagonal needs both cells and both orthogonal neighbours free.
    Costs are additive (0.05 or inf) so a relaxation step is one add and one minimum.
    """
    inf = np.inf
    v = free[:-1, :] & free[1:, :]
    h = free[:, :-1] & free[:, 1:]
    dm = v[:, :-1] & v[:, 1:]  # (k,l),(k+1,l),(k,l+1),(k+1,l+1) all free
    c_v = np.where(v, STEP_COST, inf)
    c_h = np.where(h, STEP_COST, inf)
    c_d = np.where(dm, DIAG_COST, inf)
    # Both diagonals of a 2x2 block need the same four cells free, so they share one array.
    return c_v, c_h, c_d, c_d


def _sweep_round(d: np.ndarray, c_v, c_dm, c_da, c_ht, c_dmt, c_dat, tmp: np.ndarray) -> None:
    """One round of four Gauss-Seidel passes over fields d (160, 160, F), in place."""
    n = GRID_N
    t = tmp
    t1 = tmp[1:]
    # +x: row i from row i-1.
    for i in range(1, n):
        r, p = d[i], d[i - 1]
        np.add(p, c_v[i - 1], out=t)
        np.minimum(r, t, out=r)
        np.add(p[:-1], c_dm[i - 1], out=t1)
        np.minimum(r[1:], t1, out=r[1:])
        np.add(p[1:], c_da[i - 1], out=t1)
        np.minimum(r[:-1], t1, out=r[:-1])
    # -x: row i from row i+1.
    for i in range(n - 2, -1, -1):
        r, p = d[i], d[i + 1]
        np.add(p, c_v[i], out=t)
        np.minimum(r, t, out=r)
        np.add(p[1:], c_dm[i], out=t1)
        np.minimum(r[:-1], t1, out=r[:-1])
        np.add(p[:-1], c_da[i], out=t1)
        np.minimum(r[1:], t1, out=r[1:])
    # +z: column j from column j-1 (the transposed cost arrays are contiguous per column).
    for j in range(1, n):
        c, p = d[:, j], d[:, j - 1]
        np.add(p, c_ht[j - 1], out=t)
        np.minimum(c, t, out=c)
        np.add(p[:-1], c_dmt[j - 1], out=t1)
        np.minimum(c[1:], t1, out=c[1:])
        np.add(p[1:], c_dat[j - 1], out=t1)
        np.minimum(c[:-1], t1, out=c[:-1])
    # -z: column j from column j+1.
    for j in range(n - 2, -1, -1):
        c, p = d[:, j], d[:, j + 1]
        np.add(p, c_ht[j], out=t)
        np.minimum(c, t, out=c)
        np.add(p[1:], c_dmt[j], out=t1)
        np.minimum(c[:-1], t1, out=c[:-1])
        np.add(p[:-1], c_dat[j], out=t1)
        np.minimum(c[1:], t1, out=c[1:])


def _fields_batch(occs: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, int]:
    """Distance fields for a batch: occs (F, 160, 160) bool, goals (F, 2) free cells -> (F, 160, 160)."""
    f = occs.shape[0]
    free = np.ascontiguousarray(np.moveaxis(~occs, 0, -1))  # (160, 160, F): F fastest
    c_v, c_h, c_dm, c_da = _edge_costs(free)
    # Column passes read cost columns; transposed contiguous copies avoid strided reads there.
    # Column j of cH is the edge (k, j)-(k, j+1); of cDM the edge (k, j)-(k+1, j+1) and of cDA
    # the edge (k, j+1)-(k+1, j).
    c_ht = np.ascontiguousarray(np.swapaxes(c_h, 0, 1))
    c_dmt = np.ascontiguousarray(np.swapaxes(c_dm, 0, 1))
    c_dat = c_dmt if c_da is c_dm else np.ascontiguousarray(np.swapaxes(c_da, 0, 1))
    d = np.full((GRID_N, GRID_N, f), np.inf)
    d[goals[:, 0], goals[:, 1], np.arange(f)] = 0.0
    tmp = np.empty((GRID_N, f))
    rounds = 0
    while True:
        _sweep_round(d, c_v, c_dm, c_da, c_ht, c_dmt, c_dat, tmp)
        rounds += 1
        if _is_fixed_point(d, c_v, c_h, c_dm, c_da):
            break
    return np.ascontiguousarray(np.moveaxis(d, -1, 0)), rounds


def _is_fixed_point(d: np.ndarray, c_v, c_h, c_dm, c_da) -> bool:
    """True when no edge can relax any more: d[v] <= d[u] + c(u, v) for every edge, both directions.

    This is the Bellman-Ford termination test done in whole-array operations (much cheaper than a
    sweep round that changes nothing). The relaxation only ever writes path costs, so at a fixed
    point d is the shortest-path solution, computed with the same float additions as the sweeps.
    """
    pairs = (
        (d[1:], d[:-1], c_v),  # (k, l)-(k+1, l)
        (d[:, 1:], d[:, :-1], c_h),  # (k, l)-(k, l+1)
        (d[1:, 1:], d[:-1, :-1], c_dm),  # (k, l)-(k+1, l+1)
        (d[1:, :-1], d[:-1, 1:], c_da),  # (k+1, l)-(k, l+1)
    )
    return all(bool(np.all(a <= b + c)) and bool(np.all(b <= a + c)) for a, b, c in pairs)


def distance_fields(occs: np.ndarray, goals: np.ndarray) -> np.ndarray:
    """Exact shortest-path cost to each goal cell from every cell, for a stack of scenes.

    occs: (F, 160, 160) bool occupancy grids; goals: (F, 2) int (i, j) goal cells, each free.
    Returns (F, 160, 160) float64 with inf at occupied and unreachable cells. Paper A.1.7,
    docs/contracts.md, section "Scoring".
    """
    occs = np.asarray(occs, dtype=bool).reshape(-1, GRID_N, GRID_N)
    goals = np.asarray(goals, dtype=np.int64).reshape(-1, 2)
    if occs.shape[0] != goals.shape[0]:
        raise ValueError("one goal cell per occupancy grid")
    if occs.shape[0] and occs[np.arange(occs.shape[0]), goals[:, 0], goals[:, 1]].any():
        raise ValueError("a goal cell is occupied")
    out = np.empty(occs.shape, dtype=np.float64)
    for s in range(0, occs.shape[0], _BATCH):
        out[s : s + _BATCH], _ = _fields_batch(occs[s : s + _BATCH], goals[s : s + _BATCH])
    return out


def distance_field(occ: np.ndarray, goal_cell: Sequence[int]) -> np.ndarray:
    """One field: shortest-path cost from every cell to ``goal_cell`` in grid ``occ`` (160, 160)."""
    return distance_fields(occ[None], np.asarray(goal_cell)[None])[0]


@dataclass
class GeodesicOracle:
    """Geodesic distances d(p) for many scenes, with fields cached per (rigid boxes, goal cell).

    Usage: ``key = oracle.add(physical_boxes, goal_xz)`` for every job (cheap), then
    ``oracle.distances(keys, points)`` computes every missing field in one batch and looks up d(p).
    Identical rigid-box sets share one occupancy grid; identical (grid, goal cell) pairs share a field.
    """

    _grid_of_boxes: dict[bytes, int] = field(default_factory=dict)
    _grids: list[np.ndarray] = field(default_factory=list)
    _field_of_key: dict[tuple[int, int, int], int] = field(default_factory=dict)
    _fields: list[np.ndarray | None] = field(default_factory=list)
    fields_computed: int = 0

    def grid_id(self, physical_boxes: Iterable[dict]) -> int:
        """Index of the occupancy grid of a physical box list (built once per distinct rigid set)."""
        rigid = rigid_box_array(physical_boxes)
        key = hashlib.sha256(rigid.tobytes()).digest()
        gid = self._grid_of_boxes.get(key)
        if gid is None:
            gid = len(self._grids)
            self._grids.append(occupancy(rigid))
            self._grid_of_boxes[key] = gid
        return gid

    def grid(self, gid: int) -> np.ndarray:
        return self._grids[gid]

    def add(self, physical_boxes: Iterable[dict], goal_xz: Sequence[float]) -> int:
        """Register a (physical scene, goal) pair; returns the key of its distance field."""
        gid = self.grid_id(physical_boxes)
        gi, gj = point_cells(np.asarray(goal_xz, dtype=np.float64), self._grids[gid])
        k = (gid, int(gi[0]), int(gj[0]))
        fid = self._field_of_key.get(k)
        if fid is None:
            fid = len(self._fields)
            self._fields.append(None)
            self._field_of_key[k] = fid
        return fid

    def goal_cell(self, fid: int) -> tuple[int, int]:
        for (_gid, gi, gj), f in self._field_of_key.items():
            if f == fid:
                return gi, gj
        raise KeyError(fid)

    def _grid_of_field(self) -> np.ndarray:
        out = np.empty(len(self._fields), dtype=np.int64)
        for (gid, _, _), f in self._field_of_key.items():
            out[f] = gid
        return out

    def compute_missing(self) -> int:
        """Compute every registered field not yet computed, in batches; returns how many."""
        missing = [f for f, v in enumerate(self._fields) if v is None]
        if not missing:
            return 0
        inv = {f: k for k, f in self._field_of_key.items()}
        occs = np.stack([self._grids[inv[f][0]] for f in missing])
        goals = np.array([(inv[f][1], inv[f][2]) for f in missing], dtype=np.int64)
        fields = distance_fields(occs, goals)
        for f, arr in zip(missing, fields, strict=True):
            self._fields[f] = arr
        self.fields_computed += len(missing)
        return len(missing)

    def field(self, fid: int) -> np.ndarray:
        self.compute_missing()
        out = self._fields[fid]
        assert out is not None
        return out

    def distances(self, fids: np.ndarray, points: np.ndarray) -> np.ndarray:
        """d(p) for points (n, 2), point n measured in field ``fids[n]``."""
        self.compute_missing()
        fids = np.asarray(fids, dtype=np.int64).reshape(-1)
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        out = np.empty(fids.shape[0], dtype=np.float64)
        grid_of = self._grid_of_field()
        gids = grid_of[fids]
        for gid in np.unique(gids):
            sel = np.flatnonzero(gids == gid)
            i, j = point_cells(points[sel], self._grids[gid])
            for fid in np.unique(fids[sel]):
                m = fids[sel] == fid
                arr = self._fields[fid]
                assert arr is not None
                out[sel[m]] = arr[i[m], j[m]]
        return out
