"""The work list (A.1.5), views and mixes (A.2.4), and `goinav generate`: atomic, resumable, deterministic."""
# ruff: noqa: F811  (pytest fixtures imported from tests.data_factories are named as parameters)

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from goinav_data.episodes import POLICY_KIND, aligned_set, episode_specs, mix_rows, view_specs
from goinav_data.generate import GenerateError, generate
from goinav_data.index import read_index
from goinav_data.recipe import load_recipe
from goinav_data.validate import validate
from goinav_sim.condition import inconsistent_conditions
from tests.data_factories import synthetic_dataset, tiny_dataset, tiny_recipe  # noqa: F401  (fixtures)

ROOT = Path(__file__).resolve().parents[1]
V1 = load_recipe(ROOT / "datasets" / "goinav-v1.toml")
MINI = load_recipe(ROOT / "datasets" / "goinav-mini.toml")
GOINAV = [sys.executable, "-c", "from goinav_cli import app; app()"]


# ------------------------------------------------------------------------------------ work list


def test_v1_work_list_is_the_papers():
    eps = episode_specs(V1)
    fam = Counter(e.family for e in eps)
    assert fam["aligned-rigid"] == 450  # five policies on 90 layouts
    assert all(fam[f] == 270 for f in fam if f != "aligned-rigid") and len(fam) == 8
    assert len(eps) == 450 + 7 * 270
    assert {e.split for e in eps} == {"train", "val"}
    assert not {e.layout_id for e in eps} & set(V1.splits["test"].layouts)
    assert len({e.episode_id for e in eps}) == len(eps) and len({e.file for e in eps}) == len(eps)
    # each variation source: one detour, one noisy detour, one probe per layout; deformable probes rotate
    for f in fam:
        if f == "aligned-rigid":
            continue
        per_layout = Counter((e.layout_id, POLICY_KIND[e.policy]) for e in eps if e.family == f)
        assert set(per_layout.values()) == {1} and len(per_layout) == 270
        probes = Counter(e.policy for e in eps if e.family == f and POLICY_KIND[e.policy] == "probe")
        assert probes == (
            {"probe": 30, "probe_left": 30, "probe_right": 30} if f.endswith("deformable") else {"probe": 90}
        )
        sides = Counter(e.policy for e in eps if e.family == f and POLICY_KIND[e.policy] == "detour")
        assert sides == {"shortest": 45, "alternate": 45}
    for e in eps:
        assert e.job_condition == V1.source(e.family).job and e.map_variants[0] == e.base_variant


def test_work_list_is_deterministic_and_seeds_are_distinct():
    a, b = episode_specs(V1), episode_specs(load_recipe(ROOT / "datasets" / "goinav-v1.toml"))
    assert a == b
    assert len({e.seed for e in a}) == len(a)


def test_aligned_set_is_450_views_split_400_50_and_balanced():
    eps = episode_specs(V1)
    chosen = aligned_set(V1, eps)
    assert len(chosen) == 450
    assert Counter(e.split for e, _ in chosen) == {"train": 400, "val": 50}
    assert Counter(c.aligned_variant for _, c in chosen) == {
        "canonical": 150,
        "matched_shuffled_barrier": 150,
        "matched_static_obstacle": 150,
    }
    assert len({e.episode_id for e, _ in chosen}) == 450  # no episode twice
    fam = {"canonical": "aligned-rigid", "matched_shuffled_barrier": "shuffled_barrier-rigid"}
    for e, c in chosen:
        assert e.family == fam.get(c.aligned_variant, "static_obstacle-rigid")


def test_views_keep_their_layouts_split_and_cover_every_condition():
    eps = episode_specs(V1)
    views = view_specs(V1, eps)
    split = {e.episode_id: e.split for e in eps}
    assert all(v.split == split[v.episode_id] for v in views)
    conds = Counter(v.condition for v in views if not v.aligned_set)
    assert set(conds) == {c.name for c in inconsistent_conditions()}
    assert conds["gaussian"] == 450 and conds["shuffled_physical_barrier+deformable+occlusion"] == 270
    by = {v.view_id: v for v in views}
    v = by["aligned-rigid-L0003-probe:phantom_static_obstacle+occlusion"]
    assert v.map_variant == "phantom_static_obstacle" and v.family == "aligned-rigid"
    assert len({v.corruption_seed for v in views}) > 0.99 * len(views)


def test_mixes_follow_a24():
    eps = episode_specs(V1)
    views = view_specs(V1, eps)
    rows = pl.DataFrame(mix_rows(V1, views))
    assert rows.equals(pl.DataFrame(mix_rows(V1, views)))  # deterministic
    al = rows.filter((pl.col("mix") == "aligned") & (pl.col("split") == "train"))
    assert al.height == 400
    w = al.group_by("condition").agg(pl.col("weight").sum())
    assert np.allclose(w["weight"].to_numpy(), 1 / 3)  # uniform over the three aligned conditions
    var = rows.filter((pl.col("mix") == "variational-90-10") & (pl.col("split") == "train")).sort("position")
    aligned = var["condition"].str.starts_with("aligned-")
    assert aligned.sum() == 0.9 * var.height  # exactly 90 % aligned
    inc = Counter(var.filter(~aligned)["condition"].to_list())
    assert len(inc) == 47 and set(inc.values()) == {
        10
    }  # benchmark-matched: the suite weights conditions equally
    vp = {v.view_id: v.policy for v in views}
    pol = Counter(vp[x] for x in var.filter(pl.col("condition") == "surprise_static_obstacle")["view_id"])
    assert max(pol.values()) - min(pol.values()) <= 1  # controllers round-robin
    assert not var["condition"].to_list()[:50] == sorted(var["condition"].to_list()[:50])  # shuffled
    assert set(var["view_id"]) <= {v.view_id for v in views if v.split == "train"}


# ------------------------------------------------------------------------------------ generation


def test_tiny_dataset_is_valid_and_matches_the_simulator(tiny_dataset):
    root = tiny_dataset
    assert validate(root) == []
    ep = read_index(root, "episodes")
    steps = read_index(root, "steps")
    assert ep.height == 3 and (ep["n_steps"] <= 3).all() and (ep["n_steps"] >= 1).all()
    assert steps.height == int(ep["n_frames"].sum())
    from goinav_data.mcap_io import read_episode
    from goinav_sim.jobs import make_job
    from goinav_sim.prior import PriorQuery

    row = ep.filter(pl.col("family") == "aligned-rigid").row(0, named=True)
    data = read_episode(root / row["file"])
    assert data.meta["job"] == make_job(row["layout_id"], "aligned-canonical")
    for variant, q in data.local_priors.items():
        boxes = make_job(row["layout_id"], variant)["map_boxes"]
        assert np.array_equal(q, PriorQuery.from_boxes(boxes).query_many(data.positions)), variant
    assert data.positions[0].tolist() == [row["start_x"], row["start_z"]] or np.allclose(
        data.positions[0], [row["start_x"], row["start_z"]], atol=0.01
    )
    manifest = json.loads((root / "dataset.json").read_text())
    assert manifest["counts"]["unique_transitions"] == int(ep["n_steps"].sum())
    assert "dataset_sha256" in (root / "README.md").read_text()
    # what else the bytes depend on (docs/contracts.md, "Dataset root"): the writer libraries' versions
    # as installed, and the renderer SAPIEN reports (the tiny dataset was rendered, so there is one)
    from importlib.metadata import version

    import pyarrow.parquet as pq

    from goinav_data.manifest import WRITER_LIBRARIES

    gen = manifest["generator"]
    assert sorted(gen["libraries"]) == sorted(WRITER_LIBRARIES)
    assert gen["libraries"]["polars"] == version("polars") == pl.__version__
    assert f"version {pl.__version__}" in pq.ParquetFile(root / "suite.parquet").metadata.created_by
    assert isinstance(gen["renderer"], str) and gen["renderer"]
    assert f"polars {pl.__version__}" in (root / "README.md").read_text()


def test_interrupted_then_resumed_gives_the_same_bytes(tiny_dataset, tmp_path):
    """A run stopped after one episode (plus a stale temporary file) and resumed equals a fresh run."""
    out = tmp_path / "d"
    r = generate(tiny_recipe(), out, workers=1, progress=False, limit=1)
    assert r.dataset_sha256 == "" and not (out / "dataset.json").exists()
    assert len(list(out.rglob("*.mcap"))) == 1
    (out / "episodes" / "aligned-rigid" / ".junk.mcap.123.tmp").write_bytes(b"half")
    with pytest.raises(GenerateError, match="--resume"):
        generate(tiny_recipe(), out, workers=1, progress=False)
    r = generate(tiny_recipe(), out, workers=1, progress=False, resume=True)
    assert r.episodes_run == 2
    fresh = json.loads((tiny_dataset / "dataset.json").read_text())
    assert r.dataset_sha256 == fresh["dataset_sha256"]
    assert not list(out.rglob("*.tmp"))
    # resuming a complete root does no work and changes nothing
    again = generate(tiny_recipe(), out, workers=1, progress=False, resume=True)
    assert again.episodes_run == 0 and again.dataset_sha256 == r.dataset_sha256


def test_refuses_to_mix_recipes(tmp_path):
    out = tmp_path / "d"
    generate(tiny_recipe(), out, workers=1, progress=False, limit=0)
    with pytest.raises(GenerateError, match="another recipe"):
        generate(tiny_recipe(max_blocks=2), out, workers=1, progress=False, resume=True)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x").write_text("x")
    with pytest.raises(GenerateError, match="not made by goinav"):
        generate(tiny_recipe(), tmp_path / "other", workers=1, progress=False, resume=True)


def test_synthetic_factory_is_valid(synthetic_dataset):
    assert validate(synthetic_dataset) == []
    views = read_index(synthetic_dataset, "views")
    assert views.filter(pl.col("aligned_set")).height == 1


def _write_recipe(tmp_path: Path, recipe_dict: dict) -> Path:
    import tomllib  # noqa: F401  (the dict below is TOML-representable)

    def toml_value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list):
            return "[" + ", ".join(toml_value(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
        return str(v)

    lines = []
    for k, v in recipe_dict.items():
        if k == "source":
            continue
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {toml_value(vv)}" for kk, vv in v.items()]
        else:
            lines.insert(0, f"{k} = {toml_value(v)}")
    for s in recipe_dict["source"]:
        lines.append("[[source]]")
        lines += [f"{kk} = {toml_value(vv)}" for kk, vv in s.items()]
    path = tmp_path / "recipe.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.slow
def test_two_workers_via_the_cli_give_the_same_bytes(tiny_dataset, tmp_path):
    from tests.data_factories import tiny_recipe_dict

    recipe = _write_recipe(tmp_path, tiny_recipe_dict())
    out = tmp_path / "d2"
    subprocess.run([*GOINAV, "generate", "--recipe", str(recipe), "--out", str(out), "--workers", "2", "--no-progress"],
                   check=True, cwd=ROOT, timeout=900)  # fmt: skip
    a = json.loads((out / "dataset.json").read_text())["dataset_sha256"]
    assert a == json.loads((tiny_dataset / "dataset.json").read_text())["dataset_sha256"]


@pytest.mark.slow
def test_mini_one_worker_equals_two_workers_killed_and_resumed(tmp_path):
    """Issue 3 "Done when": the mini recipe, 1 worker vs 2 workers killed midway and resumed."""
    recipe = str(ROOT / "datasets" / "goinav-mini.toml")
    one, two = tmp_path / "one", tmp_path / "two"
    subprocess.run(
        [*GOINAV, "generate", "-r", recipe, "-o", str(one), "--no-progress"],
        check=True,
        cwd=ROOT,
        timeout=1800,
    )
    proc = subprocess.Popen([*GOINAV, "generate", "-r", recipe, "-o", str(two), "-w", "2", "--no-progress"], cwd=ROOT,
                            start_new_session=True)  # fmt: skip
    n_total = len(episode_specs(MINI))
    deadline = time.time() + 1200
    while time.time() < deadline and len(list(two.rglob("*.mcap"))) < n_total // 2:
        time.sleep(1.0)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its workers, mid-run
    proc.wait()
    done = len(list(two.rglob("*.mcap")))
    assert 0 < done < n_total and not (two / "dataset.json").exists()
    subprocess.run([*GOINAV, "generate", "-r", recipe, "-o", str(two), "-w", "2", "--resume", "--no-progress"],
                   check=True, cwd=ROOT, timeout=1800)  # fmt: skip
    sha = [json.loads((d / "dataset.json").read_text())["dataset_sha256"] for d in (one, two)]
    assert sha[0] == sha[1]
    assert validate(two) == []


@pytest.mark.slow
def test_ray_executor_gives_the_same_bytes(tiny_dataset, tmp_path):
    pytest.importorskip("ray")
    r = generate(tiny_recipe(), tmp_path / "r", workers=2, executor="ray", progress=False)
    assert r.dataset_sha256 == json.loads((tiny_dataset / "dataset.json").read_text())["dataset_sha256"]


def test_unknown_executor_is_a_clear_error(tmp_path):
    with pytest.raises(GenerateError, match="unknown executor"):
        generate(tiny_recipe(), tmp_path / "x", executor="slurm", progress=False)
    shutil.rmtree(tmp_path / "x", ignore_errors=True)
