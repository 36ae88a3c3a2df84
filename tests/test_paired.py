"""`goinav score --paired` (eval/paired.py): the exact McNemar p against hand-computed values and
scipy's binomial test, and the episode counts of two synthetic runs whose differences are known."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from score_factories import make_run, synthetic_job, synthetic_rollout_rows, write_suite
from typer.testing import CliRunner

from eval.paired import PAIRED_COLUMNS, mcnemar_exact
from goinav_cli import app

SEEDS = (42, 43, 44)


def test_mcnemar_golden():
    assert mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(3, 3) == 1.0
    assert mcnemar_exact(0, 5) == 2 / 32
    # 1 of 10 discordant: P(X <= 1) = (1 + 10) / 1024, doubled; symmetric in its two counts.
    assert mcnemar_exact(9, 1) == 22 / 1024 == mcnemar_exact(1, 9)
    assert mcnemar_exact(10, 1) == 2 * 12 / 2048
    assert mcnemar_exact(24, 30) == pytest.approx(0.4966, abs=1e-4)  # the suite's 0.99 comparison
    with pytest.raises(ValueError):
        mcnemar_exact(-1, 2)


def test_mcnemar_matches_scipy_binomtest():
    stats = pytest.importorskip("scipy.stats")
    for b in range(0, 31, 3):
        for c in range(0, 31, 4):
            if b + c == 0:
                continue
            want = stats.binomtest(b, b + c, 0.5, alternative="two-sided").pvalue
            assert mcnemar_exact(b, c) == pytest.approx(want, rel=1e-12), (b, c)


def _stall(job: dict) -> np.ndarray:
    """A rollout that never leaves its start: a failure whatever the job."""
    return np.repeat([[job["start_x"], job["start_z"]]], 61, axis=0)


@pytest.fixture
def two_runs(tmp_path):
    jobs = [
        synthetic_job(90, aligned_variant="canonical"),
        synthetic_job(91, aligned_variant="matched_static_obstacle"),
        synthetic_job(92, geometry="shuffled_physical_barrier"),
        synthetic_job(93, deformable=True, noise="gaussian"),
        synthetic_job(94, deformable=True),
        synthetic_job(95, noise="distortion"),
    ]
    suite = tmp_path / "data" / "suite.parquet"
    write_suite(suite, jobs)
    rows = synthetic_rollout_rows(jobs, SEEDS)
    by_id = {j["job_id"]: j for j in jobs}
    # run-b fails wherever run-a succeeds on an even seed; run-a fails on the deformable job without
    # noise at seed 43 wherever it succeeded there, which run-b keeps.
    b_rows = [(j, s, _stall(by_id[j]) if ok and s != 43 else p, ok and s == 43) for j, s, p, ok in rows]
    a_rows = [
        (j, s, _stall(by_id[j]), False) if (j == jobs[4]["job_id"] and s == 43) else (j, s, p, ok)
        for j, s, p, ok in rows
    ]
    make_run(tmp_path / "results" / "run-a", "run-a", suite, a_rows, SEEDS)
    make_run(tmp_path / "results" / "run-b", "run-b", suite, b_rows, SEEDS)
    return tmp_path / "results", jobs, rows


def test_paired_counts_and_p(two_runs):
    results, jobs, rows = two_runs
    res = CliRunner().invoke(app, ["score", str(results), "--paired"])
    assert res.exit_code == 0, res.output
    got = {r["group"]: r for r in csv.DictReader((results / "scores_paired.csv").open())}
    inconsistent = {j["job_id"] for j in jobs[2:]}
    curtain = jobs[4]["job_id"]
    ok = {(j, s): o for j, s, _, o in rows}
    a = {k: o and not (k[0] == curtain and k[1] == 43) for k, o in ok.items()}
    b = {k: o and k[1] == 43 for k, o in ok.items()}
    for group, ids in (("aligned", {j["job_id"] for j in jobs[:2]}), ("inconsistent", inconsistent)):
        keys = [k for k in ok if k[0] in ids]
        first_only = sum(a[k] and not b[k] for k in keys)
        second_only = sum(b[k] and not a[k] for k in keys)
        row = got[group]
        assert (row["first"], row["second"]) == ("run-a", "run-b")
        assert int(row["episodes"]) == len(keys) == 3 * len(ids)
        assert (int(row["first_only"]), int(row["second_only"])) == (first_only, second_only)
        assert int(row["both"]) == sum(a[k] and b[k] for k in keys)
        assert float(row["first_sr"]) == pytest.approx(100 * sum(a[k] for k in keys) / len(keys))
        assert float(row["p_mcnemar"]) == pytest.approx(mcnemar_exact(first_only, second_only))
    inc = got["inconsistent"]
    assert int(inc["first_only"]) > 0 < int(inc["second_only"])  # the fixture makes the runs differ both ways
    md = (results / "scores.md").read_text()
    assert "## Paired" in md and "McNemar" in md
    assert "Paired" in res.stdout


def test_paired_over_common_episodes_only(two_runs):
    results, jobs, _ = two_runs
    # run-c plays only the first seed: paired with run-a over its 6 episodes, not 18.
    suite = results.parent / "data" / "suite.parquet"
    make_run(results / "run-c", "run-c", suite, synthetic_rollout_rows(jobs, (42,)), (42,))
    res = CliRunner().invoke(app, ["score", str(results), "--paired"])
    assert res.exit_code == 0, res.output
    got = [r for r in csv.DictReader((results / "scores_paired.csv").open()) if r["second"] == "run-c"]
    assert {r["first"] for r in got} == {"run-a", "run-b"}
    assert {int(r["episodes"]) for r in got if r["group"] == "aligned"} == {2}


def test_runs_of_two_suites_are_not_paired(two_runs, tmp_path):
    results, jobs, _ = two_runs
    other = tmp_path / "other" / "suite.parquet"
    write_suite(other, jobs[:3])
    make_run(results / "run-d", "run-d", other, synthetic_rollout_rows(jobs[:3], SEEDS), SEEDS)
    res = CliRunner().invoke(app, ["score", str(results), "--paired"])
    assert res.exit_code == 0, res.output
    got = list(csv.DictReader((results / "scores_paired.csv").open()))
    assert all("run-d" not in (r["first"], r["second"]) for r in got)
    assert "run-a and run-d: scored against different suites, not paired" in res.output


def test_without_paired_nothing_paired_is_written(two_runs):
    results, _, _ = two_runs
    res = CliRunner().invoke(app, ["score", str(results)])
    assert res.exit_code == 0, res.output
    assert not (results / "scores_paired.csv").exists()
    assert "## Paired" not in (results / "scores.md").read_text()


def test_one_run_says_there_is_nothing_to_pair(two_runs):
    results, _, _ = two_runs
    res = CliRunner().invoke(app, ["score", str(results / "run-a"), "--paired"])
    assert res.exit_code == 0, res.output
    assert "one run, nothing to compare it with" in res.output
    assert (results / "run-a" / "scores_paired.csv").read_text().splitlines() == [",".join(PAIRED_COLUMNS)]
