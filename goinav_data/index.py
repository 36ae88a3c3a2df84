"""The Parquet indexes of a dataset root, built from the episode files themselves.

``episodes`` (one row per physical episode), ``steps`` (per frame: position, action, outcome, pixel
byte range), ``priors`` (per episode, map variant and frame: the local query's byte range),
``views`` (per training sample: episode under a condition) and ``mixes`` (the A.2.4 condition
mixes). A clip needs only these tables and ``pread`` calls. Every table is sorted by its key, so the
bytes are a function of the recipe alone.

Every column of every table: docs/data.md, section "Parquet indexes".
"""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl

from goinav_data.episodes import EpisodeSpec, ViewSpec, mix_rows, view_specs
from goinav_data.mcap_io import EpisodeScan, scan_episode
from goinav_data.recipe import Recipe
from goinav_data.suite import BOX_STRUCT, _box, scene_columns, write_parquet_atomic
from goinav_sim.condition import Condition
from goinav_sim.files import sha256_bytes

INDEX_FILES = {
    "episodes": "episodes.parquet",
    "steps": "steps.parquet",
    "priors": "priors.parquet",
    "views": "views.parquet",
    "mixes": "mixes.parquet",
}


def _episode_row(spec: EpisodeSpec, s: EpisodeScan, sha: str, size: int) -> dict:
    job = s.meta["job"]
    return {
        "episode_id": spec.episode_id,
        "file": spec.file,
        "sha256": sha,
        "bytes": size,
        "layout_id": spec.layout_id,
        "split": spec.split,
        "family": spec.family,
        "policy": spec.policy,
        "slot": spec.slot,
        "seed": spec.seed,
        "job_condition": spec.job_condition,
        "n_steps": s.n_frames - 1,
        "n_frames": s.n_frames,
        "terminated": bool(s.meta["terminated"]),
        "truncated": bool(s.meta["truncated"]),
        "image_encoding": s.image_encoding,
        **scene_columns(job),
        "map_variants": list(spec.map_variants),
        "job_json": json.dumps(job, sort_keys=True),
    }


EPISODE_SCHEMA = {
    "episode_id": pl.String,
    "file": pl.String,
    "sha256": pl.String,
    "bytes": pl.Int64,
    "layout_id": pl.Int64,
    "split": pl.String,
    "family": pl.String,
    "policy": pl.String,
    "slot": pl.Int64,
    "seed": pl.Int64,
    "job_condition": pl.String,
    "n_steps": pl.Int64,
    "n_frames": pl.Int64,
    "terminated": pl.Boolean,
    "truncated": pl.Boolean,
    "image_encoding": pl.String,
    "start_x": pl.Float64,
    "start_z": pl.Float64,
    "goal_x": pl.Float64,
    "goal_z": pl.Float64,
    "physical_boxes": pl.List(BOX_STRUCT),
    "map_boxes": pl.List(BOX_STRUCT),
    "map_variants": pl.List(pl.String),
    "job_json": pl.String,
}


def _steps_frame(eid: str, s: EpisodeScan) -> pl.DataFrame:
    n = s.n_frames
    last = [None]
    return pl.DataFrame(
        {
            "episode_id": [eid] * n,
            "step": list(range(n)),
            "t": [k * 0.4 for k in range(n)],
            "x": s.positions[:, 0],
            "z": s.positions[:, 1],
            "action_x": list(s.actions[:, 0]) + last,
            "action_z": list(s.actions[:, 1]) + last,
            "collided": list(s.collided) + last,
            "clipped": list(s.clipped) + last,
            "rgb_offset": s.rgb_offsets,
            "rgb_length": s.rgb_lengths,
        },
        schema={
            "episode_id": pl.String,
            "step": pl.Int64,
            "t": pl.Float64,
            "x": pl.Float64,
            "z": pl.Float64,
            "action_x": pl.Float64,
            "action_z": pl.Float64,
            "collided": pl.Boolean,
            "clipped": pl.Boolean,
            "rgb_offset": pl.Int64,
            "rgb_length": pl.Int64,
        },
    )


def _priors_frame(eid: str, s: EpisodeScan) -> pl.DataFrame:
    parts = []
    for v in sorted(s.prior_offsets):
        n = len(s.prior_offsets[v])
        parts.append(
            pl.DataFrame(
                {
                    "episode_id": [eid] * n,
                    "map_variant": [v] * n,
                    "step": list(range(n)),
                    "offset": s.prior_offsets[v],
                    "length": s.prior_lengths[v],
                },
                schema={
                    "episode_id": pl.String,
                    "map_variant": pl.String,
                    "step": pl.Int64,
                    "offset": pl.Int64,
                    "length": pl.Int64,
                },
            )
        )
    return pl.concat(parts)


def views_frame(
    views: list[ViewSpec], episodes: pl.DataFrame, maps: dict[tuple[str, str], list]
) -> pl.DataFrame:
    rows = []
    ep = {r["episode_id"]: r for r in episodes.select("episode_id", "n_steps", "file").iter_rows(named=True)}
    for v in views:
        c = Condition.parse(v.condition)
        rows.append(
            {
                "view_id": v.view_id,
                "episode_id": v.episode_id,
                "condition": v.condition,
                "group": c.group,
                "aligned_variant": c.aligned_variant,
                "geometry": c.geometry,
                "deformable": c.deformable,
                "noise": c.noise,
                "factors": c.factors,
                "map_variant": v.map_variant,
                "corruption_seed": v.corruption_seed,
                "layout_id": v.layout_id,
                "split": v.split,
                "family": v.family,
                "policy": v.policy,
                "aligned_set": v.aligned_set,
                "n_steps": ep[v.episode_id]["n_steps"],
                "file": ep[v.episode_id]["file"],
                "map_boxes": [_box(b) for b in maps[(v.episode_id, v.map_variant)]],
            }
        )
    schema = {
        "view_id": pl.String,
        "episode_id": pl.String,
        "condition": pl.String,
        "group": pl.String,
        "aligned_variant": pl.String,
        "geometry": pl.String,
        "deformable": pl.Boolean,
        "noise": pl.String,
        "factors": pl.Int64,
        "map_variant": pl.String,
        "corruption_seed": pl.Int64,
        "layout_id": pl.Int64,
        "split": pl.String,
        "family": pl.String,
        "policy": pl.String,
        "aligned_set": pl.Boolean,
        "n_steps": pl.Int64,
        "file": pl.String,
        "map_boxes": pl.List(BOX_STRUCT),
    }
    return pl.DataFrame(rows, schema=schema, orient="row")


def build_indexes(root: str | Path, recipe: Recipe, specs: list[EpisodeSpec]) -> dict[str, pl.DataFrame]:
    """Scan every episode file under ``root`` and build the five index tables (sorted)."""
    root = Path(root)
    ep_rows, steps, priors = [], [], []
    maps: dict[tuple[str, str], list] = {}
    for spec in sorted(specs, key=lambda s: s.episode_id):
        data = (root / spec.file).read_bytes()
        s = scan_episode(data, spec.file)
        if s.meta.get("episode_id") != spec.episode_id:
            raise ValueError(
                f"{spec.file}: holds episode {s.meta.get('episode_id')!r}, expected {spec.episode_id!r}"
            )
        ep_rows.append(_episode_row(spec, s, sha256_bytes(data), len(data)))
        steps.append(_steps_frame(spec.episode_id, s))
        priors.append(_priors_frame(spec.episode_id, s))
        for v, boxes in s.meta["maps"].items():
            maps[(spec.episode_id, v)] = boxes
    episodes = pl.DataFrame(ep_rows, schema=EPISODE_SCHEMA, orient="row")
    views = view_specs(recipe, specs)
    tables = {
        "episodes": episodes,
        "steps": pl.concat(steps).sort("episode_id", "step"),
        "priors": pl.concat(priors).sort("episode_id", "map_variant", "step"),
        "views": views_frame(views, episodes, maps),
        "mixes": pl.DataFrame(
            mix_rows(recipe, views),
            schema={
                "mix": pl.String,
                "split": pl.String,
                "position": pl.Int64,
                "view_id": pl.String,
                "condition": pl.String,
                "weight": pl.Float64,
            },
            orient="row",
        ).sort("mix", "split", "position"),
    }
    return tables


def write_indexes(root: str | Path, tables: dict[str, pl.DataFrame]) -> list[str]:
    """Write the tables atomically; returns their relative paths."""
    root = Path(root)
    for name, df in tables.items():
        write_parquet_atomic(df, root / INDEX_FILES[name])
    return [INDEX_FILES[n] for n in tables]


def read_index(root: str | Path, name: str) -> pl.DataFrame:
    """One index table of a dataset root (``episodes``, ``steps``, ``priors``, ``views``, ``mixes``)."""
    if name not in INDEX_FILES:
        raise KeyError(f"unknown index {name!r}; choose from {sorted(INDEX_FILES)}")
    return pl.read_parquet(Path(root) / INDEX_FILES[name])
