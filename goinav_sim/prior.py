"""The static semantic prior of a GOI-NAV map and its local query (paper 3.2, A.1.1, A.2.2).

:func:`build_prior`: the map's point cloud (x, y, z, walkable, deformable), built analytically from
the room and the job's ``map_boxes`` on a 0.025 m grid (floor, the four walls, six faces per box).
:meth:`PriorQuery.query`: the points within 1 m of the agent's base, exactly 1024 rows float32
``(x - x_t, y, z - z_t, w, d)``: deterministic voxel subsampling when there are more, padding by
repetition when fewer, zeros when none. :meth:`PriorQuery.from_boxes` is the cached fast
constructor; its queries are bit-identical to ``PriorQuery(build_prior(map_boxes))``. The prior at
the goal is ``query(goal_x, goal_z)``.

The exact point layout, the voxel ladder, why the voxel step is numpy and the measured cost:
docs/simulator.md, section "The static prior and its local query".
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from goinav_sim.constants import (
    BOX_KINDS,
    PRIOR_COLUMNS,
    PRIOR_QUERY_POINTS,
    PRIOR_QUERY_RADIUS,
    ROOM_HALF,
    WALL_HEIGHT,
)

PRIOR_SPACING = 0.025
"""Surface sampling grid of the prior in metres (1600 points per square metre)."""


# Voxel ladder v_k = 2 ** (-k / VOXEL_LADDER_STEPS), k = 0..VOXEL_LADDER_MAX: 1 m down to ~1 mm, with
# rungs 4.4 % apart so the kept count overshoots 1024 by under ~10 % (few points dropped at the end).
VOXEL_LADDER_STEPS = 16
VOXEL_LADDER_MAX = 160
_SEARCH_SLACK = 1e-6  # the tree's radius test is not the exact one; re-test exactly in float64
_MAX_ABS_COORD = 1000.0  # keeps voxel keys inside 21 bits per axis at the finest rung

assert PRIOR_COLUMNS == ("x", "y", "z", "walkable", "deformable")


# --------------------------------------------------------------------------------------------------
# Building the prior


def _validated_box(box: Mapping) -> tuple[str, float, float, float, float, float]:
    """(kind, cx, cz, size_x, size_z, height) of a box struct (docs/contracts.md), or ValueError."""
    try:
        kind = box["kind"]
        values = tuple(float(box[k]) for k in ("cx", "cz", "size_x", "size_z", "height"))
    except (KeyError, TypeError) as exc:
        raise ValueError(f"a map box needs kind, cx, cz, size_x, size_z, height: {box!r}") from exc
    if kind not in BOX_KINDS:
        raise ValueError(f"unknown box kind {kind!r} (expected one of {BOX_KINDS})")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"non-finite box field: {box!r}")
    cx, cz, sx, sz, h = values
    if sx <= 0 or sz <= 0 or h <= 0:
        raise ValueError(f"box sizes must be positive: {box!r}")
    if max(abs(cx) + sx / 2, abs(cz) + sz / 2, h) > _MAX_ABS_COORD:
        raise ValueError(f"box lies too far outside the room: {box!r}")
    return (kind, cx, cz, sx, sz, h)


def _canonical_boxes(
    map_boxes: Iterable[Mapping],
) -> tuple[tuple[str, float, float, float, float, float], ...]:
    return tuple(_validated_box(b) for b in map_boxes)


def _cells(lo: float, hi: float) -> np.ndarray:
    """Cell centres of a grid over [lo, hi] with spacing <= PRIOR_SPACING (float64)."""
    extent = hi - lo
    # The tolerance stops 8.0 / 0.025 = 320.00000000000006 from becoming 321 cells.
    n = max(1, int(math.ceil(extent / PRIOR_SPACING - 1e-6)))
    return lo + (np.arange(n, dtype=np.float64) + 0.5) * (extent / n)


def _face(
    axis: int, value: float, u: np.ndarray, v: np.ndarray, walkable: float, deformable: float
) -> np.ndarray:
    """Rows (x, y, z, w, d) of a planar face at coordinate ``value`` on ``axis``; (u, v) span the
    other two axes in increasing axis order."""
    uu, vv = np.meshgrid(u, v, indexing="ij")
    out = np.empty((uu.size, 5), dtype=np.float64)
    others = [a for a in range(3) if a != axis]
    out[:, axis] = value
    out[:, others[0]] = uu.ravel()
    out[:, others[1]] = vv.ravel()
    out[:, 3] = walkable
    out[:, 4] = deformable
    return out


def _box_rows(box: tuple[str, float, float, float, float, float]) -> np.ndarray:
    kind, cx, cz, sx, sz, h = box
    d = 1.0 if kind == "deformable" else 0.0
    xs = _cells(cx - sx / 2, cx + sx / 2)
    ys = _cells(0.0, h)
    zs = _cells(cz - sz / 2, cz + sz / 2)
    faces = [
        _face(1, h, xs, zs, 0.0, d),  # top
        _face(1, 0.0, xs, zs, 0.0, d),  # bottom (where the floor under the box was)
        _face(0, cx - sx / 2, ys, zs, 0.0, d),
        _face(0, cx + sx / 2, ys, zs, 0.0, d),
        _face(2, cz - sz / 2, xs, ys, 0.0, d),
        _face(2, cz + sz / 2, xs, ys, 0.0, d),
    ]
    return np.concatenate(faces).astype(np.float32)


def _footprints(boxes: Sequence[tuple]) -> np.ndarray:
    """(m, 4) float64 rows (cx, cz, half_x, half_z)."""
    if not boxes:
        return np.zeros((0, 4), dtype=np.float64)
    return np.array([(b[1], b[2], b[3] / 2, b[4] / 2) for b in boxes], dtype=np.float64)


def _under_footprints(x: np.ndarray, z: np.ndarray, footprints: np.ndarray) -> np.ndarray:
    """Strictly inside any footprint. x, z are float64 copies of the float32 coordinates, so the
    prior builder and the query mask decide each floor point identically."""
    inside = np.zeros(x.shape, dtype=bool)
    for cx, cz, hx, hz in footprints:  # a handful of boxes, each test vectorised over the points
        inside |= (np.abs(x - cx) < hx) & (np.abs(z - cz) < hz)
    return inside


@functools.lru_cache(maxsize=1)
def _room_rows() -> tuple[np.ndarray, int]:
    """Floor then the four inward wall faces, float32 (230400, 5), and the number of floor rows."""
    g = _cells(-ROOM_HALF, ROOM_HALF)
    ys = _cells(0.0, WALL_HEIGHT)
    floor = _face(1, 0.0, g, g, 1.0, 0.0)
    walls = [
        _face(0, -ROOM_HALF, ys, g, 0.0, 0.0),
        _face(0, ROOM_HALF, ys, g, 0.0, 0.0),
        _face(2, -ROOM_HALF, g, ys, 0.0, 0.0),
        _face(2, ROOM_HALF, g, ys, 0.0, 0.0),
    ]
    rows = np.concatenate([floor, *walls]).astype(np.float32)
    rows.setflags(write=False)
    return rows, len(floor)


def build_prior(map_boxes: Iterable[Mapping]) -> np.ndarray:
    """The static semantic prior of a map: float32 (N, 5) rows (x, y, z, walkable, deformable).

    Paper A.1.1. ``map_boxes`` are box struct (docs/contracts.md)s (``kind``, ``cx``, ``cz``, ``size_x``,
    ``size_z``, ``height``); the room walls are implicit. Row order: floor, walls, boxes (see the
    module docstring for the exact sampling). Deterministic; a fresh writable array each call.
    """
    boxes = _canonical_boxes(map_boxes)
    room, n_floor = _room_rows()
    floor = room[:n_floor]
    drop = _under_footprints(
        floor[:, 0].astype(np.float64), floor[:, 2].astype(np.float64), _footprints(boxes)
    )
    parts = [floor[~drop], room[n_floor:]] + [_box_rows(b) for b in boxes]
    return np.ascontiguousarray(np.concatenate(parts))


# --------------------------------------------------------------------------------------------------
# Querying it


class _Part:
    """A block of prior rows with its own KD-tree; rows [0, n_masked) are floor rows that the query
    drops when they fall under a footprint."""

    def __init__(self, rows: np.ndarray, n_masked: int = 0, footprints: np.ndarray | None = None):
        import open3d as o3d

        self.rows = rows
        self.xyz = rows[:, :3].astype(np.float64)
        self.n_masked = n_masked
        self.footprints = np.zeros((0, 4)) if footprints is None else footprints
        # open3d's tree keeps its own copy of the coordinates; hold the cloud anyway for clarity.
        self._cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz))
        self.tree = o3d.geometry.KDTreeFlann(self._cloud)

    def with_footprints(self, footprints: np.ndarray) -> _Part:
        clone = object.__new__(_Part)
        clone.__dict__.update(self.__dict__)
        clone.footprints = footprints
        return clone

    def candidates(self, centre: np.ndarray, radius: float) -> np.ndarray:
        _, idx, _ = self.tree.search_radius_vector_3d(centre, radius + _SEARCH_SLACK)
        idx = np.sort(np.asarray(idx, dtype=np.int64))
        p = self.xyz[idx]
        dx = p[:, 0] - centre[0]
        dy = p[:, 1] - centre[1]
        dz = p[:, 2] - centre[2]
        keep = dx * dx + dy * dy + dz * dz <= radius * radius
        if self.n_masked and len(self.footprints):
            masked = idx < self.n_masked
            keep &= ~(masked & _under_footprints(p[:, 0], p[:, 2], self.footprints))
        return idx[keep]


@functools.lru_cache(maxsize=1)
def _room_part() -> _Part:
    rows, n_floor = _room_rows()
    return _Part(rows, n_masked=n_floor)


@functools.lru_cache(maxsize=64)
def _query_for_boxes(boxes: tuple) -> PriorQuery:
    parts = [_room_part().with_footprints(_footprints(boxes))]
    if boxes:
        parts.append(_Part(np.concatenate([_box_rows(b) for b in boxes])))
    return PriorQuery._from_parts(parts, boxes=boxes)


def _voxel_keys(xyz_t: np.ndarray, v: float) -> tuple[np.ndarray, int]:
    """Voxel keys of the world-anchored grid floor(p / v) of points given as (3, n) rows, packed into
    one int64 per point (cells offset by their minimum, so equal keys <=> equal voxels), and the bits
    they use. (3, n) rather than (n, 3): numpy reduces contiguous rows several times faster."""
    cells = np.floor(xyz_t / v).astype(np.int64)
    cells -= cells.min(axis=1, keepdims=True)
    bits = max(1, int(cells.max()).bit_length())
    return (cells[0] << (2 * bits)) | (cells[1] << bits) | cells[2], 3 * bits


def _voxel_count(xyz_t: np.ndarray, k: int) -> int:
    keys, _ = _voxel_keys(xyz_t, 2.0 ** (-k / VOXEL_LADDER_STEPS))
    s = np.sort(keys)
    return 1 + int(np.count_nonzero(s[1:] != s[:-1]))


def _ladder_rung(xyz_t: np.ndarray, target: int) -> int | None:
    """The ladder index the query uses (module docstring, step 2), or None if no rung reaches target."""
    n = xyz_t.shape[1]
    v_est = PRIOR_SPACING * math.sqrt(n / target)
    k = min(VOXEL_LADDER_MAX, max(0, round(-VOXEL_LADDER_STEPS * math.log2(v_est))))
    if _voxel_count(xyz_t, k) >= target:
        while k > 0 and _voxel_count(xyz_t, k - 1) >= target:
            k -= 1
        return k
    while k < VOXEL_LADDER_MAX:
        k += 1
        if _voxel_count(xyz_t, k) >= target:
            return k
    return None


def voxel_subsample(xyz: np.ndarray, target: int = PRIOR_QUERY_POINTS) -> np.ndarray:
    """Indices (ascending, exactly ``target`` of them) that the query keeps of ``len(xyz) > target``
    candidate points (float64 (n, 3), world frame, in row order). Module docstring, step 2."""
    n = len(xyz)
    if n <= target:
        raise ValueError(f"voxel_subsample needs more than {target} points, got {n}")
    xyz_t = np.ascontiguousarray(np.asarray(xyz, dtype=np.float64).T)
    k = _ladder_rung(xyz_t, target)
    if k is None:
        reps = np.arange(n, dtype=np.int64)
    else:
        keys, key_bits = _voxel_keys(xyz_t, 2.0 ** (-k / VOXEL_LADDER_STEPS))
        row_bits = max(1, (n - 1).bit_length())
        if key_bits + row_bits > 63:
            raise ValueError("points span too many voxels for the packed voxel keys")
        # (voxel, row) packed into distinct int64s: one plain sort groups the voxels and puts each
        # voxel's earliest row first, with no reliance on a stable sort.
        s = np.sort((keys << row_bits) | np.arange(n, dtype=np.int64))
        voxel = s >> row_bits
        first = np.empty(n, dtype=bool)
        first[0] = True
        np.not_equal(voxel[1:], voxel[:-1], out=first[1:])
        reps = np.sort(s[first] & ((1 << row_bits) - 1))
    m = len(reps)
    return reps[(np.arange(target, dtype=np.int64) * m) // target]


def subsample_or_pad(xyz: np.ndarray, target: int = PRIOR_QUERY_POINTS) -> np.ndarray:
    """The rule of A.1.1 for a cloud of n > 0 points: ``target`` row indices, deterministic voxel
    subsampling (:func:`voxel_subsample`) when n > target, else padding by repetition in row order."""
    n = len(xyz)
    return voxel_subsample(xyz, target) if n > target else np.arange(target, dtype=np.int64) % n


class PriorQuery:
    """Local queries of one static prior (paper A.1.1): ``query(x, z)`` -> float32 (1024, 5).

    ``PriorQuery(points)`` takes any prior array (N, 5) as :func:`build_prior` returns it and builds
    one KD-tree over it (about 90 ms for a full map). ``PriorQuery.from_boxes(map_boxes)`` gives the
    same answers for a map, cached per map, and costs a few ms per new map.
    """

    def __init__(self, points: np.ndarray):
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != len(PRIOR_COLUMNS):
            raise ValueError(f"prior points must have shape (N, 5), got {pts.shape}")
        pts = np.ascontiguousarray(pts, dtype=np.float32)
        if not np.isfinite(pts).all():
            raise ValueError("prior points must be finite")
        if len(pts) and np.abs(pts[:, :3]).max() > _MAX_ABS_COORD:
            raise ValueError(f"prior coordinates must lie within {_MAX_ABS_COORD} m of the origin")
        pts.setflags(write=False)
        self._parts = [_Part(pts)] if len(pts) else []
        self._points = pts
        self._boxes: tuple | None = None

    @classmethod
    def _from_parts(cls, parts: list[_Part], boxes: tuple) -> PriorQuery:
        self = object.__new__(cls)
        self._parts = parts
        self._points = None
        self._boxes = boxes
        return self

    @classmethod
    def from_boxes(cls, map_boxes: Iterable[Mapping]) -> PriorQuery:
        """The query object of a map (job ``map_boxes``), cached per map (64 maps per process)."""
        return _query_for_boxes(_canonical_boxes(map_boxes))

    @property
    def points(self) -> np.ndarray:
        """The full prior (read-only float32 (N, 5)), e.g. for plots."""
        if self._points is None:
            pts = build_prior(
                [
                    dict(zip(("kind", "cx", "cz", "size_x", "size_z", "height"), b, strict=True))
                    for b in self._boxes
                ]
            )
            pts.setflags(write=False)
            self._points = pts
        return self._points

    def candidates(self, x: float, z: float, radius: float = PRIOR_QUERY_RADIUS) -> np.ndarray:
        """All prior rows within ``radius`` of (x, 0, z), in row order, world coordinates (float32)."""
        centre = _centre(x, z)
        return np.concatenate(
            [p.rows[p.candidates(centre, radius)] for p in self._parts] or [np.zeros((0, 5), np.float32)]
        )

    def query(self, x: float, z: float) -> np.ndarray:
        """Exactly 1024 agent-centred rows (x - x_t, y, z - z_t, walkable, deformable), float32."""
        centre = _centre(x, z)
        idx = [p.candidates(centre, PRIOR_QUERY_RADIUS) for p in self._parts]
        rows = np.concatenate(
            [p.rows[i] for p, i in zip(self._parts, idx, strict=True)] or [np.zeros((0, 5), np.float32)]
        )
        xyz = np.concatenate([p.xyz[i] for p, i in zip(self._parts, idx, strict=True)] or [np.zeros((0, 3))])
        n = len(rows)
        target = PRIOR_QUERY_POINTS
        if n == 0:
            return np.zeros((target, 5), dtype=np.float32)
        sel = subsample_or_pad(xyz, target)
        out = rows[sel].copy()
        out[:, :3] = (xyz[sel] - centre).astype(np.float32)
        return out

    def query_many(self, positions: np.ndarray) -> np.ndarray:
        """``query`` for each (x, z) row of ``positions`` (K, 2): float32 (K, 1024, 5)."""
        pos = np.asarray(positions, dtype=np.float64)
        if pos.ndim != 2 or pos.shape[1] != 2:
            raise ValueError(f"positions must have shape (K, 2), got {pos.shape}")
        out = np.empty((len(pos), PRIOR_QUERY_POINTS, 5), dtype=np.float32)
        for i, (x, z) in enumerate(pos):  # one query per position; each query is vectorised
            out[i] = self.query(x, z)
        return out


def _centre(x: float, z: float) -> np.ndarray:
    x, z = float(x), float(z)
    if not (math.isfinite(x) and math.isfinite(z)):
        raise ValueError(f"query position must be finite, got ({x}, {z})")
    return np.array([x, 0.0, z], dtype=np.float64)


def local_prior(points: np.ndarray, x: float, z: float) -> np.ndarray:
    """One local query of a prior array (builds the tree each call: use :class:`PriorQuery` to repeat)."""
    return PriorQuery(points).query(x, z)
