"""Benchmark: the fast batched CEM planner against the naive reference (paper A.2.6, A.2.7).

Both plan the same solve (same seed, same random-init paper-shape predictor, fp32) at a preset
(default ``paper``: 256 candidates, 25 elites, 5 rounds, horizon 8). Timed is the planner alone on
latents that are already encoded (the vision and geometry encoders cost the same in both paths, once
per solve in the fast one); GFLOPs come from ``torch.utils.flop_counter.FlopCounterMode``. The two
paths are timed interleaved (medians of ``--repeats``), in wall time (``*_ms``, ``speedup``) and in
process CPU time (``*_cpu_ms``, ``speedup_cpu``: steadier on a machine shared with other jobs).

    .venv/bin/python bench/cem.py --json
    {"naive_ms": ..., "fast_ms": ..., "speedup": ..., "naive_gflops": ..., "fast_gflops": ...,
     "flops_ratio": ..., "same_actions": true, "predictor": "geomamba" | "stand-in", ...}

The predictor is ``geomamba``'s (through ``eval.wm_adapter.geomamba_predictor``) when it can be
built, else :class:`eval.wm_adapter.StandInPredictor` of the same shape (A.2.3); the line says which.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from eval.cem import get_preset, seed_generator, solve, solve_naive  # noqa: E402
from eval.wm_adapter import PredictorPlanningModel, StandInPredictor  # noqa: E402


def build_predictor(seed: int = 0) -> tuple[torch.nn.Module, str]:
    """The paper-shape predictor, random init: geomamba's if available, else the stand-in."""
    try:
        from eval.wm_adapter import geomamba_predictor

        return geomamba_predictor(seed=seed), "geomamba"
    except ImportError:
        torch.manual_seed(seed)
        return StandInPredictor(), "stand-in"


def _gflops(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 1e9


def run(preset: str = "paper", envs: int = 1, repeats: int = 3, seed: int = 42) -> dict:
    pred, which = build_predictor()
    model = PredictorPlanningModel(pred)
    cfg = get_preset(preset)
    g = torch.Generator().manual_seed(seed)
    obs = list(torch.randn(envs, 384, generator=g))
    goals = list(torch.randn(envs, 384, generator=g))

    def gens():
        return [seed_generator(seed, "bench", e) for e in range(envs)]

    def fast():
        return solve(model, cfg, obs, goals, gens())

    def naive():
        return solve_naive(model, cfg, obs, goals, gens())

    fast()  # warm-up (allocator, kernels)
    # Interleaved, so that both paths meet the same load on a shared machine; wall and CPU time.
    wall = {"fast": [], "naive": []}
    cpu = {"fast": [], "naive": []}
    for _ in range(repeats):
        for key, fn in (("fast", fast), ("naive", naive)):
            t, c = time.perf_counter(), time.process_time()
            res = fn()
            wall[key].append(time.perf_counter() - t)
            cpu[key].append(time.process_time() - c)
            if key == "fast":
                res_fast = res
            else:
                res_naive = res
    fast_ms, naive_ms = (statistics.median(wall[k]) * 1e3 for k in ("fast", "naive"))
    fast_cpu, naive_cpu = (statistics.median(cpu[k]) * 1e3 for k in ("fast", "naive"))
    fast_gf, naive_gf = _gflops(fast), _gflops(naive)
    return {
        "naive_ms": round(naive_ms, 1),
        "fast_ms": round(fast_ms, 1),
        "speedup": round(naive_ms / fast_ms, 2),
        "naive_gflops": round(naive_gf, 2),
        "fast_gflops": round(fast_gf, 2),
        "flops_ratio": round(naive_gf / fast_gf, 2),
        "same_actions": bool(torch.equal(res_fast.plan, res_naive.plan)),
        "naive_cpu_ms": round(naive_cpu, 1),
        "fast_cpu_ms": round(fast_cpu, 1),
        "speedup_cpu": round(naive_cpu / fast_cpu, 2),
        "repeats": repeats,
        "predictor": which,
        "preset": preset,
        "n_envs": envs,
        "threads": torch.get_num_threads(),
        "device": "cpu",
    }


def per_action(
    model_preset: str = "cpu", planner_preset: str = "cpu", actions: int = 4, device: str = "cpu"
) -> dict:
    """Cost of one action of the whole GeoMamba-WM policy (A.2.7): DINOv2 (offline default weights),
    geometry encoder, SSM corrector, fusion and CEM, from a rendered-size observation to an action;
    the simulator is not involved (a fixed synthetic observation of a real job). Random init."""
    import numpy as np

    from eval.costs import CostMeter, count_params
    from eval.policies import PlannerPolicy
    from eval.wm_adapter import WorldModelPlanning, goal_prior_query
    from geomamba.baselines import build_model
    from geomamba.config import preset as config_preset
    from geomamba.vit import load_vision_encoder
    from goinav_sim.jobs import make_job
    from goinav_sim.prior import PriorQuery

    cfg = config_preset(model_preset)
    torch.manual_seed(0)
    wm = build_model(cfg, vision=load_vision_encoder(device=device)).to(device)
    plan = get_preset(planner_preset)
    policy = PlannerPolicy(WorldModelPlanning(wm), plan)
    job = make_job(0, "aligned-canonical")
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (256, 256, 3), dtype=np.uint8)
    prior = PriorQuery.from_boxes(job["map_boxes"]).query(job["start_x"], job["start_z"])
    goal_prior_query(job)  # builds the map's query structure once, outside the timing
    obs = {"rgb": rgb, "prior": prior, "goal_rgb": rgb}
    info = {"position": (job["start_x"], job["start_z"]), "goal": (job["goal_x"], job["goal_z"]), "block": 0}
    key = (job["job_id"], 42)
    policy.begin(key, job, obs, info)
    meter = CostMeter(
        params_loaded=count_params([wm]), model_evals_per_action=plan.model_evals_per_action, device=device
    )
    meter.instrument(lambda: policy.act([key], [obs], [info]))
    cpu = []
    for _ in range(actions):
        c = time.process_time()
        meter.timed(lambda: policy.act([key], [obs], [info]))
        cpu.append((time.process_time() - c) * 1e3)
    out = meter.summary()
    out.update({"cpu_ms_median": round(statistics.median(cpu), 1), "model_preset": model_preset,
                "planner_preset": planner_preset, "device": device, "threads": torch.get_num_threads()})  # fmt: skip
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON line")
    ap.add_argument("--preset", default="paper", help="planner preset: paper, cpu or tiny")
    ap.add_argument("--envs", type=int, default=1, help="environments planned in one batch")
    ap.add_argument("--repeats", type=int, default=3, help="timed solves of each path (interleaved; medians)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--per-action", action="store_true",
                    help="instead: the whole policy's cost per action (encoders + CEM), GeoMamba-WM random init")  # fmt: skip
    ap.add_argument("--model-preset", default="cpu", help="with --per-action: geomamba config preset")
    ap.add_argument("--device", default="cpu", help="with --per-action: torch device")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.per_action:
        out = per_action(args.model_preset, args.preset, args.repeats, args.device)
    else:
        out = run(args.preset, args.envs, args.repeats)
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>14}: {v}")


if __name__ == "__main__":
    main()
