"""``diagnose``: every diagnostic of issue 15 for one checkpoint on one dataset (A.2.9, A.7, A.8).

Loads the run (``eval.eval_command.load_world_model``), reads balanced clips of the dataset's
validation split (the run's feature cache when there is one, else RGB through the model's encoder),
collects latents (:mod:`eval.diagnose.collect`), computes the sections (:mod:`eval.diagnose.analyze`),
runs the CEM ranking study on the suite's start states (:mod:`eval.diagnose.ranking`, needs SAPIEN)
and returns the JSON document of docs/diagnostics.md. Problems a user can fix raise
:class:`DiagnoseError` with one line.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eval.diagnose import analyze as A
from eval.diagnose import collect as C
from eval.diagnose.report import FORMAT_VERSION, contract


class DiagnoseError(ValueError):
    """A checkpoint, dataset or option ``goinav diagnose`` cannot use (one-line message)."""


@dataclass
class DiagnoseConfig:
    """What to measure and how much of it."""

    clips: int = 2500
    """Four-frame validation clips, balanced across conditions (A.2.9: 2500)."""
    starts: int = 150
    """Start states of the CEM ranking study (A.7: 150); 0 skips it."""
    ranking_jobs: str = "suite"
    """Whose start states the ranking study uses, one of ``eval.rollouts.JOB_SOURCES`` as with
    ``goinav eval --jobs``: "suite" (the suite's jobs, A.7), "val" (the jobs of the dataset's validation
    episodes, ``goinav_data.tables.validation_suite``) or "val-suite" (the suite's conditions on the
    validation layouts, ``validation_layout_suite``), read by ``eval.closed_loop.source_jobs`` as the
    eval run plays them; the last two choose models and planners without touching the test set."""
    encoded_finals: int = 0
    """Candidates per start state (the first of the 256) whose final position is rendered and encoded:
    ``ranking.encoded``, the planning cost a perfect predictor would give, so a weak ranking is put on
    the predictor or on the latent's own cost geometry; 0 skips it (one render and encode each)."""
    landscape: int = 0
    """Start states (the ranking study's first) whose room is costed on a grid: ``ranking.landscape``
    and ``landscape.png``, the planning cost of the observation at every free cell against the
    geodesic distance to the goal; 0 skips it (about 1,300 renders and encodes per job at 0.2 m)."""
    landscape_step: float = 0.2
    """Grid spacing of the landscape, metres."""
    near_start_geometry: bool = False
    """Also measure, at every start state, the geometry's share of the planning cost within 1.2 m
    of the start (``ranking.near_start_geometry``; cheap, no rendering)."""
    near_goal: bool = False
    """Also cost, at every start state, the observations on the grid within 1 m of its goal
    (``ranking.near_goal``: does the objective's minimum sit at the goal; about 80 renders and
    encodes per start)."""
    plans: int = 0
    """Start states (the ranking study's first) at whose oracle-path states the full planner is solved
    and its first action compared with the oracle's (``ranking.plans``, ``plans.png``); 0 skips it
    (one render, one encode and one CEM solve per state, 6 to 9 states per job)."""
    blocked: int = 0
    """Start states (the ranking study's first that are blocked driving straight at the goal, so the
    aligned jobs) where the plans' predicted costs are set against the costs of the observations they
    really reach (``ranking.blocked``); 0 skips it (about 20 renders and encodes per state)."""
    homing: int = 0
    """Start states (the ranking study's first) around whose goal the probe preset's chosen plan is set
    against the plans that end on the goal (``ranking.homing``); 0 skips it (up to 16 states per goal,
    each one CEM solve and 6 renders and encodes)."""
    plan_preset: str = "cpu"
    """CEM preset of that probe (``goinav eval --planner-preset``'s names; default: eval's default)."""
    planner_preset: str = "paper"
    """CEM preset whose first iteration is ranked (A.7 scores A.2.6's 256 candidates, 25 elites, H = 8);
    another preset ranks the candidates of the planner a run really uses (``cpu-h4``: 64, 8, H = 4)."""
    batch_size: int = 64
    """Clips encoded together (also the minibatch the geometry is permuted within, Table 13)."""
    seed: int = 0
    """Seed of the clip selection."""
    cache_root: str | None = None
    """Where feature caches live (default DATASET/.features)."""
    device: str = "cpu"
    """Torch device of the model."""
    overrides: tuple[str, ...] = ()
    """Planning-time ``KEY=VALUE`` overrides of the checkpoint's config, the keys of ``goinav eval
    --set`` (``eval.eval_command.PLANNING_KEYS``), e.g. ``planning.goal_fusion=ema``: the ranking
    study and the goal latent then use them. Recorded under ``model.overrides``."""


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def stage0_latent_use(ckpt: Path, wm, priors: np.ndarray | None) -> tuple[Any, dict]:
    """Chamfer from a shuffled Z_g over Chamfer from the cloud's own (A.2.2's decoder): 1.0 means the
    decoder ignores Z_g. Measured on ``priors`` (the validation clips' first queries, held-out layouts)
    with the stage-0 decoder kept beside the encoder's weights (``geomamba.train.DECODER_FILE``);
    a run older than that file falls back to the trainer's last probe on a training batch. Returns
    the ratio and ``{"chamfer_own", "chamfer_shuffled", "source"}``."""
    from geomamba.pointenc import GeometryEncoder

    cfg = wm.cfg
    encoder = getattr(wm, "geometry", None)
    if not cfg.geometry.frozen or not isinstance(encoder, GeometryEncoder):
        return A.Missing("the model has no frozen stage-0 geometry encoder"), {}
    from geomamba.train import DECODER_FILE

    home = Path(cfg.geometry.weights).parent if cfg.geometry.weights else ckpt.parent.parent
    if (home / DECODER_FILE).is_file() and priors is not None and len(priors) >= 2:
        own, shuffled = _heldout_chamfers(encoder, home / DECODER_FILE, cfg, priors)
        detail = {
            "chamfer_own": own,
            "chamfer_shuffled": shuffled,
            "source": f"{len(priors)} validation queries",
        }
        return shuffled / own, detail
    if cfg.geometry.weights:
        return A.Missing(f"no stage-0 decoder beside {cfg.geometry.weights}"), {}
    metrics = ckpt.parent.parent / "metrics.jsonl"
    last = None
    if metrics.is_file():
        for line in metrics.read_text().splitlines():
            try:
                r = json.loads(line)
            except ValueError:
                continue
            if r.get("stage") == "geometry" and r.get("split") == "probe" and r.get("chamfer"):
                last = r
    if last is None:
        return A.Missing(f"no stage-0 decoder and no latent probe in {metrics}"), {}
    detail = {"chamfer_own": float(last["chamfer"]), "chamfer_shuffled": float(last["chamfer_shuffled"]),
              "source": "the trainer's last stage-0 training batch (no decoder kept)"}  # fmt: skip
    return detail["chamfer_shuffled"] / detail["chamfer_own"], detail


def _heldout_chamfers(
    encoder, decoder_path: Path, cfg, priors: np.ndarray, batch: int = 64
) -> tuple[float, float]:
    """Mean Chamfer of each query decoded from its own Z_g and from the next query's: stage 0's
    ``latent_probe`` over batches of ``batch`` in clip order, on the points the frozen encoder reads."""
    import torch
    from safetensors.torch import load_file

    from geomamba.pointenc import PointAutoencoder, latent_probe, select_points

    with torch.random.fork_rng(devices=[]):  # throw-away init: the model's encoder replaces it
        ae = PointAutoencoder(cfg)
    ae.encoder = encoder
    ae.decoder.load_state_dict(load_file(str(decoder_path)), strict=True)
    dev = next(encoder.parameters()).device
    ae = ae.to(dev).eval()
    own = shuffled = 0.0
    n = 0
    pts_all = select_points(np.asarray(priors, np.float32), cfg.geometry.points)
    for i in range(0, len(pts_all) - 1, batch):
        x = torch.from_numpy(np.ascontiguousarray(pts_all[i : i + batch])).to(dev)
        if len(x) < 2:
            break
        probe = latent_probe(ae, x)
        own += probe["chamfer"] * len(x)
        shuffled += probe["chamfer_shuffled"] * len(x)
        n += len(x)
    return own / n, shuffled / n


def _clip_source(root: Path, wm, clip_len: int, cache_root):
    """A ClipDataset over the validation views of both mixes (the views training validates on and
    a default feature cache holds), reading the run's feature cache when it has them, else RGB."""
    from goinav_data.cache import FeatureCacheError
    from goinav_data.dataset import ClipDataset, DatasetError, IntegrityError, mix_views

    try:
        views = sorted(
            set(mix_views(root, "aligned", "val")) | set(mix_views(root, "variational-90-10", "val"))
        )
    except DatasetError as exc:
        raise DiagnoseError(str(exc)) from None
    if not views:
        raise DiagnoseError(f"{root} has no validation split (its mixes list no 'val' views)")
    enc = None
    vision = getattr(wm, "vision", None)
    if vision is not None and hasattr(vision, "encoder"):  # eval.wm_adapter.RegistryVision
        enc = vision.encoder
    elif vision is not None:
        from geomamba.vit import FrozenDinoV2

        enc = FrozenDinoV2(vision)
    try:
        try:
            return ClipDataset(
                root, "val", clip_len=clip_len, views=views, features=enc, cache_root=cache_root
            ), "cache"
        except FeatureCacheError as exc:  # no cache of these views: encode RGB with the model's encoder
            reason = " ".join(str(exc).split())[:120]
            return ClipDataset(root, "val", clip_len=clip_len, views=views), f"rgb ({reason})"
    except IntegrityError:
        raise  # keeps its type: the command reports a damaged file as a failed check (exit 1)
    except DatasetError as exc:
        raise DiagnoseError(str(exc)) from None


def _check_dataset(root: Path, ckpt: Path) -> str:
    from goinav_data.dataset import DatasetError, read_dataset_sha256

    try:
        sha = read_dataset_sha256(root)
    except (DatasetError, OSError, ValueError) as exc:
        raise DiagnoseError(f"{root}: not a dataset root ({exc})") from None
    from geomamba.config import read_run_config

    try:
        record = read_run_config(ckpt.parent.parent)
    except (OSError, ValueError) as exc:
        raise DiagnoseError(str(exc)) from None
    if record is not None:
        recorded = record["run_info"].get("dataset_sha256")
        if recorded and recorded != sha:
            raise DiagnoseError(f"{ckpt.parent.parent} was trained on dataset {str(recorded)[:12]}, {root} is {sha[:12]}; "
                                "diagnose a run on the dataset it was trained on")  # fmt: skip
    return sha


def _apply_overrides(wm, overrides: tuple[str, ...]) -> None:
    """``--set``: goinav eval's planning-time keys onto the loaded model's config (DiagnoseError)."""
    if not overrides:
        return
    from eval.eval_command import planning_overrides
    from geomamba.config import apply_overrides

    try:
        wm.cfg = apply_overrides(wm.cfg, planning_overrides(list(overrides)))
    except ValueError as exc:
        raise DiagnoseError(str(exc) if str(exc).startswith("--set") else f"--set {exc}") from None


def _check_options(cfg: DiagnoseConfig) -> None:
    """The options' own errors, before anything is loaded (DiagnoseError)."""
    from eval.cem import PRESETS

    if cfg.clips < 2:
        raise DiagnoseError("--clips must be at least 2")
    if cfg.starts < 0:
        raise DiagnoseError("--starts must be >= 0")
    from eval.rollouts import check_job_source

    try:
        check_job_source(cfg.ranking_jobs, "--ranking-jobs")
    except ValueError as exc:
        raise DiagnoseError(str(exc)) from None
    if cfg.plans < 0 or cfg.plan_preset not in PRESETS:
        raise DiagnoseError(f"--plans {cfg.plans} --plan-preset {cfg.plan_preset!r}: --plans must be >= 0 "
                            f"and the preset one of {', '.join(PRESETS)}")  # fmt: skip
    if cfg.planner_preset not in PRESETS:
        raise DiagnoseError(f"--ranking-preset {cfg.planner_preset!r}: choose one of {', '.join(PRESETS)}")
    for name, n in (("--blocked", cfg.blocked), ("--homing", cfg.homing)):
        if n < 0:
            raise DiagnoseError(f"{name} {n}: must be >= 0")
    for name, n in (("--plans", cfg.plans), ("--blocked", cfg.blocked), ("--homing", cfg.homing)):
        if n and not cfg.starts:
            raise DiagnoseError(f"{name} probes the ranking study's start states: give --starts >= 1")


def diagnose(checkpoint: Path, dataset: Path, cfg: DiagnoseConfig | None = None, env_factory=None,
             log=lambda msg: None) -> dict:  # fmt: skip
    """The diagnostics document (docs/diagnostics.md) of ``checkpoint`` on ``dataset``."""
    from eval.eval_command import CheckpointError, load_world_model
    from goinav_data.dataset import CLIP_LEN
    from goinav_data.integrity import DatasetError, check_root

    cfg = cfg or DiagnoseConfig()
    _check_options(cfg)
    checkpoint, dataset = Path(checkpoint), Path(dataset)
    try:
        check_root(dataset)
    except DatasetError as exc:
        raise DiagnoseError(str(exc)) from None
    from safetensors import SafetensorError

    try:
        wm, ckpt = load_world_model(checkpoint, cfg.device)
    except CheckpointError as exc:
        raise DiagnoseError(str(exc)) from None
    except SafetensorError as exc:  # a file that is not a safetensors checkpoint at all
        raise DiagnoseError(f"cannot load {checkpoint}: not a checkpoint ({exc})") from None
    _apply_overrides(wm, cfg.overrides)
    dataset_sha = _check_dataset(dataset, ckpt)
    ds, source = _clip_source(dataset, wm, CLIP_LEN, cfg.cache_root)
    idx = C.balanced_indices(C.clip_conditions(ds), cfg.clips, cfg.seed)
    log(f"collecting {len(idx)} clips ({source})")
    try:
        clips = C.collect_clips(wm, C.dataset_batches(ds, idx, cfg.batch_size), cfg.device)
    except C.NoParts as exc:
        raise DiagnoseError(str(exc)) from None
    windows, w_reason = None, ""
    wds, _ = _clip_source(dataset, wm, 1 + C.HORIZON, cfg.cache_root)
    if len(wds) == 0:
        w_reason = f"no validation episode has {1 + C.HORIZON} frames (Table 22 predicts {C.HORIZON} steps)"
    else:
        widx = C.balanced_indices(C.clip_conditions(wds), cfg.clips, cfg.seed)
        log(f"collecting {len(widx)} windows of {1 + C.HORIZON} frames")
        windows = C.collect_windows(wm, C.dataset_batches(wds, widx, cfg.batch_size), cfg.device)
    use, use_detail = stage0_latent_use(ckpt, wm, clips.prior0)
    stats = A.representation_stats(clips, windows, w_reason, use)
    stats["geometry_latent_use_detail"] = use_detail or A.Missing("no geometry latent-use probe")
    pert = A.perturbation(clips, C.clip_groups(ds, clips.conditions))
    ranking = _ranking(wm, dataset, cfg, env_factory, log)
    zg_rms = None if clips.zg_tokens is None else float(np.sqrt(np.mean(np.square(clips.zg_tokens))))
    doc = {
        "format_version": FORMAT_VERSION,
        "model": {
            "name": wm.cfg.model,
            "class": type(wm).__qualname__,
            "preset": wm.cfg.name,
            "checkpoint": str(ckpt),
            "parameters": wm.parameter_counts(),
            "overrides": list(cfg.overrides),
        },  # fmt: skip
        "checkpoint_sha256": file_sha256(ckpt),
        "dataset_sha256": dataset_sha,
        "clips": {
            "n": len(idx),
            "split": "val",
            "frames": int(clips.zo.shape[1]),
            "tokens": source,
            "conditions": len(set(clips.conditions)),
            "windows": 0 if windows is None else len(windows.layout),
            "seed": cfg.seed,
        },  # fmt: skip
        "stats": stats,
        "probes": A.probes(clips, windows, w_reason),
        "perturbation": pert,
        "cka": A.cka(clips, windows, w_reason),
        "ranking": ranking,
        "history": A.history(clips),
        "warnings": A.warnings(stats, pert, ranking, zg_rms),
    }
    ds.close()
    wds.close()
    return contract(doc)


def _ranking(wm, dataset: Path, cfg: DiagnoseConfig, env_factory, log) -> dict:
    from eval.diagnose.ranking import TARGETS, ranking_study

    if cfg.starts == 0:
        from eval.diagnose.metrics import RANKING_KEYS

        return {
            t: {k: A.Missing("--starts 0: the ranking study was skipped") for k in RANKING_KEYS}
            for t in TARGETS
        }
    from eval.cem import get_preset
    from eval.closed_loop import dataset_suite_path, source_jobs

    suite = dataset_suite_path(dataset)
    try:
        jobs = source_jobs(dataset, cfg.ranking_jobs)  # the rows `goinav eval --jobs SOURCE` plays
    except (FileNotFoundError, ValueError) as exc:
        from goinav_data.integrity import IntegrityError

        if isinstance(exc, IntegrityError):  # a damaged file: the command's failed check (exit 1)
            raise
        raise DiagnoseError(str(exc)) from None
    if env_factory is None:
        from eval.closed_loop import run_scene_version
        from eval.runner import scene_env_factory

        env_factory = scene_env_factory(run_scene_version(None, dataset, suite))
    cem = get_preset(cfg.planner_preset)  # a known name: _check_options
    log(
        f"ranking the first CEM iteration at {min(cfg.starts, len(jobs))} start states ({cfg.ranking_jobs} jobs)"
    )
    study = ranking_study(wm, jobs, env_factory, cem, cfg.starts, encoded=cfg.encoded_finals,
                          landscape=cfg.landscape, landscape_step=cfg.landscape_step,
                          near_start=cfg.near_start_geometry, near_goal=cfg.near_goal, plans=cfg.plans,
                          plan_preset=cfg.plan_preset, blocked=cfg.blocked, homing=cfg.homing)  # fmt: skip
    return {**study, "jobs": cfg.ranking_jobs, "preset": cfg.planner_preset, "horizon": int(cem.horizon)}
