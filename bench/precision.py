"""Benchmark: what bfloat16 autocast (``geomamba.precision``) changes against fp32, measured in one run.

Planning: ``--solves`` start states of the suite (the job at its start, seed ``--seed``, dealt
round-robin over the conditions), each rendered once; per precision the observation and goal are
encoded (``eval.wm_adapter.WorldModelPlanning``) and one CEM solve (``eval.cem.solve``, the
generator seeded from (seed, job id) as ``goinav eval`` seeds it) plans from it. Printed: the
fraction of bit-identical first actions, the mean distance between first actions beside the same
distance between fp32 solves of two CEM seeds (the planner's own sampling noise), the latent error,
and the encode and solve wall-time ratios bf16 / fp32 (the two alternate per start state).
Training (``--train-steps N``): N updates of the checkpoint's preset (aligned phase, fresh init) on
the same cached-feature batches (Z_g from the run's frozen geometry encoder, computed once), fp32
then bf16: the step-time ratio (first update excluded) and the loss difference per update.
SR (``--sr-jobs K``): ``goinav eval``'s library call on the first K jobs of a stratified sample, seed
``--seed``, in both precisions. On a CPU without AVX-512 BF16 / AMX bf16 runs emulated (same
roundings, slower): its agreement numbers hold, its timings do not; the output says which.

    .venv/bin/python bench/precision.py --checkpoint RUN/checkpoints/variational_best.safetensors \
        --dataset /tmp/data/goinav-v1 --solves 100 --train-steps 6
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PRECISIONS = ("fp32", "bf16")


def start_jobs(suite_path: Path, n: int) -> list[dict]:
    """``n`` jobs dealt round-robin over the suite's conditions in file order (every condition
    before any second job of one)."""
    from eval.closed_loop import load_suite

    jobs = load_suite(suite_path, "all")
    by: dict[tuple, list[dict]] = {}
    for j in jobs:
        by.setdefault(
            tuple(j.get(k) for k in ("group", "aligned_variant", "geometry", "deformable", "noise")), []
        ).append(j)
    queues, out = list(by.values()), []
    while len(out) < n and any(queues):
        for q in queues:
            if q and len(out) < n:
                out.append(q.pop(0))
    return out


def measure_planning(wm, suite_path: Path, dataset: Path, n: int, preset: str, seed: int) -> dict:
    import torch

    from eval.cem import get_preset, seed_generator, solve
    from eval.closed_loop import run_scene_version
    from eval.runner import scene_env_factory
    from eval.wm_adapter import WorldModelPlanning

    cfg = get_preset(preset)
    adapters = {p: WorldModelPlanning(wm, p) for p in PRECISIONS}
    times = {p: {"encode": 0.0, "solve": 0.0} for p in PRECISIONS}
    actions = {p: [] for p in PRECISIONS}
    other_seed, latent_err = [], []
    env = scene_env_factory(run_scene_version(None, dataset, suite_path))()
    jobs = start_jobs(suite_path, n)
    try:
        for i, job in enumerate(jobs):
            key = (str(job["job_id"]), seed)
            obs, info = env.reset(seed=seed, options={"job": job})
            z = {}
            for p in PRECISIONS if i % 2 == 0 else PRECISIONS[::-1]:  # alternate: drift hits both alike
                ad = adapters[p]
                t0 = time.perf_counter()
                g = ad.goal_item(key, job, obs, info)
                z[p] = ad.observation_item(key, obs, info)
                t1 = time.perf_counter()
                res = solve(ad, cfg, [z[p]], None, [seed_generator(seed, key[0])], z_goal=g[None])
                times[p]["encode"] += t1 - t0
                times[p]["solve"] += time.perf_counter() - t1
                actions[p].append(res.action[0].double())
                if p == "fp32":  # the planner's own noise: the same start planned with the next seed
                    other = solve(ad, cfg, [z[p]], None, [seed_generator(seed + 1, key[0])], z_goal=g[None])
                    other_seed.append(other.action[0].double())
                ad.end_episode(key)
            latent_err.append(float((z["bf16"] - z["fp32"]).norm() / z["fp32"].norm()))
    finally:
        env.close()
    a32, a16, a32b = (torch.stack(x) for x in (actions["fp32"], actions["bf16"], other_seed))
    dist = (a16 - a32).norm(dim=-1)
    return {
        "solves": len(jobs),
        "planner_preset": preset,
        "identical_first_actions": float((dist == 0).double().mean()),
        "mean_first_action_distance_m": float(dist.mean()),
        "max_first_action_distance_m": float(dist.max()),
        "seed_noise_mean_distance_m": float((a32b - a32).norm(dim=-1).mean()),
        "mean_latent_relative_error": sum(latent_err) / len(latent_err),
        "encode_time_ratio": times["bf16"]["encode"] / times["fp32"]["encode"],
        "solve_time_ratio": times["bf16"]["solve"] / times["fp32"]["solve"],
        "solve_ms": {p: 1e3 * times[p]["solve"] / len(jobs) for p in PRECISIONS},
        "encode_ms": {p: 1e3 * times[p]["encode"] / len(jobs) for p in PRECISIONS},
    }


def _cached_batches(dataset: Path, cfg, geometry_weights: Path, steps: int) -> list[dict]:
    """``steps`` aligned-phase batches as ``goinav train`` gets them from the dinov2 feature cache,
    with Z_g of their queries from the frozen encoder (computed here once, not per update)."""
    import torch
    from safetensors.torch import load_file

    from geomamba.config import apply_overrides
    from geomamba.data import TrainData
    from geomamba.pointenc import GeometryEncoder

    raw_cfg = apply_overrides(cfg, ["geometry.weights=none"])  # no encoder: batches carry the points
    data = TrainData(dataset, raw_cfg, features="dinov2", epoch_clips=cfg.train.batch_size * steps)
    phase = dict(raw_cfg.stages()[0], rank=0, world_size=1)
    batches = list(data.train_batches(phase, 0))[:steps]
    data.close()
    g = cfg.geometry
    enc = GeometryEncoder(cfg.dim, g.tokens, g.layers, g.heads, g.mlp_ratio, g.features, g.deformable_label)
    state = load_file(str(geometry_weights))
    enc.load_state_dict(
        {k.removeprefix("encoder."): v for k, v in state.items() if not k.startswith("decoder.")}
    )
    enc.eval()
    with torch.no_grad():
        for b in batches:
            prior = b.pop("prior")
            b["z_g"] = enc(prior.flatten(0, 1)).view(*prior.shape[:2], g.tokens, cfg.dim)
    return batches


def measure_training(dataset: Path, run_cfg, geometry_weights: Path, steps: int) -> dict:
    from geomamba.config import apply_overrides
    from geomamba.train import train

    cfg = apply_overrides(run_cfg, ["train.curriculum=aligned_only", f"geometry.weights={geometry_weights}"])
    batches = _cached_batches(dataset, cfg, geometry_weights, steps)
    out: dict = {"preset": cfg.name, "updates": len(batches), "batch_size": cfg.train.batch_size}
    losses, step_s = {}, {}
    for p in PRECISIONS:
        marks: list[float] = []

        def source(phase, epoch, marks=marks):
            for b in batches:
                marks.append(time.perf_counter())
                yield b

        with tempfile.TemporaryDirectory() as d:
            train(apply_overrides(cfg, [f"train.precision={p}"]), d, source, None, None, device="cpu",
                  stop_after_steps=len(batches), log=lambda s: None)  # fmt: skip
            rows = [json.loads(ln) for ln in (Path(d) / "metrics.jsonl").read_text().splitlines()]
        losses[p] = [r["loss"] for r in rows if "loss" in r and r.get("split") != "val"]
        step_s[p] = (marks[-1] - marks[1]) / max(1, len(marks) - 2)  # first update (warm-up) excluded
    diffs = [abs(a - b) for a, b in zip(losses["bf16"], losses["fp32"], strict=True)]
    out.update(
        step_ms={p: 1e3 * s for p, s in step_s.items()},
        step_time_ratio=step_s["bf16"] / step_s["fp32"],
        final_loss_relative_difference=diffs[-1] / abs(losses["fp32"][-1]),
        max_loss_relative_difference=max(d / abs(f) for d, f in zip(diffs, losses["fp32"], strict=True)),
    )
    out["final_loss"] = {p: v[-1] for p, v in losses.items()}
    return out


def measure_sr(wm, suite_path: Path, dataset: Path, jobs: int, preset: str, seed: int) -> dict:
    from eval.cem import get_preset
    from eval.closed_loop import evaluate_model
    from geomamba.config import apply_overrides

    out = {"jobs": jobs}
    base = wm.cfg
    rows = {}
    with tempfile.TemporaryDirectory() as d:
        for p in PRECISIONS:
            wm.cfg = apply_overrides(base, [f"planning.precision={p}"])
            res = evaluate_model(wm, get_preset(preset), suite_path, [seed], Path(d) / p, dataset=dataset,
                                 per_condition=1, limit=jobs, progress=False)  # fmt: skip
            rows[p] = res.rows
            out[f"sr_{p}"] = res.sr
    wm.cfg = base
    same = [a["positions"] == b["positions"] for a, b in zip(rows["fp32"], rows["bf16"], strict=True)]
    out["identical_rollouts"] = sum(same) / len(same)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--checkpoint", type=Path, required=True, help="checkpoint file (RUN/checkpoints/X.safetensors)"
    )
    ap.add_argument(
        "--dataset", type=Path, required=True, help="dataset root with suite.parquet (and the dinov2 cache)"
    )
    ap.add_argument(
        "--solves", type=int, default=100, help="start states planned in both precisions (0 = skip)"
    )
    ap.add_argument("--planner-preset", default="cpu", help="CEM preset of the solves (eval.cem.PRESETS)")
    ap.add_argument("--seed", type=int, default=42, help="evaluation seed (start states, CEM generators)")
    ap.add_argument(
        "--train-steps", type=int, default=0, help="updates per precision on cached features (0 = skip)"
    )
    ap.add_argument("--sr-jobs", type=int, default=0, help="closed-loop jobs per precision for SR (0 = skip)")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    import torch

    from eval.eval_command import load_world_model
    from geomamba import precision

    if args.threads:
        torch.set_num_threads(args.threads)
    native = precision.bf16_supported("cpu")
    # without native bf16 the numbers that do not depend on speed are still bf16's: emulate it
    ctx = contextlib.nullcontext() if native else precision.emulate_bf16()
    result: dict = {
        "checkpoint": str(args.checkpoint),
        "native_bf16": native,
        "threads": torch.get_num_threads(),
    }
    with ctx:
        wm, _ = load_world_model(args.checkpoint, "cpu")
        result["model"] = wm.cfg.model
        suite_path = args.dataset / "suite.parquet"
        if args.solves:
            result["planning"] = measure_planning(
                wm, suite_path, args.dataset, args.solves, args.planner_preset, args.seed
            )
        if args.train_steps:
            geo = args.checkpoint.resolve().parent.parent / "geometry_encoder.safetensors"
            result["training"] = measure_training(args.dataset, wm.cfg, geo, args.train_steps)
        if args.sr_jobs:
            result["sr"] = measure_sr(
                wm, suite_path, args.dataset, args.sr_jobs, args.planner_preset, args.seed
            )
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(f"{args.checkpoint} ({result['model']}), {result['threads']} threads; bf16 "
          + ("native (AVX-512 BF16 / AMX)" if native else "EMULATED (no AVX-512 BF16 / AMX): agreement holds, timings do not"))  # fmt: skip
    if "planning" in result:
        r = result["planning"]
        print(f"planning, {r['solves']} CEM solves ({r['planner_preset']} preset), bf16 vs fp32: "
              f"{100 * r['identical_first_actions']:.0f}% identical first actions, mean distance "
              f"{100 * r['mean_first_action_distance_m']:.2f} cm (max {100 * r['max_first_action_distance_m']:.1f}; fp32 "
              f"seed {args.seed} vs {args.seed + 1}: {100 * r['seed_noise_mean_distance_m']:.2f} cm), latent error "
              f"{r['mean_latent_relative_error']:.1e}; wall time bf16/fp32: encode {r['encode_time_ratio']:.2f}, solve "
              f"{r['solve_time_ratio']:.2f} (fp32 {r['solve_ms']['fp32']:.0f} ms / solve)")  # fmt: skip
    if "training" in result:
        r = result["training"]
        print(f"training, {r['updates']} updates of the {r['preset']} preset (batch {r['batch_size']}): step time "
              f"bf16/fp32 {r['step_time_ratio']:.2f} (fp32 {r['step_ms']['fp32']:.0f} ms); loss after them fp32 "
              f"{r['final_loss']['fp32']:.5f}, bf16 {r['final_loss']['bf16']:.5f} (relative difference "
              f"{r['final_loss_relative_difference']:.1e}, max over updates {r['max_loss_relative_difference']:.1e})")  # fmt: skip
    if "sr" in result:
        r = result["sr"]
        print(
            f"closed loop, {r['jobs']} jobs: SR fp32 {r['sr_fp32']:.1f}%, bf16 {r['sr_bf16']:.1f}%, "
            f"identical rollouts {100 * r['identical_rollouts']:.0f}%"
        )


if __name__ == "__main__":
    main()
