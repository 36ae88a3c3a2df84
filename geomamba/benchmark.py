"""Model-core measurements: parameter counts (A.2.7, A.2.8), ViT latency, predictor rollout latency.

``python -m geomamba.benchmark [--preset paper] [--threads N] [--device cpu|cuda] [--skip-vit] [--train-step]``
prints one JSON object. The rollout is the CEM inner loop at the paper's protocol (A.2.6, ``eval.cem``'s
``paper`` preset): 256 candidates x horizon 8 from one encoded observation, with the KV cache and by
recomputing the whole sequence at each step, 5 iterations per action.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from geomamba.config import preset
from geomamba.layers import count_parameters
from geomamba.model import GeoMambaWM
from geomamba.vit import DinoV2ViTS14

# The paper's CEM protocol (A.2.6), as eval.cem's "paper" preset; geomamba may not import eval.
CEM_CANDIDATES, CEM_HORIZON, CEM_ITERATIONS = 256, 8, 5


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _time(fn, device, repeats: int, warmup: int = 1) -> float:
    """Median milliseconds of ``fn()``."""
    for _ in range(warmup):
        fn()
    _sync(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


@torch.no_grad()
def measure(
    preset_name: str = "paper",
    device: str = "cpu",
    vit: bool = True,
    repeats: int = 5,
    train_step: bool = False,
    batch_size: int | None = None,
) -> dict:
    dev = torch.device(device)
    cfg = preset(preset_name)
    torch.manual_seed(0)
    model = GeoMambaWM(cfg).to(dev).eval()
    vit_net = DinoV2ViTS14().to(dev).eval()
    counts = model.parameter_counts()
    out: dict = {
        "preset": preset_name,
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "params_vit": count_parameters(vit_net),
        "params_model_without_vit": counts["loaded"],
        "params_loaded": counts["loaded"] + count_parameters(vit_net),
        "params_trainable": counts["trainable"],
        "params_predictor": count_parameters(model.predictor),
        "params_corrector": count_parameters(model.corrector) if model.corrector is not None else 0,
        "params_fusion": count_parameters(model.fusion),
        "params_geometry_encoder": count_parameters(model.geometry),
    }
    if vit:
        for b in (1, 8):
            x = torch.randn(b, 3, 224, 224, device=dev)
            out[f"vit_ms_per_image_batch{b}"] = _time(lambda x=x: vit_net(x), dev, repeats) / b
    z0 = torch.randn(1, cfg.dim, device=dev)
    acts = torch.randn(CEM_CANDIDATES, CEM_HORIZON, 2, device=dev) * 0.1
    out["rollout_shape"] = [CEM_CANDIDATES, CEM_HORIZON]
    out["rollout_ms_cache"] = _time(lambda: model.rollout(z0, acts, use_cache=True), dev, repeats)
    out["rollout_ms_no_cache"] = _time(lambda: model.rollout(z0, acts, use_cache=False), dev, repeats)
    obs = torch.randn(1, 256, 384, device=dev)
    prior = torch.randn(1, cfg.geometry.points, 5, device=dev)
    out["encode_obs_ms_raw_prior"] = _time(lambda: model.encode_obs(obs, prior=prior), dev, repeats)
    out["cem_model_ms_per_action_estimate"] = (
        CEM_ITERATIONS * out["rollout_ms_cache"] + out["encode_obs_ms_raw_prior"]
    )
    if train_step:
        out.update(_train_step(cfg, dev, batch_size or cfg.train.batch_size, repeats))
    return out


def _train_step(cfg, dev, batch_size: int, repeats: int) -> dict:
    """One optimizer update on cached features (tokens + z_g), 4-frame clips, as the trainer does it."""
    with torch.enable_grad():
        torch.manual_seed(0)
        model = GeoMambaWM(cfg).to(dev).train()
        opt = torch.optim.AdamW(model.trainable_parameters(), lr=cfg.train.stage1_lr)
        t = cfg.train.clip_frames
        batch = {
            "tokens": torch.randn(batch_size, t, 256, 384, device=dev),
            "z_g": torch.randn(batch_size, t, cfg.geometry.tokens, cfg.dim, device=dev),
            "actions": torch.randn(batch_size, t - 1, 2, device=dev) * 0.1,
        }

        def step():
            losses = model.compute_losses(batch)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            model.update_ema()

        return {"train_batch": batch_size, "train_step_ms": _time(step, dev, repeats)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    ap.add_argument("--skip-vit", action="store_true", help="do not time the ViT")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--train-step", action="store_true", help="also time one optimizer update")
    ap.add_argument("--batch-size", type=int, default=0, help="train-step batch (0 = the preset's)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    res = measure(
        args.preset, args.device, not args.skip_vit, args.repeats, args.train_step, args.batch_size or None
    )
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
