"""eval.score: golden rollouts with hand-computed SoftSPL, the mean +- sd convention, groups, JSON.

Geometry used by the goldens (docs/contracts.md grid: cell (i, j) centred at (-3.975 + 0.05 i,
-3.975 + 0.05 j), a point in cell floor((x + 4) / 0.05)):

- start S = (0.025, -1.075) is cell (80, 58); goal G = (0.025, 1.075) is cell (80, 101).
- A rigid barrier at (0, 0), 1.2 x 0.04 m, inflated by 0.16 m, occupies rows j = 76..83
  (z = -0.175..0.175). Its rightmost occupied cell is i = 92 in rows 76 and 83 (corner distance
  sqrt(0.025^2 + 0.155^2) = 0.157 <= 0.16, next 0.172 > 0.16), i = 93 in rows 77 and 82, and i = 94
  in rows 78..81 (x = 0.725 is 0.125 from the end, x = 0.775 is 0.175). Mirror image on the left
  (i >= 65 occupied in rows 78..81).
- Through that barrier from S to G: the path must visit rows 78..81 at i >= 95. Cheapest: S to
  (95, 78) (di = 15, dj = 20: 15 diagonals + 5 straight, realised diagonals first so it never clips
  the barrier corner), 3 straight up to (95, 81), then 15 diagonals + 5 straight to G:
  d0 = 30 * 0.05 sqrt(2) + 13 * 0.05 = 2.771320. The left way needs i <= 64: 16 columns, longer.
- With the curtain (deformable) instead, nothing but walls is occupied: d0 = 43 * 0.05 = 2.15.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pytest
from score_factories import box, job, rollouts_table, synthetic_job, write_suite

from eval import score as sc

STEP = 0.05
DIAG = 0.05 * math.sqrt(2.0)
S = (0.025, -1.075)
G = (0.025, 1.075)
BARRIER = box("rigid", 0.0, 0.0, 1.2, 0.04)
CURTAIN = box("deformable", 0.0, 0.0, 1.2, 0.04)
PILLAR = box("rigid", 1.0, 2.0, 0.2, 0.2)


def _score(tmp_path, jobs, rows):
    write_suite(tmp_path / "suite.parquet", jobs)
    suite = sc.read_suite(tmp_path / "suite.parquet")
    ro = sc.rollouts_from_table(rollouts_table(rows), "rollouts.parquet")
    return suite, sc.score_rollouts(suite, ro)


def _one(tmp_path, physical, positions, deformable=False):
    j = job("j", S, G, physical, deformable=deformable, aligned_variant="canonical")
    _, per = _score(tmp_path, [j], [("j", 42, positions, False)])
    return per.row(0, named=True)


def _straight(zs):
    return [(0.025, z) for z in zs]


def test_golden_straight_through_curtain(tmp_path):
    # z = -1.075 + 0.4 k: at k = 5, z = 0.925 is 0.15 m from G (<= 0.35): success at block 5.
    pos = _straight(-1.075 + 0.4 * np.arange(6))
    r = _one(tmp_path, [CURTAIN], pos, deformable=True)
    d0 = 43 * STEP  # cells 58 -> 101 along z, the curtain is free space: 2.15
    dT = 3 * STEP  # z = 0.925 is cell 98 (floor(4.925 / 0.05)), 3 cells from 101: 0.15
    L = 5 * 0.4  # 2.0
    P = 1 - dT / d0  # 0.930233
    E = d0 / max(d0, L)  # 1.0
    assert r["success"] and r["K"] == 5
    assert r["d0"] == pytest.approx(d0, abs=1e-9)
    assert r["dT"] == pytest.approx(dT, abs=1e-9)
    assert r["L"] == pytest.approx(L, abs=1e-9)
    assert r["softspl"] == pytest.approx(P * E, abs=1e-9)
    assert r["softspl"] == pytest.approx(0.930233, abs=1e-6)


def test_golden_detour_round_rigid_barrier(tmp_path):
    # Every step is 0.4 m: (0.24, 0.32) or (0.32, 0.24) or (0, 0.4). p7 is 0.01 m from G; p6 is
    # |(0.24, 0.31)| = 0.392 m away (> 0.35), so success is at block 7.
    pos = [
        S,
        (0.265, -0.755),
        (0.505, -0.435),
        (0.825, -0.195),
        (0.825, 0.205),
        (0.505, 0.445),
        (0.265, 0.765),
        (0.025, 1.085),
    ]
    r = _one(tmp_path, [BARRIER], pos)
    d0 = 30 * DIAG + 13 * STEP  # the right-hand detour (module docstring): 2.771320
    dT = 0.0  # p7 lies in the goal's own cell (80, 101)
    L = 7 * 0.4  # 2.8
    P, E = 1.0, d0 / max(d0, L)  # E = 2.771320 / 2.8 = 0.989757
    assert r["success"] and r["K"] == 7
    assert r["d0"] == pytest.approx(d0, abs=1e-9)
    assert r["dT"] == dT
    assert r["L"] == pytest.approx(L, abs=1e-9)
    assert r["softspl"] == pytest.approx(P * E, abs=1e-9)
    assert r["softspl"] == pytest.approx(0.989757, abs=1e-6)


def test_golden_stall(tmp_path):
    # 60 blocks without moving in front of the rigid barrier.
    r = _one(tmp_path, [BARRIER], [S] * 61)
    d0 = 30 * DIAG + 13 * STEP
    # K = 60, L = 0, dT = d0: P = max(0, 1 - 1) = 0, E = d0 / max(d0, 0) = 1, SoftSPL = 0.
    assert not r["success"] and r["K"] == 60
    assert r["L"] == 0.0
    assert r["d0"] == pytest.approx(d0, abs=1e-9) and r["dT"] == r["d0"]
    assert r["P"] == 0.0 and r["E"] == 1.0 and r["softspl"] == 0.0


def test_golden_past_60_blocks(tmp_path):
    # 60 blocks creeping 0.02 m along z, then 5 more blocks jump onto the goal: those are past
    # max_blocks = 60 and never count, so there is no success.
    pos = _straight(-1.075 + 0.02 * np.arange(61)) + [G] * 5
    r = _one(tmp_path, [CURTAIN], pos, deformable=True)
    d0 = 43 * STEP  # 2.15
    dT = 19 * STEP  # z_60 = 0.125 is cell 82 (floor(4.125 / 0.05)); 101 - 82 = 19 cells: 0.95
    L = 60 * 0.02  # 1.2
    P, E = 1 - dT / d0, 1.0  # 1.2 / 2.15 = 0.558140; L < d0 so E = 1
    assert not r["success"] and r["K"] == 60
    assert r["dT"] == pytest.approx(dT, abs=1e-9)
    assert r["L"] == pytest.approx(L, abs=1e-9)
    assert r["softspl"] == pytest.approx(P * E, abs=1e-9)
    assert r["softspl"] == pytest.approx(0.558140, abs=1e-6)


def test_golden_success_then_keeps_moving(tmp_path):
    # The curtain golden, but the agent drives on 1.2 m past the goal (z up to 2.125, cell 122).
    # Evaluation ends at the first successful block (k = 5): same numbers as the straight golden,
    # not L = 3.2 and dT = 21 cells.
    pos = _straight(-1.075 + 0.4 * np.arange(9))
    r = _one(tmp_path, [CURTAIN], pos, deformable=True)
    assert r["success"] and r["K"] == 5
    assert r["L"] == pytest.approx(2.0, abs=1e-9)
    assert r["dT"] == pytest.approx(3 * STEP, abs=1e-9)
    assert r["softspl"] == pytest.approx(1 - 0.15 / 2.15, abs=1e-9)


def test_golden_final_position_in_occupied_cell(tmp_path):
    # Curtain at z = 0 plus a rigid pillar at (1.0, 2.0), 0.2 x 0.2 m. The agent goes straight up
    # through the curtain, veers right past the goal (never within 0.35 m: closest is p3 at 0.95 m,
    # p5 at 0.571 m, p6 at 0.72 m) and ends pressed into the pillar at p8 = (1.01, 1.80).
    pos = [
        S,
        (0.025, -0.675),
        (0.025, -0.275),
        (0.025, 0.125),
        (0.265, 0.445),
        (0.505, 0.765),
        (0.745, 1.085),
        (0.985, 1.405),
        (1.01, 1.80),
    ]
    r = _one(tmp_path, [CURTAIN, PILLAR], pos, deformable=True)
    d0 = 43 * STEP  # the pillar is far from the straight line: 2.15
    # p8 is in cell (100, 116), centre (1.025, 1.825), 0.075 m from the pillar: occupied. Free
    # centres below the pillar start at z = 1.725 (j = 114; 1.775 is 0.125 m away); the nearest to p8
    # is (100, 114), 0.0765 m away. From there to G (80, 101): di = 20, dj = 13 in open floor, so
    # 13 diagonals + 7 straight = 1.269239.
    dT = 13 * DIAG + 7 * STEP
    L = 7 * 0.4 + math.hypot(0.025, 0.395)  # 2.8 + 0.395790 = 3.195790
    P = 1 - dT / d0  # 0.409656
    E = d0 / max(d0, L)  # 0.672760
    assert not r["success"] and r["K"] == 8
    assert r["dT"] == pytest.approx(dT, abs=1e-9)
    assert r["L"] == pytest.approx(L, abs=1e-9)
    assert r["softspl"] == pytest.approx(P * E, abs=1e-9)
    assert r["softspl"] == pytest.approx(0.275601, abs=1e-6)


def test_d0_zero_and_no_blocks_conventions(tmp_path):
    # Start in the goal's cell: SoftSPL 1 if it ends there, 0 if it wanders off (documented decision).
    j1 = job("home", G, G, [BARRIER])
    j2 = job("away", G, G, [BARRIER])
    j3 = job("none", S, G, [BARRIER])
    away = [G, (0.025, 1.5), (0.025, 2.0)]
    _, per = _score(
        tmp_path, [j1, j2, j3], [("home", 1, [G, G], True), ("away", 1, away, True), ("none", 1, [S], False)]
    )
    rows = {r["job_id"]: r for r in per.iter_rows(named=True)}
    assert rows["home"]["d0"] == 0.0 and rows["home"]["softspl"] == 1.0 and rows["home"]["success"]
    # "away" succeeds at block... never: the goal check starts at block 1, which is 0.425 m away.
    assert rows["away"]["d0"] == 0.0 and rows["away"]["softspl"] == 0.0 and not rows["away"]["success"]
    # No executed block: K = 0, L = 0, dT = d0, P = 0.
    assert rows["none"]["K"] == 0 and rows["none"]["L"] == 0.0 and rows["none"]["softspl"] == 0.0


def test_unreachable_goal_scores_zero(tmp_path):
    wall = box("rigid", 0.0, 0.0, 9.0, 0.04)
    r = _one(tmp_path, [wall], [S, (0.025, -0.8)])
    assert math.isinf(r["d0"]) and r["softspl"] == 0.0 and not r["success"]


def test_mean_sd_paper_convention():
    # Table 12's aligned SR for cross attention: seeds 30.0, 40.0, 43.33 % -> 37.78 +- 6.94.
    m, s = sc.mean_sd([30.0, 40.0, 43.33])
    assert round(m, 2) == 37.78 and round(s, 2) == 6.94
    assert sc.mean_sd([12.5]) == (12.5, 0.0)


def test_group_scores_reproduce_37_78_pm_6_94(tmp_path):
    # 30 aligned jobs; 9, 12 and 13 of them succeed under seeds 42, 43 and 44: 30.0, 40.0, 43.33 %.
    jobs = [synthetic_job(90 + k, aligned_variant="canonical") for k in range(30)]
    rows = []
    for seed, wins in ((42, 9), (43, 12), (44, 13)):
        for k, j in enumerate(jobs):
            s, g = (j["start_x"], j["start_z"]), (j["goal_x"], j["goal_z"])
            rows.append((j["job_id"], seed, [s, g] if k < wins else [s, s], k < wins))
    suite, per = _score(tmp_path, jobs, rows)
    grp = sc.score_groups(suite, per)["aligned"]
    assert grp.sr_per_seed == pytest.approx((30.0, 40.0, 43.3333333333))
    assert round(grp.sr, 2) == 37.78 and round(grp.sr_std, 2) == 6.94
    assert grp.jobs == 30 and grp.seeds == (42, 43, 44)
    assert sc.score_groups(suite, per)["inconsistent"].jobs == 0


def test_condition_names_match_simulator_vocabulary():
    from goinav_sim import condition as C
    from goinav_sim.constants import BOX_KINDS

    assert sc.BOX_KINDS == BOX_KINDS
    conds = C.all_conditions()
    assert len(conds) == 50
    for c in conds:
        assert sc.condition_name(c.aligned_variant, c.geometry, c.deformable, c.noise) == c.name
    assert sc.condition_order() == [c.name for c in conds]
    # The paper's report order (A.1.6): aligned variants first, then by factor count, then by name.
    order = sc.condition_order()
    assert order[:4] == [
        "aligned-canonical",
        "aligned-matched_shuffled_barrier",
        "aligned-matched_static_obstacle",
        "deformable",
    ]
    assert order[-1] == "surprise_static_obstacle+deformable+occlusion"


def test_constants_mirror_the_simulator():
    from eval import plots
    from goinav_sim import constants as c

    assert plots.DYNAMIC_OBSTACLE_AMPLITUDE == c.DYNAMIC_OBSTACLE_AMPLITUDE
    assert plots.ROOM_HALF == c.ROOM_HALF


def test_import_is_pure():
    # eval.score reads the condition vocabulary from goinav_sim's registry and hashes files with
    # goinav_sim.files (stdlib only); scoring must still load neither SAPIEN, torch nor open3d, nor any
    # goinav_sim module outside that numpy-only closure (condition, registry, the entry packages and
    # what their entries import, files).
    code = (
        "import sys, eval.score, eval.geodesic, eval.crossing\n"
        "eval.score.condition_order()\n"
        "bad = [m for m in ('torch', 'sapien', 'open3d', 'geomamba', 'goinav_data', 'scipy', 'matplotlib') if m in sys.modules]\n"
        "light = ('goinav_sim', 'goinav_sim.condition', 'goinav_sim.registry', 'goinav_sim.constants', 'goinav_sim.layout',\n"
        "         'goinav_sim.files')\n"
        "bad += [m for m in sys.modules if m.startswith('goinav_sim') and m not in light\n"
        "        and not m.startswith(('goinav_sim.inconsistencies', 'goinav_sim.noises'))]\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""


def test_positions_accept_list_variants(tmp_path):
    # polars writes large_list; some writers use fixed_size_list(2). Both are the same logical type.
    j = job("j", S, G, [CURTAIN], deformable=True)
    write_suite(tmp_path / "suite.parquet", [j])
    suite = sc.read_suite(tmp_path / "suite.parquet")
    pos = _straight(-1.075 + 0.4 * np.arange(6))
    ref = None
    for t in (
        pa.list_(pa.list_(pa.float64())),
        pa.large_list(pa.list_(pa.float64(), 2)),
        pa.large_list(pa.large_list(pa.float64())),
    ):
        schema = pa.schema(
            [("job_id", pa.large_string()), ("seed", pa.int64()), ("positions", t), ("success", pa.bool_())]
        )
        table = pa.table(
            {"job_id": ["j"], "seed": [42], "positions": [[list(p) for p in pos]], "success": [True]},
            schema=schema,
        )
        per = sc.score_rollouts(suite, sc.rollouts_from_table(table, "x"))
        ref = ref if ref is not None else per
        assert per.equals(ref)


def test_mistyped_rollout_columns(tmp_path):
    schema = pa.schema(
        [("job_id", pa.string()), ("seed", pa.int32()), ("positions", pa.list_(pa.list_(pa.float32())))]
    )
    table = pa.table({"job_id": ["j"], "seed": [1], "positions": [[[0.0, 0.0]]]}, schema=schema)
    with pytest.raises(sc.ScoreInputError) as e:
        sc.rollouts_from_table(table, "r.parquet")
    text = "\n".join(e.value.problems)
    assert "r.parquet: column 'seed' has type int32" in text
    assert "r.parquet: column 'positions'" in text
    assert "r.parquet: missing column 'success'" in text
    bad_pairs = pa.table(
        {"job_id": ["j"], "seed": [1], "positions": [[[0.0, 0.0, 1.0]]], "success": [False]},
        schema=pa.schema(
            [
                ("job_id", pa.string()),
                ("seed", pa.int64()),
                ("positions", pa.list_(pa.list_(pa.float64()))),
                ("success", pa.bool_()),
            ]
        ),
    )
    with pytest.raises(sc.ScoreInputError, match=r"\[x, z\] pairs"):
        sc.rollouts_from_table(bad_pairs, "r.parquet")


def test_suite_validation(tmp_path):
    good = job("a", S, G, [BARRIER])
    bad_cond = dict(good, job_id="b", group="inconsistent", aligned_variant=None)  # no factor
    bad_kind = dict(good, job_id="c", physical_boxes=[dict(BARRIER, kind="cloth")])
    bad_start = dict(good, job_id="d", start_x=float("nan"))
    write_suite(tmp_path / "s.parquet", [good, bad_cond, bad_kind, bad_start, dict(good)])
    with pytest.raises(sc.ScoreInputError) as e:
        sc.read_suite(tmp_path / "s.parquet")
    text = "\n".join(e.value.problems)
    name = str(tmp_path / "s.parquet")
    assert all(line.startswith(name) for line in e.value.problems)
    assert "duplicate job_id a" in text
    assert "valid condition in jobs b" in text
    assert "unknown box kind" in text and "jobs c" in text
    assert "outside the room in jobs d" in text
    # Boxes stored as a list of strings instead of structs: a type problem.
    t = pa.table({c: [1] for c in ["x"]})
    pa_boxes = pa.table(
        {
            **{k: [v] for k, v in good.items() if k not in ("physical_boxes", "map_boxes")},
            "physical_boxes": pa.array([["rigid"]]),
            "map_boxes": pa.array([["rigid"]]),
        }
    )
    problems = sc.validate_suite_table(pa_boxes, "s2.parquet")
    assert any("column 'physical_boxes'" in p and "list of struct" in p for p in problems)
    assert sc.validate_suite_table(t, "s3.parquet")[0].startswith("s3.parquet: missing column")


def test_contract_json_shape_and_determinism(tmp_path):
    from score_factories import make_run

    j1 = job("j1", S, G, [CURTAIN], deformable=True)
    j2 = job("j2", S, G, [box("rigid", 0.0, 0.0, 9.0, 0.04)])  # unreachable: d0 and dT null
    write_suite(tmp_path / "suite.parquet", [j1, j2])
    straight = _straight(-1.075 + 0.4 * np.arange(6))
    rows = [(j, s, straight if j == "j1" else [S, S], False) for j in ("j1", "j2") for s in (42, 43)]
    make_run(tmp_path / "res" / "a", "run-a", tmp_path / "suite.parquet", rows, [42, 43])
    out = [
        json.dumps(sc.contract_json(sc.score_directory(tmp_path / "res")), allow_nan=False) for _ in range(2)
    ]
    assert out[0] == out[1]
    doc = json.loads(out[0])
    run = doc["runs"]["run-a"]
    assert set(doc) == {"runs"} and set(run) == {"groups", "jobs"}
    assert list(run["groups"]) == list(sc.GROUPS)
    for g in run["groups"].values():
        assert set(g) == {
            "sr",
            "sr_std",
            "softspl",
            "softspl_std",
            "jobs",
            "crossing",
            "crossing_std",
            "crossing_jobs",
            "receded",
            "receded_std",
            "near_miss",
            "near_miss_std",
        }
    assert run["groups"]["aligned"]["jobs"] == 1 and run["groups"]["inconsistent"]["jobs"] == 1
    assert set(run["jobs"]["j1"]) == {"42", "43"}
    assert set(run["jobs"]["j1"]["42"]) == {
        "success",
        "softspl",
        "d0",
        "dT",
        "L",
        "crossed",
        "receded",
        "near_miss",
    }
    assert run["jobs"]["j1"]["42"]["success"] is True
    # j1's straight path goes through its curtain; j2 has no curtain: null, not false.
    assert run["jobs"]["j1"]["42"]["crossed"] is True and run["jobs"]["j2"]["42"]["crossed"] is None
    assert (
        run["groups"]["deformation"]["crossing"] == 100.0
        and run["groups"]["deformation"]["crossing_jobs"] == 1
    )
    assert run["groups"]["aligned"]["crossing"] is None and run["groups"]["aligned"]["crossing_jobs"] == 0
    assert run["jobs"]["j2"]["42"]["d0"] is None and run["jobs"]["j2"]["42"]["dT"] is None
    # Unreachable start: neither receded nor not; the aligned group has no other rollout.
    assert run["jobs"]["j2"]["42"]["receded"] is None and run["groups"]["aligned"]["receded"] is None
    assert run["jobs"]["j1"]["42"]["receded"] is False
    assert run["groups"]["aligned"]["sr"] == 0.0  # the unreachable job is the aligned one
    assert run["groups"]["deformation"]["sr"] == 100.0 and run["groups"]["deformation"]["sr_std"] == 0.0
    assert run["groups"]["noise"]["sr"] is None and run["groups"]["noise"]["jobs"] == 0


def test_near_miss_golden(tmp_path):
    """docs/contracts.md, "Near miss": a failing rollout whose end is within 1 m (geodesic) of the
    goal; a success is never one; per-seed percent, mean and sd over seeds; the JSON,
    the CSV and the table of where the rollouts end carry it."""
    from score_factories import make_run

    write_suite(
        tmp_path / "suite.parquet", [job("near", S, G, []), job("far", S, G, []), job("won", S, G, [])]
    )
    paths = {
        ("near", 42): [S, (0.025, 0.125)],  # 0.95 m short: a near miss
        ("near", 43): [S, (0.025, 0.025)],  # 1.05 m short: not one
        ("far", 42): [S, S],
        ("far", 43): [S, (0.025, 0.675)],  # 0.4 m short
        ("won", 42): [S, G],
        ("won", 43): [S, G],
    }
    rows = [(j, s, paths[(j, s)], False) for j in ("near", "far", "won") for s in (42, 43)]
    make_run(tmp_path / "res" / "a", "run-a", tmp_path / "suite.parquet", rows, [42, 43])
    run = sc.score_directory(tmp_path / "res").runs[0]
    got = {(j, s): m for j, s, m in run.per_rollout.select(["job_id", "seed", "near_miss"]).iter_rows()}
    assert got == {("near", 42): True, ("near", 43): False, ("far", 42): False, ("far", 43): True,
                   ("won", 42): False, ("won", 43): False}  # fmt: skip
    aligned = run.groups["aligned"]  # 1 of 3 at each seed
    assert aligned.near_miss == pytest.approx(100.0 / 3.0) and aligned.near_miss_std == 0.0
    assert run.groups["geometry"].near_miss is None
    doc = sc.contract_json(run_report := sc.score_directory(tmp_path / "res"))["runs"]["run-a"]
    assert doc["jobs"]["near"]["42"]["near_miss"] is True and doc["groups"]["aligned"]["near_miss_std"] == 0.0
    from eval.report import ending_rows, scores_frame

    assert scores_frame(run_report)["aligned_near_miss"][0] == pytest.approx(100.0 / 3.0)
    header, table = ending_rows(run_report)
    assert header[3:] == ["Aligned near miss", "Inconsistent near miss"] and table[0][3] == "33.33 ± 0.00"


def test_receded_golden(tmp_path):
    """docs/contracts.md, "Receded": dT > d0 per rollout (equal is not receded), per-seed percent
    over a group's rollouts, mean and sample sd over seeds; the JSON and the CSV carry it."""
    from score_factories import make_run

    noisy = job("still", S, G, [], noise="gaussian")
    write_suite(tmp_path / "suite.parquet", [job("toward", S, G, []), job("away", S, G, []), noisy])
    closer, farther = [S, (0.025, -0.675)], [S, (0.025, -1.475)]
    paths = {("toward", 42): closer, ("toward", 43): farther, ("away", 42): farther, ("away", 43): farther}
    rows = [(j, s, paths.get((j, s), [S, S]), False) for j in ("toward", "away", "still") for s in (42, 43)]
    make_run(tmp_path / "res" / "a", "run-a", tmp_path / "suite.parquet", rows, [42, 43])
    run = sc.score_directory(tmp_path / "res").runs[0]
    got = {(j, s): r for j, s, r in run.per_rollout.select(["job_id", "seed", "receded"]).iter_rows()}
    assert got == {
        ("toward", 42): False,
        ("toward", 43): True,
        ("away", 42): True,
        ("away", 43): True,
        ("still", 42): False,  # ends where it started: dT == d0
        ("still", 43): False,
    }
    aligned = run.groups["aligned"]  # seed 42: 1 of 2, seed 43: 2 of 2
    assert aligned.receded == 75.0 and aligned.receded_std == pytest.approx(50.0 / math.sqrt(2.0))
    assert run.groups["inconsistent"].receded == 0.0 and run.groups["inconsistent"].receded_std == 0.0
    assert run.groups["geometry"].receded is None  # no rollout in the group
    doc = sc.contract_json(sc.score_directory(tmp_path / "res"))["runs"]["run-a"]
    assert doc["groups"]["aligned"]["receded"] == 75.0 and doc["jobs"]["away"]["43"]["receded"] is True
    from io import StringIO

    from eval.report import print_rich, score_command

    assert score_command(tmp_path / "res", stdout=StringIO(), stderr=StringIO()) == 0
    csv = (tmp_path / "res" / "scores.csv").read_text().splitlines()
    head, row = csv[0].split(","), csv[1].split(",")
    assert row[head.index("aligned_receded")] == "75.0" and row[head.index("geometry_receded")] == ""
    md = (tmp_path / "res" / "scores.md").read_text()
    assert "## Where the rollouts end" in md and "| run-a | 75.00 ± 35.36 | 0.00 ± 0.00 |" in md
    out = StringIO()
    print_rich(sc.score_directory(tmp_path / "res"), False, out, width=80)
    assert "Where the rollouts end" in out.getvalue() and "75.00 ± 35.36" in out.getvalue()
