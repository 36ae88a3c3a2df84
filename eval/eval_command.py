"""``goinav eval``: closed-loop evaluation of a world model or a reference policy (paper 3.6, A.1.6,
A.2.6, A.2.7). A thin typer wrapper over :mod:`eval.closed_loop`; register it with :func:`register`.

    goinav eval --policy oracle -d datasets/goinav-mini-v2 --group aligned --seeds 42 43 44 -o results/oracle
    goinav eval --checkpoint runs/geomamba -d datasets/goinav-v2 --planner-preset cpu -o results/geomamba

Every (job, seed) of the dataset's ``suite.parquet`` (or of one ``--group``) is played in ``goinav_sim``;
``OUT/run.json`` and ``OUT/rollouts.parquet`` follow docs/contracts.md, section "Rollouts and results";
``goinav score`` scores them. Errors are one line ``goinav eval: ...`` and exit 2 (goinav_sim.cli_grammar).
"""

from __future__ import annotations

from pathlib import Path

import typer

from goinav_data.integrity import DatasetError
from goinav_sim.cli_grammar import dataset_option, fail, renamed, user_errors

EVAL_CONTEXT_SETTINGS = {"allow_extra_args": True, "ignore_unknown_options": False}
"""Lets ``--seeds 42 43 44`` take several values (the extra ones arrive as ``ctx.args``)."""


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded (missing, malformed, or no loader in this build)."""


def resolve_checkpoint(path: Path) -> Path:
    """The checkpoint file a ``--checkpoint`` names: the file itself, or in a training run directory
    the newest ``checkpoints/*_last.safetensors`` (by training step, then phase, epoch and batch: the
    end of the final curriculum phase for a finished run, A.2.5)."""
    if path.is_file():
        return path
    from geomamba.train import checkpoint_position  # the trainer owns the checkpoint format

    ckpt_dir = path / "checkpoints"
    files = sorted(ckpt_dir.glob("*_last.safetensors")) if ckpt_dir.is_dir() else []
    if not files:
        raise CheckpointError(
            f"{path}: neither a checkpoint file nor a training run (no checkpoints/*_last.safetensors)"
        )

    def position(p: Path) -> tuple:
        try:
            pos = checkpoint_position(p)
            return tuple(int(pos.get(k, 0)) for k in ("step", "phase", "epoch", "batch"))
        except (OSError, ValueError, TypeError) as exc:  # TypeError: a field that is no number
            raise CheckpointError(f"{p}: not a readable checkpoint ({exc})") from exc

    return max(files, key=position)


# Config fields that change only how a trained model is used in the loop, never its weights.
PLANNING_KEYS = (
    "odometry.infer_radius", "odometry.sigma", "corrector.reset_state", "planning.goal_fusion", "planning.precision",
    "planning.target",
)  # fmt: skip


def planning_overrides(sets: list[str]) -> list[str]:
    """Validate ``--set key=value`` items of ``goinav eval``: only :data:`PLANNING_KEYS` (a ValueError
    names the bad item)."""
    for item in sets:
        key = item.split("=", 1)[0].strip()
        if "=" not in item or key not in PLANNING_KEYS:
            raise ValueError(f"--set {item!r}: expected key=value with key one of {', '.join(PLANNING_KEYS)}")
    return list(sets)


def _list_planning_keys() -> None:
    """``goinav eval --set help``: the planning-time keys with their help (geomamba.config)."""
    from geomamba.config import describe_fields

    docs = describe_fields()
    for key in PLANNING_KEYS:
        typer.echo(f"{key}: {docs.get(key, '')}")


def load_world_model(checkpoint: Path, device: str = "cpu", vision=None):
    """(world model in eval mode, checkpoint file) of a training run or checkpoint file, through
    ``geomamba``'s trainer, which owns the format; the frozen vision encoder is rebuilt from the
    weights the run's config names (the offline default when none). Raises :class:`CheckpointError`
    with a one-line reason."""
    if not checkpoint.exists():
        raise CheckpointError(f"no checkpoint at {checkpoint}")
    try:
        from geomamba.train import load_model, read_checkpoint
        from geomamba.vit import load_vision_encoder
    except ImportError as exc:
        raise CheckpointError(f"loading a checkpoint needs geomamba's trainer: {exc}") from exc
    ckpt = resolve_checkpoint(checkpoint)
    try:
        _, meta = read_checkpoint(ckpt)
        if vision is None:
            vision = _registry_vision(ckpt)
        if vision is None:
            weights = (meta.get("config") or {}).get("vision", {}).get("weights")
            vision = load_vision_encoder(weights, device=device)
        return load_model(ckpt, vision=vision, device=device), ckpt
    except (OSError, ValueError, KeyError) as exc:
        raise CheckpointError(f"cannot load {ckpt}: {exc}") from exc


def _registry_vision(ckpt: Path):
    """The frozen encoder a run was trained on, when it is not DINOv2 (a feature cache from another
    registered encoder, e.g. the demo's weight-free ``pixelpool-384``): planning must see the same
    tokens as training. Read from the run's ``config.json`` (RUN/checkpoints/x.safetensors); its
    recorded weight hash must match. None means: the run used DINOv2 (or records no encoder)."""
    from geomamba.config import RUN_CONFIG, read_run_config

    config = ckpt.parent.parent / RUN_CONFIG
    record = read_run_config(ckpt.parent.parent)  # ValueError naming the file: CheckpointError above
    if record is None:
        return None
    enc = record["run_info"].get("encoder") or {}
    if not isinstance(enc, dict):
        raise CheckpointError(f"{config}: run_info.encoder is not an object")
    name = enc.get("encoder_id")
    if not isinstance(name, str) or name.startswith("dinov2"):
        return None
    from eval.wm_adapter import RegistryVision

    vision = RegistryVision(name)
    recorded = enc.get("weights_sha256")
    if recorded and recorded != vision.weight_sha256:
        raise CheckpointError(f"{config}: encoder {name} now has weights {vision.weight_sha256[:12]}, "
                              f"the run was trained with {str(recorded)[:12]}")  # fmt: skip
    return vision


def _seeds(first: list[int] | None, extra: list[str]) -> list[int]:
    if first is None:
        if extra:
            fail(f"unexpected arguments {' '.join(extra)}")
        from goinav_sim.constants import EVAL_SEEDS

        return list(EVAL_SEEDS)
    seeds = list(first)
    for a in extra:
        try:
            seeds.append(int(a))
        except ValueError:
            fail(f"unexpected argument {a!r} (--seeds takes integers)")
    if len(set(seeds)) != len(seeds):
        fail("--seeds must be distinct")
    if any(s < 0 for s in seeds):
        fail("--seeds must be non-negative")
    return seeds


def _shard(text: str | None) -> tuple[int, int] | None:
    """``--shard K/N`` as (K, N); a bad value fails in one line."""
    if text is None:
        return None
    from eval.closed_loop import check_shard

    k, sep, n = text.partition("/")
    try:
        if sep:
            return check_shard((int(k), int(n)))
    except ValueError:
        pass
    fail(f"--shard {text!r}: expected K/N with 1 <= K <= N, e.g. --shard 1/2")


def _check_jobs(jobs: str) -> None:
    """``--jobs``: one of ``eval.rollouts.JOB_SOURCES``, or a one-line failure."""
    from eval.rollouts import check_job_source

    with user_errors(ValueError):
        check_job_source(jobs)


def _suite_file(dataset: Path) -> Path:
    """The dataset's suite.parquet, or a one-line failure where ``dataset`` is not a dataset root
    (``goinav_data.integrity.check_root``) or holds no suite."""
    from eval.closed_loop import dataset_suite_path
    from goinav_data.integrity import check_root

    with user_errors(DatasetError):
        check_root(dataset)
    suite_file = dataset_suite_path(dataset)
    if not suite_file.is_file():
        fail(f"{dataset}: no suite.parquet in this dataset root; run `goinav generate` first")
    return suite_file


def _jobs_file(jobs: str, dataset: Path, out: Path, suite_file: Path) -> Path:
    """The suite file a run plays: the dataset's, or with ``--jobs val`` / ``val-suite``
    OUT/val_jobs.parquet / OUT/val_suite_jobs.parquet (written once the model has loaded, so a failed
    start leaves no run folder behind)."""
    if jobs == "suite":
        return suite_file
    from eval.closed_loop import validation_suite_file

    return validation_suite_file(dataset, out, jobs)


def _device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError:
        fail(f"unknown --device {name!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        fail("--device cuda asked for, but torch sees no CUDA device")
    return name


def eval_command(
    ctx: typer.Context,
    dataset: Path | None = dataset_option(
        "Dataset root (from `goinav generate`) whose suite.parquet lists the jobs; required."
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        "-o",
        help="Run folder, e.g. results/NAME: run.json and rollouts.parquet go here; required.",
        show_default=False,
    ),
    checkpoint: Path | None = typer.Option(
        None, "--checkpoint", help="Training run (checkpoint) of the world model to plan with."
    ),
    policy: str | None = typer.Option(
        None,
        "--policy",
        help="Reference policy instead of a model: oracle (privileged A*), random, or straight "
        "(straight at the goal, blind to the barrier).",
    ),
    jobs: str = typer.Option(
        "suite",
        "--jobs",
        help="suite (the test set, A.1.6); for choices without it, val (the validation episodes' jobs) or "
        "val-suite (the suite's conditions on the validation layouts), kept in the run folder.",
    ),
    group: str = typer.Option("all", "--group", help="Which jobs: aligned, inconsistent or all (A.1.6)."),
    old_group: str | None = typer.Option(None, "--suite", hidden=True, help="Deprecated: --group."),
    limit: int | None = typer.Option(
        None, "--limit", min=1, help="Only the first N jobs of the chosen group."
    ),
    per_condition: int | None = typer.Option(
        None,
        "--per-condition",
        min=1,
        help="Only the first N jobs of each condition: a stratified sample that keeps every condition.",
    ),
    shard: str | None = typer.Option(
        None,
        "--shard",
        help="Play only shard K of N of the selected jobs (every N-th job from the K-th), e.g. 1/2 and "
        "2/2 on two machines under one --name: goinav score merges the parts.",
        show_default=False,
    ),
    seeds: list[int] | None = typer.Option(
        None, "--seeds", help="Evaluation seeds, e.g. --seeds 42 43 44 (the default, A.1.6)."
    ),
    planner: str = typer.Option(
        "cem", "--planner", help="Planner over the world model, by registered name (eval/planners/)."
    ),
    planner_preset: str | None = typer.Option(
        None,
        "--planner-preset",
        help="The planner's preset; for cem: paper (A.2.6 exactly), cpu (2 cores, the default), cpu-h4 (cpu "
        "with horizon 4) or tiny.",
    ),
    resume: bool = typer.Option(
        False,
        "--resume",
        help="Continue an interrupted run in OUT, skipping finished (job, seed) pairs; "
        "may widen its selection (e.g. drop --per-condition), never narrow it.",
    ),
    record: bool = typer.Option(
        False, "--record", help="Also write every rollout as MCAP (Foxglove) under OUT/episodes/."
    ),
    workers: int = typer.Option(
        1, "--workers", min=1, help="Simulator processes (reference policies only; latency needs 1)."
    ),
    batch_envs: int = typer.Option(
        1, "--batch-envs", min=1, help="Episodes planned in one CEM batch (1 = the paper's latency setting)."
    ),
    device: str = typer.Option(
        "auto", "--device", help="Torch device of the model: auto, cpu, cuda or cuda:N."
    ),
    name: str | None = typer.Option(
        None, "--name", help="Run name in run.json (default: OUT's folder name)."
    ),
    threads: int = typer.Option(
        0,
        "--threads",
        min=0,
        help="Torch CPU threads (0 = torch's default; 1 is fastest on a busy shared machine).",
    ),
    progress: bool = typer.Option(
        True, "--progress/--no-progress", help="Show the progress bar with the running SR."
    ),
    sets: list[str] | None = typer.Option(
        None,
        "--set",
        help="Planning-time override of the checkpoint's config, KEY=VALUE (repeatable), e.g. the "
        "noisy inference of Table 17; `--set help` lists the keys.",
    ),
) -> None:
    """Play every (job, seed) of a suite in the simulator and write the rollouts (docs/contracts.md)."""
    from eval.closed_loop import SUITES, evaluate, evaluate_model
    from eval.planners import PlannerError, get_planner
    from eval.policies import POLICY_NAMES, ReferencePolicyFactory

    if sets == ["help"]:
        return _list_planning_keys()
    seed_list = _seeds(seeds, list(ctx.args))
    if dataset is None:
        fail("missing option --dataset/-d DIR")
    if out is None:
        fail("missing option --out/-o DIR")
    # one meaning per option (issue 17): --suite is a file (goinav score), the group selector --group
    suite = renamed(group, old_group, name="group", new="--group", old="--suite GROUP")
    if (checkpoint is None) == (policy is None):
        fail(f"pass exactly one of --checkpoint RUN and --policy {'|'.join(POLICY_NAMES)}")
    if policy is not None and policy not in POLICY_NAMES:
        fail(f"unknown --policy {policy!r} (choose from {', '.join(POLICY_NAMES)})")
    if suite not in SUITES:
        fail(f"unknown --group {suite!r} (choose from {', '.join(SUITES)})")
    _check_jobs(jobs)
    try:
        spec = get_planner(planner)
    except PlannerError as exc:
        fail(f"--planner: {exc}")
    try:
        planner_cfg = spec.config(planner_preset)
    except PlannerError as exc:
        fail(f"--planner-preset: {exc}")
    suite_file = _suite_file(dataset)
    if workers > 1 and checkpoint is not None:
        fail("--workers > 1 is for reference policies; plan many jobs at once with --batch-envs")
    common = dict(
        dataset=dataset, suite=suite, limit=limit, per_condition=per_condition, shard=_shard(shard), resume=resume,
        record=record, batch_envs=batch_envs,
        name=name, progress=progress, meta={"jobs": jobs} if jobs != "suite" else {},
    )  # fmt: skip
    if threads:
        import torch

        torch.set_num_threads(threads)
    try:
        if policy is not None:
            suite_file = _jobs_file(jobs, dataset, out, suite_file)
            res = evaluate(
                suite_file, seed_list, ReferencePolicyFactory(policy), out, workers=workers, **common
            )
        else:
            dev = _device(device)
            wm, checkpoint_file = load_world_model(checkpoint, dev)
            common["meta"]["checkpoint_file"] = str(checkpoint_file)  # a run folder's newest *_last
            overrides = planning_overrides(sets or [])
            if overrides:
                from geomamba.config import apply_overrides

                try:
                    wm.cfg = apply_overrides(wm.cfg, overrides)
                except ValueError as exc:
                    fail(f"--set {exc}")
                common["meta"]["overrides"] = overrides
            suite_file = _jobs_file(jobs, dataset, out, suite_file)
            res = evaluate_model(
                wm, planner_cfg, suite_file, seed_list, out, checkpoint=checkpoint, planner=planner, **common
            )
    except (CheckpointError, DatasetError, FileExistsError, FileNotFoundError, ValueError) as exc:
        fail(str(exc))
        return
    except OSError as exc:  # a full disk or no permission: one line (the writes left no temporary)
        from eval.rollouts import write_failure

        typer.echo(f"goinav eval: {write_failure(exc)}", err=True)
        raise typer.Exit(1) from None
    s = res.run["summary"]
    typer.echo(
        f"{res.run['name']}: {s['rollouts']} rollouts ({res.ran} run, {res.skipped} already done), "
        f"SR {res.sr:.1f}% as the simulator reported; score with `goinav score {out.parent}`"
    )


def register(app: typer.Typer, name: str = "eval") -> None:
    """Add ``goinav eval`` to a typer app (the eval package's ``cli.py``)."""
    app.command(name, context_settings=EVAL_CONTEXT_SETTINGS, help=eval_command.__doc__)(eval_command)
