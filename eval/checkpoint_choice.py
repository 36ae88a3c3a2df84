"""The checkpoint chosen per training run: scored runs that differ only in the checkpoint they played.

Task card (docs/evaluation.md, "By checkpoint"):
- A training run is every scored run whose run.json agrees on everything that makes the evaluation
  but the checkpoint file: the recipe of eval/recipes.py with its ``train.seed`` kept and its
  checkpoint stage dropped. Its runs are the candidates, one per checkpoint stage (``aligned_epoch4``,
  ``variational_last``); runs without a training seed (reference policies) are no training run's.
- Candidates must have played the same (job, seed) episodes, or the training run is left out with a
  note; a training run with two candidates of one stage (one checkpoint under two names) is left
  out with a note too.
- The chosen candidate has the highest SR over every episode it played; a tie goes to the one
  earlier in training (:func:`training_order`), the rule of docs/model.md, "Choosing the checkpoint
  per training seed on the val-suite sample". Play the chosen checkpoint on the suite afterwards:
  the choice is made on validation jobs (``--jobs val-suite``), never on the suite.
- polars only (``goinav score`` loads no model package).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import polars as pl

from eval.recipes import (
    RECIPE_FREE,
    checkpoint_stage,
    group_trained_runs,
    name_pattern,
    training_seed,
    unique_label,
)
from eval.score import RunScore, ScoreReport

PHASE_ORDER = ("aligned", "ladder", "variational")
"""The training phases in the order every curriculum runs them (``GeoMambaConfig.stages``: stage 1
``aligned`` or the ``ladderK`` rungs, then ``variational``)."""
_STAGE = re.compile(r"(?P<phase>[a-z]+?)(?P<rung>\d*)_(?:epoch(?P<epoch>\d+)|(?P<kind>last|average|best))")
_KIND_ORDER = {"last": 1, "average": 2, "best": 3}


def training_order(stage: str) -> tuple:
    """A sort key of checkpoint stages in training order: phase (:data:`PHASE_ORDER`, a ladder by its
    rung), then its epochs, then ``_last`` (the last epoch's end), ``_average`` (written after it) and
    ``_best`` (an epoch the name does not tell). Unknown names sort after every known one, by name."""
    m = _STAGE.fullmatch(stage)
    if m is None or m["phase"] not in PHASE_ORDER:
        return (len(PHASE_ORDER), 0, 0, 0, stage)
    within = (0, int(m["epoch"])) if m["epoch"] is not None else (_KIND_ORDER[m["kind"]], 0)
    return (PHASE_ORDER.index(m["phase"]), int(m["rung"] or 0), *within, stage)


def training_run_key(meta: dict) -> dict:
    """What the candidates of one training run share: run.json less :data:`RECIPE_FREE` (the training
    seed stays in ``model_config``)."""
    return {k: v for k, v in meta.items() if k not in RECIPE_FREE}


@dataclass(frozen=True)
class Candidate:
    """One checkpoint of a training run, as one scored run played it."""

    run: str
    stage: str
    checkpoint: str
    """The checkpoint file as run.json records it (``checkpoint_file``, else ``checkpoint``)."""
    episodes: int
    sr: float
    softspl: float


@dataclass(frozen=True)
class TrainingRun:
    """A training run's candidates in training order and the index of the chosen one."""

    label: str
    seed: int
    candidates: tuple[Candidate, ...]
    chosen: int

    @property
    def choice(self) -> Candidate:
        return self.candidates[self.chosen]


@dataclass(frozen=True)
class CheckpointReport:
    """Everything ``goinav score --by checkpoint`` adds."""

    runs: list[TrainingRun]
    notes: list[str]


def _candidate(run: RunScore) -> Candidate:
    per = run.per_rollout
    return Candidate(
        run.name,
        checkpoint_stage(run.meta),
        str(run.meta.get("checkpoint_file") or run.meta.get("checkpoint") or ""),
        per.height,
        100.0 * float(per["success"].mean()) if per.height else 0.0,
        100.0 * float(per["softspl"].mean()) if per.height else 0.0,
    )


def _episodes(run: RunScore) -> frozenset:
    return frozenset(zip(run.per_rollout["job_id"].to_list(), run.per_rollout["seed"].to_list(), strict=True))


def choose(candidates: list[Candidate]) -> int:
    """The index of the highest SR, the earliest in training among equals (candidates in training order)."""
    best = max(c.sr for c in candidates)
    return next(i for i, c in enumerate(candidates) if c.sr == best)


def checkpoint_report(report: ScoreReport) -> CheckpointReport:
    """The report's runs grouped into training runs (in the order of their first run), each with its
    chosen checkpoint, and the notes of what was left out and why."""
    groups, notes = group_trained_runs(report, training_run_key, "--by checkpoint", "training run")
    out: list[TrainingRun] = []
    for _, members in groups:
        members.sort(key=lambda r: training_order(checkpoint_stage(r.meta)))
        names = [r.name for r in members]
        label = unique_label(name_pattern(names, len(out), "training run"), {t.label for t in out})
        stages = [checkpoint_stage(r.meta) for r in members]
        repeated = sorted({s for s in stages if stages.count(s) > 1})
        if repeated:
            notes.append(f"--by checkpoint: {', '.join(names)} agree but for their names and share checkpoint(s) "
                         f"{', '.join(repeated)}: left out (a training run's candidates are one per checkpoint)")  # fmt: skip
            continue
        if len({_episodes(r) for r in members}) > 1:
            counts = ", ".join(str(r.per_rollout.height) for r in members)
            notes.append(f"--by checkpoint: {label}: its checkpoints played different episodes ({counts}): "
                         "left out (candidates are compared on the same episodes)")  # fmt: skip
            continue
        candidates = [_candidate(r) for r in members]
        out.append(TrainingRun(label, training_seed(members[0].meta), tuple(candidates), choose(candidates)))
    return CheckpointReport(out, notes)


CHOICE_COLUMNS = {
    "training_run": pl.String,
    "training_seed": pl.Int64,
    "run": pl.String,
    "checkpoint_stage": pl.String,
    "checkpoint": pl.String,
    "episodes": pl.Int64,
    "sr": pl.Float64,
    "softspl": pl.Float64,
    "chosen": pl.Boolean,
}
"""The columns of ``scores_by_checkpoint.csv``, in order: one row per candidate, in training order."""


def choice_frame(cr: CheckpointReport) -> pl.DataFrame:
    return pl.DataFrame(
        [
            {
                "training_run": t.label,
                "training_seed": t.seed,
                "run": c.run,
                "checkpoint_stage": c.stage,
                "checkpoint": c.checkpoint,
                "episodes": c.episodes,
                "sr": c.sr,
                "softspl": c.softspl,
                "chosen": i == t.chosen,
            }
            for t in cr.runs
            for i, c in enumerate(t.candidates)
        ],
        schema=CHOICE_COLUMNS,
    )


def choice_png(cr: CheckpointReport, dpi: int = 100) -> bytes | None:
    """``checkpoint_choice.png``: each training run's SR over its checkpoints in training order, one
    line per training run, its chosen checkpoint starred; None without a training run. Bytes, so that
    ``goinav score`` writes it with the other score files, all or none."""
    if not cr.runs:
        return None
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    stages = sorted({c.stage for t in cr.runs for c in t.candidates}, key=training_order)
    x_of = {s: i for i, s in enumerate(stages)}
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(stages) + 3.0), 4.0), dpi=dpi)
    colours = plt.get_cmap("tab20" if len(cr.runs) > 10 else "tab10")
    for k, t in enumerate(cr.runs):
        xs = [x_of[c.stage] for c in t.candidates]
        colour = colours(k % colours.N)
        ax.plot(
            xs, [c.sr for c in t.candidates], "o-", color=colour, label=f"{t.label} (seed {t.seed})", lw=1.2
        )
        ax.plot([x_of[t.choice.stage]], [t.choice.sr], "*", color=colour, ms=15, mec="black", mew=0.6)
    ax.set_xticks(range(len(stages)), stages, rotation=20, ha="right")
    ax.set_ylabel("SR over the episodes played (%)")
    ax.set_title(
        "Checkpoint chosen per training run (star: highest SR, the earliest among equals)", fontsize=9
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5), frameon=False)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()
