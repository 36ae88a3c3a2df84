"""The goinav-v1 evaluation suite has the paper's composition (A.1.6), counted by eval.score's groups.

A.1.6: 30 aligned jobs (10 per aligned variant), 20 geometry-only, 4 deformation-only, 12 noise-only,
92 two-factor and 60 three-factor jobs (218); overlapping marginals over the 188 inconsistent jobs:
geometry 160, deformation 96, noise 144, multi-factor 152; 47 inconsistent conditions, 4 layouts each.
"""

from __future__ import annotations

from pathlib import Path

import polars as pl
import pytest
from score_factories import synthetic_suite_jobs, write_suite

from eval import score as sc

ROOT = Path(__file__).resolve().parents[1]


def assert_paper_composition(suite: sc.Suite) -> None:
    jobs = suite.jobs
    assert jobs.height == 218
    disjoint = sc.disjoint_groups(jobs).value_counts().sort("disjoint_group")
    assert dict(disjoint.iter_rows()) == {
        "aligned": 30,
        "geometry-only": 20,
        "deformation-only": 4,
        "noise-only": 12,
        "two-factor": 92,
        "three-factor": 60,
    }
    aligned = jobs.filter(pl.col("group") == "aligned")
    assert dict(aligned["aligned_variant"].value_counts().iter_rows()) == {
        v: 10 for v in ("canonical", "matched_shuffled_barrier", "matched_static_obstacle")
    }
    masks = sc.group_masks(jobs)
    counts = {g: int(masks[g].sum()) for g in sc.GROUPS}
    assert counts == {
        "aligned": 30,
        "inconsistent": 188,
        "geometry": 160,
        "deformation": 96,
        "noise": 144,
        "multi_factor": 152,
    }
    inc = jobs.filter(pl.col("group") == "inconsistent")
    per_cond = inc.group_by("condition").agg(
        pl.col("layout_id").n_unique().alias("layouts"), pl.len().alias("jobs")
    )
    assert per_cond.height == 47
    assert (per_cond["layouts"] == 4).all() and (per_cond["jobs"] == 4).all()
    assert set(jobs["condition"]) == set(sc.condition_order())


@pytest.fixture(scope="module")
def v1_suite(tmp_path_factory) -> sc.Suite:
    """goinav-v1's suite written by `goinav suite -r datasets/goinav-v1.toml -o FILE` (no simulation)."""
    pytest.importorskip("goinav_data.suite")
    recipe = ROOT / "datasets" / "goinav-v1.toml"
    if not recipe.is_file():
        pytest.skip("datasets/goinav-v1.toml is not in this checkout")
    from typer.testing import CliRunner

    from goinav_cli import app

    out = tmp_path_factory.mktemp("v1") / "suite.parquet"
    res = CliRunner().invoke(app, ["suite", "-r", str(recipe), "-o", str(out)])
    assert res.exit_code == 0, res.output
    return sc.read_suite(out)  # also validates every column against docs/contracts.md


def test_v1_suite_composition(v1_suite):
    assert_paper_composition(v1_suite)


def test_v1_suite_condition_column_agrees(v1_suite):
    # goinav_data stores the condition name; ours is derived from the factor columns.
    raw = pl.read_parquet(v1_suite.path, columns=["job_id", "condition"])
    assert raw["condition"].to_list() == v1_suite.jobs["condition"].to_list()


def test_v1_suite_uses_30_test_layouts(v1_suite):
    jobs = v1_suite.jobs
    assert jobs["layout_id"].n_unique() == 30
    assert (jobs["max_blocks"] == 60).all() and (jobs["success_radius"] == 0.35).all()


def test_factory_suite_composition(tmp_path):
    # The synthetic A.1.6 suite the scorer's other tests and bench/score.py use has the same shape.
    write_suite(tmp_path / "suite.parquet", synthetic_suite_jobs())
    assert_paper_composition(sc.read_suite(tmp_path / "suite.parquet"))
