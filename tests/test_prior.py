"""The static semantic prior and its local query (paper A.1.1 "Static Geometric Prior", 3.2, A.2.2)."""

from __future__ import annotations

import hashlib
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from goinav_sim import prior as pr
from goinav_sim.constants import (
    PRIOR_COLUMNS,
    PRIOR_QUERY_POINTS,
    PRIOR_QUERY_RADIUS,
    WALL_HEIGHT,
)
from goinav_sim.prior import PRIOR_SPACING, PriorQuery, build_prior, local_prior, voxel_subsample

# Barrier centred between floor cell centres so the footprint arithmetic below is exact.
CX = 0.05
BARRIER = dict(kind="rigid", cx=CX, cz=0.0, size_x=1.15, size_z=0.04, height=2.0)
CURTAIN = dict(BARRIER, kind="deformable")
OBSTACLE = dict(kind="rigid", cx=0.9, cz=0.55, size_x=0.7, size_z=0.08, height=2.0)
ROOM_ROWS = 320 * 320 + 4 * 320 * 100


def _face_counts(sx: float, sz: float, h: float) -> int:
    nx, nz, ny = (math.ceil(e / PRIOR_SPACING - 1e-6) for e in (sx, sz, h))
    return 2 * nx * nz + 2 * ny * nz + 2 * nx * ny


def test_empty_room_counts_and_labels():
    p = build_prior([])
    assert p.dtype == np.float32 and p.shape == (ROOM_ROWS, len(PRIOR_COLUMNS)) == (230400, 5)
    floor = p[:102400]
    assert np.all(floor[:, 1] == 0) and np.all(floor[:, 3] == 1) and np.all(floor[:, 4] == 0)
    walls = p[102400:]
    assert np.all(walls[:, 3] == 0) and np.all(walls[:, 4] == 0)
    on_wall = (np.abs(walls[:, 0]) == 4.0) | (np.abs(walls[:, 2]) == 4.0)
    assert on_wall.all()
    assert walls[:, 1].min() > 0 and walls[:, 1].max() < WALL_HEIGHT
    # 2.5 cm cell-centred grid: the floor's x values are -3.9875, -3.9625, ..., 3.9875.
    xs = np.unique(floor[:, 0])
    assert len(xs) == 320
    np.testing.assert_allclose(np.diff(xs.astype(np.float64)), PRIOR_SPACING, atol=1e-6)
    assert xs[0] == np.float32(-4 + PRIOR_SPACING / 2)


def test_barrier_faces_counts_and_floor_under_it():
    p = build_prior([BARRIER])
    # 46 floor cells along x times 2 along z lie strictly under the 1.15 x 0.04 m footprint.
    expected = ROOM_ROWS - 46 * 2 + _face_counts(1.15, 0.04, 2.0)
    assert len(p) == expected == 238172
    floor = p[p[:, 3] == 1]
    under = (np.abs(floor[:, 0] - CX) < 1.15 / 2) & (np.abs(floor[:, 2]) < 0.02)
    assert not under.any()
    box = p[ROOM_ROWS - 92 :]
    assert np.all(box[:, 3] == 0) and np.all(box[:, 4] == 0)
    # All six faces, including the top and the bottom no camera sees.
    assert np.isclose(box[:, 1], 2.0).sum() == 46 * 2
    assert (box[:, 1] == 0).sum() == 46 * 2
    assert np.isclose(box[:, 0], CX - 0.575).sum() == 80 * 2
    assert np.isclose(box[:, 2], 0.02).sum() == 46 * 80
    assert np.all(np.abs(box[:, 0] - CX) <= 0.575 + 1e-6) and np.all(np.abs(box[:, 2]) <= 0.02 + 1e-6)


def test_deformable_flag_and_kinds():
    rigid = build_prior([BARRIER])
    soft = build_prior([CURTAIN, OBSTACLE])
    n_box = _face_counts(1.15, 0.04, 2.0)
    n_obst = _face_counts(0.7, 0.08, 2.0)
    curtain_rows = soft[len(soft) - n_obst - n_box : len(soft) - n_obst]
    assert np.all(curtain_rows[:, 4] == 1) and np.all(curtain_rows[:, 3] == 0)
    # Only the primary (deformable) barrier is deformable; floor, walls and rigid obstacles are not.
    assert soft[:, 4].sum() == n_box
    assert np.all(soft[-n_obst:, 4] == 0)
    curtain_only = build_prior([CURTAIN])
    np.testing.assert_array_equal(rigid[:, :4], curtain_only[:, :4])
    assert curtain_only[:, 4].sum() == n_box
    # A dynamic box never belongs in a map, but if one is there it is treated as rigid.
    dyn = build_prior([dict(BARRIER, kind="dynamic")])
    np.testing.assert_array_equal(dyn, rigid)


@pytest.mark.parametrize(
    "box",
    [
        dict(BARRIER, kind="cloth"),
        dict(BARRIER, size_x=0.0),
        dict(BARRIER, height=-1.0),
        dict(BARRIER, cx=float("nan")),
        {"kind": "rigid", "cx": 0.0},
    ],
)
def test_bad_boxes_raise(box):
    with pytest.raises(ValueError):
        build_prior([box])


def test_build_is_deterministic_and_accepts_numpy_scalars():
    a = build_prior([CURTAIN, OBSTACLE])
    b = build_prior(
        [{k: (np.float64(v) if isinstance(v, float) else v) for k, v in CURTAIN.items()}, OBSTACLE]
    )
    assert a.tobytes() == b.tobytes()


@pytest.fixture(scope="module")
def curtain_query() -> PriorQuery:
    return PriorQuery.from_boxes([CURTAIN, OBSTACLE])


@pytest.fixture(scope="module")
def curtain_prior() -> np.ndarray:
    return build_prior([CURTAIN, OBSTACLE])


POSITIONS = [(0.0, -1.1), (CX, -0.25), (0.3, 0.02), (0.9, 0.4), (-3.84, 3.84), (2.0, -2.0), (0.6, 0.0)]


@pytest.mark.parametrize("x,z", POSITIONS)
def test_query_shape_radius_and_agent_centring(curtain_query, curtain_prior, x, z):
    out = curtain_query.query(x, z)
    assert out.dtype == np.float32 and out.shape == (PRIOR_QUERY_POINTS, 5)
    assert np.all(np.linalg.norm(out[:, :3].astype(np.float64), axis=1) <= PRIOR_QUERY_RADIUS + 1e-6)
    # Agent-centred and not rotated: every output row is a prior row minus (x, 0, z), byte for byte.
    cand = curtain_query.candidates(x, z)
    assert len(cand) > PRIOR_QUERY_POINTS  # inside the room the subsampling path is the normal one
    centred = cand.copy()
    centred[:, :3] = (cand[:, :3].astype(np.float64) - [x, 0.0, z]).astype(np.float32)
    index = {row.tobytes(): i for i, row in enumerate(centred)}
    rows = [index.get(row.tobytes()) for row in out]
    assert None not in rows
    # Subsampling keeps distinct original points.
    assert len(set(rows)) == PRIOR_QUERY_POINTS
    # Candidates are exactly the prior rows in the 3D ball around (x, 0, z).
    dist = np.linalg.norm(curtain_prior[:, :3].astype(np.float64) - [x, 0.0, z], axis=1)
    np.testing.assert_array_equal(cand, curtain_prior[dist <= PRIOR_QUERY_RADIUS])


def test_query_is_a_sphere_at_the_base_not_a_disc(curtain_query):
    out = curtain_query.query(CX, -0.5)
    barrier = out[out[:, 3] == 0]
    assert barrier[:, 1].max() <= math.sqrt(1 - 0.5**2) + 1e-3
    assert barrier[:, 1].min() < 0.1 and barrier[:, 1].max() > 0.7
    floor = out[out[:, 3] == 1]
    assert np.all(floor[:, 1] == 0)


def test_labels_in_query(curtain_query):
    beside = curtain_query.query(CX, -0.3)
    w, d = beside[:, 3], beside[:, 4]
    assert set(np.unique(w)) == {0.0, 1.0} and set(np.unique(d)) == {0.0, 1.0}
    # Every deformable point is a barrier point; the floor is never deformable.
    assert np.all(w[d == 1] == 0)
    curtain = beside[d == 1]
    assert np.all(np.abs(curtain[:, 2] - 0.3) <= 0.02 + 1e-5)
    open_floor = curtain_query.query(-2.0, -2.0)
    assert np.all(open_floor[:, 3] == 1) and np.all(open_floor[:, 4] == 0)


def _naive_select(xyz: np.ndarray, target: int = PRIOR_QUERY_POINTS) -> np.ndarray:
    """The documented procedure written the slow, obvious way (sets and dicts)."""
    n = len(xyz)

    def voxels(k):
        v = 2.0 ** (-k / 16)
        return [tuple(c) for c in np.floor(xyz / v).astype(np.int64)]

    def count(k):
        return len(set(voxels(k)))

    k = min(160, max(0, round(-16 * math.log2(0.025 * math.sqrt(n / target)))))
    if count(k) >= target:
        while k > 0 and count(k - 1) >= target:
            k -= 1
    else:
        while count(k) < target:
            k += 1
    first: dict[tuple, int] = {}
    for row, key in enumerate(voxels(k)):
        first.setdefault(key, row)
    reps = np.array(sorted(first.values()))
    return reps[(np.arange(target) * len(reps)) // target]


@pytest.mark.parametrize("x,z", [(CX, -0.25), (-2.0, -2.0), (3.84, -3.84), (0.9, 0.3)])
def test_subsampling_matches_the_naive_procedure(curtain_query, x, z):
    cand = curtain_query.candidates(x, z)
    xyz = cand[:, :3].astype(np.float64)
    sel = voxel_subsample(xyz)
    np.testing.assert_array_equal(sel, _naive_select(xyz))
    expected = cand[sel].copy()
    expected[:, :3] = (xyz[sel] - [x, 0.0, z]).astype(np.float32)
    assert curtain_query.query(x, z).tobytes() == expected.tobytes()


def test_ladder_rung_is_locally_largest(curtain_query):
    for x, z in [(CX, -0.25), (-1.0, 1.0), (3.9, 3.9)]:
        xyz_t = np.ascontiguousarray(curtain_query.candidates(x, z)[:, :3].astype(np.float64).T)
        k = pr._ladder_rung(xyz_t, PRIOR_QUERY_POINTS)
        assert pr._voxel_count(xyz_t, k) >= PRIOR_QUERY_POINTS
        assert k == 0 or pr._voxel_count(xyz_t, k - 1) < PRIOR_QUERY_POINTS
        # rungs are 4.4 % apart, so only a small share of the kept voxels is dropped at the end
        assert pr._voxel_count(xyz_t, k) < 1.25 * PRIOR_QUERY_POINTS


def test_voxel_grid_is_open3d_s(curtain_query):
    """Same partition as open3d's voxel_down_sample_and_trace with a grid-aligned origin."""
    o3d = pytest.importorskip("open3d")
    xyz = curtain_query.candidates(CX, -0.25)[:, :3].astype(np.float64)
    v = 2.0**-4  # exact in binary, so both sides compute the same floor()
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    lo = np.full(3, -64 * v)
    _, _, traced = cloud.voxel_down_sample_and_trace(v, lo, -lo, False)
    theirs = sorted(tuple(sorted(np.asarray(t).tolist())) for t in traced)
    keys, _ = pr._voxel_keys(np.ascontiguousarray(xyz.T), v)
    groups: dict[int, list[int]] = {}
    for i, key in enumerate(keys.tolist()):
        groups.setdefault(key, []).append(i)
    assert sorted(tuple(g) for g in groups.values()) == theirs


def test_padding_path_outside_the_room(curtain_query):
    # 0.9 m outside the x = +4 wall: only a small cap of the wall and a sliver of floor remain.
    x, z = 4.9, 0.0
    cand = curtain_query.candidates(x, z)
    assert 0 < len(cand) < PRIOR_QUERY_POINTS
    out = curtain_query.query(x, z)
    n = len(cand)
    reps = cand[np.arange(PRIOR_QUERY_POINTS) % n]
    np.testing.assert_array_equal(out[:, 3:], reps[:, 3:])
    np.testing.assert_allclose(out[:, :3], reps[:, :3] - np.float32([x, 0, z]), atol=1e-6)
    far = curtain_query.query(7.0, 0.0)
    assert far.shape == (PRIOR_QUERY_POINTS, 5) and not far.any()


def test_padding_path_tiny_map():
    pts = np.zeros((10, 5), dtype=np.float32)
    pts[:, 0] = np.linspace(-0.5, 0.5, 10)
    pts[:, 3] = 1
    out = local_prior(pts, 0.25, 0.0)
    np.testing.assert_allclose(out[:, 0], pts[np.arange(1024) % 10, 0] - 0.25, atol=1e-7)
    assert np.all(out[:, 3] == 1)
    assert out.tobytes() == PriorQuery(pts).query(0.25, 0.0).tobytes()


def test_from_boxes_equals_generic_query(curtain_prior):
    fast = PriorQuery.from_boxes([CURTAIN, OBSTACLE])
    slow = PriorQuery(curtain_prior)
    for x, z in POSITIONS + [(4.9, 0.0), (CX, 0.0)]:
        assert fast.query(x, z).tobytes() == slow.query(x, z).tobytes()
    assert fast.points.tobytes() == curtain_prior.tobytes()
    assert PriorQuery.from_boxes([CURTAIN, OBSTACLE]) is fast  # cached per map


def test_query_many_and_bad_input(curtain_query):
    pos = np.array([[0.0, -1.1], [0.1, 1.1]])
    many = curtain_query.query_many(pos)
    assert many.shape == (2, PRIOR_QUERY_POINTS, 5)
    assert many[1].tobytes() == curtain_query.query(0.1, 1.1).tobytes()  # the prior at the goal
    with pytest.raises(ValueError):
        curtain_query.query(float("nan"), 0.0)
    with pytest.raises(ValueError):
        PriorQuery(np.zeros((5, 4), dtype=np.float32))


_HASH_SCRIPT = """
import hashlib, numpy as np
from goinav_sim.prior import PriorQuery, build_prior
boxes = [dict(kind="deformable", cx=0.05, cz=0.0, size_x=1.15, size_z=0.04, height=2.0),
         dict(kind="rigid", cx=0.9, cz=0.55, size_x=0.7, size_z=0.08, height=2.0)]
q = PriorQuery.from_boxes(boxes)
h = hashlib.sha256(build_prior(boxes).tobytes())
for x, z in [(0.0, -1.1), (0.05, -0.25), (0.9, 0.4), (-3.84, 3.84), (4.9, 0.0)]:
    h.update(q.query(x, z).tobytes())
print(h.hexdigest())
"""


def test_deterministic_across_processes_and_thread_counts(curtain_query, curtain_prior):
    h = hashlib.sha256(curtain_prior.tobytes())
    for x, z in [(0.0, -1.1), (0.05, -0.25), (0.9, 0.4), (-3.84, 3.84), (4.9, 0.0)]:
        h.update(curtain_query.query(x, z).tobytes())
    env = dict(os.environ, OMP_NUM_THREADS="2")
    out = subprocess.run(
        [sys.executable, "-c", _HASH_SCRIPT], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.strip() == h.hexdigest()


def test_query_speed_report(curtain_query):
    rng = np.random.default_rng([7, 1])
    pos = np.concatenate(
        [rng.uniform(-3.8, 3.8, (100, 2)), np.c_[rng.uniform(-0.7, 0.8, 100), rng.uniform(-0.6, 0.8, 100)]]
    )
    sizes, best = [], []
    for x, z in pos:
        sizes.append(len(curtain_query.candidates(x, z)))
        ts = []
        for _ in range(3):
            t0 = time.perf_counter()
            curtain_query.query(x, z)
            ts.append(time.perf_counter() - t0)
        best.append(min(ts))
    t0 = time.perf_counter()
    build_prior([CURTAIN, OBSTACLE])
    t_build = time.perf_counter() - t0
    print(
        f"\nprior: {len(build_prior([CURTAIN, OBSTACLE]))} points (built in {t_build * 1e3:.1f} ms); query "
        f"candidates median {np.median(sizes):.0f} (min {min(sizes)}, max {max(sizes)}); "
        f"{np.median(best) * 1e3:.2f} ms per query median, {np.percentile(best, 95) * 1e3:.2f} ms p95"
    )


def test_start_and_goal_maps_are_open_floor_and_the_barrier_enters_on_the_way():
    """A.1 samples the start and the goal 1.05-1.15 m from the barrier on opposite sides, and A.2.2
    queries 1 m around the agent: on canonical layouts both local maps are all walkable floor, and
    0.3 m from the start towards the goal the barrier is in the map. Why the terminal objective's
    geometry term carries no direction near the start (docs/evaluation.md, "What the terminal
    objective rewards on goinav-v2")."""
    from goinav_sim.jobs import make_job

    for layout in range(12):
        job = make_job(layout, "aligned-canonical")
        q = PriorQuery.from_boxes(job["map_boxes"])
        s, g = np.array([job["start_x"], job["start_z"]]), np.array([job["goal_x"], job["goal_z"]])
        on_way = s + 0.3 * (g - s) / np.linalg.norm(g - s)
        start, goal, way = q.query_many(np.stack([s, g, on_way]))
        assert (start[:, 3] == 1).all() and (goal[:, 3] == 1).all(), layout
        assert (way[:, 3] == 0).mean() > 0.1, layout
