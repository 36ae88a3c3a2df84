"""Benchmark: training-clip throughput of ``goinav_data.ClipDataset`` against the in-memory limit (issue 3).

Five loaders, the same sampler indices (the dataset's mix, default ``aligned``), the same DataLoader
(``--workers``, ``--batch-size``, default collate), measured in this run one after the other:

- image clips: ``ClipDataset`` reading raw frames and priors by ``pread`` at stored offsets, applying
  each view's corruption;
- image in-memory limit: the same clips sliced from numpy arrays preloaded with every frame (already
  corrupted), prior and pose the views have;
- feature clips: ``ClipDataset(features=ENCODER)`` reading tokens from the memory-mapped cache
  (built first with ``build_feature_cache`` if missing);
- feature in-memory limit: the same clips sliced from the cache shards loaded into RAM;
- image clips unchecked: ``ClipDataset(verify=False)``, without the integrity check of every file
  (manifest sha256 and MCAP CRCs, ``goinav_data.integrity``) that the loaders make before reading.

Both sides build the same item dict, so the ratio isolates storage. The checked image loader's
every pass is charged with checking all its files again (``ClipDataset`` checks them once when built,
in the parent, and the workers inherit it; a run pays this once, a pass here every time: the worst
case). On a loaded machine that rate ratio is noisy, so the check's CPU seconds are also measured
against the unchecked pass's own (``process_time``). Targets: feature clips >= 50 % of their in-memory limit; image clips >= 400/s
with 2 workers; checked >= 90 % of unchecked, per pass checked anew (the worst case) and over a
`cpu`-preset training run's epochs, checked once (what a run pays). Timed after a warm-up (worker start and first
page-cache reads excluded), best of ``--repeats`` (the check itself too, each time from a forgotten
cache). ``--check-only`` measures the check alone (the two image loaders; no feature cache).

    .venv/bin/python bench/loader.py                  # builds /tmp/goinav-mini-bench if missing
    .venv/bin/python bench/loader.py --dataset datasets/goinav-mini --workers 2 --json
    .venv/bin/python bench/loader.py --dataset datasets/goinav-v2 --check-only --workers 0,2 --clips 2400
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from goinav_data.dataset import ClipDataset  # noqa: E402
from goinav_data.sampler import mix_sampler  # noqa: E402

DEFAULT_ROOT = Path("/tmp/goinav-mini-bench")
MINI_RECIPE = Path(__file__).resolve().parents[1] / "datasets" / "goinav-mini.toml"


class InMemoryClips:
    """The in-memory limit: ``ds``'s clips sliced from preloaded arrays (same item dict as ``ds``)."""

    def __init__(self, ds: ClipDataset, features: bool) -> None:
        self.ds, self.features = ds, features
        t = ds.tables
        self.rgb: list[np.ndarray | None] = []
        self.tok: list[np.ndarray | None] = []
        self.prior: list[np.ndarray] = []
        full = {}
        if features:  # whole shards in RAM (no memmap)
            fc = ds.features
            full = {
                i: np.load(fc.dir / s["file"], allow_pickle=False)
                for i, s in enumerate(fc.manifest["shards"])
            }
        for vi, r in enumerate(ds.view_rows):
            n = int(ds.view_frames[vi])
            if features:
                fc = ds.features
                s = fc.stream_of(r["view_id"])
                st = fc.manifest["streams"][s]
                self.tok.append(full[st["shard"]][st["row"] : st["row"] + n])
                self.rgb.append(None)
            else:
                rgb = t.read_rgb(r["episode_id"], 0, n)
                p = ds.params(vi)
                if p is not None:
                    from goinav_sim.corruptions import apply_corruption_batch

                    rgb = apply_corruption_batch(rgb, p, 0)
                self.rgb.append(rgb)
                self.tok.append(None)
            self.prior.append(t.read_prior(r["episode_id"], r["map_variant"], 0, n))
        t.close()

    def __len__(self) -> int:
        return len(self.ds)

    def __getitem__(self, index: int) -> dict:
        ds = self.ds
        vi, k = ds.locate(index)
        r = ds.view_rows[vi]
        t = ds.tables
        T = ds.clip_len
        s = t.episode(r["episode_id"]).step0 + k
        item = {}
        if self.features:
            item["features"] = self.tok[vi][k : k + T].copy()
        else:
            item["rgb"] = self.rgb[vi][k : k + T].copy()
        item["actions"] = np.stack([t.ax[s : s + T - 1], t.az[s : s + T - 1]], axis=1)
        item["prior"] = self.prior[vi][k : k + T].copy()
        item["positions"] = np.stack([t.x[s : s + T], t.z[s : s + T]], axis=1)
        item["frames"] = np.arange(k, k + T, dtype=np.int64)
        item.update(view_id=r["view_id"], episode_id=r["episode_id"], condition=r["condition"], group=r["group"],
                    aligned=r["group"] == "aligned", noise=r["noise"] or "", map_variant=r["map_variant"],
                    policy=r["policy"], layout_id=int(r["layout_id"]), start=int(k),
                    index=int(ds.clip_offsets[vi]) + int(k))  # fmt: skip
        return item


class TransportOnly:
    """The DataLoader's own limit: constant items of the image-clip shapes (no reading, no slicing work)."""

    def __init__(self, ds: ClipDataset, features: bool) -> None:
        it = ds[0]
        self.item = {k: v for k, v in it.items() if k != ("rgb" if features else "features")}
        self.n = len(ds)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index: int) -> dict:
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in self.item.items()}


def clips_per_second(
    dataset, indices: list[int], workers: int, batch_size: int, warmup: int, repeats: int, cold: bool = False
) -> float:
    """Best of ``repeats`` timed passes over ``indices`` (after ``warmup`` batches) through a DataLoader;
    ``cold``: forget every integrity check first and charge the pass with checking its dataset's files
    again, as ``ClipDataset`` does when it is built (in this process, before the workers start)."""
    import torch
    from torch.utils.data import DataLoader

    from goinav_data import integrity

    best = 0.0
    checked = integrity.verified_keys()
    for _ in range(repeats):
        extra = 0.0
        if cold:
            integrity.forget()
            c0 = time.perf_counter()
            dataset.tables.check_files(sorted({r["episode_id"] for r in dataset.view_rows}))
            extra = time.perf_counter() - c0
        loader = DataLoader(
            dataset,
            batch_size=batch_size,
            sampler=list(indices[: warmup * batch_size]) + list(indices),
            num_workers=workers,
            persistent_workers=False,
            prefetch_factor=4 if workers else None,
        )
        it = iter(loader)
        for _ in range(warmup):
            next(it)
        n = 0
        t0 = time.perf_counter()
        for batch in it:
            n += int(batch["actions"].shape[0])
            assert isinstance(batch["prior"], torch.Tensor)
        best = max(best, n / (time.perf_counter() - t0 + extra))
        del it, loader
    integrity.trust(checked)  # the other loaders start from the checks this process had made
    return best


def check_cpu(
    checked: ClipDataset, unchecked: ClipDataset, indices: list[int], batch_size: int, repeats: int = 1
) -> dict:
    """CPU seconds (``process_time``, so other load on the machine hardly matters) of checking every
    episode file of the dataset's views once, against the unchecked pass itself through an in-process
    DataLoader (reading and collate; workers add transport on top, so the share is an upper bound).
    The check is timed ``repeats`` times from a forgotten cache, best of each (as the rates are)."""
    from goinav_data import integrity

    t = checked.tables
    ids = sorted({r["episode_id"] for r in checked.view_rows})
    files = sorted({t.episode(e).file for e in ids})
    kept = integrity.verified_keys()
    check_s = check_wall = float("inf")
    for _ in range(max(1, repeats)):
        integrity.forget()
        c0, w0 = time.process_time(), time.perf_counter()
        t.check_files(ids)
        check_s = min(check_s, time.process_time() - c0)
        check_wall = min(check_wall, time.perf_counter() - w0)
    integrity.trust(kept)
    from torch.utils.data import DataLoader

    c0 = time.process_time()
    for _ in DataLoader(unchecked, batch_size=batch_size, sampler=indices, num_workers=0):
        pass
    read_s = time.process_time() - c0
    nbytes = sum((t.root / f).stat().st_size for f in files)
    return {
        "files": len(files), "bytes": nbytes, "check_cpu_s": check_s, "check_wall_s": check_wall,
        "read_cpu_s": read_s,
    }  # fmt: skip


def run_epochs_and_length(dataset: ClipDataset) -> tuple[int, int]:
    """(epochs, clips per epoch) of a `cpu`-preset training run on ``dataset``: the stage-1 and stage-2
    epochs of ``geomamba.config`` and the aligned sampler's default epoch length (A.2.4)."""
    from geomamba.config import preset
    from goinav_data.sampler import AlignedSampler

    t = preset("cpu").train
    return t.stage1_epochs + t.stage2_epochs, len(AlignedSampler(dataset))


def ensure_dataset(root: Path, workers: int) -> Path:
    if (root / "dataset.json").is_file():
        return root
    from goinav_data.generate import generate
    from goinav_data.recipe import load_recipe

    print(f"generating {MINI_RECIPE.name} into {root} (a few minutes) ...", file=sys.stderr)
    generate(load_recipe(MINI_RECIPE), root, workers=workers, resume=root.exists(), progress=True)
    return root


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--dataset",
        type=Path,
        default=DEFAULT_ROOT,
        help="dataset root (generated from the mini recipe if missing)",
    )
    ap.add_argument("--split", default="train")
    ap.add_argument("--mix", default="aligned", help="aligned or variational-90-10")
    ap.add_argument("--clip-len", type=int, default=4)
    ap.add_argument("--workers", default="2", help="DataLoader workers, or a comma list (e.g. 0,2)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--clips", type=int, default=3072, help="clips per timed pass")
    ap.add_argument("--warmup", type=int, default=4, help="batches before timing")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument(
        "--encoder",
        default="pixelpool-384",
        help="encoder of the feature cache (DINOv2-shaped tokens by default)",
    )
    ap.add_argument(
        "--check-only",
        action="store_true",
        help="only the integrity check's measures: no feature cache, in-memory or transport loaders",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    workers = [int(w) for w in str(a.workers).split(",")]
    root = ensure_dataset(a.dataset, max(1, max(workers)))
    img = ClipDataset(root, a.split, clip_len=a.clip_len, mix=a.mix)
    sampler = mix_sampler(img, seed=0, num_samples=a.clips)
    idx = [int(i) for i in sampler.rank_indices(0)]
    unchecked = ClipDataset(root, a.split, clip_len=a.clip_len, mix=a.mix, verify=False)
    loaders = {"image": img, "image_unchecked": unchecked}
    feat, preload_s = None, 0.0
    if not a.check_only:
        from goinav_data.cache import build_feature_cache

        build_feature_cache(root, a.encoder)  # no-op when an up-to-date cache exists
        feat = ClipDataset(root, a.split, clip_len=a.clip_len, mix=a.mix, features=a.encoder)
        t0 = time.perf_counter()
        mem_img = InMemoryClips(img, features=False)
        mem_feat = InMemoryClips(feat, features=True)
        preload_s = time.perf_counter() - t0
        for probe in idx[:8]:  # the in-memory copy really is the same data
            a_, b_ = img[probe], mem_img[probe]
            assert np.array_equal(a_["rgb"], b_["rgb"]) and np.array_equal(a_["prior"], b_["prior"])
            assert np.array_equal(feat[probe]["features"], mem_feat[probe]["features"])
        loaders.update({
            "image_in_memory": mem_img,
            "image_transport": TransportOnly(img, features=False),
            "feature": feat,
            "feature_in_memory": mem_feat,
            "feature_transport": TransportOnly(feat, features=True),
        })  # fmt: skip
    cpu = check_cpu(img, unchecked, idx, a.batch_size, a.repeats)
    runs = []
    for w in workers:
        rates = {k: 0.0 for k in loaders}
        # Interleaved rounds, best of each: on a shared machine the load drifts during a run.
        for _ in range(a.repeats):
            for k, d in loaders.items():
                cold = k == "image"
                rates[k] = max(rates[k], clips_per_second(d, idx, w, a.batch_size, a.warmup, 1, cold))
        r = {"workers": w, "load_average": list(os.getloadavg())}
        r.update({f"{k}_clips_per_s": v for k, v in rates.items()})
        if feat is not None:
            r["image_ratio"] = rates["image"] / rates["image_in_memory"]
            r["feature_ratio"] = rates["feature"] / rates["feature_in_memory"]
            r["feature_target_met"] = bool(r["feature_ratio"] >= 0.5)
        r["check_ratio"] = rates["image"] / rates["image_unchecked"]  # with / without the integrity check
        r["check_cpu_fraction"] = cpu["check_cpu_s"] / cpu["read_cpu_s"]  # checks once, before the pass
        r["check_target_met"] = bool(r["check_ratio"] >= 0.9)
        # A run pays the check once (ClipDataset checks when built, workers inherit): over a `cpu`-preset
        # run's epochs the loader's rate with the check against without it.
        epochs, per_epoch = run_epochs_and_length(img)
        load_s = epochs * per_epoch / rates["image_unchecked"]
        r["run_epochs"], r["run_epoch_clips"] = epochs, per_epoch
        r["check_run_ratio"] = load_s / (load_s + cpu["check_wall_s"])
        r["image_target_met"] = bool(rates["image"] >= 400) if w == 2 else None
        runs.append(r)
    res = {
        "dataset": str(root),
        "mix": a.mix,
        "split": a.split,
        "clip_len": a.clip_len,
        "batch_size": a.batch_size,
        "clips_timed": len(idx),
        "encoder": a.encoder,
        "token_shape": list(feat.features.token_shape) if feat is not None else None,
        "token_dtype": str(feat.features.dtype) if feat is not None else None,
        "cpu_count": os.cpu_count(),
        "preload_seconds": preload_s,
        "check_cpu": cpu,
        "runs": runs,
    }
    if a.json:
        print(json.dumps(res, indent=1))
        return res
    print(f"{root} mix={a.mix} split={a.split} T={a.clip_len} batch={a.batch_size} clips={len(idx)} "
          + (f"features={a.encoder} {tuple(res['token_shape'])} {res['token_dtype']}" if feat is not None
             else "check only"))  # fmt: skip
    for r in runs:
        w = r["workers"]
        print(f"workers={w} (load average {r['load_average'][0]:.1f} on {os.cpu_count()} cores)")
        kinds = (("image", "image clips >= 400/s with 2 workers"), ("feature", "ratio >= 0.50"))
        for kind, target in kinds if feat is not None else ():
            met = r[f"{kind}_target_met"]
            print(f"  {kind:7s} clips {r[f'{kind}_clips_per_s']:7.0f}/s   in-memory limit "
                  f"{r[f'{kind}_in_memory_clips_per_s']:7.0f}/s   ratio {r[f'{kind}_ratio']:.2f}   "
                  f"DataLoader transport limit {r[f'{kind}_transport_clips_per_s']:7.0f}/s   "
                  f"({target}: {'n/a' if met is None else 'met' if met else 'NOT met'})")  # fmt: skip
        print(f"  integrity check: image clips {r['image_clips_per_s']:7.0f}/s checked, "
              f"{r['image_unchecked_clips_per_s']:7.0f}/s unchecked, ratio {r['check_ratio']:.3f} per pass "
              f"checked anew (>= 0.90: {'met' if r['check_target_met'] else 'NOT met'}); CPU: checking the "
              f"{cpu['files']} files ({cpu['bytes'] / 1e9:.2f} GB) {cpu['check_cpu_s']:.2f} s "
              f"({cpu['check_wall_s']:.2f} s wall), the pass itself {cpu['read_cpu_s']:.2f} s in-process: "
              f"+{100 * r['check_cpu_fraction']:.1f} %")  # fmt: skip
        print(f"  integrity check over a cpu-preset run ({r['run_epochs']} epochs of {r['run_epoch_clips']} clips, "
              f"checked once): ratio {r['check_run_ratio']:.3f} (>= 0.90: "
              f"{'met' if r['check_run_ratio'] >= 0.9 else 'NOT met'})")  # fmt: skip
    return res


if __name__ == "__main__":
    main()
