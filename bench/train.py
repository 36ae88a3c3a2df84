"""Benchmark: training updates/s of the `paper` and `cpu` presets and the share of step time spent
waiting for data (issue 5; target < 5 %), measured in one run on a real dataset.

Both presets run the real training loop (``geomamba.train.train``, stage 1: aligned mix, AdamW, EMA
updates) on batches from ``geomamba.data.TrainData`` over a dataset root's feature cache, so the
batches are the bytes ``goinav train`` reads: ``--features pixelpool-384`` (default; DINOv2 ViT-S/14's
token shape (256, 384) float16, no weights, built with ``goinav_data.cache`` if missing) or
``dinov2`` when its cache exists. Each preset keeps its own batch size (paper 64, cpu 32); the epoch is
cut to ``(warmup + steps + 1)`` batches (``epoch_clips``) so no validation falls inside the window.

Stage 1 reads cached geometry tokens (``geomamba.data``: the frozen encoder's Z_g, computed once per
stored local query); that one-time pass is timed apart, before the window, for the queries the epoch
draws. Timing: the data source calls back whenever the trainer asks for a batch; the window runs from the
request of batch ``warmup`` to the request of the last batch, and the data wait is the time the loop
spent blocked on the prefetch queue within it.

    .venv/bin/python bench/train.py --dataset /tmp/goinav-mini            # both presets
    .venv/bin/python bench/train.py --dataset D --presets cpu --steps 20 --json
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def measure(dataset: Path, name: str, features: str, steps: int, warmup: int, device: str | None) -> dict:
    import torch
    from safetensors.torch import save_file

    from geomamba.config import preset
    from geomamba.data import TrainData
    from geomamba.pointenc import GeometryEncoder
    from geomamba.train import train

    cfg = preset(name, ["train.curriculum=aligned_only"])
    b = cfg.train.batch_size
    marks: list[tuple[float, float]] = []
    with tempfile.TemporaryDirectory() as out:
        # Stage 0's output, as goinav train has it before stage 1: a frozen geometry encoder (random
        # weights: the timing does not depend on their values), so batches carry cached Z_g.
        torch.manual_seed(0)
        enc = GeometryEncoder.from_config(cfg)
        save_file(enc.state_dict(), str(Path(out) / "geometry_encoder.safetensors"))
        data = TrainData(dataset, cfg, features=features, epoch_clips=b * (warmup + steps + 1), run_dir=out)
        t = time.perf_counter()
        zg = 0
        if data.prepare_geometry():  # the one-time pass over the stored queries this epoch draws
            ds = data.datasets["train"]
            pairs = sorted({(ds.view_rows[ds.locate(int(i))[0]]["episode_id"], ds.view_rows[ds.locate(int(i))[0]]["map_variant"])
                            for i in data.epoch_indices("train", 0.0, 0)})  # fmt: skip
            for ep, mv in pairs:
                data.z_g(ds.tables, ep, mv)
            zg = len(pairs)
        zg_s = time.perf_counter() - t
        data.on_batch = lambda: marks.append((time.perf_counter(), data.stats.wait_s))
        train(cfg, out, data.train_batches, None, None, device=device,
              stop_after_steps=warmup + steps + 1, log=lambda s: None)  # fmt: skip
        data.close()
    (t0, w0), (t1, w1) = marks[warmup], marks[warmup + steps]
    wall = t1 - t0
    return {
        "preset": name,
        "batch_size": b,
        "visual_tokens": cfg.visual_tokens,
        "updates": steps,
        "updates_per_s": steps / wall,
        "clips_per_s": steps * b / wall,
        "step_ms": 1e3 * wall / steps,
        "data_wait_share": (w1 - w0) / wall,
        "geometry_pass_s": zg_s,
        "geometry_pass_sequences": zg,
        "device": str(device or ("cuda" if torch.cuda.is_available() else "cpu")),
        "threads": torch.get_num_threads(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", type=Path, required=True, help="dataset root (e.g. goinav-mini)")
    ap.add_argument(
        "--features", default="pixelpool-384", help="encoder whose feature cache feeds the batches"
    )
    ap.add_argument("--presets", nargs="+", default=["paper", "cpu"], help="presets to measure")
    ap.add_argument("--steps", type=int, default=4, help="timed updates per preset")
    ap.add_argument("--warmup", type=int, default=1, help="untimed updates first")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    ap.add_argument("--device", default=None, help="cpu or cuda (default: CUDA when available)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args()
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from goinav_data.cache import build_feature_cache, open_feature_cache
    from goinav_data.dataset import DatasetError

    try:
        open_feature_cache(args.dataset, args.features)
    except DatasetError:
        if args.features == "dinov2":
            sys.exit(f"no dinov2 feature cache in {args.dataset}: run goinav encode first")
        build_feature_cache(args.dataset, args.features)
    rows = [
        measure(args.dataset, p, args.features, args.steps, args.warmup, args.device) for p in args.presets
    ]
    result = {"dataset": str(args.dataset), "features": args.features, "results": rows}
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(
        f"dataset {args.dataset}, batches from the {args.features} feature cache (256 x 384 float16 tokens)"
    )
    for r in rows:
        print(
            f"{r['preset']:>6}: {r['updates_per_s']:.3f} updates/s ({r['step_ms']:.0f} ms/update, batch "
            f"{r['batch_size']}, {r['visual_tokens']} visual tokens), data wait {100 * r['data_wait_share']:.2f}% "
            f"of step time [{r['device']}, {r['threads']} threads]; one-time Z_g pass "
            f"{r['geometry_pass_s']:.1f} s for {r['geometry_pass_sequences']} query sequences"
        )


if __name__ == "__main__":
    main()
