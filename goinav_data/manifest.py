"""``dataset.json`` (the manifest) and ``README.md`` (the dataset card) of a dataset root (docs/contracts.md).

The manifest lists every file of the root except itself and the card (which are derived from it):
relative path, sha256 and size, sorted by path. ``dataset_sha256`` is the sha256 of the UTF-8 text
``"".join(f"{path}\\t{sha256}\\n" for path, sha256 in sorted(files))``, so two roots with the same
data have the same identity whatever their manifest's generator fields say.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any

import polars as pl

from goinav_data.episodes import EpisodeSpec
from goinav_data.mcap_io import FORMAT_VERSION
from goinav_data.recipe import Recipe
from goinav_sim.files import sha256_file, write_atomic

MANIFEST = "dataset.json"
CARD = "README.md"
SUITE = "suite.parquet"
STATE_FILE = ".goinav-generate.json"
"""Written by ``goinav generate`` when it starts; ``--resume`` refuses a directory made from another
recipe, and the manifest lists the invocations it records (``generation_runs``)."""
PAPER_UNIQUE_TRANSITIONS = 11048  # paper Table 8 / docs/facts.md


def scene_version_of(manifest: dict[str, Any]) -> int:
    """The look of the room a dataset was rendered in (``scene_version``; absent in datasets made before
    scene versions existed, which are all scene 1). ValueError for a value this goinav does not know."""
    from goinav_sim.scene import SCENE_VERSIONS

    v = manifest.get("scene_version", 1)
    if isinstance(v, bool) or v not in SCENE_VERSIONS:
        raise ValueError(f"scene_version {v!r} is not a known scene version {SCENE_VERSIONS}")
    return int(v)


def dataset_sha256(files: list[tuple[str, str]]) -> str:
    """The dataset identity from (relative path, sha256) pairs (see the module docstring)."""
    text = "".join(f"{p}\t{s}\n" for p, s in sorted(files))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def generator_version() -> str:
    try:
        from importlib.metadata import version

        return f"goinav {version('goinav')}"
    except Exception:  # not installed (a source checkout on sys.path)
        return "goinav (unknown version)"


def git_commit() -> str | None:
    """HEAD of the checkout this module lives in (None outside git); '+dirty' if it has local changes.

    ``GOINAV_GIT_COMMIT`` overrides it for a source tree exported without ``.git`` (``git archive``).
    """
    import os

    if os.environ.get("GOINAV_GIT_COMMIT"):
        return os.environ["GOINAV_GIT_COMMIT"]
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10
        )
        if head.returncode != 0:
            return None
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
        )
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


WRITER_LIBRARIES = ("polars", "pyarrow", "mcap", "protobuf", "numpy", "sapien", "pillow")
"""Libraries whose version the dataset's bytes depend on: every Parquet file carries its writer's
version (``created_by``), the MCAP files their encoder's output, the frames the renderer's."""


def writer_versions() -> dict[str, str | None]:
    """The installed version of each of :data:`WRITER_LIBRARIES` (None if absent)."""
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for name in WRITER_LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def renderer() -> str | None:
    """The Vulkan device SAPIEN renders with, e.g. 'llvmpipe (LLVM 15.0.6, 256 bits)' (software
    rendering: its vector width follows the CPU), and Mesa's version where ``vulkaninfo`` reports it;
    None when no renderer can be asked."""
    try:
        import sapien

        first = sapien.render.get_device_summary().strip().splitlines()[0]
    except Exception:  # no Vulkan device here: the manifest says so rather than failing the run
        return None
    device = first.removeprefix("GPU:").strip()
    try:
        out = subprocess.run(["vulkaninfo", "--summary"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return device
    driver = next((ln.split("=", 1)[1].strip() for ln in out.splitlines() if "driverInfo" in ln), None)
    return f"{device}, {driver}" if driver else device


def counts(tables: dict[str, pl.DataFrame], suite: pl.DataFrame) -> dict[str, Any]:
    """Counts for the manifest and the card, all sorted dicts."""
    ep, steps, views = tables["episodes"], tables["steps"], tables["views"]

    def tally(df: pl.DataFrame, col: str) -> dict[str, int]:
        return dict(sorted(Counter(df[col].to_list()).items()))

    transitions = int(ep["n_steps"].sum())
    return {
        "episodes": ep.height,
        "episodes_by_split": tally(ep, "split"),
        "episodes_by_family": tally(ep, "family"),
        "episodes_by_policy": tally(ep, "policy"),
        "frames": steps.height,
        "unique_transitions": transitions,
        "unique_transitions_by_split": {
            s: int(ep.filter(pl.col("split") == s)["n_steps"].sum()) for s in sorted(set(ep["split"]))
        },
        "paper_unique_transitions": PAPER_UNIQUE_TRANSITIONS,
        "views": views.height,
        "views_by_split": tally(views, "split"),
        "views_by_condition": tally(views, "condition"),
        "aligned_set_by_split": tally(views.filter(pl.col("aligned_set")), "split"),
        "mixes": {
            f"{m}/{s}": n
            for (m, s), n in sorted(
                Counter(zip(tables["mixes"]["mix"], tables["mixes"]["split"], strict=True)).items()
            )
        },
        "suite_jobs": suite.height,
        "suite_by_group": tally(suite, "group"),
    }


def list_files(root: Path) -> list[dict[str, Any]]:
    """Every regular file under ``root`` except the manifest, the card and hidden files, sorted."""
    out = []
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel in (MANIFEST, CARD) or any(part.startswith(".") for part in Path(rel).parts):
            continue
        if p.is_file():
            out.append({"path": rel, "sha256": sha256_file(p), "bytes": p.stat().st_size})
    return out


def write_manifest_and_card(root: str | Path, recipe: Recipe, specs: list[EpisodeSpec]) -> str:
    """Build the indexes and the suite, then write dataset.json and README.md; returns dataset_sha256."""
    from goinav_data.index import INDEX_FILES, build_indexes, write_indexes
    from goinav_data.suite import write_suite

    root = Path(root)
    tables = build_indexes(root, recipe, specs)
    write_indexes(root, tables)
    suite = write_suite(recipe, root / SUITE)
    files = list_files(root)
    ds = dataset_sha256([(f["path"], f["sha256"]) for f in files])
    manifest = {
        "name": recipe.name,
        "format_version": FORMAT_VERSION,
        # what else the bytes depend on, to tell why two roots of one recipe differ (docs/contracts.md)
        "generator": {
            "version": generator_version(),
            "git_commit": git_commit(),
            "libraries": writer_versions(),
            "renderer": renderer(),
        },
        "generation_runs": _runs(root),
        "license": recipe.license,
        "scene_version": recipe.scene_version,
        "recipe": recipe.to_dict(),
        "recipe_sha256": recipe.sha256(),
        "seeds": {
            "recipe_seed": recipe.seed,
            "mix_shuffle_seed": recipe.mix.shuffle_seed,
            "derivation": "episode seed and view corruption seed = sha256('goinav:{recipe_seed}:{kind}:{id}')[:4] "
            "little-endian & 0x7fffffff, kind 'episode' (id = episode_id) or 'corruption' (id = view_id)",
        },
        "counts": counts(tables, suite),
        "indexes": {"suite": SUITE, **dict(sorted(INDEX_FILES.items()))},
        "files": files,
        "bytes_total": sum(f["bytes"] for f in files),
        "dataset_sha256": ds,
        "dataset_sha256_method": "sha256 of ''.join(f'{path}\\t{sha256}\\n' for path, sha256 in sorted(files))",
    }
    write_atomic(root / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
    write_atomic(root / CARD, card(manifest).encode())
    return ds


def _runs(root: Path) -> list:
    """The invocations recorded by ``goinav generate`` (commit and missing episodes of each)."""
    try:
        return list(json.loads((root / STATE_FILE).read_text()).get("runs", []))
    except (OSError, json.JSONDecodeError, AttributeError):
        return []


def card(m: dict[str, Any]) -> str:
    """The dataset card (README.md) from the manifest."""
    c = m["counts"]

    def table(d: dict[str, int], head: str) -> str:
        return f"| {head} | count |\n|---|---|\n" + "".join(f"| {k} | {v} |\n" for k, v in d.items())

    return f"""# {m["name"]}

{m["recipe"]["description"]}

- format version {m["format_version"]}, generated by {m["generator"]["version"]} (commit {m["generator"]["git_commit"]}), scene version {scene_version_of(m)} (docs/scene.md)
- written with {", ".join(f"{k} {v}" for k, v in (m["generator"].get("libraries") or {}).items()) or "unrecorded libraries"}; rendered by {m["generator"].get("renderer") or "an unrecorded renderer"}
- generation runs (commit, episodes missing at its start): {", ".join(f"{r.get('git_commit')} ({r.get('episodes_missing')})" for r in m.get("generation_runs", [])) or "unknown"}
- dataset_sha256 `{m["dataset_sha256"]}` (check with `goinav validate -d <this directory>`)
- license: {m["license"]}
- {c["episodes"]} physical episodes, {c["unique_transitions"]} unique transitions (the paper reports {c["paper_unique_transitions"]}), {c["frames"]} frames, {c["views"]} views, {c["suite_jobs"]} evaluation jobs, {m["bytes_total"]:,} bytes

## What is in here

- `episodes/<family>/<episode_id>.mcap`: one physical episode per file (MCAP, Foxglove well-known schemas:
  `/camera/rgb`, `/goal/rgb`, `/agent/pose`, `/tf`, `/action`, `/prior/map`, `/prior/local/<map variant>`;
  simulated clock, 0.4 s per action block). Open one in Foxglove to look at it.
- `episodes.parquet`, `steps.parquet`, `priors.parquet`, `views.parquet`, `mixes.parquet`: the indexes
  (see `goinav_data/index.py`); `suite.parquet`: the evaluation jobs (docs/contracts.md); `dataset.json`: the manifest.
- Frames are stored clean; a view's visual corruption is applied at load time from its `corruption_seed`
  (`goinav_sim.corruptions.sample_corruption(noise, corruption_seed, layout_id)`, frame index = step).

## How to load

With goinav installed, `goinav_data.dataset.ClipDataset(root, split="train", clip_len=4, mix="aligned")` gives
training clips (RGB with the view's corruption applied, actions, priors, positions). Without it, the files
are plain Parquet and MCAP:

```python
import polars as pl
root = "{m["name"]}"
views = pl.read_parquet(f"{{root}}/views.parquet").filter(pl.col("split") == "train")
steps = pl.read_parquet(f"{{root}}/steps.parquet")
v = views.row(0, named=True)
frames = steps.filter(pl.col("episode_id") == v["episode_id"]).sort("step")
with open(f"{{root}}/{{v['file']}}", "rb") as f:       # raw rgb8 frames at stored offsets
    import numpy as np
    k = frames.row(0, named=True)
    f.seek(k["rgb_offset"]); rgb = np.frombuffer(f.read(k["rgb_length"]), np.uint8).reshape(256, 256, 3)
```

## Counts

{table(c["episodes_by_split"], "split (episodes)")}
{table(c["episodes_by_family"], "family (episodes)")}
{table(c["episodes_by_policy"], "policy (episodes)")}
{table(c["views_by_split"], "split (views)")}
{table(c["views_by_condition"], "condition (views)")}
{table(c["suite_by_group"], "suite group (jobs)")}
## How to cite

Cite the paper that defines GOI-NAV and GeoMamba-WM, *Geometry-Conditioned Latent World Models with Recurrent
Adaptation in Dynamic Environments* (training data: appendix A.1.5; evaluation composition: A.1.6), and this
dataset by its name, format version and dataset_sha256.
"""
