"""ClipDataset and the A.2.4 samplers (issue 3 "Loading").

Fast tests use a synthetic root (no simulator): four layouts, three aligned source families, episodes of
different lengths, so every aligned condition and both mixes exist. The simulator test renders noisy and
prior-altered jobs with ``GoinavEnv`` and checks that the loader reproduces those exact pixels and priors
from the clean stored frames (``tests.data_factories.tiny_dataset``).
"""

# ruff: noqa: F811  (pytest fixtures imported from tests.data_factories are named as parameters)

from __future__ import annotations

import os
import pickle
from collections import Counter
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from goinav_data.dataset import ClipDataset, DatasetError
from goinav_data.sampler import AlignedSampler, CycleSampler, mix_sampler
from tests.data_factories import tiny_dataset  # noqa: F401  (session fixture)

LAYOUT_FRAMES = {0: 6, 1: 7, 2: 8, 80: 6}  # frames per episode, by layout (clip counts differ per view)


def loader_recipe_dict() -> dict:
    from tests.data_factories import tiny_recipe_dict

    d = tiny_recipe_dict(max_blocks=10)
    d["name"] = "goinav-loader-test"
    d["splits"] = {
        "train": {"start": 0, "stop": 3},
        "val": {"start": 80, "stop": 81},
        "test": {"start": 90, "stop": 93},
    }
    for s in d["source"]:
        s["splits"] = ["train", "val"]
        s["policies"] = [
            "shortest"
        ]  # a detour everywhere, so each layout's aligned variant finds its episode
    return d


def make_loader_dataset(root: Path) -> Path:
    """A synthetic root for the loader tests (tests.data_factories.synthetic_episode, varied lengths)."""
    from goinav_data.episodes import episode_specs
    from goinav_data.manifest import write_manifest_and_card
    from goinav_data.mcap_io import encode_episode
    from goinav_data.recipe import parse_recipe
    from goinav_sim.files import write_atomic
    from tests.data_factories import synthetic_episode

    recipe = parse_recipe(loader_recipe_dict(), origin="<loader-test>")
    specs = episode_specs(recipe)
    for spec in specs:
        ep = synthetic_episode(spec, n_steps=LAYOUT_FRAMES[spec.layout_id] - 1)
        write_atomic(root / spec.file, encode_episode(ep, **asdict(recipe.format)))
    write_manifest_and_card(root, recipe, specs)
    return root


@pytest.fixture(scope="session")
def loader_dataset(tmp_path_factory) -> Path:
    return make_loader_dataset(tmp_path_factory.mktemp("loader") / "goinav-loader-test")


# --------------------------------------------------------------------------------------- items


def test_items_match_the_episode_files(loader_dataset):
    """Every field against an independent full decode of the MCAP file (mcap_io.read_episode)."""
    from goinav_data.mcap_io import read_episode

    ds = ClipDataset(loader_dataset, "train", clip_len=4, mix=None)
    assert len(ds) == sum(int(n) - 3 for n in ds.view_frames)
    cache: dict[str, object] = {}
    for i in range(0, len(ds), 3):
        it = ds[i]
        eid = it["episode_id"]
        if eid not in cache:
            cache[eid] = read_episode(loader_dataset / ds.tables.episode(eid).file)
        ep = cache[eid]
        k = it["start"]
        assert it["prior"].shape == (4, 1024, 5) and it["prior"].dtype == np.float32
        assert it["rgb"].shape == (4, 256, 256, 3) and it["rgb"].dtype == np.uint8
        assert it["actions"].shape == (3, 2) and it["actions"].dtype == np.float32
        assert it["positions"].dtype == np.float64
        np.testing.assert_array_equal(it["prior"], ep.local_priors[it["map_variant"]][k : k + 4])
        np.testing.assert_array_equal(it["positions"], ep.positions[k : k + 4])
        np.testing.assert_array_equal(it["actions"], ep.actions[k : k + 3].astype(np.float32))
        np.testing.assert_array_equal(it["frames"], np.arange(k, k + 4))
        if not it["noise"]:
            np.testing.assert_array_equal(it["rgb"], ep.rgb[k : k + 4])
        assert it["aligned"] == (it["group"] == "aligned") == it["condition"].startswith("aligned-")
        assert ds.clip_index(it["view_id"], k) == i == it["index"]


def test_noisy_views_apply_the_view_seed_corruption_with_frame_indices(loader_dataset):
    from goinav_sim.corruptions import apply_corruption, sample_corruption

    ds = ClipDataset(loader_dataset, "train", clip_len=3, mix=None)
    clean = ClipDataset(loader_dataset, "train", clip_len=3, mix=None, views=None)
    seen = set()
    for vi, r in enumerate(ds.view_rows):
        if not r["noise"] or r["noise"] in seen:
            continue
        seen.add(r["noise"])
        k = 2  # not the first clip: the Gaussian noise of frame k must use frame index k
        it = ds[ds.clip_index(vi, k)]
        params = sample_corruption(r["noise"], r["corruption_seed"], r["layout_id"])
        raw = clean.tables.read_rgb(r["episode_id"], k, 3)
        for t in range(3):
            np.testing.assert_array_equal(it["rgb"][t], apply_corruption(raw[t], params, k + t))
        assert not np.array_equal(it["rgb"], raw)
    assert seen == {"gaussian", "occlusion", "distortion"}


def test_prior_altered_views_read_their_map_variant(loader_dataset):
    """A prior-altered view's prior is the local query of its own map (goinav_sim.prior), not the base."""
    from goinav_sim.jobs import make_job
    from goinav_sim.prior import PriorQuery

    ds = ClipDataset(loader_dataset, "train", clip_len=4, mix=None)
    variants = {}
    for vi, r in enumerate(ds.view_rows):
        if r["map_variant"] in variants:
            continue
        variants[r["map_variant"]] = r["condition"]
        it = ds[ds.clip_index(vi, 1)]
        boxes = make_job(r["layout_id"], r["condition"])["map_boxes"]
        np.testing.assert_array_equal(it["prior"], PriorQuery.from_boxes(boxes).query_many(it["positions"]))
    assert {"aligned-canonical", "shuffled_map_barrier", "phantom_static_obstacle"} <= set(variants)


def test_items_are_deterministic_and_pickle_without_file_state(loader_dataset):
    a = ClipDataset(loader_dataset, "train", mix="variational-90-10")
    b = ClipDataset(loader_dataset, "train", mix="variational-90-10")
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x.keys() == y.keys()
        for k in x:
            assert np.array_equal(x[k], y[k]) if isinstance(x[k], np.ndarray) else x[k] == y[k]
    a[0]
    assert a.tables._fds  # a descriptor is open in this process ...
    blob = pickle.dumps(a)
    c = pickle.loads(blob)
    assert not c.tables._fds and len(blob) < 2_000_000  # ... but none travels, and no frames do
    np.testing.assert_array_equal(c[len(c) - 1]["rgb"], a[len(a) - 1]["rgb"])


def test_dataloader_workers_give_identical_batches(loader_dataset):
    import torch
    from torch.utils.data import DataLoader

    torch.set_num_threads(1)
    ds = ClipDataset(loader_dataset, "train", mix="variational-90-10")
    sampler = mix_sampler(ds, seed=3, num_samples=24)

    def batches(workers: int) -> list[dict]:
        dl = DataLoader(ds, batch_size=5, sampler=sampler, num_workers=workers)
        return list(dl)

    b0, b2 = batches(0), batches(2)
    assert len(b0) == len(b2) == 5
    for x, y in zip(b0, b2, strict=True):
        assert torch.equal(x["rgb"], y["rgb"]) and torch.equal(x["prior"], y["prior"])
        assert torch.equal(x["actions"], y["actions"]) and x["view_id"] == y["view_id"]


def test_bad_requests_are_one_line_errors(loader_dataset, tmp_path):
    with pytest.raises(DatasetError, match="unknown mix"):
        ClipDataset(loader_dataset, "train", mix="nope")
    with pytest.raises(DatasetError, match="no views"):
        ClipDataset(loader_dataset, "test", mix=None)
    with pytest.raises(DatasetError, match="not a dataset root"):
        ClipDataset(tmp_path, "train")
    ds = ClipDataset(loader_dataset, "train", mix=None)
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_truncated_episode_file_is_reported(loader_dataset, tmp_path):
    import shutil

    root = tmp_path / "copy"
    shutil.copytree(loader_dataset, root)
    ds = ClipDataset(root, "train", mix=None)
    f = root / ds.tables.episode(ds.view_rows[-1]["episode_id"]).file
    os.truncate(f, f.stat().st_size // 2)
    # the integrity check (size against the manifest) names the file before any read comes up short
    with pytest.raises(DatasetError, match="truncated or replaced"):
        ds[len(ds) - 1]
    unchecked = ClipDataset(root, "train", mix=None, verify=False)  # without it: the short read
    with pytest.raises(DatasetError, match="short read"):
        unchecked[len(unchecked) - 1]


# ------------------------------------------------------------------------------------- samplers


def test_aligned_sampler_is_uniform_over_the_three_aligned_conditions(loader_dataset):
    ds = ClipDataset(loader_dataset, "train", mix="aligned")
    s = AlignedSampler(ds, seed=0, num_samples=30000)
    assert s.conditions == [
        "aligned-canonical",
        "aligned-matched_shuffled_barrier",
        "aligned-matched_static_obstacle",
    ]
    idx = s.rank_indices(0)
    conds = Counter(ds.view_rows[ds.locate(int(i))[0]]["condition"] for i in idx)
    for c in s.conditions:
        assert abs(conds[c] / len(idx) - 1 / 3) < 0.015
    # within a condition the clips are uniform, repeats included: every clip shows up
    assert set(idx.tolist()) == set(range(len(ds)))
    assert len(idx) > len(set(idx.tolist()))
    # default epoch: one draw per clip of the mix
    assert len(AlignedSampler(ds)) == len(ds)


def test_samplers_are_deterministic_per_seed_and_epoch(loader_dataset):
    ds = ClipDataset(loader_dataset, "train", mix="variational-90-10")
    for cls in (AlignedSampler, CycleSampler):
        d = ClipDataset(loader_dataset, "train", mix=cls.mix)
        a, b = cls(d, seed=5, num_samples=40), cls(d, seed=5, num_samples=40)
        assert np.array_equal(a.epoch_indices(0), b.epoch_indices(0))
        assert not np.array_equal(a.epoch_indices(0), a.epoch_indices(1))
        a.set_epoch(1)
        assert list(a) == a.epoch_indices(1).tolist()
    assert not np.array_equal(
        CycleSampler(ds, seed=1, num_samples=40).epoch_indices(0),
        CycleSampler(ds, seed=2, num_samples=40).epoch_indices(0),
    )


def test_cycle_sampler_walks_the_stored_cycle_across_epochs(loader_dataset):
    import polars as pl

    ds = ClipDataset(loader_dataset, "train", mix="variational-90-10")
    m = (
        pl.read_parquet(loader_dataset / "mixes.parquet")
        .filter((pl.col("mix") == "variational-90-10") & (pl.col("split") == "train"))
        .sort("position")
    )
    cycle = m["view_id"].to_list()
    s = CycleSampler(ds, seed=0, num_samples=7)
    assert s.cycle_length == len(cycle) == 20
    seq = []
    for e in range(6):  # 42 draws: more than two passes over the cycle
        for i in s.epoch_indices(e):
            vi, k = ds.locate(int(i))
            assert 0 <= k < ds.view_clips[vi]
            seq.append(ds.view_rows[vi]["view_id"])
    assert seq == [cycle[g % len(cycle)] for g in range(42)]
    # A.2.4: 90 % aligned, 10 % inconsistent over a whole cycle
    groups = Counter(ds.view_rows[ds.view_index[v]]["group"] for v in cycle)
    assert groups["aligned"] / len(cycle) == pytest.approx(0.9)
    # default epoch length = the aligned mix's clip count (A.2.5: same number of updates)
    assert len(CycleSampler(ds)) == len(ClipDataset(loader_dataset, "train", mix="aligned"))


@pytest.mark.parametrize("num_samples,world", [(40, 4), (41, 4), (7, 3)])
def test_ddp_shards_are_disjoint_and_cover_the_epoch(loader_dataset, num_samples, world):
    ds = ClipDataset(loader_dataset, "train", mix="aligned")
    full = AlignedSampler(ds, seed=9, num_samples=num_samples).epoch_indices(2)
    shards = [
        AlignedSampler(ds, seed=9, num_samples=num_samples, rank=r, world_size=world) for r in range(world)
    ]
    got = [sh.rank_indices(2) for sh in shards]
    assert len({len(g) for g in got}) == 1 and all(
        len(g) == len(sh) for g, sh in zip(got, shards, strict=True)
    )
    merged = np.empty(len(got[0]) * world, np.int64)
    for r, g in enumerate(got):
        merged[r::world] = g
    np.testing.assert_array_equal(merged[:num_samples], full)  # rank r holds positions r, r + w, ...
    np.testing.assert_array_equal(merged[num_samples:], full[: len(merged) - num_samples])  # padding wraps
    dropped = [AlignedSampler(ds, seed=9, num_samples=num_samples, rank=r, world_size=world, drop_last=True)
               for r in range(world)]  # fmt: skip
    assert sum(len(d) for d in dropped) == num_samples // world * world
    with pytest.raises(DatasetError):
        AlignedSampler(ds, rank=world, world_size=world)


def test_sampler_needs_the_mix_views_in_the_dataset(loader_dataset):
    ds = ClipDataset(loader_dataset, "train", mix="aligned")
    with pytest.raises(DatasetError, match="does not hold view"):
        CycleSampler(ds)


# ------------------------------------------------------------------ against the simulator (SAPIEN)

SIM_CONDITIONS = [
    "gaussian",
    "occlusion",
    "distortion",
    "shuffled_map_barrier+gaussian",
    "phantom_static_obstacle",
    "surprise_static_obstacle+occlusion",
]


def test_loader_reproduces_the_simulator_under_noisy_and_prior_altered_jobs(tiny_dataset):
    """Render each condition's job with the view's corruption seed and replay the stored actions: the
    loader's frames (clean stored pixels + load-time corruption) and priors must be the same bytes."""
    from goinav_sim.env import GoinavEnv
    from goinav_sim.jobs import make_job

    env = GoinavEnv()
    for cond in SIM_CONDITIONS:
        ds0 = ClipDataset(tiny_dataset, "train", mix=None, clip_len=1)
        views = [r for r in ds0.view_rows if r["condition"] == cond]
        assert len(views) == 1, cond
        r = views[0]
        n = int(ds0.view_frames[ds0.view_index[r["view_id"]]])
        ds = ClipDataset(tiny_dataset, "train", mix=None, clip_len=n, views=[r["view_id"]])
        item = ds[0]
        job = make_job(r["layout_id"], cond)
        obs, info = env.reset(seed=int(r["corruption_seed"]), options={"job": job})
        frames, priors, positions = [obs["rgb"]], [obs["prior"]], [info["position"]]
        # replay the commanded actions as stored (float64: float32 would perturb the physics)
        for a in _actions(tiny_dataset, r["episode_id"]):
            obs, _, _, _, info = env.step(a)
            frames.append(obs["rgb"])
            priors.append(obs["prior"])
            positions.append(info["position"])
        np.testing.assert_array_equal(item["rgb"], np.stack(frames), err_msg=cond)
        np.testing.assert_array_equal(item["prior"], np.stack(priors), err_msg=cond)
        np.testing.assert_array_equal(item["positions"], np.asarray(positions), err_msg=cond)
        if job["noise"] is not None:
            clean = ds.tables.read_rgb(r["episode_id"], 0, n)
            assert not np.array_equal(item["rgb"], clean), cond


def _actions(root: Path, episode_id: str) -> np.ndarray:
    import polars as pl

    s = pl.read_parquet(root / "steps.parquet").filter(pl.col("episode_id") == episode_id).sort("step")
    return s.select("action_x", "action_z").to_numpy()[:-1]


def test_png_datasets_load_the_same_pixels(tmp_path):
    """Lossless PNG storage (recipe ``[format] image_encoding = "png"``) decodes to the raw frames."""
    from tests.data_factories import make_synthetic_dataset, tiny_recipe

    raw_root = make_synthetic_dataset(tmp_path / "raw", tiny_recipe(image_encoding="raw"))
    png_root = make_synthetic_dataset(tmp_path / "png", tiny_recipe(image_encoding="png"))
    raw = ClipDataset(raw_root, "train", mix="variational-90-10")
    png = ClipDataset(png_root, "train", mix="variational-90-10")
    assert png.tables.episode(png.view_rows[0]["episode_id"]).encoding == "png"
    assert len(raw) == len(png)
    for i in range(len(raw)):
        np.testing.assert_array_equal(raw[i]["rgb"], png[i]["rgb"])
