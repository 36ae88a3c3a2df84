"""`goinav eval --jobs val` and `--jobs val-suite` (docs/evaluation.md, "Validation jobs"): closed-loop
runs on the jobs of a dataset's validation episodes, or on the suite's conditions laid on the validation
layouts, for choosing a checkpoint, training seed or setting without the test set. A synthetic dataset
with a two-layout val split; the oracle plays (no model needed)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from goinav_cli import app
from tests.data_factories import make_val_dataset, synthetic_dataset  # noqa: F401

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def val_ds(tmp_path_factory):
    return make_val_dataset(tmp_path_factory.mktemp("valjobs") / "ds", features=False)


def _eval(ds, out, *extra, jobs="val"):
    args = ["eval", "--policy", "oracle", "-d", ds, "--jobs", jobs, "--seeds", "42", "--out", out,
            "--no-progress", *extra]  # fmt: skip
    return CliRunner().invoke(app, [str(a) for a in args])


def test_validation_suite_is_the_val_episodes_jobs(val_ds):
    """One suite row per validation job (sorted by id), with the suite's columns and types, on the
    validation layouts only: none of them is a suite layout."""
    from goinav_data.suite import SUITE_SCHEMA
    from goinav_data.tables import validation_jobs, validation_suite

    df = validation_suite(val_ds)
    jobs = validation_jobs(val_ds)
    assert df["job_id"].to_list() == [j["job_id"] for j in jobs] == sorted(df["job_id"].to_list())
    assert dict(df.schema) == SUITE_SCHEMA
    assert df.height >= 2 and set(df["group"]) <= {"aligned", "inconsistent"}
    suite = pl.read_parquet(val_ds / "suite.parquet")
    assert not set(df["layout_id"]) & set(suite["layout_id"])
    first = jobs[0]
    row = df.row(0, named=True)
    assert (row["start_x"], row["goal_z"], row["condition"]) == (
        first["start_x"],
        first["goal_z"],
        first["condition"],
    )


def test_eval_plays_val_jobs_and_score_says_so(val_ds, tmp_path):
    """--jobs val writes OUT/val_jobs.parquet, names it as the run's suite, records "jobs": "val";
    goinav score scores it with a note; a resume replays nothing; a folder whose val_jobs.parquet
    holds other jobs is refused in one line and left as it was."""
    out = tmp_path / "results" / "oracle-val"
    res = _eval(val_ds, out, "--per-condition", "1")
    assert res.exit_code == 0, res.output
    run = json.loads((out / "run.json").read_text())
    assert run["jobs"] == "val" and run["suite_from_run"] == "val_jobs.parquet"
    played = pl.read_parquet(out / "rollouts.parquet")
    val = pl.read_parquet(out / "val_jobs.parquet")
    conditions = val.unique("condition").height
    assert played.height == conditions and set(played["job_id"]) <= set(val["job_id"])
    res = CliRunner().invoke(app, ["score", str(tmp_path / "results"), "--partial"])
    assert res.exit_code == 0, res.output
    assert "oracle-val: plays the dataset's validation jobs" in res.output
    res = _eval(val_ds, out, "--per-condition", "1", "--resume")
    assert res.exit_code == 0 and f"{conditions} rollouts (0 run, {conditions} already done)" in res.output
    other = val.head(1)
    other.write_parquet(out / "val_jobs.parquet")
    before = (out / "val_jobs.parquet").read_bytes()
    res = _eval(val_ds, out, "--per-condition", "1", "--resume")
    assert res.exit_code == 2 and "holds other jobs than" in res.stderr and "Traceback" not in res.output
    assert (out / "val_jobs.parquet").read_bytes() == before


def test_bad_job_sources_fail_in_one_line(val_ds, synthetic_dataset, tmp_path):  # noqa: F811
    res = _eval(val_ds, tmp_path / "a", "--jobs", "test")
    assert res.exit_code == 2 and "unknown --jobs 'test' (choose from suite, val, val-suite)" in res.stderr
    res = _eval(synthetic_dataset, tmp_path / "b")
    assert res.exit_code == 2 and "has no validation episodes" in res.stderr
    assert not (tmp_path / "b").exists()


def test_validation_layout_suite_is_the_suites_rule_on_the_val_layouts(val_ds):
    """--jobs val-suite: every condition of the suite and every aligned variant, as many jobs of each
    as the suite's rule gives on the validation layouts, none on a suite layout; the aligned jobs are
    among the validation episodes' own. On goinav-v1's recipe: 30 aligned and 188 inconsistent jobs over
    the ten validation layouts, each condition on four of them, 96 of the 188 with a curtain as in
    the suite (the validation episodes' jobs have four curtains in their five conditions)."""
    from goinav_data.recipe import load_recipe
    from goinav_data.suite import SUITE_SCHEMA, assignment_on_layouts, suite_assignment
    from goinav_data.tables import validation_layout_suite, validation_suite

    df = validation_layout_suite(val_ds)
    suite = pl.read_parquet(val_ds / "suite.parquet")
    assert dict(df.schema) == SUITE_SCHEMA
    assert set(df["layout_id"]) == {80, 81} and not set(df["layout_id"]) & set(suite["layout_id"])
    assert sorted(df["condition"]) == sorted(suite["condition"])
    own = validation_suite(val_ds).filter(pl.col("group") == "aligned")
    assert set(df.filter(pl.col("group") == "aligned")["job_id"]) <= set(own["job_id"])
    v1 = load_recipe(REPO / "datasets" / "goinav-v1.toml")
    pairs = assignment_on_layouts(v1.suite, v1.splits["val"].layouts)
    test_pairs = suite_assignment(v1)
    assert len(pairs) == len(test_pairs) == 218
    assert {c.name for _, c in pairs} == {c.name for _, c in test_pairs}
    by_cond = {}
    for layout, cond in pairs:
        by_cond.setdefault(cond.name, set()).add(layout)
    assert all(len(v) == (10 if c.startswith("aligned") else 4) for c, v in by_cond.items())
    assert set().union(*by_cond.values()) == set(range(80, 90))
    curtains = [c for _, c in pairs if c.group == "inconsistent" and c.deformable]
    assert len(curtains) == sum(c.group == "inconsistent" and c.deformable for _, c in test_pairs) == 96


def test_eval_plays_the_val_suite_and_refuses_a_recipe_that_does_not_match(val_ds, tmp_path):
    """--jobs val-suite writes OUT/val_suite_jobs.parquet (the run's suite), records "jobs": "val-suite",
    and score says what it played; a manifest whose recipe is not the one its recipe_sha256 names is
    refused in one line and leaves no run folder."""
    out = tmp_path / "results" / "oracle-vs"
    res = _eval(val_ds, out, "--per-condition", "1", jobs="val-suite")
    assert res.exit_code == 0, res.output
    run = json.loads((out / "run.json").read_text())
    assert run["jobs"] == "val-suite" and run["suite_from_run"] == "val_suite_jobs.parquet"
    jobs = pl.read_parquet(out / "val_suite_jobs.parquet")
    played = pl.read_parquet(out / "rollouts.parquet")
    assert played.height == jobs.unique("condition").height and played["success"].all()
    res = CliRunner().invoke(app, ["score", str(tmp_path / "results"), "--partial"])
    assert res.exit_code == 0, res.output
    assert "oracle-vs: plays the suite's conditions on the validation layouts" in res.output
    bad = tmp_path / "bad"
    shutil.copytree(val_ds, bad)
    m = json.loads((bad / "dataset.json").read_text())
    m["recipe"]["suite"]["layouts_per_condition"] = 2
    (bad / "dataset.json").write_text(json.dumps(m))
    res = _eval(bad, tmp_path / "c", jobs="val-suite")
    assert res.exit_code == 2 and "does not match its recipe_sha256" in res.stderr
    assert "Traceback" not in res.output and not (tmp_path / "c").exists()
    from goinav_data.recipe import recipe_dict_sha256

    m["recipe"]["suite"]["layouts_per_condition"] = "four"  # hashed as it is: the parse refuses it
    m["recipe_sha256"] = recipe_dict_sha256(m["recipe"])
    (bad / "dataset.json").write_text(json.dumps(m))
    res = _eval(bad, tmp_path / "c", jobs="val-suite")
    assert res.exit_code == 2 and "suite.layouts_per_condition: expected int" in res.stderr
    assert "Traceback" not in res.output and not (tmp_path / "c").exists()


def test_source_jobs_are_the_rows_an_eval_run_plays(val_ds, tmp_path):
    """eval.closed_loop.source_jobs (what `goinav diagnose --ranking-jobs SOURCE` ranks at) gives, for
    every job source, exactly the rows of the suite file a `goinav eval --jobs SOURCE` run plays,
    read back as the run reads it (load_suite); an unknown source is one ValueError."""
    from eval.closed_loop import load_suite, source_jobs, validation_suite_file
    from eval.rollouts import JOB_SOURCES

    for source in JOB_SOURCES:
        if source == "suite":
            played = val_ds / "suite.parquet"
        else:
            played = validation_suite_file(val_ds, tmp_path / source, source)
        rows = load_suite(played, "all")
        assert rows and source_jobs(val_ds, source) == rows, source
    with pytest.raises(ValueError, match=r"unknown --jobs 'test' \(choose from suite, val, val-suite\)"):
        source_jobs(val_ds, "test")
