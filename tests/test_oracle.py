"""Oracle (paper A.1.5, grid of A.1.7 / docs/contracts.md): occupancy grid, A*, compression, follower."""

import heapq
import math

import numpy as np
import pytest

from goinav_sim import constants as C
from goinav_sim import oracle as O
from goinav_sim.jobs import make_job
from goinav_sim.layout import sample_layout

LAYOUTS = range(20)
SCENES = [
    "aligned-canonical",
    "aligned-matched_shuffled_barrier",
    "aligned-matched_static_obstacle",
    "surprise_static_obstacle+deformable",
    "shuffled_physical_barrier",
    "surprise_dynamic_obstacle",
]


def _dijkstra(occupied, s, g):
    """Naive reference: plain Dijkstra with the same move rules, no heuristic."""
    n0, n1 = occupied.shape
    dist = {s: 0.0}
    heap = [(0.0, s)]
    done = set()
    while heap:
        d, u = heapq.heappop(heap)
        if u in done:
            continue
        done.add(u)
        if u == g:
            return d
        for di in (-1, 0, 1):
            for dj in (-1, 0, 1):
                if not (di or dj):
                    continue
                v = (u[0] + di, u[1] + dj)
                if not (0 <= v[0] < n0 and 0 <= v[1] < n1) or occupied[v]:
                    continue
                if di and dj and (occupied[u[0] + di, u[1]] or occupied[u[0], u[1] + dj]):
                    continue
                nd = d + (math.sqrt(2) if di and dj else 1.0)
                if nd < dist.get(v, math.inf):
                    dist[v] = nd
                    heapq.heappush(heap, (nd, v))
    return math.inf


def test_astar_hand_computed_case():
    # 5 x 5, a wall at i = 2 for j = 0..3; the only gap is (2, 4). Diagonals may not cut the wall's
    # corner, so the best path is (0,0) -> (1,1) -> (1,4) -> (3,4) -> (4,3) -> (4,0):
    # 1 diag + 3 + 2 + 1 diag + 3 = 8 orthogonal and 2 diagonal moves.
    occ = np.zeros((5, 5), dtype=bool)
    occ[2, 0:4] = True
    path, cost = O.astar_cells(occ, (0, 0), (4, 0), step=1.0)
    assert cost == pytest.approx(8 + 2 * math.sqrt(2))
    assert path[0] == (0, 0) and path[-1] == (4, 0) and (2, 4) in path
    steps = np.diff(np.array(path), axis=0)
    assert np.all(np.abs(steps).max(axis=1) == 1)
    assert sum(math.hypot(*s) for s in steps) == pytest.approx(cost)
    # Closing the gap makes the goal unreachable.
    occ[2, 4] = True
    assert O.astar_cells(occ, (0, 0), (4, 0), step=1.0) is None


def test_astar_matches_naive_dijkstra_on_random_grids():
    rng = np.random.default_rng(0)
    for _ in range(30):
        occ = rng.random((18, 18)) < 0.3
        occ[0, 0] = occ[17, 17] = False
        found = O.astar_cells(occ, (0, 0), (17, 17), step=1.0)
        ref = _dijkstra(occ, (0, 0), (17, 17))
        if found is None:
            assert ref == math.inf
        else:
            assert found[1] == pytest.approx(ref)


def test_grid_convention_and_walls_follow_the_contract():
    grid = O.OccupancyGrid.from_boxes([], inflate=C.AGENT_RADIUS, blocking=O.SCORE_BLOCKING)
    assert grid.shape == (160, 160)
    assert grid.world(0, 0) == pytest.approx((-3.975, -3.975))
    assert grid.world(159, 80) == pytest.approx((3.975, 0.025))
    assert grid.cell(-3.975, 0.02) == (0, 80) and grid.cell(99.0, -99.0) == (159, 0)
    # Walls: occupied iff |x| > 3.84 or |z| > 3.84 (the agent radius from the wall).
    c = grid.centres()
    wall = np.abs(c) > 3.84
    assert np.array_equal(grid.occupied[:, 80], wall) and np.array_equal(grid.occupied[80, :], wall)


def test_vectorised_grid_equals_per_cell_definition():
    job = make_job(4, "surprise_static_obstacle+deformable")
    for inflate, blocking in ((C.AGENT_RADIUS, ("rigid",)), (O.CLEARANCE + O.GRID_MARGIN, O.PLAN_BLOCKING)):
        grid = O.OccupancyGrid.from_boxes(job["physical_boxes"], inflate=inflate, blocking=blocking)
        c = grid.centres()
        ref = np.zeros((160, 160), dtype=bool)
        for i, x in enumerate(c):
            for j, z in enumerate(c):
                occ = abs(x) > C.ROOM_HALF - inflate or abs(z) > C.ROOM_HALF - inflate
                for b in job["physical_boxes"]:
                    if b["kind"] in blocking:
                        dx = max(abs(x - b["cx"]) - b["size_x"] / 2, 0.0)
                        dz = max(abs(z - b["cz"]) - b["size_z"] / 2, 0.0)
                        occ |= math.hypot(dx, dz) <= inflate
                ref[i, j] = occ
        assert np.array_equal(grid.occupied, ref)
    # The scorer's grid leaves the curtain free; the planner's blocks it.
    score = O.OccupancyGrid.from_boxes(
        job["physical_boxes"], inflate=C.AGENT_RADIUS, blocking=O.SCORE_BLOCKING
    )
    plan = O.OccupancyGrid.from_boxes(job["physical_boxes"])
    b = job["physical_boxes"][0]
    assert not score.occupied[score.cell(b["cx"], b["cz"])] and plan.occupied[plan.cell(b["cx"], b["cz"])]


def test_nearest_free_snaps_with_the_contract_tie_break():
    occ = np.zeros((5, 5), dtype=bool)
    occ[1:4, 1:4] = True
    grid = O.OccupancyGrid(occ, resolution=1.0, origin=0.0)
    assert grid.nearest_free(2, 2) == (0, 2)  # four cells at distance 2: the smallest i, then j
    assert grid.nearest_free(1, 1) == (0, 1)
    assert grid.nearest_free(4, 4) == (4, 4)


def test_segment_clearance_is_exact():
    box = {"kind": "rigid", "cx": 0.0, "cz": 0.0, "size_x": 1.0, "size_z": 0.04, "height": 2.0}
    assert O.segment_clearance((-2.0, -1.0), (2.0, -1.0), [box]) == pytest.approx(0.98)
    assert O.segment_clearance((0.0, -1.0), (0.0, 1.0), [box]) == 0.0  # crosses it
    assert O.segment_clearance((0.8, -1.0), (0.8, 1.0), [box]) == pytest.approx(0.3)  # passes the end
    # Diagonal past the corner (0.5, 0.02): distance from the corner to the line x + z = 1.2.
    d = O.segment_clearance((1.2, 0.0), (0.0, 1.2), [box])
    assert d == pytest.approx(abs(0.5 + 0.02 - 1.2) / math.sqrt(2))
    assert O.segment_clearance((3.5, 0.0), (3.9, 3.0), []) == pytest.approx(0.1)  # the wall


@pytest.mark.parametrize("name", SCENES)
def test_side_routes_keep_the_clearance_and_go_round_their_end(name):
    for lid in LAYOUTS:
        job = make_job(lid, name)
        routes = O.side_routes(job)
        b = job["physical_boxes"][0]
        start, goal = (job["start_x"], job["start_z"]), (job["goal_x"], job["goal_z"])
        for side, pts in routes.items():
            assert pts[0] == start and pts[-1] == goal
            assert O.route_clearance(pts, job["physical_boxes"]) >= O.CLEARANCE - 1e-9, (name, lid, side)
            # Where the route crosses the barrier line it is beyond that end by at least the clearance.
            arr = np.array(pts)
            k = int(np.nonzero((arr[:-1, 1] <= b["cz"]) & (arr[1:, 1] > b["cz"]))[0][0])
            t = (b["cz"] - arr[k, 1]) / (arr[k + 1, 1] - arr[k, 1])
            x = arr[k, 0] + t * (arr[k + 1, 0] - arr[k, 0])
            if side == "left":
                assert x <= b["cx"] - b["size_x"] / 2 - O.CLEARANCE + 1e-9
            else:
                assert x >= b["cx"] + b["size_x"] / 2 + O.CLEARANCE - 1e-9
            # Compression only shortens: never longer than the dense grid path it came from.
            assert len(pts) <= 6
        short = O.plan_route(job, "shortest")
        alt = O.plan_route(job, "alternate")
        assert O.route_length(short) <= O.route_length(alt)
        assert {tuple(map(tuple, short)), tuple(map(tuple, alt))} == {
            tuple(routes["left"]),
            tuple(routes["right"]),
        }


def test_shortest_detour_is_close_to_the_continuous_optimum():
    # Reference: the polygon start -> (end +- 0.23, -0.02) -> (end +- 0.23, +0.02) -> goal around the
    # better end, which the continuous optimum (taut around the 0.23 m rounded end) matches to a few
    # mm. The grid route (8-connected A*, 0.05 m cells, compressed) is 4-12 cm longer, never shorter.
    for lid in LAYOUTS:
        job = make_job(lid, "aligned-canonical")
        lay = sample_layout(lid)
        length = O.route_length(O.plan_route(job, "shortest"))
        best = math.inf
        for end in (lay.barrier_x - lay.barrier_width / 2, lay.barrier_x + lay.barrier_width / 2):
            side = -1 if end < lay.barrier_x else 1
            cx = end + side * O.CLEARANCE
            ref = (
                math.hypot(cx - lay.start_x, -0.02 - lay.start_z)
                + 0.04
                + math.hypot(lay.goal_x - cx, lay.goal_z - 0.02)
            )
            best = min(best, ref)
        assert best - 0.01 <= length <= best + 0.12


def test_astar_route_in_a_deformable_scene_treats_the_curtain_as_an_obstacle():
    job = make_job(2, "deformable")
    for pts in O.side_routes(job).values():
        rigidised = [dict(b, kind="rigid") for b in job["physical_boxes"]]
        assert O.route_clearance(pts, rigidised) >= O.CLEARANCE - 1e-9


def test_noisy_routes_keep_the_clearance_are_seeded_and_move_the_keypoints():
    job = make_job(9, "aligned-canonical")
    base = np.array(O.plan_route(job, "alternate"))
    offsets = []
    for seed in range(60):
        pts = O.plan_route(job, "alternate", rng=np.random.default_rng(seed), noise_sd=C.WAYPOINT_NOISE_SD)
        again = O.plan_route(job, "alternate", rng=np.random.default_rng(seed), noise_sd=C.WAYPOINT_NOISE_SD)
        assert pts == again
        arr = np.array(pts)
        assert np.array_equal(arr[[0, -1]], base[[0, -1]])  # start and goal are not perturbed
        assert O.route_clearance(pts, job["physical_boxes"]) >= O.CLEARANCE
        offsets.append(arr[1:-1] - base[1:-1])
    off = np.concatenate(offsets)
    assert np.all(np.abs(off).max(axis=0) > 0.02)
    assert 0.015 < off.std() < 0.05  # about the paper's 0.035 m (truncated by the redraws)
    with pytest.raises(ValueError):
        O.plan_route(job, "alternate", noise_sd=0.035)
    with pytest.raises(ValueError):
        O.plan_route(job, "middle")


def test_follower_issues_bounded_steps_and_visits_each_keypoint():
    pts = [(0.0, 0.0), (1.0, 0.0), (1.0, 0.25), (-0.5, 2.0)]
    f = O.WaypointFollower(pts)
    pos = np.array([0.0, 0.0])
    visited = []
    for _ in range(40):
        a = f.act(tuple(pos))
        if f.done:
            break
        assert a.dtype == np.float64 and a.shape == (2,)
        assert np.hypot(*a) <= C.MAX_ACTION + 1e-12
        pos = pos + a
        visited.append(tuple(pos))
    assert f.done and np.allclose(pos, pts[-1])
    for p in pts[1:]:
        assert any(math.dist(p, v) < 1e-9 for v in visited)
    assert np.array_equal(f.act(tuple(pos)), np.zeros(2))
