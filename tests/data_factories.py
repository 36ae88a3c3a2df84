"""Dataset factories for tests (lerobot-style session fixtures; STYLE.md 6).

Two kinds of roots, both complete (episodes, indexes, suite, manifest, card) and ``goinav validate``-clean:

- ``synthetic_dataset``: no simulator. Episodes drive straight from the start toward the goal with
  made-up pixels (a deterministic function of the seed and frame); the priors are the real local
  queries of the real maps. A second or two to build: for format, index, loader and validation tests.
- ``tiny_dataset``: the same tiny recipe actually simulated (SAPIEN; costs the renderer start-up).

``tiny_recipe()`` is a goinav recipe with three physical episodes of at most ``max_blocks`` blocks
(aligned canonical, matched shuffled barrier, matched static obstacle: enough for the aligned set, views
and both mixes) and a small suite; ``make_tiny_dataset(root)`` generates it. In conftest-free form so
any test module can reuse it::

    from tests.data_factories import tiny_dataset  # noqa: F401  (a session fixture)

    def test_something(tiny_dataset):
        root = tiny_dataset  # a generated, validated dataset root (read-only: copy before editing)
"""

from __future__ import annotations

from pathlib import Path

import pytest

from goinav_data.recipe import Recipe, parse_recipe


def tiny_recipe_dict(max_blocks: int = 3, image_encoding: str = "raw", scene: int = 2) -> dict:
    return {
        "schema": 1,
        "name": "goinav-tiny",
        "scene": scene,
        "description": "Three short episodes for tests.",
        "seed": 7,
        "max_blocks_per_episode": max_blocks,
        "splits": {"train": {"start": 0, "stop": 1}, "val": {"start": 80, "stop": 81}, "test": {"start": 90, "stop": 93}},
        "source": [
            {"geometry": "aligned", "deformable": False, "job": "aligned-canonical", "splits": ["train"],
             "policies": ["shortest"]},
            {"geometry": "shuffled_barrier", "deformable": False, "job": "aligned-matched_shuffled_barrier",
             "splits": ["train"], "policies": ["probe"]},
            {"geometry": "static_obstacle", "deformable": False, "job": "aligned-matched_static_obstacle",
             "splits": ["train"], "policies": ["alternate"]},
        ],
        "aligned_set": {"slots_per_layout": 1},
        "suite": {"aligned_layouts_per_variant": 1, "layouts_per_condition": 1,
                  "conditions": ["shuffled_map_barrier", "surprise_static_obstacle+gaussian", "deformable"]},
        "mix": {"inconsistent_per_condition": 1},
        "format": {"image_encoding": image_encoding},
    }  # fmt: skip


def tiny_recipe(**kw) -> Recipe:
    return parse_recipe(tiny_recipe_dict(**kw), origin="<tiny>")


def synthetic_episode(spec, n_steps: int | None = None):
    """An :class:`~goinav_data.mcap_io.EpisodeData` for ``spec`` without simulating (see module docstring)."""
    import numpy as np

    from goinav_data.generate import assemble_episode
    from goinav_sim.jobs import make_job

    job = make_job(spec.layout_id, spec.job_condition)
    n = min(spec.max_blocks, 3) if n_steps is None else n_steps
    start = np.array([job["start_x"], job["start_z"]])
    goal = np.array([job["goal_x"], job["goal_z"]])
    step = goal - start
    step = step / np.linalg.norm(step) * 0.2
    positions = [start + k * step for k in range(n + 1)]
    rng = np.random.default_rng([spec.seed, 1])
    base = rng.integers(0, 256, size=(256, 256, 3), dtype=np.uint8)
    frames = [np.roll(base, 7 * k, axis=1) for k in range(n + 1)]
    return assemble_episode(
        spec,
        job,
        frames=frames,
        goal_rgb=base[::-1].copy(),
        positions=positions,
        actions=[step.copy() for _ in range(n)],
        collided=[k % 2 == 1 for k in range(n)],
        clipped=[False] * n,
        base_priors=None,
        outcome={"terminated": False, "truncated": False, "policy_done": False},
    )


def make_synthetic_dataset(root: str | Path, recipe: Recipe | None = None) -> Path:
    """Write a complete dataset root for ``recipe`` (default: the tiny one) from synthetic episodes."""
    from dataclasses import asdict

    from goinav_data.episodes import episode_specs
    from goinav_data.manifest import write_manifest_and_card
    from goinav_data.mcap_io import encode_episode
    from goinav_sim.files import write_atomic

    recipe = recipe or tiny_recipe()
    root = Path(root)
    specs = episode_specs(recipe)
    for spec in specs:
        write_atomic(root / spec.file, encode_episode(synthetic_episode(spec), **asdict(recipe.format)))
    write_manifest_and_card(root, recipe, specs)
    return root


def make_tiny_dataset(root: str | Path, workers: int = 1, **kw) -> Path:
    from goinav_data.generate import generate

    generate(tiny_recipe(**kw), root, workers=workers, progress=False)
    return Path(root)


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    """A synthetic (unsimulated) tiny dataset root shared by the session (read-only)."""
    return make_synthetic_dataset(tmp_path_factory.mktemp("synthetic") / "goinav-synthetic")


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A generated tiny dataset root shared by the session (treat it as read-only)."""
    return make_tiny_dataset(tmp_path_factory.mktemp("tiny") / "goinav-tiny")


TINY_ENCODER = "pixelpool-384"  # DINOv2's token shape (256, 384), no weights


@pytest.fixture(scope="session")
def tiny_feature_cache(tiny_dataset, tmp_path_factory) -> Path:  # noqa: F811
    """The cache root holding a ``TINY_ENCODER`` feature cache of ``tiny_dataset``, built once per
    session beside the read-only dataset (pass it as ``cache_root``; treat it as read-only)."""
    from goinav_data.cache import build_feature_cache

    root = tmp_path_factory.mktemp("features")
    build_feature_cache(tiny_dataset, TINY_ENCODER, cache_root=root)
    return root


def rehash_manifest(root: Path, rel: str) -> None:
    """Update a root's manifest for a changed file, as a careful forger would (only the CRCs can catch
    the change then)."""
    import hashlib
    import json

    from goinav_data.manifest import dataset_sha256

    m = json.loads((root / "dataset.json").read_text())
    for f in m["files"]:
        if f["path"] == rel:
            data = (root / rel).read_bytes()
            f["sha256"], f["bytes"] = hashlib.sha256(data).hexdigest(), len(data)
    m["dataset_sha256"] = dataset_sha256([(f["path"], f["sha256"]) for f in m["files"]])
    (root / "dataset.json").write_text(json.dumps(m))


def make_val_dataset(root: Path, features: bool = True) -> Path:
    """The tiny recipe with every source also in a two-layout val split, episodes of 9 steps (so
    Table 22's eight-step windows exist), synthetic pixels; plus (``features``) a feature cache of its
    training views."""
    from dataclasses import asdict

    from goinav_data.cache import build_feature_cache
    from goinav_data.episodes import episode_specs
    from goinav_data.manifest import write_manifest_and_card
    from goinav_data.mcap_io import encode_episode
    from goinav_data.recipe import parse_recipe
    from goinav_sim.files import write_atomic

    d = tiny_recipe_dict(max_blocks=9)
    d["splits"]["val"] = {"start": 80, "stop": 82}
    for s in d["source"]:
        s["splits"], s["policies"] = ["train", "val"], ["shortest"]
    recipe = parse_recipe(d, origin="<diagnose test>")
    specs = episode_specs(recipe)
    for spec in specs:
        write_atomic(
            root / spec.file, encode_episode(synthetic_episode(spec, n_steps=9), **asdict(recipe.format))
        )
    write_manifest_and_card(root, recipe, specs)
    if features:
        build_feature_cache(root, TINY_ENCODER, cache_root=root.parent / "features")
    return root


# --- a tiny world model and observation for planning tests (adapter, CEM, precision, targets) ---------
def tiny_planning_model(overrides=(), ablation: str | None = None):
    """The tiny preset's world model (``ablation`` and ``overrides`` applied), in eval mode, seeded,
    with its zero-initialised parameters filled: AdaLN-Zero and zero gates would make the predictor
    ignore actions and the aux head read nothing."""
    import torch

    from geomamba.config import preset
    from geomamba.world_model import build_model

    torch.manual_seed(0)
    wm = build_model(preset("tiny", list(overrides), ablation=ablation))
    with torch.no_grad():
        g = torch.Generator().manual_seed(1)
        for prm in wm.parameters():
            if prm.abs().sum() == 0:
                prm.copy_(torch.randn(prm.shape, generator=g) * 0.05)
    return wm.eval()


def planning_observation():
    """(observation with pre-encoded view tokens, a local prior and the goal's tokens; a job with an
    empty map): what ``WorldModelPlanning`` reads, without a simulator."""
    import numpy as np

    rng = np.random.default_rng(0)
    prior = rng.standard_normal((1024, 5)).astype(np.float32)
    prior[:, 3:] = prior[:, 3:] > 0
    obs = {"rgb": rng.standard_normal((256, 384)).astype(np.float32), "prior": prior,
           "goal_rgb": rng.standard_normal((256, 384)).astype(np.float32)}  # fmt: skip
    return obs, {"goal_x": 0.5, "goal_z": -0.5, "map_boxes": []}
