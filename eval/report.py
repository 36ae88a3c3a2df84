"""Score tables: the paper's Table 1 layout as a rich table, ``scores.md``, ``scores.csv`` and ``scores.json``.

Table 1 (paper section 6): one row per method; Aligned, Inconsistent and the Geometry, Deformation,
Noise (and A.1.6's Multi-factor) marginals, SR and SoftSPL in percent as mean +- sd over the seeds
(as the appendix tables, e.g. Table 12, give them); then Table 3's crossing rate (over every
deformable job); run.json ``costs`` become extra columns. Files written next to the scored runs
(``DIR`` of ``goinav score DIR``): ``scores.json`` (the score JSON of docs/contracts.md,
:func:`eval.score.contract_json`); ``scores.csv`` (per run ``<group>_sr``, ``_sr_std``, ``_softspl``,
``_softspl_std``, ``_jobs``, ``_crossing``, ``_crossing_std``, ``_crossing_jobs``, ``_receded``,
``_receded_std``, ``_near_miss``, ``_near_miss_std``, coverage, costs);
``scores.md`` (the same in Markdown, with ``--by condition`` the per-condition tables, with
``--paired`` the paired comparison of every two runs); with ``--by condition``
``scores_by_condition.csv``, with ``--paired`` ``scores_paired.csv`` (eval/paired.py), with ``--by
training-seed`` each recipe's mean ± sd over its training seeds in ``scores.md``,
``scores_by_training_seed.csv`` and ``scores_recipes_compared.csv`` (eval/recipes.py), with ``--by
checkpoint`` the checkpoint chosen per training run in ``scores.md``, ``scores_by_checkpoint.csv`` and
``checkpoint_choice.png`` (eval/checkpoint_choice.py). All or none is written; a failed write is one
line (:func:`score_command`). The terminal table fits the terminal: Aligned and Inconsistent always,
more columns while whole ones fit, the rest named with how to see them; the crossing rate, where the
rollouts end (receded: farther from the goal than they started; near miss: failing within 1 m of it)
and the costs are tables of their own (:func:`print_rich`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import polars as pl

from eval.checkpoint_choice import CheckpointReport, checkpoint_report, choice_frame, choice_png
from eval.paired import PairedScore, paired_frame, paired_scores
from eval.recipes import TrainingSeedReport, comparison_frame, recipe_frame, training_seed_report
from eval.rollouts import write_failure
from eval.score import (
    COST_KEYS,
    GROUPS,
    GroupScore,
    ScoreInputError,
    ScoreReport,
    contract_json,
    score_directory,
)
from goinav_sim.files import atomic_path

GROUP_LABELS = {
    "aligned": "Aligned",
    "inconsistent": "Inconsistent",
    "geometry": "Geometry Marginal",
    "deformation": "Deformation Marginal",
    "noise": "Noise Marginal",
    "multi_factor": "Multi-factor Marginal",
}
CROSSING_LABEL = "Crossing rate"
"""Table 3's column: the barrier crossing rate over every deformable job."""
RUN_COLUMNS = 3
"""A run's columns in the conditions table: SR, SoftSPL, crossing rate."""
COST_LABELS = {
    "latency_ms_median": "Median latency (ms)",
    "latency_ms_p95": "P95 latency (ms)",
    "gflops_per_action": "GFLOPs/action",
    "params_loaded": "Loaded params",
    "model_evals_per_action": "Model evals/action",
    "peak_mem_mb": "Peak memory (MB)",
}


def fmt_pm(mean: float | None, sd: float | None) -> str:
    """``37.78 ± 6.94`` (two decimals, the appendix tables' convention); ``-`` for an empty group."""
    if mean is None:
        return "-"
    return f"{mean:.2f} ± {sd:.2f}"


def fmt_cost(key: str, value: float | None) -> str:
    if value is None:
        return "-"
    if key == "params_loaded":
        return f"{value / 1e6:.2f}M" if value >= 1e5 else f"{value:,.0f}"
    if key == "model_evals_per_action":
        return f"{value:,.0f}" if float(value).is_integer() else f"{value:,.1f}"
    return f"{value:,.1f}" if abs(value) >= 100 else f"{value:.3g}"


def cost_keys_present(report: ScoreReport) -> list[str]:
    return [k for k in COST_KEYS if any(r.costs.get(k) is not None for r in report.runs)]


def _partial(report: ScoreReport) -> bool:
    return any(r.jobs_covered < r.jobs_in_suite for r in report.runs)


def table_rows(report: ScoreReport) -> tuple[list[str], list[list[str]]]:
    """Header and formatted rows of the Table 1 layout (one row per run), then Table 3's crossing
    rate (over every deformable job: the deformation group's)."""
    header = ["Method"]
    for g in GROUPS:
        header += [f"{GROUP_LABELS[g]} SR", f"{GROUP_LABELS[g]} SoftSPL"]
    header.append(CROSSING_LABEL)
    partial = _partial(report)
    if partial:
        header.append("Jobs scored")
    costs = cost_keys_present(report)
    header += [COST_LABELS[k] for k in costs]
    rows = []
    for run in report.runs:
        row = [run.name]
        for g in GROUPS:
            s = run.groups[g]
            row += [fmt_pm(s.sr, s.sr_std), fmt_pm(s.softspl, s.softspl_std)]
        crossing = run.groups["deformation"]
        row.append(fmt_pm(crossing.crossing, crossing.crossing_std))
        if partial:
            row.append(f"{run.jobs_covered}/{run.jobs_in_suite}")
        row += [fmt_cost(k, run.costs.get(k)) for k in costs]
        rows.append(row)
    return header, rows


def _score_cols(prefix: str, s: GroupScore) -> dict:
    return {
        f"{prefix}sr": s.sr,
        f"{prefix}sr_std": s.sr_std,
        f"{prefix}softspl": s.softspl,
        f"{prefix}softspl_std": s.softspl_std,
        f"{prefix}jobs": s.jobs,
        f"{prefix}crossing": s.crossing,
        f"{prefix}crossing_std": s.crossing_std,
        f"{prefix}crossing_jobs": s.crossing_jobs,
        f"{prefix}receded": s.receded,
        f"{prefix}receded_std": s.receded_std,
        f"{prefix}near_miss": s.near_miss,
        f"{prefix}near_miss_std": s.near_miss_std,
    }


def _extra_schema(prefix: str) -> dict:
    """The columns after SR and SoftSPL: Table 3's crossing rate, the receded and near-miss shares."""
    return {
        f"{prefix}crossing": pl.Float64,
        f"{prefix}crossing_std": pl.Float64,
        f"{prefix}crossing_jobs": pl.Int64,
        f"{prefix}receded": pl.Float64,
        f"{prefix}receded_std": pl.Float64,
        f"{prefix}near_miss": pl.Float64,
        f"{prefix}near_miss_std": pl.Float64,
    }


def scores_frame(report: ScoreReport) -> pl.DataFrame:
    """One row per run with full-precision numbers (the content of ``scores.csv``)."""
    rows = []
    for run in report.runs:
        row: dict = {
            "run": run.name,
            "suite_sha256": run.suite.sha256,
            "seeds": " ".join(str(s) for s in sorted(set(run.per_rollout["seed"].to_list()))),
            "jobs_scored": run.jobs_covered,
            "jobs_in_suite": run.jobs_in_suite,
        }
        for g in GROUPS:
            row.update(_score_cols(f"{g}_", run.groups[g]))
        for k in COST_KEYS:
            v = run.costs.get(k)
            row[k] = None if v is None else float(v)
        rows.append(row)
    schema = {
        "run": pl.String,
        "suite_sha256": pl.String,
        "seeds": pl.String,
        "jobs_scored": pl.Int64,
        "jobs_in_suite": pl.Int64,
    }
    for g in GROUPS:
        schema |= {
            f"{g}_sr": pl.Float64,
            f"{g}_sr_std": pl.Float64,
            f"{g}_softspl": pl.Float64,
            f"{g}_softspl_std": pl.Float64,
            f"{g}_jobs": pl.Int64,
        } | _extra_schema(f"{g}_")
    schema |= {k: pl.Float64 for k in COST_KEYS}
    return pl.DataFrame(rows, schema=schema, orient="row")


def conditions_frame(report: ScoreReport) -> pl.DataFrame:
    """One row per (run, condition): the ``--by condition`` breakdown at full precision."""
    rows = []
    for run in report.runs:
        jobs = run.suite.jobs
        for cond, s in run.conditions.items():
            sel = jobs.filter(pl.col("condition") == cond)
            rows.append(
                {
                    "run": run.name,
                    "condition": cond,
                    "group": sel["group"][0],
                    "factors": int(sel["factors"][0]),
                    **_score_cols("", s),
                }
            )
    schema = {
        "run": pl.String,
        "condition": pl.String,
        "group": pl.String,
        "factors": pl.Int64,
        "jobs": pl.Int64,
        "sr": pl.Float64,
        "sr_std": pl.Float64,
        "softspl": pl.Float64,
        "softspl_std": pl.Float64,
    } | _extra_schema("")
    return pl.DataFrame(rows, schema=schema, orient="row")


def condition_table(report: ScoreReport) -> tuple[list[str], list[list[str]]]:
    """Rows = conditions (aligned variants, then the 47 inconsistent ones), column triples = runs
    (SR, SoftSPL, crossing rate: ``-`` where the condition has no curtain)."""
    header = ["Condition", "Jobs"]
    for run in report.runs:
        header += [f"{run.name} SR", f"{run.name} SoftSPL", f"{run.name} Crossing"]
    names: list[str] = []
    for run in report.runs:
        names += [c for c in run.conditions if c not in names]
    rows = []
    for cond in names:
        jobs = max((r.conditions[cond].jobs for r in report.runs if cond in r.conditions), default=0)
        row = [cond, str(jobs)]
        for run in report.runs:
            s = run.conditions.get(cond)
            row += (
                ["-"] * RUN_COLUMNS
                if s is None
                else [
                    fmt_pm(s.sr, s.sr_std),
                    fmt_pm(s.softspl, s.softspl_std),
                    fmt_pm(s.crossing, s.crossing_std),
                ]
            )
        rows.append(row)
    return header, rows


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    def esc(s: str) -> str:
        return s.replace("|", "\\|")

    lines = ["| " + " | ".join(esc(h) for h in header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


ENDING_GROUPS = ("aligned", "inconsistent")
ENDING_NOTE = (
    "Percent of rollouts that end farther from the goal (geodesic) than they started (receded), and "
    "that fail within 1 m of it (near miss), mean ± sd over the seeds: a planner that drives away "
    "from the goal, or one that gets near it and does not close in, shows here before SR says why "
    '(docs/contracts.md, "Receded" and "Near miss").'
)


def ending_rows(report: ScoreReport) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the table of where rollouts end: per run, the Aligned and Inconsistent
    receded shares, then their near-miss shares."""
    kinds = (("receded", "receded"), ("near_miss", "near miss"))
    header = ["Method"] + [f"{GROUP_LABELS[g]} {label}" for _, label in kinds for g in ENDING_GROUPS]
    rows = [
        [r.name]
        + [
            fmt_pm(getattr(r.groups[g], key), getattr(r.groups[g], key + "_std"))
            for key, _ in kinds
            for g in ENDING_GROUPS
        ]
        for r in report.runs
    ]
    return header, rows


PAIRED_NOTE = (
    "Every two runs over the (job, seed) episodes both played: SR over those episodes, the episodes "
    "only one of them succeeds in, and the two-sided exact McNemar p of that split (a small p: the two "
    'success rates differ on these episodes; docs/evaluation.md, "Paired comparison").'
)
PAIRED_GROUPS = ("aligned", "inconsistent")
"""The groups the terminal's paired table shows (scores.md and scores_paired.csv hold all six)."""


def fmt_p(p: float) -> str:
    """A p-value to three significant digits, ``<0.001`` below."""
    return "<0.001" if p < 1e-3 else f"{p:.3g}"


def paired_rows(pairs: Sequence[PairedScore], groups: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the paired table: one row per two runs and group of ``groups``, with episodes."""
    header = [
        "First",
        "Second",
        "Group",
        "Episodes",
        "First SR",
        "Second SR",
        "Only first",
        "Only second",
        "p",
    ]
    rows = [
        [p.first, p.second, GROUP_LABELS[p.group], str(p.episodes), f"{p.first_sr:.2f}", f"{p.second_sr:.2f}",
         str(p.first_only), str(p.second_only), fmt_p(p.p_value)]
        for p in pairs
        if p.group in groups and p.episodes
    ]  # fmt: skip
    return header, rows


TRAINING_SEED_NOTE = (
    "Runs that differ only in their model's train.seed are one recipe (eval/recipes.py): per group, "
    "each training seed's SR (its mean over the evaluation seeds), then the mean ± sample sd over "
    "training seeds. Every two recipes on one suite and evaluation seeds: the difference of mean SR "
    "and the two-sided exact Mann-Whitney p over their training seeds' SRs (a large p: these seeds "
    "cannot order the recipes; smallest p: the least these numbers of seeds can give, so with three "
    'seeds per recipe p never reaches 0.05; docs/evaluation.md, "By training seed").'
)
TRAINING_SEED_GROUPS = ("aligned", "inconsistent")
"""The groups the terminal's training-seed tables show (scores.md and the CSVs hold all six)."""


def training_seed_rows(ts: TrainingSeedReport, groups: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the recipes table: one row per recipe and group of ``groups``."""
    header = ["Recipe", "Group", "Jobs", "Training seeds", "SR per seed", "SR", "SoftSPL"]
    rows = [
        [row.recipe, GROUP_LABELS[row.group], str(row.jobs), ", ".join(map(str, row.seeds)),
         ", ".join(f"{v:.1f}" for v in row.sr_per_seed), fmt_pm(*row.sr), fmt_pm(*row.softspl)]
        for row in ts.rows
        if row.group in groups
    ]  # fmt: skip
    return header, rows


def comparison_rows(ts: TrainingSeedReport, groups: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the recipe comparisons: one row per two recipes and group of ``groups``."""
    header = ["First", "Second", "Group", "Seeds", "SR difference", "p", "Smallest p"]
    rows = [
        [c.first, c.second, GROUP_LABELS[c.group], f"{c.first_seeds} / {c.second_seeds}", f"{c.difference:+.2f}",
         fmt_p(c.p_value), fmt_p(c.smallest_p)]
        for c in ts.comparisons
        if c.group in groups
    ]  # fmt: skip
    return header, rows


def training_seed_markdown(ts: TrainingSeedReport) -> list[str]:
    """The "By training seed" section of ``scores.md``: the recipes, their rows and comparisons."""
    out = ["", "## By training seed", "", TRAINING_SEED_NOTE, ""]
    for r in ts.recipes:
        differs = f"; differs from {ts.recipes[0].label} in {', '.join(r.differs)}" if r.differs else ""
        out.append(
            f"- `{r.label}`: {', '.join(x.name for x in r.runs)} (checkpoint {r.key['checkpoint_stage']}{differs})"
        )
    out += [f"- note: {n}" for n in ts.notes]
    out += ["", _md_table(*training_seed_rows(ts, GROUPS))]
    if ts.comparisons:
        out += ["", _md_table(*comparison_rows(ts, GROUPS))]
    return out


CHECKPOINT_NOTE = (
    "Runs that differ only in the checkpoint they played are one training run (eval/checkpoint_choice.py): "
    "its candidates in training order, each one's SR and SoftSPL over every episode it played, and the "
    "chosen one (the highest SR, the earliest in training among equals). Choose on validation jobs "
    '(`--jobs val-suite`), then play the chosen checkpoint on the suite (docs/evaluation.md, "By checkpoint").'
)


def checkpoint_rows(cr: CheckpointReport) -> tuple[list[str], list[list[str]]]:
    """Header and rows of the checkpoint table: one row per candidate, the chosen one marked."""
    header = ["Training run", "Seed", "Checkpoint", "Episodes", "SR", "SoftSPL", "Chosen"]
    rows = [
        [t.label, str(t.seed), c.stage, str(c.episodes), f"{c.sr:.1f}", f"{c.softspl:.1f}", "yes" if i == t.chosen else ""]
        for t in cr.runs
        for i, c in enumerate(t.candidates)
    ]  # fmt: skip
    return header, rows


def checkpoint_markdown(cr: CheckpointReport) -> list[str]:
    """The "By checkpoint" section of ``scores.md``: every training run's candidates and its choice."""
    out = ["", "## By checkpoint", "", CHECKPOINT_NOTE, ""]
    out += [f"- `{t.label}` (training seed {t.seed}): chosen `{t.choice.checkpoint}`" for t in cr.runs]
    out += [f"- note: {n}" for n in cr.notes]
    return out + ["", _md_table(*checkpoint_rows(cr))]


def seeds_text(report: ScoreReport) -> str:
    seeds = sorted({s for r in report.runs for s in r.per_rollout["seed"].to_list()})
    return ", ".join(str(s) for s in seeds)


def markdown(
    report: ScoreReport,
    by_condition: bool = False,
    pairs: Sequence[PairedScore] | None = None,
    ts: TrainingSeedReport | None = None,
    cr: CheckpointReport | None = None,
) -> str:
    """``scores.md``: the Table 1 layout, coverage and notes, and optionally the per-condition table,
    the paired comparison (``pairs``, :func:`eval.paired.paired_scores`), the recipes over
    training seeds (``ts``, :func:`eval.recipes.training_seed_report`) and the checkpoint chosen per
    training run (``cr``, :func:`eval.checkpoint_choice.checkpoint_report`)."""
    header, rows = table_rows(report)
    out = [
        "# GOI-NAV scores",
        "",
        f"SR and SoftSPL in percent, mean ± sample sd over evaluation seeds ({seeds_text(report)}); "
        "scored by `goinav score` (paper A.1.7, docs/contracts.md). Crossing rate (Table 3): percent of "
        "the deformable jobs whose path passes through the curtain, mean ± sd over the seeds too.",
        "",
        _md_table(header, rows),
        "",
    ]
    for run in report.runs:
        out.append(
            f"- `{run.name}`: {run.jobs_covered}/{run.jobs_in_suite} suite jobs, {len(run.per_rollout)} rollouts, "
            f"suite `{run.suite.path.name}` sha256 `{run.suite.sha256[:16]}…`"
        )
    out += [f"- note: {n}" for n in report.notes]
    out += ["", "## Where the rollouts end", "", ENDING_NOTE, "", _md_table(*ending_rows(report))]
    if by_condition:
        h, r = condition_table(report)
        out += ["", "## By condition", "", _md_table(h, r)]
    if pairs is not None:
        out += ["", "## Paired", "", PAIRED_NOTE, "", _md_table(*paired_rows(pairs, GROUPS))]
    if ts is not None:
        out += training_seed_markdown(ts)
    if cr is not None:
        out += checkpoint_markdown(cr)
    return "\n".join(out) + "\n"


def _write_all(files: Sequence[tuple[Path, bytes]]) -> None:
    """Write every file or none: each goes to its temporary first and all are renamed only once every
    one is complete, so a full disk midway leaves the earlier score files as they were and no
    temporary (each :func:`atomic_path` removes its own). A failure raises :class:`WriteFailure`."""
    with contextlib.ExitStack() as stack:
        for path, data in files:
            try:
                tmp = stack.enter_context(atomic_path(path))
                with open(tmp, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
            except OSError as exc:
                raise WriteFailure(write_failure(exc, path)) from exc


class WriteFailure(Exception):
    """A score file that could not be written (full disk, no permission): one line, ``<reason>
    writing <path>``."""


def write_outputs(
    report: ScoreReport,
    out_dir: Path,
    by_condition: bool = False,
    pairs: Sequence[PairedScore] | None = None,
    ts: TrainingSeedReport | None = None,
    cr: CheckpointReport | None = None,
) -> list[Path]:
    """Write scores.json, scores.csv, scores.md (and scores_by_condition.csv, scores_paired.csv,
    scores_by_training_seed.csv, scores_recipes_compared.csv, scores_by_checkpoint.csv,
    checkpoint_choice.png) into ``out_dir``, all or none (:func:`_write_all`)."""
    payload = json.dumps(contract_json(report), indent=2, allow_nan=False) + "\n"
    files = [
        (out_dir / "scores.json", payload.encode()),
        (out_dir / "scores.csv", scores_frame(report).write_csv().encode()),
        (out_dir / "scores.md", markdown(report, by_condition, pairs, ts, cr).encode()),
    ]
    if by_condition:
        files.append((out_dir / "scores_by_condition.csv", conditions_frame(report).write_csv().encode()))
    if pairs is not None:
        files.append((out_dir / "scores_paired.csv", paired_frame(pairs).write_csv().encode()))
    if ts is not None:
        files.append((out_dir / "scores_by_training_seed.csv", recipe_frame(ts).write_csv().encode()))
        files.append((out_dir / "scores_recipes_compared.csv", comparison_frame(ts).write_csv().encode()))
    if cr is not None:
        files.append((out_dir / "scores_by_checkpoint.csv", choice_frame(cr).write_csv().encode()))
        png = choice_png(cr)
        files += [(out_dir / "checkpoint_choice.png", png)] if png is not None else []
    _write_all(files)
    return [p for p, _ in files]


FOLD_MIN = 8
"""Cells a folding first column (Method, Condition) keeps when a table is fitted to the terminal."""


@dataclass
class _Column:
    """One column of a terminal table: its label (lines split by newlines) and its cells."""

    label: str
    cells: list[str]
    first: bool = False
    """The row label (Method, Condition): folds onto several lines instead of being cut."""

    @property
    def width(self) -> int:
        """Natural width, with rich's padding of one cell each side."""
        from rich.cells import cell_len

        return 2 + max(cell_len(t) for t in [*self.label.split("\n"), *self.cells])


def _table_width(cols: Sequence[_Column], fold: bool) -> int:
    """Width of a rich table without outer edges: the columns plus one separator between two; with
    ``fold`` the first column counts at most :data:`FOLD_MIN` + 2."""
    widths = [min(c.width, FOLD_MIN + 2) if (fold and c.first) else c.width for c in cols]
    return sum(widths) + len(cols) - 1


def _fit(fixed: list[_Column], blocks: list[list[_Column]], width: int) -> int:
    """How many of ``blocks`` (column groups in display order) fit beside ``fixed`` in ``width``.
    Only the first column may fold; the others never shrink, so a shown number is never cut."""
    n = 0
    while n < len(blocks) and _table_width(fixed + [c for b in blocks[: n + 1] for c in b], True) <= width:
        n += 1
    return n


def _label(h: str) -> str:
    for word in (" SoftSPL", " SR", " Crossing"):
        if h.endswith(word):  # the figure's name on a line of its own, under its group or run
            h = h.removesuffix(word) + "\n" + word[1:]
    return h.replace(" Marginal", "\nmarginal")


def _rich_table(title: str, cols: Sequence[_Column]):
    from rich.table import Table

    t = Table(title=title, show_edge=False)
    for c in cols:
        # Score cells never wrap ("37.78 ± 6.94" on one line); only the row label folds.
        t.add_column(c.label, justify="left" if c.first else "right", no_wrap=not c.first, overflow="fold")
    for r in range(len(cols[0].cells)):
        t.add_row(*(c.cells[r] for c in cols))
    return t


def _columns(header: list[str], rows: list[list[str]], label=_label) -> list[_Column]:
    return [_Column(label(h), [r[k] for r in rows], first=k == 0) for k, h in enumerate(header)]


def _blocks(cols: list[_Column], start: int, n: int = 2) -> list[list[_Column]]:
    """Blocks of ``n`` columns from ``start`` on (a run's or a group's figures, shown or left out whole)."""
    return [cols[k : k + n] for k in range(start, len(cols) - n + 1, n)]


def _two_lines(h: str) -> str:
    """A cost label on two lines at its last space ("Median latency\n(ms)")."""
    return "\n".join(h.rsplit(" ", 1)) if h != "Method" else h


@dataclass
class _TermTable:
    """A terminal table: the columns always shown, then optional blocks, in display order, of which
    the first ``required`` always show (more would cut the table's purpose)."""

    title: str
    fixed: list[_Column]
    blocks: list[list[_Column]]
    required: int

    def columns(self, n: int) -> list[_Column]:
        return self.fixed + [c for b in self.blocks[:n] for c in b]


def _condition_tables(report: ScoreReport, width: int | None) -> list[_TermTable]:
    """The conditions with every run side by side where they fit (``width`` None: always), else one
    table per run, so no run is left out."""
    cond = _columns(*condition_table(report))
    if width is None or _table_width(cond, True) <= width or len(report.runs) == 1:
        return [_TermTable("By condition", cond[:2], _blocks(cond, 2, RUN_COLUMNS), len(report.runs))]
    return [
        _TermTable(
            f"By condition: {run.name}",
            cond[:2],
            [[_Column(c.label.rsplit("\n", 1)[1], c.cells) for c in block]],
            1,
        )
        for run, block in zip(report.runs, _blocks(cond, 2, RUN_COLUMNS), strict=True)
    ]


def _crossing_table(report: ScoreReport) -> _TermTable | None:
    """Table 3 (the crossing rate over every deformable job) as its own small table, so that it shows
    at any width beside the headline; None when no run has a deformable job."""
    if not any(r.groups["deformation"].crossing_jobs for r in report.runs):
        return None
    cols = [
        _Column("Method", [r.name for r in report.runs], first=True),
        _Column(
            "Crossing\nrate",
            [
                fmt_pm(r.groups["deformation"].crossing, r.groups["deformation"].crossing_std)
                for r in report.runs
            ],
        ),
        _Column("Deformable\njobs", [str(r.groups["deformation"].crossing_jobs) for r in report.runs]),
    ]
    return _TermTable("Barrier crossing (Table 3, %)", cols[:1], [cols[1:]], 1)


def _ending_table(report: ScoreReport) -> _TermTable:
    """Where the rollouts end, Aligned and Inconsistent: receded (farther from the goal than they
    started) and near miss (failing within 1 m of it)."""
    header, rows = ending_rows(report)
    cols = [_Column("Method", [r[0] for r in rows], first=True)]
    cols += [_Column(h.replace(" ", "\n", 1), [r[i] for r in rows]) for i, h in enumerate(header) if i]
    return _TermTable("Where the rollouts end (% receded; % failing within 1 m)", cols[:1], [cols[1:]], 1)


def _paired_table(pairs: Sequence[PairedScore]) -> _TermTable:
    """The paired comparison of every two runs, Aligned and Inconsistent."""
    header, rows = paired_rows(pairs, PAIRED_GROUPS)
    cols = _columns(header, rows, lambda h: h.replace(" ", "\n", 1))
    return _TermTable("Paired (episodes both runs played; exact McNemar p)", cols[:1], [cols[1:]], 1)


def _training_seed_tables(ts: TrainingSeedReport) -> list[_TermTable]:
    """The recipes over training seeds and their comparisons, Aligned and Inconsistent."""
    out = []
    header, rows = training_seed_rows(ts, TRAINING_SEED_GROUPS)
    if rows:
        cols = _columns(header, rows, lambda h: h.replace(" ", "\n", 1))
        out.append(_TermTable("By training seed (%, mean ± sd over training seeds)", cols[:1], [cols[1:]], 1))
    header, rows = comparison_rows(ts, TRAINING_SEED_GROUPS)
    if rows:
        cols = _columns(header, rows, lambda h: h.replace(" ", "\n", 1))
        out.append(
            _TermTable("Recipes compared (exact Mann-Whitney p over training seeds)", cols[:1], [cols[1:]], 1)
        )
    return out


def _checkpoint_table(cr: CheckpointReport) -> _TermTable | None:
    """Every training run's candidates and the chosen one; None when there is no training run."""
    header, rows = checkpoint_rows(cr)
    if not rows:
        return None
    cols = _columns(header, rows, lambda h: h.replace(" ", "\n", 1))
    return _TermTable("By checkpoint (SR %, the chosen one per training run)", cols[:1], [cols[1:]], 1)


def _terminal_tables(
    report: ScoreReport,
    by_condition: bool,
    width: int | None,
    pairs: Sequence[PairedScore] | None = None,
    ts: TrainingSeedReport | None = None,
    cr: CheckpointReport | None = None,
) -> list[_TermTable]:
    """The scores (Aligned and Inconsistent always), the crossing rate, the costs, the conditions
    (every run), the paired comparison, the recipes over training seeds and the checkpoint chosen per
    training run."""
    header, rows = table_rows(report)
    n_groups = 1 + 2 * len(GROUPS)  # Method and the group pairs; the crossing rate follows them
    cut = len(header) - len(cost_keys_present(report))
    cols = _columns(
        header[:n_groups] + header[n_groups + 1 : cut], [r[:n_groups] + r[n_groups + 1 : cut] for r in rows]
    )
    blocks = _blocks(cols[:n_groups], 1) + [[c] for c in cols[n_groups:]]  # the coverage, if partial
    out = [_TermTable(f"GOI-NAV scores (%, mean ± sd over seeds {seeds_text(report)})", cols[:1], blocks, 2)]
    crossing = _crossing_table(report)
    out += [crossing] if crossing else []
    out.append(_ending_table(report))
    if cut < len(header):
        costs = _columns(["Method", *header[cut:]], [[r[0], *r[cut:]] for r in rows], _two_lines)
        out.append(_TermTable("Costs per action (run.json)", costs[:1], [[c] for c in costs[1:]], 0))
    if by_condition:
        out += _condition_tables(report, width)
    if pairs:
        out.append(_paired_table(pairs))
    if ts is not None:
        out += _training_seed_tables(ts)
    chosen = _checkpoint_table(cr) if cr is not None else None
    out += [chosen] if chosen else []
    return out


def all_notes(
    report: ScoreReport, ts: TrainingSeedReport | None = None, cr: CheckpointReport | None = None
) -> list[str]:
    """The scoring notes, then the notes of the training-seed and checkpoint breakdowns that ran."""
    return report.notes + (ts.notes if ts is not None else []) + (cr.notes if cr is not None else [])


def print_rich(
    report: ScoreReport,
    by_condition: bool,
    file: TextIO,
    width: int | None = None,
    wide: bool = False,
    pairs: Sequence[PairedScore] | None = None,
    ts: TrainingSeedReport | None = None,
    cr: CheckpointReport | None = None,
) -> None:
    """The Table 1 layout, the crossing rate and the costs (own tables) and the conditions, fitted to
    ``width`` (default: the terminal's; 240 in a file or a pipe): columns that do not fit are left out
    whole and named, with how to see them. ``wide``: every column, the console widened to hold them."""
    from rich.console import Console

    width = width or (shutil.get_terminal_size().columns if file.isatty() else 240)
    tables = _terminal_tables(report, by_condition, None if wide else width, pairs, ts, cr)
    if wide:
        width = max([width] + [_table_width(t.columns(len(t.blocks)), False) for t in tables])
    console = Console(file=file, width=width)
    hidden: list[str] = []
    for t in tables:
        n = len(t.blocks) if wide else max(t.required, _fit(t.fixed, t.blocks, width))
        console.print(_rich_table(t.title, t.columns(n)))
        hidden += [b[0].label.replace("\n", " ").removesuffix(" SR") for b in t.blocks[n:]]
    if "Jobs scored" in hidden:
        for run in report.runs:
            console.print(f"{run.name}: {run.jobs_covered}/{run.jobs_in_suite} suite jobs scored")
    if hidden:
        console.print(
            f"Not shown at {width} columns: {', '.join(hidden)}. `--wide` shows every column, "
            "`--by condition` the conditions; all figures are in scores.md, scores.csv and scores.json."
        )
    for n in all_notes(report, ts, cr):
        console.print(f"note: {n}")


BREAKDOWNS = ("condition", "training-seed", "checkpoint")
"""What ``goinav score --by`` breaks the scores down by: the suite's conditions, recipes over
training seeds (eval/recipes.py), or the checkpoints of each training run (eval/checkpoint_choice.py)."""


def score_command(
    directory: Path,
    suite: Path | None = None,
    as_json: bool = False,
    by: str | None = None,
    partial: bool = False,
    plots: bool = False,
    wide: bool = False,
    paired: bool = False,
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
    width: int | None = None,
) -> int:
    """What ``goinav score`` does; returns the exit code: 0 ok, 2 bad input (one line per problem,
    nothing written), 1 a score file that could not be written (one line, no temporary left)."""
    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    if by is not None and by not in BREAKDOWNS:
        print(f"--by: unknown breakdown {by!r} (one of {', '.join(map(repr, BREAKDOWNS))})", file=stderr)
        return 2
    try:
        report = score_directory(directory, suite=suite, partial=partial)
    except ScoreInputError as exc:
        for line in exc.problems:
            print(line, file=stderr)
        return 2
    by_condition = by == "condition"
    ts = training_seed_report(report) if by == "training-seed" else None
    cr = checkpoint_report(report) if by == "checkpoint" else None
    pairs = None
    if paired:  # runs of two suites are not compared: say so wherever the notes go
        pairs, unpaired = paired_scores(report)
        report.notes += unpaired
    try:
        written = write_outputs(report, Path(directory), by_condition, pairs, ts, cr)
        if plots:
            from eval.plots import write_plots

            written += write_plots(report, Path(directory) / "plots")
    except WriteFailure as exc:
        print(str(exc), file=stderr)  # the CLI puts "goinav score: " before each line
        return 1
    except OSError as exc:  # the plots: every PNG is atomic, the ones done stay
        print(
            str(write_failure(exc, None if exc.filename else Path(directory) / "plots")),
            file=stderr,
        )
        return 1
    if as_json:
        stdout.write(json.dumps(contract_json(report), indent=2, allow_nan=False) + "\n")
        for n in all_notes(report, ts, cr):
            print(f"note: {n}", file=stderr)
    else:
        print_rich(report, by_condition, stdout, width=width, wide=wide, pairs=pairs, ts=ts, cr=cr)
        stdout.write(
            f"wrote {', '.join(str(p) for p in written[:4])}"
            + (f" and {len(written) - 4} more" if len(written) > 4 else "")
            + "\n"
        )
    return 0
