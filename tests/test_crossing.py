"""eval.crossing and the crossing rate of `goinav score` (paper Table 3): hand-built goldens.

Footprints used: the curtain of tests/test_score.py, (0, 0), 1.2 x 0.04 m, so x in [-0.6, 0.6] (its
long axis) and z in [-0.02, 0.02]; and a dyadic one, 1.0 x 0.25 m at (0, 0), whose corners
(+-0.5, +-0.125) lie exactly on the float segments drawn through them.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from score_factories import box, job, make_run, write_suite

from eval import score as sc
from eval.crossing import Footprint, crosses, rollout_crosses

CURTAIN = box("deformable", 0.0, 0.0, 1.2, 0.04)
DYADIC = box("deformable", 0.0, 0.0, 1.0, 0.25)
ALONG_Z = box("deformable", 0.0, 0.0, 0.04, 1.2)  # the same curtain turned: its long axis is z
S = (0.025, -1.075)
G = (0.025, 1.075)


def _crosses(b: dict, *points) -> bool:
    return crosses(np.array(points, dtype=float), Footprint.of_box(b))


CASES = {
    # name: (box, path, crosses)
    "straight, 0.4 m blocks (one jumps the curtain)": (
        CURTAIN,
        [S, (0.025, -0.675), (0.025, -0.275), (0.025, 0.125)],
        True,
    ),
    "straight, a block ending inside": (CURTAIN, [(0, -0.5), (0, 0), (0, 0.5)], True),
    "straight, the other way": (CURTAIN, [(0, 0.5), (0, -0.5)], True),
    "one long diagonal step": (CURTAIN, [(-1, -1), (1, 1)], True),
    "one long step past the end": (CURTAIN, [(0.7, -1), (0.9, 1)], False),
    "approach and turn back": (CURTAIN, [(0, -1), (0, -0.1), (0, -1)], False),
    "touch the near face and turn back": (CURTAIN, [(0, -1), (0, -0.02), (0, -1)], False),
    "step inside and turn back": (CURTAIN, [(0, -1), (0, 0.01), (0, -1)], False),
    "reach the far face from inside": (CURTAIN, [(0, -1), (0, 0.02)], True),
    "stop inside": (CURTAIN, [(0, -1), (0, 0)], False),
    "stall inside, then go on": (CURTAIN, [(0, -1), (0, 0), (0, 0), (0, 1)], True),
    "start inside and leave": (CURTAIN, [(0, 0), (0, 1)], False),
    "start inside, leave, come back through": (CURTAIN, [(0, 0), (0, -1), (0, 1)], True),
    "cut the corner: in by the near face, out by the end": (CURTAIN, [(0.59, -0.1), (0.61, 0.1)], False),
    "in by the end, out by the far face": (CURTAIN, [(1, 0), (0, 0.01), (0, 1)], False),
    # Two visits: near face to end, then end to far face; neither runs from one long face to the other.
    "corner cut, round the end, in by the end, out by the far face": (
        CURTAIN,
        [(0.59, -0.1), (0.61, 0.1), (0.7, 0.0), (0.5, 0.0), (0.5, 0.5)],
        False,
    ),
    "slide along the end edge": (CURTAIN, [(0.6, -1), (0.6, 1)], False),
    "slide along the near face": (CURTAIN, [(-1, -0.02), (1, -0.02)], False),
    "along the near face, then through": (CURTAIN, [(-1, -0.02), (0, -0.02), (0, 1)], True),
    "detour round the end": (CURTAIN, [S, (0.825, -0.195), (0.825, 0.205), G], False),
    "graze a corner (one point)": (DYADIC, [(0.375, -0.25), (0.625, 0.0)], False),
    "touch a corner and turn back": (DYADIC, [(0.5, -0.5), (0.5, -0.125), (0.75, -0.5)], False),
    "in exactly at a corner, out by the far face": (
        DYADIC,
        [(0.625, -0.25), (0.375, 0.0), (0.25, 0.25)],
        True,
    ),
    "diagonal from corner to corner": (DYADIC, [(-0.75, -0.1875), (0.75, 0.1875)], True),
    "turned curtain: across its long axis z": (ALONG_Z, [(-1, 0), (1, 0)], True),
    "turned curtain: lengthwise through it": (ALONG_Z, [(0, -1), (0, 1)], False),
}


@pytest.mark.parametrize("name", list(CASES))
def test_golden_paths(name):
    b, path, expected = CASES[name]
    assert _crosses(b, *path) is expected
    # Here the reversed path gives the same answer (the rule is symmetric in the two faces, and
    # starting inside is like stopping inside).
    assert _crosses(b, *path[::-1]) is expected


def test_one_position_and_other_box_kinds():
    assert not _crosses(CURTAIN, (0, 0))
    path = np.array([(0, -1), (0, 1)], dtype=float)
    assert rollout_crosses(path, [CURTAIN])
    assert not rollout_crosses(path, [dict(CURTAIN, kind="rigid"), dict(CURTAIN, kind="dynamic")])
    # Any of several curtains counts.
    assert rollout_crosses(path, [box("deformable", 2.0, 0.0, 1.0, 0.04), CURTAIN])


def test_square_footprint_has_long_axis_x():
    sq = box("deformable", 0.0, 0.0, 0.5, 0.5)
    assert _crosses(sq, (0, -1), (0, 1)) and not _crosses(sq, (-1, 0), (1, 0))


# ----------------------------------------------------------------------------- in the scorer


def _jobs():
    return [
        job("curtain-a", S, G, [CURTAIN], deformable=True),
        job(
            "curtain-b", S, G, [CURTAIN, box("rigid", 1.0, 2.0, 0.2, 0.2)], deformable=True, noise="gaussian"
        ),
        job("rigid", S, G, [box("rigid", 0.0, 0.0, 1.2, 0.04)]),
    ]


THROUGH = [S, (0.025, -0.675), (0.025, -0.275), (0.025, 0.125), (0.025, 0.525), (0.025, 0.925)]
AROUND = [
    S,
    (0.265, -0.755),
    (0.505, -0.435),
    (0.825, -0.195),
    (0.825, 0.205),
    (0.505, 0.445),
    (0.265, 0.765),
    (0.025, 1.085),
]
# Through the curtain only after block 60: evaluation has ended (K = 60), so it does not count.
LATE = [S] * 61 + [(0.025, 1.075)]
PATHS = {
    ("curtain-a", 42): THROUGH,
    ("curtain-a", 43): AROUND,
    ("curtain-b", 42): THROUGH,
    ("curtain-b", 43): THROUGH,
    ("rigid", 42): AROUND,
    ("rigid", 43): LATE,
}


@pytest.fixture
def scored(tmp_path):
    write_suite(tmp_path / "data" / "suite.parquet", _jobs())
    rows = [(j, s, p, False) for (j, s), p in PATHS.items()]
    make_run(tmp_path / "results" / "a", "run-a", tmp_path / "data" / "suite.parquet", rows, [42, 43])
    return tmp_path / "results"


def test_per_rollout_crossed_and_the_group_rate(scored):
    run = sc.score_directory(scored).runs[0]
    got = {(j, s): c for j, s, c in run.per_rollout.select(["job_id", "seed", "crossed"]).iter_rows()}
    assert got == {
        ("curtain-a", 42): True,
        ("curtain-a", 43): False,
        ("curtain-b", 42): True,
        ("curtain-b", 43): True,
        ("rigid", 42): None,  # no curtain: null, not False
        ("rigid", 43): None,
    }
    # Per seed over the 2 deformable jobs: 42 -> 100 %, 43 -> 50 %; mean 75, sample sd 35.355339.
    d = run.groups["deformation"]
    assert d.crossing_per_seed == (100.0, 50.0) and d.crossing_jobs == 2
    assert d.crossing == 75.0 and d.crossing_std == pytest.approx(50.0 / np.sqrt(2.0), abs=1e-12)
    assert run.groups["inconsistent"].crossing == 75.0
    # A group is rated over its own deformable jobs: noise holds curtain-b only.
    assert run.groups["noise"].crossing == 100.0 and run.groups["noise"].crossing_jobs == 1
    assert run.groups["aligned"].crossing is None and run.groups["aligned"].crossing_jobs == 0
    assert run.conditions["deformable"].crossing == 50.0 and run.conditions[
        "deformable"
    ].crossing_std == pytest.approx(np.sqrt(5000.0))
    assert run.conditions["aligned-canonical"].crossing is None


def test_a_crossing_after_the_scored_blocks_does_not_count(tmp_path):
    from score_factories import rollouts_table

    near = (0.025, -0.5)  # a goal on the start side: success at block 1, before the curtain
    jobs = [job("late", S, G, [CURTAIN], deformable=True), job("early", S, near, [CURTAIN], deformable=True)]
    write_suite(tmp_path / "suite.parquet", jobs)
    suite = sc.read_suite(tmp_path / "suite.parquet")
    rows = [("late", 1, LATE, False), ("early", 1, [S, (0.025, -0.6), (0.025, 0.5)], True)]
    per = sc.score_rollouts(suite, sc.rollouts_from_table(rollouts_table(rows), "r"))
    # LATE jumps through at block 61 (past max_blocks = 60); "early" ends at its success (K = 1):
    # neither crossing is scored, as neither block counts for SoftSPL.
    assert per["K"].to_list() == [60, 1]
    assert per["crossed"].to_list() == [False, False]


def test_json_csv_markdown_and_terminal_carry_the_crossing_rate(scored):
    from io import StringIO

    from eval.report import print_rich, score_command

    assert score_command(scored, stdout=StringIO(), stderr=StringIO()) == 0
    doc = json.loads((scored / "scores.json").read_text())["runs"]["run-a"]
    assert (
        doc["groups"]["deformation"]["crossing"] == 75.0
        and doc["groups"]["deformation"]["crossing_jobs"] == 2
    )
    assert doc["groups"]["aligned"]["crossing"] is None
    assert (
        doc["jobs"]["curtain-a"]["43"]["crossed"] is False and doc["jobs"]["rigid"]["42"]["crossed"] is None
    )
    csv = (scored / "scores.csv").read_text().splitlines()
    head, row = csv[0].split(","), csv[1].split(",")
    assert (
        row[head.index("deformation_crossing")] == "75.0"
        and row[head.index("deformation_crossing_jobs")] == "2"
    )
    assert row[head.index("aligned_crossing")] == ""
    md = (scored / "scores.md").read_text()
    assert "| Crossing rate |" in md and "| 75.00 ± 35.36 |" in md
    for width in (80, 200):
        out = StringIO()
        print_rich(sc.score_directory(scored), False, out, width=width)
        text = out.getvalue()
        assert "Barrier crossing" in text and "75.00 ± 35.36" in text
        assert max(len(line) for line in text.splitlines()) <= width


def test_no_crossing_table_without_curtains(tmp_path):
    from io import StringIO

    from eval.report import print_rich

    write_suite(tmp_path / "data" / "suite.parquet", _jobs()[2:])
    make_run(
        tmp_path / "r" / "a",
        "run-a",
        tmp_path / "data" / "suite.parquet",
        [("rigid", 42, AROUND, True)],
        [42],
    )
    out = StringIO()
    print_rich(sc.score_directory(tmp_path / "r"), False, out, width=80)
    assert "Barrier crossing" not in out.getvalue()


def test_the_flag_and_the_curtain_must_agree(tmp_path):
    no_curtain = job("flagged", S, G, [box("rigid", 0.0, 0.0, 1.2, 0.04)], deformable=True)
    unflagged = job("unflagged", S, G, [CURTAIN])
    write_suite(tmp_path / "s.parquet", [no_curtain, unflagged, _jobs()[0]])
    with pytest.raises(sc.ScoreInputError) as e:
        sc.read_suite(tmp_path / "s.parquet")
    assert e.value.problems == [
        f"{tmp_path / 's.parquet'}: 'deformable' disagrees with physical_boxes (a deformable job has a box of "
        "kind 'deformable', no other job has one) in jobs flagged, unflagged"
    ]
