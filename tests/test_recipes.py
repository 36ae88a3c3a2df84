"""`goinav score --by training-seed` (eval/recipes.py): the exact Mann-Whitney p against hand-computed
values, scipy and brute-force enumeration with ties, and the recipes of synthetic runs whose training
seeds' SRs are known."""

from __future__ import annotations

import csv
import itertools
import math
import statistics

import numpy as np
import pytest
from score_factories import TRAINED_SEEDS, make_run, stall, synthetic_job, trained_run, write_suite
from typer.testing import CliRunner

from eval.recipes import COMPARISON_COLUMNS, RECIPE_COLUMNS, mann_whitney_exact
from goinav_cli import app

SEEDS = TRAINED_SEEDS


def test_mann_whitney_golden():
    # every x below every y: 1 of the C(6, 3) = 20 splits in each tail, doubled
    assert mann_whitney_exact([1, 2, 3], [4, 5, 6]) == 2 / 20 == mann_whitney_exact([4, 5, 6], [1, 2, 3])
    assert mann_whitney_exact([1, 2, 3, 4], [5, 6, 7, 8]) == 2 / 70
    assert mann_whitney_exact([1.0], [2.0]) == 1.0
    assert mann_whitney_exact([5, 5, 5], [5, 5]) == 1.0  # all tied: every split has the same rank sum
    with pytest.raises(ValueError):
        mann_whitney_exact([], [1.0])


def test_mann_whitney_matches_scipy_without_ties():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for n1, n2 in [(3, 3), (4, 5), (7, 6), (2, 9), (10, 10)]:
        for _ in range(5):
            v = rng.permutation(100)[: n1 + n2].astype(float)
            x, y = list(v[:n1]), list(v[n1:])
            want = stats.mannwhitneyu(x, y, method="exact", alternative="two-sided").pvalue
            assert mann_whitney_exact(x, y) == pytest.approx(want, rel=1e-12), (x, y)


def _brute_force(x, y):
    """The same test by listing every split of the pooled midranks."""
    pooled = [*x, *y]
    rank = {v: (sum(1 for u in pooled if u < v) + 1 + sum(1 for u in pooled if u <= v)) / 2 for v in pooled}
    ranks = [rank[v] for v in pooled]
    observed = sum(ranks[: len(x)])
    sums = [sum(c) for c in itertools.combinations(ranks, len(x))]
    lower = sum(s <= observed + 1e-9 for s in sums)
    upper = sum(s >= observed - 1e-9 for s in sums)
    return min(1.0, 2 * min(lower, upper) / len(sums))


def test_mann_whitney_with_ties_equals_enumeration():
    # SRs over one suite group are multiples of 100 / jobs, so training seeds tie often
    cases = [
        ([0.0, 25.0, 8.3], [41.7, 25.0, 33.3]),
        ([31.9, 38.3, 31.9, 23.4, 10.6, 36.2, 4.3], [44.7, 48.9, 2.1, 17.0, 27.7, 25.5, 46.8]),
        ([10.0, 10.0, 20.0, 20.0], [10.0, 20.0, 30.0]),
        ([1, 1, 1, 2], [2, 2, 3, 3, 3]),
    ]
    for x, y in cases:
        assert mann_whitney_exact(x, y) == pytest.approx(_brute_force(x, y), abs=1e-12), (x, y)


@pytest.fixture
def recipe_runs(tmp_path):
    jobs = [synthetic_job(90 + i, aligned_variant="canonical") for i in range(4)]
    jobs += [synthetic_job(100 + i, geometry="shuffled_physical_barrier") for i in range(4)]
    suite = tmp_path / "data" / "suite.parquet"
    write_suite(suite, jobs)
    ids = [j["job_id"] for j in jobs]
    al, inc = ids[:4], ids[4:]
    res = tmp_path / "results"
    # recipe "full": seeds 0 1 2 reach 1, 2, 3 aligned jobs and 4, 3, 2 inconsistent ones
    for seed, (a, i) in enumerate([(1, 4), (2, 3), (3, 2)]):
        trained_run(res / f"full-s{seed}", f"full-s{seed}-h4", suite, jobs, {*al[:a], *inc[:i]}, seed)
    # recipe "no-ssm": seeds 0 1 2 reach 0 aligned jobs and 1, 1, 0 inconsistent ones
    for seed, i in enumerate([1, 1, 0]):
        trained_run(
            res / f"nossm-s{seed}", f"nossm-s{seed}-h4", suite, jobs, set(inc[:i]), seed, corrector=False
        )
    # the aligned-only checkpoint of seed 0: another recipe (the checkpoint's file name differs)
    trained_run(res / "full-s0-al", "full-s0-al", suite, jobs, set(al), 0,
                 checkpoint_file="runs/full-s0/checkpoints/aligned_last.safetensors")  # fmt: skip
    make_run(res / "straight", "straight", suite, [(j, s, stall(x), False) for x in jobs for j in [x["job_id"]] for s in SEEDS], SEEDS)  # fmt: skip
    return res


def _csv(path):
    return list(csv.DictReader(path.read_text().splitlines()))


def test_by_training_seed_groups_recipes_and_scores_them(recipe_runs):
    res = CliRunner().invoke(app, ["score", str(recipe_runs), "--by", "training-seed"])
    assert res.exit_code == 0, res.output
    rows = _csv(recipe_runs / "scores_by_training_seed.csv")
    assert list(rows[0]) == list(RECIPE_COLUMNS)
    got = {(r["recipe"], r["group"]): r for r in rows}
    assert {k[0] for k in got} == {"full-s*-h4", "nossm-s*-h4", "full-s0-al"}
    full = got[("full-s*-h4", "aligned")]
    assert full["runs"] == "full-s0-h4;full-s1-h4;full-s2-h4"
    assert full["training_seeds"] == "0;1;2" and full["jobs"] == "4"
    assert [float(v) for v in full["sr_per_seed"].split(";")] == [25.0, 50.0, 75.0]
    assert float(full["sr"]) == pytest.approx(50.0)
    assert float(full["sr_std"]) == pytest.approx(statistics.stdev([25.0, 50.0, 75.0]))
    nossm = got[("nossm-s*-h4", "inconsistent")]
    assert [float(v) for v in nossm["sr_per_seed"].split(";")] == [25.0, 25.0, 0.0]
    assert got[("full-s0-al", "aligned")]["sr_per_seed"] == "100.0000"  # one seed: sd 0
    assert float(got[("full-s0-al", "aligned")]["sr_std"]) == 0.0
    assert ("full-s*-h4", "noise") not in got  # a group the runs did not play has no row
    comp = {
        (r["first"], r["second"], r["group"]): r for r in _csv(recipe_runs / "scores_recipes_compared.csv")
    }
    assert list(next(iter(comp.values()))) == list(COMPARISON_COLUMNS)
    inc = comp[("full-s*-h4", "nossm-s*-h4", "inconsistent")]
    assert float(inc["sr_difference"]) == pytest.approx(75.0 - 50.0 / 3)
    want = mann_whitney_exact([100.0, 75.0, 50.0], [25.0, 25.0, 0.0])
    assert float(inc["p_mann_whitney"]) == pytest.approx(want) == pytest.approx(0.1)
    assert float(inc["smallest_p"]) == pytest.approx(2 / math.comb(6, 3))
    md = (recipe_runs / "scores.md").read_text()
    assert "## By training seed" in md
    assert "differs from full-s*-h4 in model_config.corrector.enabled" in md
    assert "checkpoint aligned_last" in md
    assert "straight record no training seed" in res.output


def test_shared_training_seed_is_not_a_recipe(recipe_runs, tmp_path):
    # the same checkpoint evaluated twice under two names is not two training seeds
    suite = tmp_path / "data" / "suite.parquet"
    import polars as pl

    jobs = pl.read_parquet(suite).to_dicts()
    trained_run(recipe_runs / "full-s1-again", "full-s1-again", suite, jobs, set(), 1)
    res = CliRunner().invoke(app, ["score", str(recipe_runs), "--by", "training-seed"])
    assert res.exit_code == 0, res.output
    assert "share training seed(s) 1: left out" in res.output
    recipes = {r["recipe"] for r in _csv(recipe_runs / "scores_by_training_seed.csv")}
    assert "full-s*-h4" not in recipes and "nossm-s*-h4" in recipes


def test_seeds_that_played_different_jobs_are_not_averaged(tmp_path):
    jobs = [synthetic_job(90 + i, aligned_variant="canonical") for i in range(3)]
    suite = tmp_path / "data" / "suite.parquet"
    write_suite(suite, jobs)
    ids = {j["job_id"] for j in jobs}
    trained_run(tmp_path / "r" / "a", "a-s0", suite, jobs, ids, 0)
    trained_run(tmp_path / "r" / "b", "a-s1", suite, jobs, ids, 1, plays=sorted(ids)[:2])
    res = CliRunner().invoke(app, ["score", str(tmp_path / "r"), "--by", "training-seed", "--partial"])
    assert res.exit_code == 0, res.output
    assert "a-s*, aligned: its training seeds played 3, 2 jobs" in " ".join(res.output.split())
    assert _csv(tmp_path / "r" / "scores_by_training_seed.csv") == []
