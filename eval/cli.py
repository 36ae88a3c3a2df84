"""Command-line verbs of `eval` (a typer sub-app composed by `goinav_cli`).

Each verb is a thin wrapper over a library function; heavy imports stay inside the functions so
``goinav --help`` stays fast. Errors are lines ``goinav <verb>: ...`` on stderr (goinav_sim.cli_grammar).
"""

import io
from pathlib import Path

import typer

from goinav_sim.cli_grammar import make_app, say

app = make_app()


@app.command("score")
def score(
    directory: Path = typer.Argument(
        ...,
        help="A results directory (every folder below it holding run.json is a run) or one run folder.",
        metavar="DIR",
        show_default=False,
    ),
    suite: Path | None = typer.Option(
        None,
        "--suite",
        help="The suite.parquet to score against; default: found from run.json (its 'suite', "
        "'suite_from_run' or 'dataset'). Its sha256 must equal run.json's suite_sha256.",
    ),
    as_json: bool = typer.Option(
        False, "--json", help="Print score JSON of docs/contracts.md on stdout and nothing else there."
    ),
    by: str | None = typer.Option(
        None,
        "--by",
        help="'condition': also break the scores down over the aligned variants and the 47 "
        "inconsistent conditions (scores.md, scores_by_condition.csv). 'training-seed': group runs that "
        "differ only in train.seed into recipes, mean ± sd over training seeds and the exact "
        "Mann-Whitney p between recipes (scores.md, scores_by_training_seed.csv, scores_recipes_compared.csv). "
        "'checkpoint': group runs that differ only in the checkpoint they played into training runs and "
        "choose one per training run, the highest SR, the earliest in training among equals (scores.md, "
        "scores_by_checkpoint.csv, checkpoint_choice.png).",
    ),
    partial: bool = typer.Option(
        False,
        "--partial",
        help="Accept runs that lack some suite jobs: score the jobs present and report coverage.",
    ),
    plots: bool = typer.Option(
        False,
        "--plots",
        help="Also draw overhead path plots (one PNG per job, every run's paths) into DIR/plots with an index page.",
    ),
    wide: bool = typer.Option(
        False, "--wide", help="Show every column (all marginals, costs), however wide the terminal."
    ),
    paired: bool = typer.Option(
        False,
        "--paired",
        help="Also compare every two runs on the (job, seed) episodes both played: the episodes only one "
        "succeeds in and the exact McNemar p, per group (scores.md, scores_paired.csv).",
    ),
) -> None:
    """Score stored rollouts: SR, SoftSPL and the barrier crossing rate per group, mean ± sd over seeds (paper A.1.7, Table 3, docs/contracts.md).

    Writes DIR/scores.md, DIR/scores.csv and DIR/scores.json (and scores_by_condition.csv, scores_paired.csv, scores_by_training_seed.csv, scores_recipes_compared.csv, scores_by_checkpoint.csv, checkpoint_choice.png, plots/).

    Bad input (a missing or unknown format tag, mistyped columns, bad positions or seeds, a start off the job's, blocks against the positions, files outside DIR, a suite hash mismatch, missing suite jobs without --partial; docs/contracts.md, "Scoring") prints one line per problem on stderr, writes nothing and exits with code 2. A score file that cannot be written (full disk, no permission) is one line and exit 1, and leaves no temporary.

    The terminal table fits the terminal and names what it leaves out; --wide shows everything.

    A rollout that starts in the goal's cell (d0 = 0) scores SoftSPL 1 if it ends there, else 0; infinite geodesic distances are null in the JSON.

    The crossing rate is over the deformable jobs: a rollout crosses when its path passes through the curtain's footprint from one long face to the other (docs/contracts.md, "Barrier crossing").
    """
    from eval.report import score_command

    # score_command words its refusals and notes for any caller; the CLI gives each line its verb
    err = io.StringIO()
    try:
        code = score_command(directory, suite=suite, as_json=as_json, by=by, partial=partial, plots=plots,
                             wide=wide, paired=paired, stderr=err)  # fmt: skip
    finally:
        for line in err.getvalue().splitlines():
            say(line)
    if code:
        raise typer.Exit(code)


# `goinav eval` lives beside its runner (eval/eval_command.py); it is light to import.
from eval.eval_command import register as _register_eval  # noqa: E402

_register_eval(app)
