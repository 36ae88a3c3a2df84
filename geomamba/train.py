"""The training procedure over generic batch sources (paper 5.1, A.2.2, A.2.3, A.2.5, A.10).

Stage 0 pretrains the point autoencoder and keeps the encoder; then the phases of ``cfg.stages()``
(the paper's ``two_stage``: aligned epochs keeping the best-validation checkpoint, then the 90/10
cycle from it with a frozen teacher copy). Batch sources are callables
``train_batches(phase, epoch)``, ``val_batches(phase, epoch)`` and ``point_batches(epoch)``,
deterministic in their arguments (``geomamba.data`` builds them); the trainer knows no files.
A run directory holds ``config.json`` (with ``run_info``), ``metrics.jsonl``,
``geometry_encoder.safetensors``, ``checkpoints/<phase>_{last,best}.safetensors`` (with
``train.average_epochs``, also the kept epoch ends and their mean ``<phase>_average``) and
``loss_curve.png``; ``resume=True`` continues exactly from the newest checkpoint.

Curricula, the run directory and what exact resume guarantees: docs/training.md, section
"The training procedure".
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable
from pathlib import Path

import torch
from safetensors import safe_open

from geomamba import precision
from geomamba.config import RUN_CONFIG, GeoMambaConfig, TrainConfig, recorded_config_differences
from geomamba.pointenc import LATENT_USE_FLOOR, PointAutoencoder, latent_probe
from geomamba.tensor_files import write_safetensors
from geomamba.world_model import build_model
from goinav_sim.files import atomic_path, remove_stale_temporaries, temporary_name, write_atomic, write_error

Batches = Callable[[dict, int], Iterable[dict]]
FORMAT_VERSION = "1"


def _device(device: str | torch.device | None) -> torch.device:
    import os

    if device is not None:
        return torch.device(device)
    if torch.cuda.is_available():
        return torch.device(f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}")
    return torch.device("cpu")


class _Dist:
    """Data parallelism under ``torchrun`` (any backend; gloo on CPU): gradients are averaged across
    processes after every backward, so parameters stay identical; rank 0 alone writes files. Each
    process's batch source sees ``phase["rank"]`` and ``phase["world_size"]`` and yields its shard."""

    def __init__(self) -> None:
        import torch.distributed as dist

        self.dist = dist
        self.on = dist.is_available() and dist.is_initialized()
        self.rank = dist.get_rank() if self.on else 0
        self.world = dist.get_world_size() if self.on else 1
        self.main = self.rank == 0

    def average_gradients(self, params: list[torch.nn.Parameter]) -> None:
        if self.world == 1:
            return
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads])
        self.dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for p, g in zip(params, grads, strict=True):
            n = g.numel()
            p.grad = flat[offset : offset + n].view_as(p).clone()
            offset += n

    def broadcast_module(self, module: torch.nn.Module) -> None:
        if self.world > 1:
            for t in module.state_dict().values():
                self.dist.broadcast(t, 0)

    def sum(self, values: list[float]) -> list[float]:
        if self.world == 1:
            return values
        t = torch.tensor(values, dtype=torch.float64)
        self.dist.all_reduce(t)
        return t.tolist()

    def barrier(self) -> None:
        if self.world > 1:
            self.dist.barrier()


def _to(batch: dict, device: torch.device) -> dict:
    return {
        k: (v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v) for k, v in batch.items()
    }


def _batch_size(batch: dict) -> int:
    return int(batch["actions"].shape[0])


def _atomic_save(tensors: dict[str, torch.Tensor], path: Path, meta: dict[str, str]) -> None:
    write_safetensors(path, tensors, meta)  # reproducible bytes: the same run, the same sha256


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.{idx}.{k}"] = v
            else:
                scalars[f"{idx}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _load_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    state: dict = {}
    for key, v in tensors.items():
        _, idx, k = key.split(".", 2)
        state.setdefault(int(idx), {})[k] = v
    for key, v in meta["scalars"].items():
        idx, k = key.split(".", 1)
        state.setdefault(int(idx), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


def save_checkpoint(path: Path, model, opt, position: dict, cfg: GeoMambaConfig) -> None:
    tensors = {f"model.{k}": v for k, v in model.checkpoint_state_dict().items()}
    meta = {"format_version": FORMAT_VERSION, "config": cfg.to_json(), "position": json.dumps(position)}
    if opt is not None:
        ot, om = _optimizer_tensors(opt)
        tensors.update(ot)
        meta["optimizer"] = json.dumps(om)
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available():
        tensors["rng.cuda"] = torch.cuda.get_rng_state()
    _atomic_save(tensors, path, meta)


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """(tensors, metadata) of a checkpoint; the metadata's JSON fields are decoded."""
    with safe_open(str(path), framework="pt") as f:
        meta = dict(f.metadata() or {})
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: unknown checkpoint format {meta.get('format_version')!r}")
    for key in ("config", "position", "optimizer"):
        if key in meta:
            meta[key] = _metadata_object(path, meta, key)
    return tensors, meta


def checkpoint_position(path: str | Path) -> dict:
    """A checkpoint's training position (step, phase, epoch, batch) from its metadata alone, no
    tensors read; {} when it records none. ValueError when it is not a JSON object."""
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
    return _metadata_object(path, meta, "position") if "position" in meta else {}


def _metadata_object(path, meta: dict, key: str) -> dict:
    """A JSON field of a checkpoint's metadata, decoded; it must be an object (checkpoints travel
    between labs)."""
    value = json.loads(meta[key])
    if not isinstance(value, dict):
        raise ValueError(f"{path}: checkpoint metadata {key} is not a JSON object")
    return value


def load_model(path: str | Path, vision=None, device=None):
    """A model from a checkpoint file (its own config), in eval mode."""
    tensors, meta = read_checkpoint(path)
    cfg = GeoMambaConfig.from_dict(meta["config"])
    with torch.random.fork_rng(devices=[]):  # loading a model must not shift the training RNG stream
        model = build_model(cfg, vision)
    model.load_checkpoint_state_dict(_model_state(tensors))
    return model.to(_device(device)).eval()


def _model_state(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The model's tensors of a checkpoint (stored under ``model.``)."""
    return {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}


class MetricsLog:
    """Appends one JSON object per line; on resume, lines past the checkpoint are dropped first."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._ends_clean = False  # known to end with a newline (checked before the first append)

    def truncate_after(self, step: int) -> None:
        if not self.path.exists():
            return
        keep = []
        for ln in self.path.read_text().splitlines():
            try:
                rec = json.loads(ln) if ln else None
            except json.JSONDecodeError:
                continue  # the torn last line of a write that failed (full disk, kill)
            if rec is not None and rec.get("step", 0) <= step:
                keep.append(ln)
        write_atomic(self.path, "".join(ln + "\n" for ln in keep).encode())

    def write(self, record: dict) -> None:
        line = json.dumps(record, sort_keys=True) + "\n"
        try:
            if not self._ends_clean:  # a failed write (full disk) may have left a torn last line
                if self.path.exists() and self.path.stat().st_size:
                    with open(self.path, "rb") as f:
                        f.seek(-1, 2)
                        if f.read(1) != b"\n":
                            line = "\n" + line  # end the torn line so this record stays readable
                self._ends_clean = True
            with open(self.path, "a") as f:
                f.write(line)
        except OSError as e:  # one line naming the file (goinav_sim.files.WriteError)
            raise write_error(e, self.path) from e


def pretrain_geometry(
    cfg: GeoMambaConfig,
    point_batches: Callable[[int], Iterable[torch.Tensor]],
    out_dir: str | Path,
    device=None,
    log: Callable[[str], None] = print,
    dist: _Dist | None = None,
) -> dict[str, torch.Tensor]:
    """Stage 0 (A.2.2, A.2.3): train the point autoencoder, save and return the encoder's weights.
    Skipped when ``geometry_encoder.safetensors`` already exists in ``out_dir`` (resume)."""
    out = Path(out_dir)
    path = out / "geometry_encoder.safetensors"
    if (dist is None or dist.main) and out.is_dir():
        clean_run_dir(out)
    if path.exists():
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    dist = dist or _Dist()
    dev = _device(device)
    torch.manual_seed(cfg.train.seed)
    ae = PointAutoencoder(cfg).to(dev).train()
    dist.broadcast_module(ae)
    g = cfg.geometry
    opt = torch.optim.AdamW(ae.parameters(), lr=g.pretrain_lr, weight_decay=g.pretrain_weight_decay)
    lr_at = _pretrain_schedule(g, point_batches)
    metrics = MetricsLog(out / "metrics.jsonl")
    step = 0
    probe = probe_batch = None
    for epoch in range(g.pretrain_epochs):
        for pts in point_batches(epoch):
            for group in opt.param_groups:
                group["lr"] = lr_at(step)
            losses = ae(pts.to(dev))
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            dist.average_gradients(list(ae.parameters()))
            opt.step()
            step += 1
            if pts.shape[0] >= 2:  # an epoch's last batch may hold a single cloud: probe the last full one
                probe_batch = pts
            if dist.main:
                metrics.write(
                    {"stage": "geometry", "epoch": epoch, "step": 0, "geometry_step": step}
                    | {k: float(v.detach()) for k, v in losses.items() if k != "pred"}
                )
        probe = latent_probe(ae, probe_batch.to(dev)) if probe_batch is not None else None
        text = f"geometry epoch {epoch}: loss {float(losses['loss'].detach()):.4f}"
        if probe is not None:
            if dist.main:
                metrics.write({"stage": "geometry", "split": "probe", "epoch": epoch, "step": 0,
                               "geometry_step": step} | probe)  # fmt: skip
            text += f", latent use {probe['latent_use']:+.2%}, Z_g spread {probe['zg_spread']:.1e}"
        log(text)
    if probe is not None and probe["latent_use"] < LATENT_USE_FLOOR:
        log(f"warning: the geometry decoder barely reads its latent (latent use {probe['latent_use']:+.2%} < "
            f"{LATENT_USE_FLOOR:.0%}): Z_g is close to constant and the world model gets no geometry from it; "
            "pretrain longer (geometry.pretrain_epochs, geometry.pretrain_clouds)"
            + ("" if g.embedding == "groups" and g.occupancy_weight > 0 else
               ", with the default encoder reading and occupancy read-out (docs/model.md)"))  # fmt: skip
    state = {k: v.detach().cpu() for k, v in ae.encoder.state_dict().items()}
    if dist.main:
        meta = {"format_version": FORMAT_VERSION, "config": cfg.to_json()}
        # the decoder too, so `goinav diagnose` can measure latent use on held-out layouts (A.2.9)
        decoder = {k: v.detach().cpu().contiguous() for k, v in ae.decoder.state_dict().items()}
        _atomic_save(decoder, out / DECODER_FILE, meta)
        _atomic_save(state, path, meta)
    dist.barrier()
    return state


DECODER_FILE = "geometry_decoder.safetensors"
"""Stage 0's decoder D_G, kept beside ``geometry_encoder.safetensors`` for the diagnostics only."""


def _pretrain_schedule(g, point_batches) -> Callable[[int], float]:
    """Learning rate of stage-0 update ``step`` (``geometry.pretrain_schedule``). The cosine schedule
    needs the number of updates: the source's ``per_epoch`` (``TrainData.point_source``), else
    epoch 0's batches counted once."""
    if g.pretrain_schedule == "constant":
        return lambda step: g.pretrain_lr
    per_epoch = getattr(point_batches, "per_epoch", None)
    if per_epoch is None:
        per_epoch = sum(1 for _ in point_batches(0))
    total = max(1, int(per_epoch) * g.pretrain_epochs)
    warm = max(1, round(0.05 * total))
    return lambda step: (
        g.pretrain_lr * min(1.0, (step + 1) / warm) * 0.5 * (1 + math.cos(math.pi * step / total))
    )


def clean_run_dir(out: Path) -> list[Path]:
    """Remove the temporaries a killed run left in ``out`` and its checkpoints (their writer's process
    is gone), so a resumed run holds only whole files."""
    return remove_stale_temporaries(out) + remove_stale_temporaries(out / "checkpoints")


def _validate(
    model, val_batches: Batches | None, phase: dict, epoch: int, device, dist: _Dist, prec: str = "fp32"
) -> float | None:
    if val_batches is None:
        return None
    model.eval()
    total, n = 0.0, 0
    with torch.no_grad(), precision.autocast(prec, device):
        for batch in val_batches(phase, epoch):
            bs = _batch_size(batch)
            total += float(model.compute_losses(_to(batch, device))["wm"]) * bs
            n += bs
    model.train()
    total, n = dist.sum([total, float(n)])
    return total / n if n else None


def train(
    cfg: GeoMambaConfig,
    out_dir: str | Path,
    train_batches: Batches,
    val_batches: Batches | None = None,
    point_batches: Callable[[int], Iterable[torch.Tensor]] | None = None,
    resume: bool = False,
    run_info: dict | None = None,
    device=None,
    vision=None,
    checkpoint_every: int = 0,
    stop_after_steps: int | None = None,
    log: Callable[[str], None] = print,
    keep_epochs: bool = False,
) -> dict:
    """Run stage 0 (when ``point_batches`` is given and the encoder is frozen) and every curriculum
    phase. ``checkpoint_every`` > 0 also checkpoints every that many updates; ``stop_after_steps``
    stops early (after checkpointing) to simulate an interruption; ``keep_epochs`` also keeps every
    epoch's end as ``<phase>_epoch<k>`` (to choose one on validation jobs). Returns a summary."""
    cfg.validate()
    dist = _Dist()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if dist.main:
        clean_run_dir(out)
    dev = _device(device)
    quiet = log if dist.main else (lambda _msg: None)  # the fallback line once, not once per rank
    prec = precision.resolve(cfg.train.precision, dev, quiet, "train.precision")
    # what ran (a bf16 request on a CPU without bf16 runs fp32): recorded beside the config
    _start_run_dir(cfg, out, resume, dict(run_info or {}, precision=prec), vision, dist)
    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg, vision).to(dev)
    geometry_source = _load_frozen_geometry(model, cfg, point_batches, out, dev, log, dist)
    dist.broadcast_module(model)
    model.train()
    phases = cfg.stages()
    runner = _Curriculum(cfg, model, out, dev, dist, log, checkpoint_every, stop_after_steps, prec)
    runner.keep_epochs = keep_epochs
    start = runner.resume() if resume else (None, None)
    summary: dict = {"phases": [], "geometry_encoder": geometry_source}
    for pi in range(runner.position["phase"], len(phases)):
        done = runner.run_phase(pi, phases, start, (train_batches, val_batches), vision)
        start = (None, None)
        if done is None:
            break
        summary["phases"].append(done)
    summary["stopped"] = runner.stopped
    summary["steps"] = runner.position["step"]
    try:
        if dist.main:
            plot_metrics(out)
    except Exception as exc:  # a plot must never fail a finished run
        log(f"loss curve not written: {exc}")
    return summary


def _start_run_dir(cfg: GeoMambaConfig, out: Path, resume: bool, run_info: dict | None, vision, dist) -> None:
    """Refuse a resume with another config or a fresh start over checkpoints; write ``config.json``."""
    ckpt_dir = out / "checkpoints"
    config_path = out / RUN_CONFIG
    differ = recorded_config_differences(out, cfg) if resume else None
    if differ:
        raise ValueError(
            f"{config_path}: the run was started with a different config ({', '.join(differ[:4])}); "
            "resume with the same one"
        )
    elif not resume and (ckpt_dir.exists() and any(ckpt_dir.iterdir())):
        raise FileExistsError(f"{out} already holds checkpoints: pass resume=True or use a new directory")
    run_info = dict(run_info or {})
    # float rounding of CPU matmuls depends on the thread count: a run is bit-exact (and resumes
    # bit-exactly) only with the same torch_threads, so it is recorded
    run_info.update(torch=torch.__version__, torch_threads=torch.get_num_threads())
    if vision is not None:
        run_info.setdefault("encoder", vision.info)  # encoder id + weight hash of raw-RGB runs
    if dist.main:
        body = json.dumps({"config": json.loads(cfg.to_json()), "run_info": run_info}, indent=2) + "\n"
        write_atomic(config_path, body.encode())


def averaged_epochs(cfg: GeoMambaConfig, phase: dict) -> list[str]:
    """The checkpoint names ``train.average_epochs`` averages for ``phase``: its last N epoch ends
    (all of them when it has fewer; none when averaging is off)."""
    n = min(cfg.train.average_epochs, phase["epochs"])
    return [f"{phase['name']}_epoch{k}.safetensors" for k in range(phase["epochs"] - n, phase["epochs"])]


def averaged_epoch_files(cfg: GeoMambaConfig, phase: dict, ckpt_dir: Path) -> list[Path]:
    """:func:`averaged_epochs` in ``ckpt_dir``; ValueError naming the first that is not there
    (docs/training.md, "Weight averaging")."""
    files = [ckpt_dir / name for name in averaged_epochs(cfg, phase)]
    missing = next((p for p in files if not p.is_file()), None)
    if missing is not None:
        raise ValueError(f"{ckpt_dir} has no {missing.name}: train.average_epochs={cfg.train.average_epochs} "
                         f"averages {phase['name']}'s last epoch ends (train that stage with --keep-epochs "
                         "or with train.average_epochs set)")  # fmt: skip
    return files


def seed_stage2_run(source: str | Path, out: str | Path, cfg: GeoMambaConfig) -> list[str]:
    """A new run folder ``out`` holding ``source``'s stage 1 (its stage-0 files, metrics and
    checkpoints of the first phase), so that ``train(cfg, out, resume=True)`` runs only a new stage 2
    on it (docs/training.md, "A new stage 2 from another run's stage 1"). ``cfg`` may differ from the
    source's config only in ``TrainConfig.STAGE2_FIELDS``; anything else raises ValueError naming the
    keys, as do a missing stage 1 and an ``out`` that exists. Built in a temporary folder renamed at the
    end, so a failure leaves no ``out``. Returns the files copied."""
    import shutil

    source, out = Path(source), Path(out)
    phases = cfg.stages()
    if len(phases) < 2:
        raise ValueError(f"curriculum {cfg.train.curriculum} has one phase: there is no stage 2")
    differ = recorded_config_differences(source, cfg)
    if differ is None:
        raise ValueError(f"{source}: not a goinav training run (no {RUN_CONFIG})")
    stage2 = {f"train.{k}" for k in TrainConfig.STAGE2_FIELDS}
    differ = [k for k in differ if k not in stage2]
    if differ:
        raise ValueError(f"{source} was trained with other values of {', '.join(differ[:4])}: only "
                         f"{', '.join(sorted(stage2))} may differ from its stage 1")  # fmt: skip
    first = phases[0]["name"]
    # not its average: the new run writes its own from the copied epoch ends (its average_epochs may differ)
    ckpts = [p for p in sorted((source / "checkpoints").glob(f"{first}_*.safetensors"))
             if p.name != f"{first}_average.safetensors"]  # fmt: skip
    if not any(p.name == f"{first}_best.safetensors" for p in ckpts) or not any(
        p.name == f"{first}_last.safetensors" for p in ckpts
    ):
        raise ValueError(f"{source} has no finished stage 1 ({first}_best and {first}_last checkpoints)")
    averaged_epoch_files(cfg, phases[0], source / "checkpoints")  # what the new stage 2 will average
    if out.exists():
        raise ValueError(f"{out} already exists: a new stage 2 needs a new --out")
    files = [p for p in (source / "geometry_encoder.safetensors", source / DECODER_FILE,
                         source / "metrics.jsonl") if p.is_file()] + ckpts  # fmt: skip
    linked = [p.name for p in files if p.is_symlink()]
    if linked:  # a run folder holds its own files: a link may lead outside it
        raise ValueError(f"{source}: {linked[0]} is a symbolic link; copy the run with its files")
    tmp = temporary_name(out)  # the project's temporary name, so remove_stale_temporaries knows it
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        (tmp / "checkpoints").mkdir(parents=True)
        for p in files:
            shutil.copyfile(p, tmp / p.relative_to(source))
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return [str(p.relative_to(source)) for p in files]


def _load_frozen_geometry(model, cfg: GeoMambaConfig, point_batches, out: Path, dev, log, dist) -> str:
    """Give a model with a frozen geometry encoder its weights (``geometry.weights``, else stage 0);
    returns where they came from ("random" when nowhere)."""
    if not model.frozen_geometry(cfg):
        return "random"
    if cfg.geometry.weights:
        with safe_open(cfg.geometry.weights, framework="pt") as f:
            model.load_geometry_encoder({k: f.get_tensor(k) for k in f.keys()})
        return cfg.geometry.weights
    if point_batches is not None:
        model.load_geometry_encoder(pretrain_geometry(cfg, point_batches, out, dev, log, dist))
        return str(out / "geometry_encoder.safetensors")
    log("warning: frozen geometry encoder left at its random init (no geometry.weights, no point batches);")
    log("         fine only when every batch carries cached z_g")
    return "random"


class _Curriculum:
    """The phase loop's state: the model, its optimizer and the ``position`` (phase, epoch, batch,
    step, best validation loss) that every checkpoint records and a resume continues from."""

    def __init__(self, cfg, model, out: Path, dev, dist: _Dist, log, checkpoint_every: int, stop_after_steps,
                 prec: str = "fp32"):  # fmt: skip
        self.cfg, self.model, self.dev, self.dist, self.log = cfg, model, dev, dist, log
        self.ckpt_dir = out / "checkpoints"
        self.metrics = MetricsLog(out / "metrics.jsonl")
        self.checkpoint_every, self.stop_after_steps = checkpoint_every, stop_after_steps
        self.position = {"phase": 0, "epoch": 0, "batch": 0, "step": 0, "best_val": None}
        self.opt = None
        self.stopped = False
        self.precision = prec  # what this device runs (precision.resolve of train.precision)
        self.keep_epochs = False  # also keep <phase>_epoch<k> at every epoch's end

    def checkpoint(self, phase: dict, kind: str) -> Path:
        """``<phase>_<kind>.safetensors`` in the run's checkpoint folder (best, last, average, epochK)."""
        return self.ckpt_dir / f"{phase['name']}_{kind}.safetensors"

    def save(self, name: str) -> None:
        if self.dist.main:
            save_checkpoint(
                self.ckpt_dir / f"{name}.safetensors", self.model, self.opt, self.position, self.cfg
            )
        self.dist.barrier()  # other ranks may read it next (phase start, teacher)

    def write_metrics(self, record: dict) -> None:
        if self.dist.main:
            self.metrics.write(record)

    def resume(self) -> tuple[dict | None, dict | None]:
        """Load the newest checkpoint (model, position, RNG); (its tensors, metadata) or (None, None)."""
        latest = _latest_checkpoint(self.ckpt_dir)
        if latest is None:
            return None, None
        tensors, meta = read_checkpoint(latest)
        pos = self.position = meta["position"]
        self.model.load_checkpoint_state_dict(_model_state(tensors))
        if self.dist.main:
            self.metrics.truncate_after(pos["step"])
        self.dist.barrier()
        torch.set_rng_state(tensors["rng.torch"])
        if "rng.cuda" in tensors and torch.cuda.is_available():
            torch.cuda.set_rng_state(tensors["rng.cuda"])
        self.log(
            f"resuming from {latest.name} at phase {pos['phase']} epoch {pos['epoch']} batch {pos['batch']}"
        )
        return tensors, meta

    def _begin_phase(self, pi: int, phases: list[dict], start: tuple, vision):
        """Starting weights, teacher and optimizer of phase ``pi``; (teacher, epoch0, skip, best)."""
        phase, (start_tensors, meta) = phases[pi], start
        # A checkpoint taken at a phase boundary (epoch 0, batch 0) resumes as a fresh phase.
        resumed_inside = self.position["epoch"] > 0 or self.position["batch"] > 0
        fresh_phase = not (start_tensors is not None and pi == self.position["phase"] and resumed_inside)
        averaged = pi > 0 and self.cfg.train.average_epochs > 0
        if averaged and fresh_phase and not self.checkpoint(phases[pi - 1], "average").is_file():
            self.write_average(phases[pi - 1])  # a stage 1 copied by --from has none yet
        if fresh_phase and pi > 0:
            kind = "average" if averaged else "best" if phase["teacher"] else "last"
            tensors, _ = read_checkpoint(self.checkpoint(phases[pi - 1], kind))
            self.model.load_checkpoint_state_dict(_model_state(tensors))
        teacher = None
        if phase["teacher"]:
            kind = "average" if averaged else "best"
            teacher = load_model(self.checkpoint(phases[pi - 1], kind), vision, self.dev)
        self.opt = torch.optim.AdamW(
            self.model.trainable_parameters(), lr=phase["lr"], weight_decay=self.cfg.train.weight_decay
        )
        if fresh_phase:
            return teacher, 0, 0, None
        _load_optimizer(
            self.opt, {k: v for k, v in start_tensors.items() if k.startswith("optim.")}, meta["optimizer"]
        )
        return teacher, self.position["epoch"], self.position["batch"], self.position["best_val"]

    def run_phase(self, pi: int, phases: list[dict], start: tuple, batches: tuple, vision) -> dict | None:
        """Phase ``pi`` to its end (its summary) or to ``stop_after_steps`` (None)."""
        phase = phases[pi]
        teacher, epoch0, skip, best = self._begin_phase(pi, phases, start, vision)
        source_phase = dict(phase, rank=self.dist.rank, world_size=self.dist.world)
        for epoch in range(epoch0, phase["epochs"]):
            t0 = time.perf_counter()
            if not self._updates(pi, source_phase, epoch, skip, best, teacher, batches[0]):
                return None
            skip = 0
            val = _validate(self.model, batches[1], source_phase, epoch, self.dev, self.dist, self.precision)
            self.write_metrics(
                {
                    "stage": phase["name"],
                    "epoch": epoch,
                    "step": self.position["step"],
                    "split": "val",
                    "wm": val,
                }
            )
            improved = val is None or best is None or val < best
            if improved:
                best = val
            self.position.update(phase=pi, epoch=epoch + 1, batch=0, best_val=best)
            self.save(f"{phase['name']}_last")
            if improved:
                self.save(f"{phase['name']}_best")
            # the epoch's end, whatever its validation loss (docs/training.md): kept on request, or
            # because weight averaging will read it
            kept = f"{phase['name']}_epoch{epoch}"
            if self.keep_epochs or f"{kept}.safetensors" in averaged_epochs(self.cfg, phase):
                self.save(kept)
            self.log(f"{phase['name']} epoch {epoch}: val wm {val} ({time.perf_counter() - t0:.1f} s)")
        self.position.update(phase=pi + 1, epoch=0, batch=0, best_val=None)
        self.save(f"{phase['name']}_last")
        if self.cfg.train.average_epochs > 0:
            self.write_average(phase)
        return {"name": phase["name"], "best_val": best, "steps": self.position["step"]}

    def write_average(self, phase: dict) -> Path:
        """``<phase>_average``: the uniform mean of the weights at the phase's last
        ``train.average_epochs`` epoch ends (geomamba.averaging), with this run's config and the last
        averaged epoch's position, so that writing it again gives the same bytes."""
        from geomamba.averaging import write_average

        epochs = averaged_epoch_files(self.cfg, phase, self.ckpt_dir)
        out = self.checkpoint(phase, "average")
        if self.dist.main:
            meta = {"format_version": FORMAT_VERSION, "config": self.cfg.to_json(),
                    "position": json.dumps(checkpoint_position(epochs[-1]))}  # fmt: skip
            write_average(out, epochs, meta)
        self.dist.barrier()
        return out

    def _updates(self, pi: int, phase: dict, epoch: int, skip: int, best, teacher, train_batches) -> bool:
        """One epoch of updates; False when ``stop_after_steps`` stopped it (after a checkpoint)."""
        model, opt, cfg, pos = self.model, self.opt, self.cfg, self.position
        for bi, batch in enumerate(train_batches(phase, epoch)):
            if bi < skip:
                continue  # resume inside an epoch: the source is deterministic, replay to the same batch
            batch = _to(batch, self.dev)
            with precision.autocast(self.precision, self.dev):
                losses = model.compute_losses(batch, teacher=teacher)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            self.dist.average_gradients(model.trainable_parameters())
            if cfg.train.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.trainable_parameters(), cfg.train.grad_clip)
            opt.step()
            model.update_ema()
            pos["step"] += 1
            self.write_metrics(
                {"stage": phase["name"], "epoch": epoch, "step": pos["step"], "lr": phase["lr"]}
                | {k: float(v.detach()) for k, v in losses.items()}
            )
            pos.update(phase=pi, epoch=epoch, batch=bi + 1, best_val=best)
            if self.checkpoint_every and pos["step"] % self.checkpoint_every == 0:
                self.save(f"{phase['name']}_last")
            if self.stop_after_steps is not None and pos["step"] >= self.stop_after_steps:
                self.save(f"{phase['name']}_last")
                self.stopped = True
                return False
        return True


def _latest_checkpoint(ckpt_dir: Path) -> Path | None:
    best = None
    for path in ckpt_dir.glob("*_last.safetensors") if ckpt_dir.exists() else ():
        _, meta = read_checkpoint(path)
        pos = meta["position"]
        key = (pos["step"], pos["phase"], pos["epoch"], pos["batch"])
        if best is None or key > best[0]:
            best = (key, path)
    return None if best is None else best[1]


def plot_metrics(out_dir: str | Path) -> Path:
    """loss_curve.png from metrics.jsonl: training world-model loss per update, validation per epoch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines() if ln]
    train_rows = [r for r in rows if r.get("split") != "val" and r.get("stage") != "geometry"]
    val_rows = [r for r in rows if r.get("split") == "val" and r.get("wm") is not None]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot([r["step"] for r in train_rows], [r["wm"] for r in train_rows], lw=0.8, label="train L_WM")
    if val_rows:
        ax.plot([r["step"] for r in val_rows], [r["wm"] for r in val_rows], "o-", label="val L_WM")
    ax.set_xlabel("update")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.legend()
    fig.tight_layout()
    path = out / "loss_curve.png"
    try:
        with atomic_path(path, suffix=".png") as tmp:  # matplotlib picks the format by extension
            fig.savefig(tmp, dpi=100)
    finally:
        plt.close(fig)
    return path
