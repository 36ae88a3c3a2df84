"""Command-line verbs of `geomamba` (a typer sub-app composed by `goinav_cli`).

``goinav train`` (paper 5.1, A.2.2, A.2.4, A.2.5): stage 0 (geometry autoencoder), stage 1 (aligned) and
stage 2 (90/10 variational with the frozen stage-1 teacher) over a dataset root, through
``geomamba.train.train`` and the batch sources of ``geomamba.data``. Heavy imports (torch) stay inside
the command so ``goinav --help`` is fast. A user's mistake is one line ``goinav train: ...`` on stderr
and exit code 2; a corrupt dataset file or a failed write (full disk, no permission) is one line and
exit code 1 (goinav_sim.cli_grammar); ``--set help`` and ``--ablation help`` list the names.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import typer

from goinav_sim.cli_grammar import dataset_option, fail, failed, make_app, user_errors

app = make_app()

STAGES = ("0", "1", "2", "all")
RGB = "rgb"  # --features value: ignore caches, encode RGB on the fly
HELP = "help"  # --set help, --ablation help: list the names instead of training


class _MetricsFollower:
    """Follows ``metrics.jsonl`` (the trainer's per-update log) and moves a rich progress bar with the
    latest losses. Called whenever the trainer asks for a batch, i.e. after each finished update."""

    def __init__(self, path: Path, progress, totals: dict[str, int]) -> None:
        self.path, self.progress, self.totals = path, progress, totals
        self.offset = 0
        self.tasks: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.val: dict[str, float] = {}
        self.latest: dict[str, dict] = {}

    def _task(self, stage: str) -> int:
        if stage not in self.tasks:
            self.tasks[stage] = self.progress.add_task(stage, total=self.totals.get(stage), losses="")
        return self.tasks[stage]

    def __call__(self) -> None:
        if self.progress is None or not self.path.exists():
            return
        size = self.path.stat().st_size
        if size < self.offset:  # truncated on resume: recount from the start
            self.offset, self.counts = 0, {}
        if size == self.offset:
            return
        with open(self.path, "rb") as f:
            f.seek(self.offset)
            chunk = f.read()
        end = chunk.rfind(b"\n") + 1
        self.offset += end
        last: dict[str, dict] = {}
        for line in chunk[:end].splitlines():
            if not line:
                continue
            r = json.loads(line)
            stage = r.get("stage", "?")
            if r.get("split") == "probe":  # stage 0's latent check, not an update
                continue
            if r.get("split") == "val":
                if r.get("wm") is not None:
                    self.val[stage] = r["wm"]
                last.setdefault(stage, self.latest.get(stage, {}))
                continue
            self.counts[stage] = self.counts.get(stage, 0) + 1
            last[stage] = self.latest[stage] = r
        for stage, r in last.items():
            keys = ("loss", "chamfer") if stage == "geometry" else ("wm", "loss", "teacher")
            text = " ".join(f"{k} {r[k]:.4f}" for k in keys if isinstance(r.get(k), int | float))
            if stage in self.val:
                text += f" val {self.val[stage]:.4f}"
            self.progress.update(self._task(stage), completed=self.counts.get(stage, 0), losses=text)


def _init_distributed(device: str):
    """torch.distributed under torchrun (WORLD_SIZE > 1): NCCL on CUDA, gloo on CPU. Returns the device."""
    import torch

    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        if not torch.cuda.is_available():
            fail("--device cuda: no CUDA device is available (use --device auto or cpu)")
        device = f"cuda:{local}"
        torch.cuda.set_device(local)
    if world > 1:
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return torch.device(device)


def _dinov2(cfg, device):
    from geomamba.vit import FrozenDinoV2, load_vision_encoder

    enc = load_vision_encoder(cfg.vision.weights, cfg.vision.image_size, cfg.vision.resize, device="cpu")
    return FrozenDinoV2(enc)


def _find_cache(dataset: Path, enc, cache_root: Path | None) -> bool:
    """True when a cache directory for the encoder's id exists (current or stale: the loader decides)."""
    from goinav_data.cache import CACHE_MANIFEST, cache_root_of

    base = cache_root_of(dataset, cache_root)
    return any((p / CACHE_MANIFEST).is_file() for p in base.glob(f"{enc.encoder_id}-*"))


@app.command("train")
def train_command(
    dataset: Path | None = dataset_option(),
    preset_name: str = typer.Option("cpu", "--preset", "-p", help="Config preset: paper, cpu or tiny."),
    out: Path | None = typer.Option(
        None,
        "--out",
        "-o",
        help="Run directory (config.json, metrics, checkpoints); required.",
        show_default=False,
    ),
    stage: str = typer.Option(
        "all",
        "--stage",
        help="0: geometry autoencoder only; 1: through the first curriculum phase (aligned); "
        "2: the remaining phases from the stage-1 checkpoint in --out; all: everything.",
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue the run in --out exactly where it stopped."
    ),
    from_run: Path | None = typer.Option(
        None,
        "--from",
        help="With --stage 2: a new run in --out that starts from this run's stage 1 (its checkpoints "
        "are copied); only the stage-2 keys (train.stage2_*, variational_fraction, teacher, lambda_*) "
        "may differ.",
    ),
    overrides: list[str] = typer.Option(
        [],
        "--set",
        help="Override a config field, KEY=VALUE (repeatable), e.g. fusion.kind=adaln; "
        "`--set help` lists every key.",
    ),
    features: str = typer.Option(
        "dinov2",
        "--features",
        help="Frozen encoder whose feature cache (goinav encode) supplies the visual tokens; with dinov2 "
        "and no cache, RGB is encoded on the fly by the frozen ViT (slow on CPU). 'rgb' ignores caches.",
    ),
    cache_root: Path | None = typer.Option(
        None, "--cache-root", help="Where caches live (default: DATASET/.features)."
    ),
    ablation: str | None = typer.Option(
        None, "--ablation", help="A named ablation of the paper's tables; `--ablation help` lists them."
    ),
    device_name: str = typer.Option(
        "auto", "--device", help="auto (CUDA when available, else CPU), cpu or cuda."
    ),
    bf16: bool = typer.Option(
        False,
        "--bf16",
        help="Shorthand for --set train.precision=bf16 (bfloat16 autocast where the CPU has it).",
    ),
    epoch_clips: int | None = typer.Option(
        None, "--epoch-clips", help="Clips per training epoch (default: the mix's clip count, A.2.5)."
    ),
    checkpoint_every: int = typer.Option(
        0, "--checkpoint-every", help="Also checkpoint every N updates (0: at epoch ends only)."
    ),
    keep_epochs: bool = typer.Option(
        False,
        "--keep-epochs",
        help="Also keep each epoch's checkpoint (PHASE_epochK in checkpoints/), to choose one on "
        "validation jobs (goinav eval --jobs val).",
    ),
    stop_after_steps: int | None = typer.Option(
        None,
        "--stop-after-steps",
        help="Checkpoint and stop after this many updates (continue with --resume).",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar."),
    threads: int | None = typer.Option(
        None, "--threads", help="torch CPU threads (default: torch's choice)."
    ),
) -> None:
    """Train GeoMamba-WM (or a baseline / ablation) on a dataset: stage 0, stage 1, stage 2."""
    from geomamba.config import ABLATIONS, describe_fields

    if overrides == [HELP]:
        for key, doc in describe_fields().items():
            typer.echo(f"{key}: {doc}" if doc else key)
        return
    if ablation == HELP:
        for name, sets in ABLATIONS.items():
            typer.echo(f"{name}: {' '.join(sets)}")
        return
    # not required in click's sense, so that the two listings above need nothing else
    if dataset is None:
        fail("missing option --dataset/-d DIR")
    if out is None:
        fail("missing option --out/-o DIR")
    cfg = _config(
        dataset, preset_name, overrides, ablation, bf16, stage, device_name, stop_after_steps, epoch_clips
    )
    phases = cfg.stages()
    if from_run is not None:
        _seed_from(from_run, out, cfg, stage)
    resume = _check_out_dir(out, cfg, phases, stage, resume)

    import torch
    import torch.distributed as dist

    if threads:
        torch.set_num_threads(threads)
    dev = _init_distributed(device_name)
    rank = dist.get_rank() if dist.is_initialized() else 0
    world = dist.get_world_size() if dist.is_initialized() else 1
    con = _Console(rank == 0)
    data, vision, encoder_info, dataset_sha = _open_data(
        dataset, cfg, features, cache_root, epoch_clips, out, dev, con
    )
    con.say(f"visual tokens: {encoder_info.get('encoder_id')} weights {str(encoder_info.get('weights_sha256'))[:12]} "
            f"({encoder_info.get('source')}); device {dev}" + (f", {world} processes" if world > 1 else ""))  # fmt: skip
    from goinav_data.manifest import git_commit

    run_info = {
        "dataset": str(dataset.resolve()),
        "dataset_sha256": dataset_sha,
        "encoder": encoder_info,
        "git_commit": git_commit(),
        "preset": preset_name,
        "ablation": ablation,
        "overrides": list(overrides),
        "stage": stage,
        "world_size": world,
        "epoch_clips": epoch_clips,
        **({"stage1_from": str(from_run)} if from_run is not None else {}),
    }
    # --- what runs: --stage 1 stops after the first curriculum phase, --stage 0 after the autoencoder
    if stage == "1":
        # train() walks cfg.stages(); an instance attribute hides the later phases from this call without
        # changing the config (to_json is the dataclass fields), so a later --stage 2 resumes the same run.
        cfg.stages = lambda: phases[:1]  # type: ignore[method-assign]
    totals = {"geometry": cfg.geometry.pretrain_epochs * data.point_batches_per_epoch(world)}
    run_phases = phases[1:] if stage == "2" else phases[:1] if stage == "1" else phases
    for ph in run_phases:
        totals[ph["name"]] = ph["epochs"] * data.batches_per_epoch("train", ph["variational_fraction"], world)
    if progress and con.main:
        con.bar = _progress_bar()
    follower = _MetricsFollower(out / "metrics.jsonl", con.bar, totals)
    data.on_batch = follower
    t0 = time.perf_counter()
    job = dict(out=out, stage=stage, run_info=run_info, dev=dev, vision=vision, resume=resume,
               checkpoint_every=checkpoint_every, stop_after_steps=stop_after_steps, keep_epochs=keep_epochs)  # fmt: skip
    summary = _run_stages(cfg, data, con, follower, rank, world, **job)
    _report(out, summary, data, time.perf_counter() - t0, con.main)
    if dist.is_initialized():
        dist.destroy_process_group()
    sys.stdout.flush()


class _Console:
    """Where rank 0's messages go: above the progress bar while it runs, else stdout."""

    def __init__(self, main: bool) -> None:
        self.main = main
        self.bar = None

    def say(self, msg: str) -> None:
        if self.main:
            (self.bar.console.print if self.bar is not None else typer.echo)(msg)

    def stop(self) -> None:
        if self.bar is not None:
            self.bar.stop()


def _progress_bar():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("[bold]{task.description:<11}"), BarColumn(bar_width=12),
                    MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("{task.fields[losses]}"))  # fmt: skip


def _config(dataset: Path, preset_name: str, overrides: list[str], ablation: str | None, bf16: bool,
            stage: str, device_name: str, stop_after_steps: int | None, epoch_clips: int | None):  # fmt: skip
    """The run's config from the options, after checking each option (one line and exit 2 if not)."""
    from geomamba.config import ABLATIONS, apply_overrides, preset
    from goinav_data.integrity import DatasetError, check_root

    if stage not in STAGES:
        fail(f"--stage {stage!r}: expected one of {', '.join(STAGES)}")
    if device_name not in ("auto", "cpu", "cuda"):
        fail(f"--device {device_name!r}: expected auto, cpu or cuda")
    if ablation is not None and ablation not in ABLATIONS:
        fail(f"unknown ablation {ablation!r}; choose from {', '.join(ABLATIONS)}")
    if stop_after_steps is not None and stop_after_steps < 1:
        fail("--stop-after-steps must be >= 1")
    if epoch_clips is not None and epoch_clips < 1:
        fail("--epoch-clips must be >= 1")
    with user_errors(ValueError):
        cfg = preset(preset_name, ablation=ablation)
    try:  # the same config as preset(name, overrides, ablation), with errors that say they are --set's
        cfg = apply_overrides(cfg, list(overrides) + (["train.precision=bf16"] if bf16 else []))
    except ValueError as e:
        fail(f"--set {e}")
    with user_errors(DatasetError):
        check_root(dataset)
    return cfg


def _seed_from(source: Path, out: Path, cfg, stage: str) -> None:
    """--from: ``out`` becomes a new run holding ``source``'s stage 1 (geomamba.train.seed_stage2_run)."""
    from geomamba.train import seed_stage2_run

    if stage != "2":
        fail(f"--from starts a new stage 2 from another run's stage 1: pass --stage 2 (not --stage {stage})")
    try:
        copied = seed_stage2_run(source, out, cfg)
    except ValueError as e:
        fail(str(e))
    except OSError as e:
        failed(e)
    typer.echo(f"{out}: stage 1 of {source} ({len(copied)} files copied)")


def _check_out_dir(out: Path, cfg, phases: list[dict], stage: str, resume: bool) -> bool:
    """Refuse an --out that holds another run or checkpoints without --resume; --stage 2 resumes."""
    from geomamba.config import recorded_config_differences

    if stage == "2" and len(phases) < 2:
        fail(f"curriculum {cfg.train.curriculum} has one phase: there is no stage 2")
    ckpt_dir = out / "checkpoints"
    has_ckpt = ckpt_dir.is_dir() and any(ckpt_dir.glob("*.safetensors"))
    with user_errors(OSError, ValueError):
        differ = recorded_config_differences(out, cfg)
    if differ:
        fail(
            f"{out} holds a run with a different config ({', '.join(differ[:4])}); use the same "
            "--preset/--set/--ablation or a new --out"
        )
    if stage == "2":
        first = ckpt_dir / f"{phases[0]['name']}_best.safetensors"
        if not first.is_file():
            fail(f"--stage 2 needs the stage-1 checkpoint {first}: run --stage 1 first")
        return True
    if has_ckpt and not resume:
        fail(f"{out} already holds checkpoints: pass --resume or choose a new --out")
    return resume


def _open_data(dataset: Path, cfg, features: str, cache_root: Path | None, epoch_clips: int | None,
               out: Path, dev, con: _Console):  # fmt: skip
    """(TrainData, vision encoder or None, the encoder record of run_info, dataset sha256): the visual
    input is a feature cache of the chosen encoder, else raw RGB for the frozen ViT."""
    from geomamba.data import DataError, TrainData
    from goinav_data.dataset import DatasetError, IntegrityError, read_dataset_sha256
    from goinav_data.encoders import EncoderError, load_encoder

    vision = None
    enc = None
    encoder_info: dict = {}
    try:
        if features != RGB:
            enc = _dinov2(cfg, "cpu") if features == "dinov2" else load_encoder(features)
            if not _find_cache(dataset, enc, cache_root):
                if features != "dinov2":
                    fail(
                        f"no feature cache for encoder {features} in {dataset}; run `goinav encode -d {dataset} --encoder {features}`"
                    )
                enc = None
        if enc is None:
            from geomamba.vit import load_vision_encoder

            vision = load_vision_encoder(
                cfg.vision.weights, cfg.vision.image_size, cfg.vision.resize, device=dev
            )
            encoder_info = dict(vision.info, source="encoded on the fly from RGB")
        data = TrainData(dataset, cfg, features=enc, cache_root=cache_root, epoch_clips=epoch_clips,
                         run_dir=out, device=dev, log=con.say)  # fmt: skip
        if enc is not None:
            fc = data.datasets["train"].features
            encoder_info = {"encoder_id": enc.encoder_id, "weights_sha256": enc.weight_sha256(),
                            "source": f"feature cache {fc.dir}"}  # fmt: skip
            if features == "dinov2":
                encoder_info.update({k: v for k, v in enc.info.items() if k not in encoder_info})
        dataset_sha = read_dataset_sha256(dataset)
    except IntegrityError as e:
        failed(e)
    except (DataError, DatasetError, EncoderError) as e:
        fail(str(e))
    except (OSError, ValueError) as e:  # weights file named in the config
        fail(f"vision encoder: {e}")
    if vision is not None and dev.type == "cpu":
        why = "--features rgb" if features == RGB else "no feature cache for dinov2"
        con.say(f"note: {why}: encoding RGB on the fly with the frozen ViT, slow on CPU "
                f"(run `goinav encode -d {dataset} --encoder dinov2` once to train from cached tokens)")  # fmt: skip
    return data, vision, encoder_info, dataset_sha


def _run_stages(cfg, data, con: _Console, follower, rank: int, world: int, *, out: Path, stage: str,
                run_info: dict, dev, vision, resume: bool, checkpoint_every: int,
                stop_after_steps: int | None, keep_epochs: bool = False) -> dict:  # fmt: skip
    """Stage 0 alone (--stage 0) or the curriculum phases through ``geomamba.train.train``; the
    trainer's summary. Data errors become one line and exit 2; the data workers always stop."""
    from geomamba.data import DataError
    from geomamba.train import pretrain_geometry, train
    from geomamba.world_model import get_model_class
    from goinav_data.dataset import DatasetError, IntegrityError
    from goinav_sim.files import WriteError, write_atomic

    summary: dict = {}
    try:
        if con.bar is not None:
            con.bar.start()
        # stage 0 pretrains a frozen geometry encoder the config does not name weights for
        pretrains = get_model_class(cfg.model).frozen_geometry(cfg) and not cfg.geometry.weights
        point_batches = data.point_source(rank, world) if pretrains else None
        if stage == "0":
            if point_batches is None:
                fail("stage 0 trains the frozen geometry encoder; this config has none to pretrain")
            if con.main:
                body = (
                    json.dumps({"config": json.loads(cfg.to_json()), "run_info": run_info}, indent=2) + "\n"
                )
                write_atomic(out / "config.json", body.encode())
            pretrain_geometry(cfg, point_batches, out, dev, con.say)
        else:
            summary = train(cfg, out, data.train_batches, data.val_batches if data.has_val else None,
                            point_batches, resume=resume, run_info=run_info, device=dev, vision=vision,
                            checkpoint_every=checkpoint_every, stop_after_steps=stop_after_steps, log=con.say,
                            keep_epochs=keep_epochs)  # fmt: skip
        follower()
    except (IntegrityError, WriteError) as e:  # a corrupt file read, a full disk: exit 1
        con.stop()
        failed(e)
    except (DataError, DatasetError, FileExistsError) as e:
        con.stop()
        fail(str(e))
    except OSError as e:  # any other failed file operation, still one line
        con.stop()
        failed(e)
    finally:
        con.stop()
        data.close()
    return summary


def _report(out: Path, summary: dict, data, wall: float, main: bool) -> None:
    share = data.stats.wait_s / wall if wall > 0 else 0.0
    if not main:
        return
    for ph in summary.get("phases", []):
        typer.echo(f"{ph['name']}: best val wm {ph['best_val']}, {ph['steps']} updates so far")
    if data.zg_seconds:
        typer.echo(
            f"geometry tokens: {len(data._zg)} query sequences encoded once in {data.zg_seconds:.1f} s"
        )
    typer.echo(f"{out}: {wall:.1f} s, data wait {data.stats.wait_s:.1f} s ({100 * share:.1f}% of wall time)")
