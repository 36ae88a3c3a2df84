"""Score tables: the paper's Table 1 layout as a rich table, ``scores.md``, ``scores.csv`` and ``scores.json``.

Table 1 (paper section 6) has one row per method and, for Aligned, Inconsistent and the Geometry,
Deformation and Noise marginals, SR and SoftSPL in percent; the appendix tables (e.g. Table 12) give
them as mean +- sd over the three evaluation seeds, which is what we print, adding the Multi-factor
marginal of A.1.6. Costs recorded in run.json (``costs``) become extra columns.

Files written next to the scored runs (``DIR`` of ``goinav score DIR``):

- ``scores.json``: exactly score JSON of docs/contracts.md (:func:`eval.score.contract_json`);
- ``scores.csv``: one row per run, ``<group>_sr``, ``<group>_sr_std``, ``<group>_softspl``,
  ``<group>_softspl_std``, ``<group>_jobs`` for the six groups, coverage and the cost columns;
- ``scores.md``: the same table in Markdown (plus the per-condition tables with ``--by condition``);
- ``scores_by_condition.csv`` (only with ``--by condition``): one row per (run, condition).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TextIO

import polars as pl

from eval.score import (
    COST_KEYS,
    GROUPS,
    GroupScore,
    ScoreInputError,
    ScoreReport,
    contract_json,
    score_directory,
)
from goinav_sim.files import write_atomic

GROUP_LABELS = {
    "aligned": "Aligned",
    "inconsistent": "Inconsistent",
    "geometry": "Geometry Marginal",
    "deformation": "Deformation Marginal",
    "noise": "Noise Marginal",
    "multi_factor": "Multi-factor Marginal",
}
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
    """Header and formatted rows of the Table 1 layout (one row per run)."""
    header = ["Method"]
    for g in GROUPS:
        header += [f"{GROUP_LABELS[g]} SR", f"{GROUP_LABELS[g]} SoftSPL"]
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
        }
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
    }
    return pl.DataFrame(rows, schema=schema, orient="row")


def condition_table(report: ScoreReport) -> tuple[list[str], list[list[str]]]:
    """Rows = conditions (aligned variants, then the 47 inconsistent ones), column pairs = runs."""
    header = ["Condition", "Jobs"]
    for run in report.runs:
        header += [f"{run.name} SR", f"{run.name} SoftSPL"]
    names: list[str] = []
    for run in report.runs:
        names += [c for c in run.conditions if c not in names]
    rows = []
    for cond in names:
        jobs = max((r.conditions[cond].jobs for r in report.runs if cond in r.conditions), default=0)
        row = [cond, str(jobs)]
        for run in report.runs:
            s = run.conditions.get(cond)
            row += ["-", "-"] if s is None else [fmt_pm(s.sr, s.sr_std), fmt_pm(s.softspl, s.softspl_std)]
        rows.append(row)
    return header, rows


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    def esc(s: str) -> str:
        return s.replace("|", "\\|")

    lines = ["| " + " | ".join(esc(h) for h in header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def seeds_text(report: ScoreReport) -> str:
    seeds = sorted({s for r in report.runs for s in r.per_rollout["seed"].to_list()})
    return ", ".join(str(s) for s in seeds)


def markdown(report: ScoreReport, by_condition: bool = False) -> str:
    """``scores.md``: the Table 1 layout, coverage and notes, and optionally the per-condition table."""
    header, rows = table_rows(report)
    out = [
        "# GOI-NAV scores",
        "",
        f"SR and SoftSPL in percent, mean ± sample sd over evaluation seeds ({seeds_text(report)}); "
        "scored by `goinav score` (paper A.1.7, docs/contracts.md).",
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
    if by_condition:
        h, r = condition_table(report)
        out += ["", "## By condition", "", _md_table(h, r)]
    return "\n".join(out) + "\n"


def write_outputs(report: ScoreReport, out_dir: Path, by_condition: bool = False) -> list[Path]:
    """Write scores.json, scores.csv, scores.md (and scores_by_condition.csv) into ``out_dir``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    payload = json.dumps(contract_json(report), indent=2, allow_nan=False) + "\n"
    for name, text in (
        ("scores.json", payload),
        ("scores.csv", scores_frame(report).write_csv()),
        ("scores.md", markdown(report, by_condition)),
    ):
        write_atomic(out_dir / name, text.encode())
        written.append(out_dir / name)
    if by_condition:
        write_atomic(out_dir / "scores_by_condition.csv", conditions_frame(report).write_csv().encode())
        written.append(out_dir / "scores_by_condition.csv")
    return written


def _rich_table(title: str, header: list[str], rows: list[list[str]], first: str):
    from rich.table import Table

    t = Table(title=title)
    for h in header:
        label = h.replace(" Marginal", "\nmarginal").replace(" SoftSPL", "\nSoftSPL").replace(" SR", "\nSR")
        # Score cells never wrap ("37.78 ± 6.94" on one line); a narrow terminal crops instead.
        t.add_column(label, justify="left" if h == first else "right", no_wrap=h != first)
    for r in rows:
        t.add_row(*r)
    return t


def print_rich(report: ScoreReport, by_condition: bool, file: TextIO) -> None:
    """The Table 1 layout, then the costs (own table, so the scores fit ~200 columns), then conditions."""
    from rich.console import Console

    # On a terminal rich fits the window; in a file or a pipe keep whole lines.
    console = Console(file=file, width=None if file.isatty() else 240)
    header, rows = table_rows(report)
    n_cost = len(cost_keys_present(report))
    cut = len(header) - n_cost
    title = f"GOI-NAV scores (%, mean ± sd over seeds {seeds_text(report)})"
    console.print(_rich_table(title, header[:cut], [r[:cut] for r in rows], "Method"))
    if n_cost:
        console.print(
            _rich_table(
                "Costs per action (run.json)",
                ["Method", *header[cut:]],
                [[r[0], *r[cut:]] for r in rows],
                "Method",
            )
        )
    if by_condition:
        h, r = condition_table(report)
        console.print(_rich_table("By condition", h, r, "Condition"))
    for n in report.notes:
        console.print(f"note: {n}")


def score_command(
    directory: Path,
    suite: Path | None = None,
    as_json: bool = False,
    by: str | None = None,
    partial: bool = False,
    plots: bool = False,
    stdout: TextIO | None = None,
    stderr: TextIO | None = None,
) -> int:
    """What ``goinav score`` does; returns the exit code (0 ok, 2 bad input, nothing written)."""
    stdout = stdout or sys.stdout
    stderr = stderr or sys.stderr
    if by is not None and by != "condition":
        print(f"--by: unknown breakdown {by!r} (the only one is 'condition')", file=stderr)
        return 2
    try:
        report = score_directory(directory, suite=suite, partial=partial)
    except ScoreInputError as exc:
        for line in exc.problems:
            print(line, file=stderr)
        return 2
    by_condition = by == "condition"
    try:
        written = write_outputs(report, Path(directory), by_condition)
        if plots:
            from eval.plots import write_plots

            written += write_plots(report, Path(directory) / "plots")
    except OSError as exc:
        print(f"{directory}: cannot write the score files ({exc})", file=stderr)
        return 2
    if as_json:
        stdout.write(json.dumps(contract_json(report), indent=2, allow_nan=False) + "\n")
        for n in report.notes:
            print(f"note: {n}", file=stderr)
    else:
        print_rich(report, by_condition, stdout)
        stdout.write(
            f"wrote {', '.join(str(p) for p in written[:4])}"
            + (f" and {len(written) - 4} more" if len(written) > 4 else "")
            + "\n"
        )
    return 0
