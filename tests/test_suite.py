"""The evaluation suite (paper A.1.6): composition, the layout assignment, the file format and determinism."""

from __future__ import annotations

import hashlib
from collections import Counter
from pathlib import Path

import polars as pl
import pytest

from goinav_data.recipe import load_recipe
from goinav_data.suite import SUITE_SCHEMA, suite_assignment

ROOT = Path(__file__).resolve().parents[1]
V1 = load_recipe(ROOT / "datasets" / "goinav-v1.toml")
MINI = load_recipe(ROOT / "datasets" / "goinav-mini.toml")

GROUPS_A16 = {
    "aligned": 30,
    "geometry-only": 20,
    "deformation-only": 4,
    "noise-only": 12,
    "two-factor": 92,
    "three-factor": 60,
}


def _disjoint_group(c) -> str:
    if c.group == "aligned":
        return "aligned"
    if c.factors == 1:
        return "geometry-only" if c.geometry else ("deformation-only" if c.deformable else "noise-only")
    return "two-factor" if c.factors == 2 else "three-factor"


def test_v1_assignment_is_the_papers_composition():
    pairs = suite_assignment(V1)
    assert len(pairs) == 218 and len(set(pairs)) == 218
    assert Counter(_disjoint_group(c) for _, c in pairs) == GROUPS_A16
    inc = [c for _, c in pairs if c.group == "inconsistent"]
    assert sum(c.geometry is not None for c in inc) == 160
    assert sum(c.deformable for c in inc) == 96
    assert sum(c.noise is not None for c in inc) == 144
    assert sum(c.factors >= 2 for c in inc) == 152
    per_condition = Counter(c.name for c in inc)
    assert len(per_condition) == 47 and set(per_condition.values()) == {4}
    aligned = Counter(c.aligned_variant for _, c in pairs if c.group == "aligned")
    assert aligned == {"canonical": 10, "matched_shuffled_barrier": 10, "matched_static_obstacle": 10}


def test_v1_assignment_uses_only_test_layouts_and_spreads_them():
    pairs = suite_assignment(V1)
    test = set(V1.splits["test"].layouts)
    assert {lay for lay, _ in pairs} == test
    # every test layout carries one aligned job and 6 or 7 inconsistent ones
    assert Counter(lay for lay, c in pairs if c.group == "aligned") == dict.fromkeys(test, 1)
    assert set(Counter(lay for lay, c in pairs if c.group == "inconsistent").values()) == {6, 7}
    # four distinct layouts per condition
    by_cond: dict[str, set] = {}
    for lay, c in pairs:
        by_cond.setdefault(c.name, set()).add(lay)
    assert all(len(v) == 4 for k, v in by_cond.items() if not k.startswith("aligned-"))


def test_mini_suite_touches_every_condition_family():
    pairs = suite_assignment(MINI)
    assert 20 <= len(pairs) <= 30
    groups = {_disjoint_group(c) for _, c in pairs}
    assert groups == set(GROUPS_A16)
    conds = [c for _, c in pairs]
    assert {c.geometry for c in conds} >= {
        "shuffled_physical_barrier",
        "shuffled_map_barrier",
        "surprise_static_obstacle",
        "phantom_static_obstacle",
        "surprise_dynamic_obstacle",
    }
    assert {c.noise for c in conds} >= {"gaussian", "occlusion", "distortion"}
    assert {lay for lay, _ in pairs} <= set(MINI.splits["test"].layouts)


def test_written_suite_has_the_contract_columns_and_is_deterministic(tmp_path):
    pytest.importorskip("goinav_sim.jobs", reason="goinav_sim.jobs has not landed")
    from goinav_data.suite import read_suite, write_suite

    a, b = tmp_path / "a.parquet", tmp_path / "b.parquet"
    df = write_suite(MINI, a)
    write_suite(MINI, b)
    assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(b.read_bytes()).digest()
    back = read_suite(a)
    assert dict(back.schema) == SUITE_SCHEMA
    assert back.equals(df)
    assert back["job_id"].n_unique() == back.height == len(suite_assignment(MINI))
    assert (back["max_blocks"] == 60).all() and (back["success_radius"] == 0.35).all()
    row = back.filter(pl.col("condition") == "surprise_dynamic_obstacle").row(0, named=True)
    assert any(b["kind"] == "dynamic" for b in row["physical_boxes"])
    assert not any(b["kind"] == "dynamic" for b in row["map_boxes"])
    row = back.filter(pl.col("condition") == "phantom_static_obstacle").row(0, named=True)
    assert len(row["map_boxes"]) == len(row["physical_boxes"]) + 1


@pytest.mark.slow
def test_v1_suite_file(tmp_path):
    from goinav_data.suite import write_suite

    df = write_suite(V1, tmp_path / "suite.parquet")
    assert df.height == 218
    assert df.filter(pl.col("group") == "inconsistent").height == 188
    assert (df["start_z"] < 0).all() and (df["goal_z"] > 0).all()


def test_cli_writes_the_same_bytes_in_another_process(tmp_path):
    pytest.importorskip("goinav_sim.jobs", reason="goinav_sim.jobs has not landed")
    import subprocess
    import sys

    from goinav_data.suite import write_suite

    here, there = tmp_path / "here.parquet", tmp_path / "there.parquet"
    write_suite(MINI, here)
    cmd = [
        sys.executable,
        "-c",
        "from goinav_cli import app; app()",
        "suite",
        str(ROOT / "datasets" / "goinav-mini.toml"),
        "-o",
        str(there),
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0 and "22 jobs" in out.stdout
    assert here.read_bytes() == there.read_bytes()
    bad = subprocess.run(
        [*cmd[:4], str(tmp_path / "nope.toml"), "-o", str(there)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert bad.returncode == 2 and "no such recipe" in bad.stderr and "Traceback" not in bad.stderr
