"""Paired comparison of two scored runs: who succeeds where the other fails, and the exact McNemar test.

Task card (docs/evaluation.md, "Paired comparison"):
- Two runs on one suite that played the same (job, seed) episode faced the same start, goal, layout
  and condition under the same seed (paper A.1.6-A.1.7), so their SR difference lies in the episodes
  where exactly one of them succeeds. ``first_only`` and ``second_only`` count those; the rest agree.
- ``p_value``: the two-sided exact McNemar test, a binomial test of ``first_only`` out of the
  discordant episodes at 1/2 (the doubled smaller tail, at most 1). It asks whether the two runs'
  success rates differ on these episodes; it does not replace the mean ± sd over seeds of Table 1.
- Only episodes both runs played are compared, so a ``--partial`` run pairs over its jobs; runs scored
  against different suites (another sha256) are not paired, and :func:`paired_scores` says so.
- Pure polars and the standard library: ``goinav score`` loads no model package.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import polars as pl

from eval.score import GROUPS, RunScore, ScoreReport, group_masks


@dataclass(frozen=True)
class PairedScore:
    """One group's paired comparison of two runs over the episodes both played."""

    first: str
    second: str
    group: str
    episodes: int
    """(job, seed) episodes of the group that both runs played."""
    first_only: int
    """Episodes the first run succeeds in and the second fails."""
    second_only: int
    both: int

    @property
    def first_sr(self) -> float | None:
        """The first run's SR over the common episodes, in percent (pooled, not per seed)."""
        return 100.0 * (self.first_only + self.both) / self.episodes if self.episodes else None

    @property
    def second_sr(self) -> float | None:
        return 100.0 * (self.second_only + self.both) / self.episodes if self.episodes else None

    @property
    def p_value(self) -> float:
        return mcnemar_exact(self.first_only, self.second_only)


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value of ``b`` and ``c`` discordant pairs: twice the smaller binomial
    tail of Binomial(b + c, 1/2), at most 1 (1 when there is no discordant pair)."""
    if b < 0 or c < 0:
        raise ValueError(f"discordant counts must be >= 0, got {b} and {c}")
    n = b + c
    if n == 0:
        return 1.0
    # Exact integer arithmetic up to the final division: no rounding in the tail sum.
    tail = sum(math.comb(n, i) for i in range(min(b, c) + 1))
    return min(1.0, 2.0 * tail / 2**n)


def _successes(per_rollout: pl.DataFrame, job_ids: pl.Series) -> pl.DataFrame:
    return per_rollout.filter(pl.col("job_id").is_in(job_ids.implode())).select("job_id", "seed", "success")


def pair_score(first: RunScore, second: RunScore, group: str, job_ids: pl.Series) -> PairedScore:
    """The paired comparison of two runs over ``job_ids`` (one group)."""
    a = _successes(first.per_rollout, job_ids).rename({"success": "a"})
    b = _successes(second.per_rollout, job_ids).rename({"success": "b"})
    n = a.join(b, on=["job_id", "seed"], how="inner").select(
        (pl.col("a") & ~pl.col("b")).sum().alias("first_only"),
        (~pl.col("a") & pl.col("b")).sum().alias("second_only"),
        (pl.col("a") & pl.col("b")).sum().alias("both"),
        pl.len().alias("episodes"),
    )
    row = n.row(0, named=True)
    return PairedScore(
        first.name, second.name, group, row["episodes"], row["first_only"], row["second_only"], row["both"]
    )


def paired_scores(report: ScoreReport, groups: Sequence[str] = GROUPS) -> tuple[list[PairedScore], list[str]]:
    """Every two runs of ``report`` (in its order) over each of ``groups``, and a note per pair of runs
    scored against different suites (not paired), or for a report of one run."""
    out: list[PairedScore] = []
    notes: list[str] = [] if len(report.runs) > 1 else ["--paired: one run, nothing to compare it with"]
    job_ids: dict[str, dict[str, pl.Series]] = {}  # per suite sha256: each group's jobs, built once
    for first, second in itertools.combinations(report.runs, 2):
        if first.suite.sha256 != second.suite.sha256:
            notes.append(f"{first.name} and {second.name}: scored against different suites, not paired")
            continue
        if first.suite.sha256 not in job_ids:
            masks = group_masks(first.suite.jobs)
            job_ids[first.suite.sha256] = {g: masks.filter(pl.col(g))["job_id"] for g in groups}
        ids = job_ids[first.suite.sha256]
        out += [pair_score(first, second, g, ids[g]) for g in groups]
    return out, notes


PAIRED_COLUMNS = {
    "first": pl.String,
    "second": pl.String,
    "group": pl.String,
    "episodes": pl.Int64,
    "first_sr": pl.Float64,
    "second_sr": pl.Float64,
    "first_only": pl.Int64,
    "second_only": pl.Int64,
    "both": pl.Int64,
    "p_mcnemar": pl.Float64,
}
"""The columns of ``scores_paired.csv``, in order."""


def paired_frame(pairs: Sequence[PairedScore]) -> pl.DataFrame:
    """``scores_paired.csv``: one row per (first, second, group)."""
    rows = [
        (p.first, p.second, p.group, p.episodes, p.first_sr, p.second_sr, p.first_only, p.second_only, p.both,
         p.p_value)
        for p in pairs
    ]  # fmt: skip
    return pl.DataFrame(rows, schema=PAIRED_COLUMNS, orient="row")
