"""Jobs (docs/contracts.md) and the scene variants behind them (paper A.1.2, A.1.3, A.1.5)."""

import copy
import hashlib
import json
import math
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest

from goinav_sim import constants as C
from goinav_sim import inconsistencies as inc
from goinav_sim.condition import Condition, aligned_variants, all_conditions, geometries
from goinav_sim.jobs import (
    JOB_COLUMNS,
    check_job_feasible,
    default_job,
    job_condition,
    make_job,
    validate_job,
)
from goinav_sim.layout import sample_layout
from goinav_sim.oracle import PLAN_BLOCKING, OccupancyGrid

LAYOUTS = range(0, 40)
CLEAR = C.AGENT_RADIUS + C.PLANNER_CLEARANCE


def _barrier(lay, dx=0.0, dz=0.0, kind="rigid"):
    return {
        "kind": kind,
        "cx": lay.barrier_x + dx,
        "cz": dz,
        "size_x": lay.barrier_width,
        "size_z": 0.04,
        "height": 2.0,
    }


def _static(lay):
    s = (-1, -1, 0, 1, 1)[lay.layout_id % 5]
    return {
        "kind": "rigid",
        "cx": lay.barrier_x + 0.95 * s,
        "cz": 0.55,
        "size_x": 0.7,
        "size_z": 0.08,
        "height": 2.0,
    }


def _expected(layout_id: int, cond: Condition):
    """The paper's description of each condition, written out independently of the variant modules."""
    lay = sample_layout(layout_id)
    dx, dz = inc.shuffle_displacement(lay)
    canon = [_barrier(lay)]
    shifted = [_barrier(lay, dx, dz)]
    dyn = {"kind": "dynamic", "cx": 0.0, "cz": 0.75, "size_x": 1.10, "size_z": 0.08, "height": 2.0}
    table = {
        "canonical": (canon, canon),
        "matched_shuffled_barrier": (shifted, shifted),
        "matched_static_obstacle": (canon + [_static(lay)], canon + [_static(lay)]),
        "shuffled_physical_barrier": (shifted, canon),
        "shuffled_map_barrier": (canon, shifted),
        "surprise_static_obstacle": (canon + [_static(lay)], canon),
        "phantom_static_obstacle": (canon, canon + [_static(lay)]),
        "surprise_dynamic_obstacle": (canon + [dyn], canon),
        None: (canon, canon),
    }
    phys, mp = copy.deepcopy(table[cond.aligned_variant or cond.geometry])
    if cond.deformable:
        phys[0]["kind"] = mp[0]["kind"] = "deformable"
    return phys, mp


def _close(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x["kind"] == y["kind"]
        for k in ("cx", "cz", "size_x", "size_z", "height"):
            assert math.isclose(x[k], y[k], abs_tol=1e-12), (k, x, y)


@pytest.mark.parametrize("cond", all_conditions(), ids=lambda c: c.name)
def test_every_condition_changes_exactly_what_the_paper_says(cond):
    for lid in range(0, 10):
        job = make_job(lid, cond)
        phys, mp = _expected(lid, cond)
        _close(job["physical_boxes"], phys)
        _close(job["map_boxes"], mp)
        lay = sample_layout(lid)
        assert (job["start_x"], job["start_z"], job["goal_x"], job["goal_z"]) == (
            lay.start_x,
            lay.start_z,
            lay.goal_x,
            lay.goal_z,
        )


@pytest.mark.parametrize("cond", all_conditions(), ids=lambda c: c.name)
def test_job_contract_and_determinism(cond):
    job = make_job(93, cond)
    assert tuple(job) == JOB_COLUMNS
    assert job["job_id"] == f"L0093-{cond.name}"
    assert job["group"] == cond.group and job_condition(job) == cond
    assert job["max_blocks"] == 60 and job["success_radius"] == 0.35
    assert validate_job(job) == job
    assert make_job(93, cond.name) == job
    assert json.dumps(make_job(93, cond)).encode() == json.dumps(job).encode()
    for b in job["physical_boxes"] + job["map_boxes"]:
        assert type(b["cx"]) is float and type(b["kind"]) is str
    assert type(job["deformable"]) is bool and type(job["layout_id"]) is int


def _digest():
    jobs = [make_job(i, c) for i in range(4) for c in all_conditions()]
    return hashlib.sha256(json.dumps(jobs).encode()).hexdigest()


def test_jobs_are_identical_in_a_second_process():
    code = "import tests.test_jobs as t; print(t._digest())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == _digest()


# Pinned: layouts, scene variants and job layout are a versioned contract (a change to any of them
# changes every dataset and suite built from it). Update only with a version bump and a changelog note.
GOLDEN_JOBS_SHA256 = "ab030e1150c8254119b83a8e68c0addb77250c40cd85fd88e8a9816af8eff332"


def test_jobs_match_the_pinned_golden_digest():
    assert _digest() == GOLDEN_JOBS_SHA256


def test_job_ids_are_unique_over_the_grid():
    ids = [make_job(i, c)["job_id"] for i in range(3) for c in all_conditions()]
    assert len(ids) == len(set(ids)) == 3 * 50


def test_static_obstacle_cycle_is_40_20_40():
    sides = [inc.static_obstacle_side(i) for i in range(100)]
    assert sides.count(-1) == 40 and sides.count(0) == 20 and sides.count(1) == 40
    for start in range(0, 95):  # any five consecutive layouts hold the exact split
        window = sides[start : start + 5]
        assert sorted(window) == [-1, -1, 0, 1, 1]
    for i in range(20):
        lay = sample_layout(i)
        box = make_job(i, "surprise_static_obstacle")["physical_boxes"][1]
        assert box["cx"] == pytest.approx(lay.barrier_x + 0.95 * sides[i]) and box["cz"] == 0.55


def test_shuffle_displacement_is_bounded_spread_and_shared():
    d = np.array([inc.shuffle_displacement(sample_layout(i)) for i in range(500)])
    assert np.abs(d).max() <= C.SHUFFLE_MAX
    # Uniform on [-0.4, 0.4] per axis: fills the range, sd 0.8 / sqrt 12.
    assert d.min(axis=0).max() < -0.38 and d.max(axis=0).min() > 0.38
    assert np.all(np.abs(d.std(axis=0) - 0.8 / math.sqrt(12)) < 0.02)
    assert abs(np.corrcoef(d.T)[0, 1]) < 0.15
    for i in range(10):
        phys = make_job(i, "shuffled_physical_barrier")["physical_boxes"][0]
        mp = make_job(i, "shuffled_map_barrier")["map_boxes"][0]
        both = make_job(i, "aligned-matched_shuffled_barrier")
        assert phys == mp == both["physical_boxes"][0] == both["map_boxes"][0]


# Every registered aligned variant and geometry (so a new variant file is checked too), and a curtain.
GEOMETRY_CONDITIONS = [
    *(f"aligned-{v}" for v in aligned_variants()),
    *geometries(),
    "shuffled_physical_barrier+deformable",
]


@pytest.mark.parametrize("name", GEOMETRY_CONDITIONS)
def test_start_goal_free_and_goal_reachable_in_scene_and_map(name):
    for lid in range(0, 30):
        job = make_job(lid, name)
        start, goal = (job["start_x"], job["start_z"]), (job["goal_x"], job["goal_z"])
        for which in ("physical_boxes", "map_boxes"):
            boxes = job[which]
            # The dynamic obstacle's whole swept band counts here: start and goal clear of it at any block.
            for b in boxes:
                hx = b["size_x"] / 2 + (C.DYNAMIC_OBSTACLE_AMPLITUDE if b["kind"] == "dynamic" else 0.0)
                for px, pz in (start, goal):
                    dx = max(abs(px - b["cx"]) - hx, 0.0)
                    dz = max(abs(pz - b["cz"]) - b["size_z"] / 2, 0.0)
                    assert math.hypot(dx, dz) >= CLEAR, (name, lid, which, b)
            grid = OccupancyGrid.from_boxes(boxes, blocking=PLAN_BLOCKING)
            assert not grid.occupied[grid.cell(*start)] and not grid.occupied[grid.cell(*goal)]
        check_job_feasible(job)  # and A* finds a route in the scene and in the map


def test_feasibility_check_refuses_blocked_jobs():
    job = make_job(0, "surprise_static_obstacle")
    check_job_feasible(job)
    wall = {"kind": "rigid", "cx": 0.0, "cz": 0.5, "size_x": 8.0, "size_z": 0.1, "height": 2.0}
    with pytest.raises(ValueError, match="no collision-free route"):
        check_job_feasible(dict(job, physical_boxes=[*job["physical_boxes"], wall]))
    near = dict(wall, cx=job["goal_x"], cz=job["goal_z"] - 0.25, size_x=0.2)
    with pytest.raises(ValueError, match="the goal is within"):
        check_job_feasible(dict(job, map_boxes=[*job["map_boxes"], near]))


def test_start_and_goal_keep_the_clearance_over_many_layouts():
    # Closed form over 500 layouts and every geometry (the A* check above covers routes on 30).
    for lid in range(500):
        for name in GEOMETRY_CONDITIONS[:-1]:
            job = make_job(lid, name)
            for b in job["physical_boxes"] + job["map_boxes"]:
                hx = b["size_x"] / 2 + (C.DYNAMIC_OBSTACLE_AMPLITUDE if b["kind"] == "dynamic" else 0.0)
                for px, pz in ((job["start_x"], job["start_z"]), (job["goal_x"], job["goal_z"])):
                    d = math.hypot(
                        max(abs(px - b["cx"]) - hx, 0.0), max(abs(pz - b["cz"]) - b["size_z"] / 2, 0.0)
                    )
                    assert d >= CLEAR, (name, lid, b)


def test_default_job_is_the_canonical_job_of_layout_seed():
    assert default_job(5) == make_job(5, "aligned-canonical")
    assert default_job(5)["job_id"] == "L0005-aligned-canonical"
    with pytest.raises(ValueError):
        default_job(-1)


def test_validate_job_normalises_a_parquet_round_trip():
    job = make_job(11, "surprise_dynamic_obstacle+deformable+occlusion")
    back = pa.Table.from_pylist([job]).to_pylist()[0]
    assert validate_job(back) == job
    numpyish = dict(
        job, layout_id=np.int64(11), start_x=np.float64(job["start_x"]), deformable=np.bool_(True)
    )
    out = validate_job(numpyish)
    assert out == job and type(out["layout_id"]) is int and type(out["deformable"]) is bool


def _bad(**changes):
    job = make_job(3, "shuffled_physical_barrier+deformable")
    job.update(changes)
    return job


def _bad_box(which, n, **changes):
    job = make_job(3, "surprise_static_obstacle")
    job[which] = copy.deepcopy(job[which])
    job[which][n].update(changes)
    return job


@pytest.mark.parametrize(
    "job, column",
    [
        ({k: v for k, v in make_job(3, "gaussian").items() if k != "goal_z"}, "goal_z"),
        (_bad(job_id=""), "job_id"),
        (_bad(group="aligned"), "group"),
        (_bad(geometry="teleport"), "geometry"),
        (_bad(noise="blur"), "noise"),
        (_bad(deformable="yes"), "deformable"),
        (_bad(aligned_variant="canonical"), "inconsistent"),
        (_bad(layout_id=True), "layout_id"),
        (_bad(layout_id=-4), "layout_id"),
        (_bad(layout_id=2.0), "layout_id"),
        (_bad(start_x=float("nan")), "start_x"),
        (_bad(goal_z=3.95), "goal_z"),
        (_bad(start_z="-1.1"), "start_z"),
        (_bad(max_blocks=0), "max_blocks"),
        (_bad(max_blocks=60.0), "max_blocks"),
        (_bad(success_radius=-0.35), "success_radius"),
        (_bad(physical_boxes=[]), "physical_boxes"),
        (_bad(map_boxes="none"), "map_boxes"),
        (_bad_box("physical_boxes", 1, kind="glass"), "physical_boxes[1].kind"),
        (_bad_box("physical_boxes", 0, size_x=0.0), "physical_boxes[0].size_x"),
        (_bad_box("physical_boxes", 1, cz=float("inf")), "physical_boxes[1].cz"),
        (_bad_box("physical_boxes", 1, cx=7.0), "physical_boxes[1].cx"),
        (_bad_box("physical_boxes", 0, height=9.0), "physical_boxes[0].height"),
        (_bad_box("map_boxes", 0, kind="dynamic"), "map_boxes[0].kind"),
        (_bad_box("map_boxes", 0, colour="red"), "map_boxes[0]"),
    ],
)
def test_validate_job_rejects_and_names_the_problem(job, column):
    with pytest.raises(ValueError, match=column.replace("[", r"\[").replace("]", r"\]")):
        validate_job(job)


def test_unknown_conditions_raise():
    with pytest.raises(ValueError):
        make_job(0, "teleporting_barrier")
    with pytest.raises(ValueError):
        make_job(0, 7)


def test_registry_names_every_variant_once():
    assert set(inc.REGISTRY) == {
        "canonical",
        "matched_shuffled_barrier",
        "matched_static_obstacle",
        "shuffled_physical_barrier",
        "shuffled_map_barrier",
        "surprise_static_obstacle",
        "phantom_static_obstacle",
        "surprise_dynamic_obstacle",
        "deformable",
    }
    for name, variant in inc.REGISTRY.items():
        doc = type(variant).__module__
        module_doc = sys.modules[doc].__doc__
        for heading in ("Physical scene", "Map", "Randomised", "Success"):
            assert heading in module_doc, (name, heading)
    with pytest.raises(ValueError):
        inc.register(type("Dup", (inc.SceneVariant,), {"name": "canonical"}))
