"""The geodesic oracle (docs/contracts.md, "Scoring"; paper A.1.7) against a heapq Dijkstra reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from geodesic_reference import dijkstra_field, reference_occupancy, reference_point_cell

from eval import geodesic as g


def _random_scene(rng: np.random.Generator) -> np.ndarray:
    """A few rigid boxes of mixed sizes, some thin walls, some crossing the room (disconnected parts)."""
    n = int(rng.integers(1, 7))
    boxes = []
    for _ in range(n):
        if rng.random() < 0.3:  # a long thin wall, sometimes spanning the whole room
            boxes.append((rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(2.0, 8.5), 0.04))
        else:
            boxes.append(
                (
                    rng.uniform(-3.5, 3.5),
                    rng.uniform(-3.5, 3.5),
                    rng.uniform(0.05, 1.5),
                    rng.uniform(0.05, 1.5),
                )
            )
    return np.array(boxes)


def test_constants_mirror_the_simulator():
    from goinav_sim import constants as c

    assert g.ROOM_HALF == c.ROOM_HALF
    assert g.AGENT_RADIUS == c.AGENT_RADIUS
    assert g.GRID_RESOLUTION == c.GRID_RESOLUTION
    assert g.GRID_N * g.GRID_RESOLUTION == pytest.approx(2 * c.ROOM_HALF)
    assert g.WALL_LIMIT == pytest.approx(c.ROOM_HALF - c.AGENT_RADIUS)


def test_cell_centres_and_walls():
    assert g.CELL_CENTRES[0] == pytest.approx(-3.975)
    assert g.CELL_CENTRES[159] == pytest.approx(3.975)
    occ = g.occupancy(np.zeros((0, 4)))
    # |x| > 3.84: centres +-3.875 and beyond are walls, +-3.825 is free.
    assert occ[:3].all() and occ[-3:].all() and occ[:, :3].all() and occ[:, -3:].all()
    assert not occ[3:-3, 3:-3].any()


def test_occupancy_matches_the_contract_text():
    rng = np.random.default_rng([7, 1])
    for _ in range(3):
        boxes = _random_scene(rng)
        assert np.array_equal(g.occupancy(boxes), reference_occupancy(boxes.tolist()))


def test_deformable_and_dynamic_boxes_are_free():
    boxes = [
        {"kind": "deformable", "cx": 0.0, "cz": 0.0, "size_x": 1.2, "size_z": 0.04, "height": 2.0},
        {"kind": "dynamic", "cx": 0.0, "cz": 0.75, "size_x": 1.1, "size_z": 0.08, "height": 2.0},
        {"kind": "rigid", "cx": 1.0, "cz": 2.0, "size_x": 0.2, "size_z": 0.2, "height": 2.0},
    ]
    rigid = g.rigid_box_array(boxes)
    assert rigid.tolist() == [[1.0, 2.0, 0.2, 0.2]]


def test_fast_fields_equal_heapq_dijkstra_on_random_scenes():
    rng = np.random.default_rng([7, 2])
    occs, goals = [], []
    for _ in range(6):
        occ = g.occupancy(_random_scene(rng))
        free_i, free_j = np.nonzero(~occ)
        k = int(rng.integers(free_i.size))
        occs.append(occ)
        goals.append((free_i[k], free_j[k]))
    fast = g.distance_fields(np.stack(occs), np.array(goals))
    for occ, goal, f in zip(occs, goals, fast, strict=True):
        ref = dijkstra_field(occ, goal)
        assert np.array_equal(np.isinf(f), np.isinf(ref))
        finite = np.isfinite(ref)
        np.testing.assert_allclose(f[finite], ref[finite], rtol=0, atol=1e-9)
        assert np.isinf(f[occ]).all()


def test_free_room_distance_is_octile():
    occ = g.occupancy(np.zeros((0, 4)))
    f = g.distance_field(occ, (80, 80))
    # 10 cells along x and 4 along z: 4 diagonals and 6 straight moves.
    assert f[90, 84] == pytest.approx(4 * 0.05 * math.sqrt(2) + 6 * 0.05, abs=1e-12)
    assert f[80, 80] == 0.0


def test_no_corner_cutting():
    # Two boxes touching at a corner leave a diagonal gap that the agent may not squeeze through.
    occ = np.zeros((160, 160), dtype=bool)
    occ[:3] = occ[-3:] = True
    occ[:, :3] = occ[:, -3:] = True
    occ[:80, 80] = True  # a wall along z = const with one opening...
    occ[81:, 80] = True
    occ[80, 80] = False  # ...the opening at i = 80
    f = g.distance_field(occ, (80, 81))
    assert f[80, 79] == pytest.approx(0.1)
    # (79, 79) -> (80, 80) is diagonal but needs (79, 80), occupied, free: so go via (80, 79).
    assert f[79, 79] == pytest.approx(0.15)


def test_point_cells_nearest_free_and_ties():
    occ = g.occupancy(np.array([[0.0, 0.0, 1.2, 0.04]]))
    # Inside the barrier's inflated band, right in front of it: the free cell just below.
    i, j = g.point_cells(np.array([[0.025, -0.18]]), occ)
    assert (int(i[0]), int(j[0])) == (80, 75)
    # The point -4 < x < -3.95 maps to cell 0, a wall cell; nearest free centre is (3, 3) for the corner.
    i, j = g.point_cells(np.array([[-3.99, -3.99]]), occ)
    assert (int(i[0]), int(j[0])) == (3, 3)
    # An exact tie (the same two squared terms summed in either order): the smaller i wins.
    occ2 = np.ones((160, 160), dtype=bool)
    occ2[12, 10] = occ2[10, 12] = False
    c = g.CELL_CENTRES[11]
    i, j = g.point_cells(np.array([[c, c]]), occ2)
    assert (int(i[0]), int(j[0])) == (10, 12)
    rng = np.random.default_rng([7, 3])
    pts = rng.uniform(-4, 4, size=(40, 2))
    pts[:20, 1] = rng.uniform(-0.25, 0.25, 20)  # many inside the barrier's band
    i, j = g.point_cells(pts, occ)
    for p, a, b in zip(pts, i, j, strict=True):
        assert (int(a), int(b)) == reference_point_cell(float(p[0]), float(p[1]), occ)


def test_indices_clip_at_room_edge():
    i, j = g.containing_cells(np.array([[4.0, -4.0], [3.9999, 0.0]]))
    assert i.tolist() == [159, 159] and j.tolist() == [0, 80]


def test_oracle_caches_per_rigid_set_and_goal_cell():
    o = g.GeodesicOracle()
    bar = {"kind": "rigid", "cx": 0.0, "cz": 0.0, "size_x": 1.2, "size_z": 0.04, "height": 2.0}
    curtain = dict(bar, kind="deformable")
    dyn = {"kind": "dynamic", "cx": 0.0, "cz": 0.75, "size_x": 1.1, "size_z": 0.08, "height": 2.0}
    k1 = o.add([bar], (0.025, 1.075))
    k2 = o.add([bar, dyn], (0.03, 1.08))  # same rigid set, same goal cell
    k3 = o.add([curtain], (0.025, 1.075))
    k4 = o.add([bar], (0.5, 1.075))
    assert k1 == k2 and len({k1, k3, k4}) == 3
    d = o.distances(np.array([k1, k3]), np.array([[0.025, -1.075], [0.025, -1.075]]))
    assert o.fields_computed == 3
    assert d[1] == pytest.approx(43 * 0.05)
    assert d[0] > d[1]
    o.distances(np.array([k4]), np.array([[0.0, 0.0]]))
    assert o.fields_computed == 3  # nothing recomputed


def test_unreachable_is_infinite():
    boxes = np.array([[0.0, 0.0, 9.0, 0.04]])  # a wall across the whole room
    occ = g.occupancy(boxes)
    f = g.distance_field(occ, (80, 120))
    assert np.isinf(f[80, 40]) and np.isfinite(f[80, 100])


def test_deterministic_bytes():
    occ = g.occupancy(np.array([[0.1, 0.0, 1.1, 0.04], [1.0, 0.55, 0.7, 0.08]]))
    a = g.distance_field(occ, (80, 101))
    b = g.distance_field(occ.copy(), (80, 101))
    assert a.tobytes() == b.tobytes()


def test_serpentine_needs_many_rounds_and_still_matches():
    # Walls alternately open at the left and right end: the shortest path turns many times, so the
    # sweeps need several rounds; the fixed-point test must not stop early.
    occ = g.occupancy(np.zeros((0, 4)))
    for k, j in enumerate(range(15, 150, 12)):
        occ[3:-3, j] = True
        if k % 2:
            occ[4:7, j] = False
        else:
            occ[-7:-4, j] = False
    goal = (80, 5)
    fast, rounds = g._fields_batch(occ[None], np.array([goal]))
    ref = dijkstra_field(occ, goal)
    assert rounds > 3
    assert np.array_equal(np.isinf(fast[0]), np.isinf(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(fast[0][fin], ref[fin], rtol=0, atol=1e-9)
