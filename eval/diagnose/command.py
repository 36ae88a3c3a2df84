"""``goinav diagnose``: a thin typer verb over :func:`eval.diagnose.run.diagnose` (docs/diagnostics.md).

    goinav diagnose --checkpoint runs/geomamba --dataset datasets/goinav-v1 --clips 200 --starts 20

Writes diagnostics.json, diagnostics.md and plots to --out (default RUN/diagnostics/) and prints the
headline table (or the JSON with --json). A problem the user can fix exits 2 with one line.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer

from goinav_sim.cli_grammar import FAILED, fail


def diagnose_command(
    checkpoint: Path = typer.Option(
        ..., "--checkpoint", help="Training run (or checkpoint file) to diagnose."
    ),
    dataset: Path = typer.Option(
        ..., "--dataset", "-d", help="Dataset root the run was trained on (its val split and suite)."
    ),
    clips: int = typer.Option(
        2500, "--clips", help="Validation clips, balanced across conditions (A.2.9: 2500)."
    ),
    starts: int = typer.Option(
        150, "--starts", help="Start states of the CEM ranking study (A.7: 150; 0 skips it)."
    ),
    ranking_jobs: str = typer.Option(
        "suite",
        "--ranking-jobs",
        help="Start states of the ranking study: suite (A.7), or val or val-suite (validation layouts, "
        "for model choice; as goinav eval --jobs).",
    ),
    encoded_finals: int = typer.Option(
        0,
        "--encoded-finals",
        min=0,
        help="Also rank N candidates per start by the encoded observation at their final position "
        "(a perfect predictor's cost); 0 skips.",
    ),
    landscape: int = typer.Option(
        0,
        "--landscape",
        min=0,
        help="Cost the room on a 0.2 m grid at the first N start states (landscape.png); 0 skips.",
    ),
    near_start_geometry: bool = typer.Option(
        False,
        "--near-start-geometry",
        help="At every start state, rank the cells within 1.2 m by the geometry's part of the cost alone "
        "(the view held at the goal's); cheap.",
    ),
    near_goal: bool = typer.Option(
        False,
        "--near-goal",
        help="At every start state, cost the observations within 1 m of the goal: does the minimum sit "
        "at the goal (about 80 renders per start).",
    ),
    plans: int = typer.Option(
        0,
        "--plans",
        min=0,
        help="Solve the full planner at the oracle-path states of the first N start states and compare "
        "its first action with the oracle's (ranking.plans, plans.png); 0 skips.",
    ),
    blocked: int = typer.Option(
        0,
        "--blocked",
        min=0,
        help="Where driving straight at the goal stops at the first N blocked start states: the plans' "
        "predicted costs against their observed ends' (ranking.blocked); 0 skips.",
    ),
    homing: int = typer.Option(
        0,
        "--homing",
        min=0,
        help="Within a metre of the first N goals: the planner's chosen plan against plans that end on "
        "the goal, by predicted and encoded cost (ranking.homing); 0 skips.",
    ),
    ranking_preset: str = typer.Option(
        "paper",
        "--ranking-preset",
        help="CEM preset whose first iteration is ranked (paper: A.7's 256 candidates, H = 8; cpu-h4 ranks "
        "the planner the cpu rows use).",
    ),
    plan_preset: str = typer.Option(
        "cpu",
        "--plan-preset",
        help="CEM preset of --plans and --homing (goinav eval --planner-preset's names); its horizon for --blocked.",
    ),
    as_json: bool = typer.Option(
        False, "--json", help="Print diagnostics.json on stdout instead of the table."
    ),
    out: Path | None = typer.Option(None, "--out", "-o", help="Output folder (default RUN/diagnostics/)."),
    cache_root: Path | None = typer.Option(
        None, "--cache-root", help="Where feature caches live (default DATASET/.features)."
    ),
    threads: int = typer.Option(0, "--threads", min=0, help="Torch CPU threads (0 = torch's default)."),
    sets: list[str] | None = typer.Option(
        None,
        "--set",
        help="Planning-time override KEY=VALUE (repeatable); `goinav eval --set help` lists the keys.",
    ),
) -> None:
    """The paper's latent diagnostics of a checkpoint: representation statistics, linear probes, geometry perturbation, CKA, CEM ranking quality, SSM history, warnings (A.2.9, A.7, A.8)."""
    from eval.diagnose.report import table, write_outputs
    from eval.diagnose.run import DiagnoseConfig, DiagnoseError, diagnose

    if threads:
        import torch

        torch.set_num_threads(threads)
    cfg = DiagnoseConfig(
        clips=clips,
        starts=starts,
        ranking_jobs=ranking_jobs,
        encoded_finals=encoded_finals,
        landscape=landscape,
        near_start_geometry=near_start_geometry,
        near_goal=near_goal,
        plans=plans,
        plan_preset=plan_preset,
        planner_preset=ranking_preset,
        blocked=blocked,
        homing=homing,
        cache_root=None if cache_root is None else str(cache_root),
        overrides=tuple(sets or ()),
    )
    from goinav_data.dataset import DatasetError, IntegrityError

    try:
        doc = diagnose(checkpoint, dataset, cfg, log=lambda m: typer.echo(m, err=True))
    except IntegrityError as exc:  # a damaged file of the dataset: a failed check, exit 1
        fail(" ".join(str(exc).split()), FAILED)
    except (DiagnoseError, FileNotFoundError, DatasetError) as exc:
        fail(" ".join(str(exc).split()))
    run_dir = checkpoint if checkpoint.is_dir() else checkpoint.parent.parent
    target = out if out is not None else run_dir / "diagnostics"
    try:
        write_outputs(doc, target)
    except OSError as exc:
        fail(f"cannot write {target}: {exc}", FAILED)
    typer.echo(json.dumps(doc, indent=2) if as_json else table(doc) + f"\nwritten to {target}")


def register(app: typer.Typer, name: str = "diagnose") -> None:
    """Add ``goinav diagnose`` to a typer app."""
    app.command(name, help=diagnose_command.__doc__)(diagnose_command)
