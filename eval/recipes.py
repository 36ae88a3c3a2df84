"""Recipes over training seeds: scored runs that differ only in ``train.seed``, as one mean ± sd.

Task card (docs/evaluation.md, "By training seed"):
- A recipe is every scored run whose run.json agrees on everything that makes the evaluation but its
  model's ``train.seed``: policy, planner, model_config (less ``train.seed``), the checkpoint's file
  name (``variational_last``, ``aligned_last``; a run folder counts as its newest ``*_last``),
  precision, planning overrides, suite sha256 and evaluation seeds. The run's name, paths, jobs played
  and costs do not count (:data:`RECIPE_FREE`). Runs without a training seed (reference policies) are
  no recipe's.
- Per recipe and group: each training seed's SR and SoftSPL (the run's mean over its evaluation
  seeds), their mean and sample sd over training seeds. Seeds of one recipe must have played the same
  jobs of the group; where they did not, the row is left out with a note.
- Every two recipes on one suite with the same evaluation seeds: the difference of means and the
  two-sided exact Mann-Whitney p over the training seeds' SRs (:func:`mann_whitney_exact`, exact
  with ties: the permutation distribution of midrank sums), the test of whether one recipe's
  training seeds tend to plan better than the other's (docs/evaluation.md says why the unit is the
  training seed).
- polars, numpy and torch-free helpers (``eval.diagnose.metrics.rankdata``,
  ``geomamba.config.differing_keys``): ``goinav score`` loads no model package.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from eval.diagnose.metrics import rankdata
from eval.score import GROUPS, PART_KEYS, RunScore, ScoreReport, mean_sd

RECIPE_FREE = PART_KEYS | {"name", "checkpoint", "checkpoint_file"}
"""run.json keys that do not make a recipe: names, paths, the jobs played, costs and timings (the
checkpoint enters by its file name, :func:`checkpoint_stage`)."""


def training_seed(meta: dict) -> int | None:
    """The run's ``model_config.train.seed``, or None when it records none (a reference policy)."""
    train = (meta.get("model_config") or {}).get("train")
    seed = train.get("seed") if isinstance(train, dict) else None
    return seed if isinstance(seed, int) and not isinstance(seed, bool) else None


def checkpoint_stage(meta: dict) -> str:
    """The played checkpoint's file name without suffix (``variational_last``); ``newest *_last`` for
    a run folder whose run.json does not record the file it resolved to."""
    path = meta.get("checkpoint_file") or meta.get("checkpoint") or ""
    return Path(path).stem if str(path).endswith(".safetensors") else "newest *_last"


def recipe_key(meta: dict) -> dict:
    """What the runs of one recipe share: run.json less :data:`RECIPE_FREE` and ``train.seed``, with
    the checkpoint's stage."""
    key = {k: v for k, v in meta.items() if k not in RECIPE_FREE}
    config = key.get("model_config")
    if isinstance(config, dict) and isinstance(config.get("train"), dict):
        key["model_config"] = {**config, "train": {k: v for k, v in config["train"].items() if k != "seed"}}
    key["checkpoint_stage"] = checkpoint_stage(meta)
    return key


@dataclass(frozen=True)
class Recipe:
    """Runs that differ only in their training seed, ordered by it."""

    label: str
    runs: tuple[RunScore, ...]
    seeds: tuple[int, ...]
    """Training seeds, one per run."""
    key: dict
    differs: tuple[str, ...] = ()
    """The run.json fields (dotted) in which this recipe differs from the first recipe."""


@dataclass(frozen=True)
class RecipeScore:
    """One recipe's figures in one group: per training seed, and mean ± sample sd over them."""

    recipe: str
    group: str
    seeds: tuple[int, ...]
    jobs: int
    sr_per_seed: tuple[float, ...]
    softspl_per_seed: tuple[float, ...]

    @property
    def sr(self) -> tuple[float, float]:
        return mean_sd(self.sr_per_seed)

    @property
    def softspl(self) -> tuple[float, float]:
        return mean_sd(self.softspl_per_seed)


@dataclass(frozen=True)
class RecipeComparison:
    """Two recipes in one group: difference of mean SR (first - second) and the exact Mann-Whitney p."""

    first: str
    second: str
    group: str
    first_seeds: int
    second_seeds: int
    difference: float
    p_value: float

    @property
    def smallest_p(self) -> float:
        """The smallest p these numbers of seeds can give (every seed of one recipe above every seed of
        the other, no ties): below 0.05 only from 4 and 4 seeds (or 3 and 5) on."""
        return min(1.0, 2.0 / math.comb(self.first_seeds + self.second_seeds, self.first_seeds))


def name_pattern(names: Sequence[str], index: int, unit: str = "recipe") -> str:
    """The runs' common name prefix and suffix around a ``*`` (``geomamba-s*-h4``), or ``<unit> N``
    (N = index + 1) when they share neither."""
    if len(names) == 1:
        return names[0]
    prefix = ""
    for chars in zip(*names, strict=False):
        if len(set(chars)) > 1:
            break
        prefix += chars[0]
    rests = [n[len(prefix) :] for n in names]
    suffix = ""
    for chars in zip(*(r[::-1] for r in rests), strict=False):
        if len(set(chars)) > 1:
            break
        suffix = chars[0] + suffix
    return f"{prefix}*{suffix}" if prefix or suffix else f"{unit} {index + 1}"


def unique_label(label: str, taken: set[str]) -> str:
    """``label``, or ``label (N)`` with the least N >= 2 not in ``taken`` (two groups whose runs share
    a name pattern: the later ones are numbered)."""
    return (
        label
        if label not in taken
        else next(f"{label} ({i})" for i in itertools.count(2) if f"{label} ({i})" not in taken)
    )


def group_trained_runs(
    report: ScoreReport, key_of: Callable[[dict], dict], breakdown: str, unit: str
) -> tuple[list[tuple[dict, list[RunScore]]], list[str]]:
    """The report's runs with a training seed grouped by ``key_of(run.json)``, in the order of each
    group's first run, and a note naming the runs without one (``<breakdown>: ... (no <unit>)``)."""
    groups: list[tuple[dict, list[RunScore]]] = []
    notes: list[str] = []
    untrained = [r.name for r in report.runs if training_seed(r.meta) is None]
    if untrained:
        notes.append(f"{breakdown}: {', '.join(untrained)} record no training seed (no {unit})")
    for run in report.runs:
        if training_seed(run.meta) is None:
            continue
        key = key_of(run.meta)
        for k, members in groups:
            if k == key:
                members.append(run)
                break
        else:
            groups.append((key, [run]))
    return groups, notes


def recipes(report: ScoreReport) -> tuple[list[Recipe], list[str]]:
    """The report's runs grouped into recipes (in the order of their first run), and notes: runs
    without a training seed, and recipes in which two runs share a training seed (left out: they are
    not training seeds of one recipe, say two evaluations of one checkpoint under two names)."""
    from geomamba.config import differing_keys  # torch-free, as eval.score's use of geomamba.config

    # a key's suite_sha256 is the scored suite's (score_directory checks it)
    groups, notes = group_trained_runs(report, recipe_key, "--by training-seed", "recipe")
    out: list[Recipe] = []
    for key, members in groups:
        members.sort(key=lambda r: training_seed(r.meta))
        seeds = [training_seed(r.meta) for r in members]
        names = [r.name for r in members]
        repeated = sorted({s for s in seeds if seeds.count(s) > 1})
        if repeated:
            notes.append(
                f"--by training-seed: {', '.join(names)} agree but for their names and share training seed(s) "
                f"{', '.join(map(str, repeated))}: left out (a recipe's runs are one per training seed)"
            )
            continue
        label = unique_label(name_pattern(names, len(out)), {r.label for r in out})
        differs = tuple(differing_keys(out[0].key, key)) if out else ()
        out.append(Recipe(label, tuple(members), tuple(seeds), key, differs))
    return out, notes


def recipe_scores(recipe: Recipe, groups: Sequence[str] = GROUPS) -> tuple[list[RecipeScore], list[str]]:
    """The recipe's rows, one per group its runs played, and a note per group whose training seeds
    played different numbers of its jobs (left out)."""
    rows, notes = [], []
    for g in groups:
        scores = [r.groups[g] for r in recipe.runs]
        if all(s.jobs == 0 for s in scores):
            continue
        if len({s.jobs for s in scores}) > 1:
            notes.append(
                f"--by training-seed: {recipe.label}, {g}: its training seeds played "
                f"{', '.join(str(s.jobs) for s in scores)} jobs (a recipe's seeds must play the same jobs)"
            )
            continue
        rows.append(
            RecipeScore(
                recipe.label,
                g,
                recipe.seeds,
                scores[0].jobs,
                tuple(float(s.sr) for s in scores),
                tuple(float(s.softspl) for s in scores),
            )
        )
    return rows, notes


def mann_whitney_exact(x: Sequence[float], y: Sequence[float]) -> float:
    """Two-sided exact Mann-Whitney (Wilcoxon rank-sum) p of samples ``x`` and ``y``: twice the
    smaller tail of the rank sum of ``x`` under every equally likely split of the pooled midranks
    into groups of len(x) and len(y), at most 1. With ties this is the exact conditional test; with
    none it equals ``scipy.stats.mannwhitneyu(method="exact")`` (tests/test_recipes.py). Integer
    counts up to the last division."""
    if not x or not y:
        raise ValueError("both samples need at least one value")
    # twice the midranks: integers (a midrank is a whole or half number), so the sums below are exact
    ranks = [int(2 * r) for r in rankdata([*x, *y])]
    n1 = len(x)
    observed = sum(ranks[:n1])
    # ways[k][s]: subsets of k of the ranks seen so far whose doubled ranks sum to s
    ways: list[dict[int, int]] = [{0: 1}] + [{} for _ in range(n1)]
    for r in ranks:
        for k in range(n1, 0, -1):
            for s, c in ways[k - 1].items():
                ways[k][s + r] = ways[k].get(s + r, 0) + c
    dist = ways[n1]
    lower = sum(c for s, c in dist.items() if s <= observed)
    upper = sum(c for s, c in dist.items() if s >= observed)
    return min(1.0, 2.0 * min(lower, upper) / math.comb(len(ranks), n1))


def compare_recipes(rows: Sequence[RecipeScore], recipes_: Sequence[Recipe]) -> list[RecipeComparison]:
    """Every two recipes on one suite with the same evaluation seeds, per group both have a row in."""
    key = {r.label: (r.key.get("suite_sha256"), tuple(r.key.get("seeds") or ())) for r in recipes_}
    by = {(row.recipe, row.group): row for row in rows}
    out = []
    for a, b in itertools.combinations([r.label for r in recipes_], 2):
        if key[a] != key[b]:
            continue
        for g in GROUPS:
            if (a, g) in by and (b, g) in by:
                ra, rb = by[(a, g)], by[(b, g)]
                out.append(
                    RecipeComparison(
                        a,
                        b,
                        g,
                        len(ra.seeds),
                        len(rb.seeds),
                        ra.sr[0] - rb.sr[0],
                        mann_whitney_exact(ra.sr_per_seed, rb.sr_per_seed),
                    )
                )
    return out


@dataclass(frozen=True)
class TrainingSeedReport:
    """Everything ``goinav score --by training-seed`` adds."""

    recipes: list[Recipe]
    rows: list[RecipeScore]
    comparisons: list[RecipeComparison]
    notes: list[str]


def training_seed_report(report: ScoreReport) -> TrainingSeedReport:
    """Recipes, their rows and comparisons, and the notes of what was left out and why."""
    found, notes = recipes(report)
    rows: list[RecipeScore] = []
    for r in found:
        more, more_notes = recipe_scores(r)
        rows += more
        notes += more_notes
    return TrainingSeedReport(found, rows, compare_recipes(rows, found), notes)


RECIPE_COLUMNS = {
    "recipe": pl.String,
    "runs": pl.String,
    "group": pl.String,
    "jobs": pl.Int64,
    "training_seeds": pl.String,
    "sr_per_seed": pl.String,
    "sr": pl.Float64,
    "sr_std": pl.Float64,
    "softspl_per_seed": pl.String,
    "softspl": pl.Float64,
    "softspl_std": pl.Float64,
}
"""The columns of ``scores_by_training_seed.csv``, in order (lists joined by ';')."""
COMPARISON_COLUMNS = {
    "first": pl.String,
    "second": pl.String,
    "group": pl.String,
    "first_seeds": pl.Int64,
    "second_seeds": pl.Int64,
    "sr_difference": pl.Float64,
    "p_mann_whitney": pl.Float64,
    "smallest_p": pl.Float64,
}
"""The columns of ``scores_recipes_compared.csv``, in order."""


def _joined(values: Sequence) -> str:
    return ";".join(f"{v:.4f}" if isinstance(v, float) else str(v) for v in values)


def recipe_frame(ts: TrainingSeedReport) -> pl.DataFrame:
    runs = {r.label: ";".join(x.name for x in r.runs) for r in ts.recipes}
    return pl.DataFrame(
        [
            {
                "recipe": row.recipe,
                "runs": runs[row.recipe],
                "group": row.group,
                "jobs": row.jobs,
                "training_seeds": _joined(row.seeds),
                "sr_per_seed": _joined(row.sr_per_seed),
                "sr": row.sr[0],
                "sr_std": row.sr[1],
                "softspl_per_seed": _joined(row.softspl_per_seed),
                "softspl": row.softspl[0],
                "softspl_std": row.softspl[1],
            }
            for row in ts.rows
        ],
        schema=RECIPE_COLUMNS,
    )


def comparison_frame(ts: TrainingSeedReport) -> pl.DataFrame:
    return pl.DataFrame(
        [
            {
                "first": c.first,
                "second": c.second,
                "group": c.group,
                "first_seeds": c.first_seeds,
                "second_seeds": c.second_seeds,
                "sr_difference": c.difference,
                "p_mann_whitney": c.p_value,
                "smallest_p": c.smallest_p,
            }
            for c in ts.comparisons
        ],
        schema=COMPARISON_COLUMNS,
    )
