"""`goinav eval --jobs val` (docs/evaluation.md, "Validation jobs"): closed-loop runs on the jobs of a
dataset's validation episodes, for choosing a checkpoint, training seed or setting without the test set.
A synthetic dataset with a two-layout val split; the oracle plays (no model needed)."""

from __future__ import annotations

import json

import polars as pl
import pytest
from typer.testing import CliRunner

from goinav_cli import app
from tests.data_factories import make_val_dataset, synthetic_dataset  # noqa: F401


@pytest.fixture(scope="module")
def val_ds(tmp_path_factory):
    return make_val_dataset(tmp_path_factory.mktemp("valjobs") / "ds", features=False)


def _eval(ds, out, *extra):
    args = ["eval", "--policy", "oracle", "-d", ds, "--jobs", "val", "--seeds", "42", "--out", out,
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
    assert res.exit_code == 2 and "unknown --jobs 'test' (choose from suite, val)" in res.stderr
    res = _eval(synthetic_dataset, tmp_path / "b")
    assert res.exit_code == 2 and "has no validation episodes" in res.stderr
    assert not (tmp_path / "b").exists()
