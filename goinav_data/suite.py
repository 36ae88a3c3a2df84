"""The evaluation suite: the benchmark's jobs as ``suite.parquet`` (paper A.1.6; docs/contracts.md,
section "The job").

The suite is a pure function of the recipe's ``[suite]`` table and the simulator's job builder
(``goinav_sim.jobs.make_job``); nothing is simulated. Composition for goinav-v1 (218 jobs over the 30
test layouts):

- aligned: 10 layouts per aligned variant; test layout position p (0-based within the split) gets
  variant ``p % 3``, replica r of variant v sits at position ``v + 3 r``;
- inconsistent: condition number c (in ``inconsistent_conditions()`` order) on positions
  ``(L c + r) mod n`` for r < L (L = layouts per condition, n = layouts in the split): L distinct layouts
  per condition, and the conditions spread evenly over the layouts (each carries 6 or 7 of the 188).

Rows are ordered aligned first (variant, then layout), then by condition order and layout; the bytes
of the written file depend on nothing but the recipe and the simulator version.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import polars as pl

from goinav_data.recipe import Recipe, SuiteSpec
from goinav_sim.condition import Condition, aligned_variants
from goinav_sim.files import atomic_path

BOX_STRUCT = pl.Struct(
    {
        "kind": pl.String,
        "cx": pl.Float64,
        "cz": pl.Float64,
        "size_x": pl.Float64,
        "size_z": pl.Float64,
        "height": pl.Float64,
    }
)
"""Polars type of one box (docs/contracts.md: kind, cx, cz, size_x, size_z, height)."""

SUITE_SCHEMA: dict[str, pl.DataType] = {
    "job_id": pl.String,
    "condition": pl.String,
    "group": pl.String,
    "aligned_variant": pl.String,
    "geometry": pl.String,
    "deformable": pl.Boolean,
    "noise": pl.String,
    "layout_id": pl.Int64,
    "start_x": pl.Float64,
    "start_z": pl.Float64,
    "goal_x": pl.Float64,
    "goal_z": pl.Float64,
    "physical_boxes": pl.List(BOX_STRUCT),
    "map_boxes": pl.List(BOX_STRUCT),
    "max_blocks": pl.Int64,
    "success_radius": pl.Float64,
}
"""Columns of ``suite.parquet``: job columns of docs/contracts.md plus ``condition`` (the condition's name)."""


def suite_assignment(recipe: Recipe) -> list[tuple[int, Condition]]:
    """The (layout_id, condition) pairs of the suite, in file order (see the module docstring)."""
    return assignment_on_layouts(recipe.suite, recipe.splits[recipe.suite.split].layouts)


def assignment_on_layouts(spec: SuiteSpec, layouts: Sequence[int]) -> list[tuple[int, Condition]]:
    """The suite's (layout_id, condition) pairs on ``layouts``: the rule of the module docstring with
    n = len(layouts). A position the rule reaches twice modulo n is taken once, so a split with fewer
    layouts than asked gives fewer jobs (the ten validation layouts: every aligned variant on all ten,
    as 3 and 10 are coprime)."""
    layouts = list(layouts)
    n = len(layouts)
    pairs: list[tuple[int, Condition]] = []
    variants = aligned_variants()
    for v, variant in enumerate(variants):
        positions = sorted({(v + len(variants) * r) % n for r in range(spec.aligned_layouts_per_variant)})
        pairs += [(layouts[p], Condition(aligned_variant=variant)) for p in positions]
    per = spec.layouts_per_condition
    for c, cond in enumerate(spec.inconsistent()):
        positions = sorted({(per * c + r) % n for r in range(per)})
        pairs += [(layouts[p], cond) for p in positions]
    return pairs


def _box(b: dict[str, Any]) -> dict[str, Any]:
    return {
        "kind": str(b["kind"]),
        "cx": float(b["cx"]),
        "cz": float(b["cz"]),
        "size_x": float(b["size_x"]),
        "size_z": float(b["size_z"]),
        "height": float(b["height"]),
    }


def scene_columns(job: dict[str, Any]) -> dict:
    """A job's scene as typed columns: start, goal and both box lists (docs/contracts.md, "The job")."""
    return {
        "start_x": float(job["start_x"]),
        "start_z": float(job["start_z"]),
        "goal_x": float(job["goal_x"]),
        "goal_z": float(job["goal_z"]),
        "physical_boxes": [_box(b) for b in job["physical_boxes"]],
        "map_boxes": [_box(b) for b in job["map_boxes"]],
    }


def job_row(
    job: dict[str, Any], condition: Condition, jid: str, max_blocks: int, success_radius: float
) -> dict:
    """One suite row from a ``make_job`` dict (only the contract's columns, typed)."""
    return {
        "job_id": jid,
        "condition": condition.name,
        "group": condition.group,
        "aligned_variant": condition.aligned_variant,
        "geometry": condition.geometry,
        "deformable": bool(condition.deformable),
        "noise": condition.noise,
        "layout_id": int(job["layout_id"]),
        **scene_columns(job),
        "max_blocks": int(max_blocks),
        "success_radius": float(success_radius),
    }


def build_suite(recipe: Recipe) -> pl.DataFrame:
    """The recipe's evaluation jobs as a DataFrame with :data:`SUITE_SCHEMA` (no simulation)."""
    return jobs_on_layouts(recipe.suite, recipe.splits[recipe.suite.split].layouts)


def jobs_on_layouts(spec: SuiteSpec, layouts: Sequence[int]) -> pl.DataFrame:
    """The jobs of :func:`assignment_on_layouts` as a DataFrame with :data:`SUITE_SCHEMA`: the suite
    itself on the suite split's layouts, its mirror on the validation layouts (``goinav eval --jobs
    val-suite``; docs/evaluation.md, "Validation jobs")."""
    from goinav_sim.jobs import make_job, validate_job

    rows = []
    for layout_id, cond in assignment_on_layouts(spec, layouts):
        job = make_job(layout_id, cond)
        row = job_row(job, cond, job["job_id"], spec.max_blocks, spec.success_radius)
        validate_job({**job, **row})
        rows.append(row)
    df = pl.DataFrame(rows, schema=SUITE_SCHEMA, orient="row")
    if df["job_id"].n_unique() != df.height:
        raise ValueError("suite job ids are not unique")
    return df


def write_parquet_atomic(df: pl.DataFrame, path: str | Path) -> Path:
    """Write ``df`` to ``path`` through a temporary file and a rename (a kill leaves no half file)."""
    path = Path(path)
    with atomic_path(path) as tmp:
        # Fixed compression and no statistics that depend on anything but the data keep the bytes stable.
        df.write_parquet(tmp, compression="zstd", compression_level=3, statistics=True)
    return path


def write_suite(recipe: Recipe, path: str | Path) -> pl.DataFrame:
    """Build the suite and write it to ``path`` (Parquet, docs/contracts.md); returns the frame."""
    df = build_suite(recipe)
    write_parquet_atomic(df, path)
    return df


def read_suite(path: str | Path) -> pl.DataFrame:
    """Read a suite file and check it has the suite columns with the suite types."""
    df = pl.read_parquet(path)
    for name, dtype in SUITE_SCHEMA.items():
        if name not in df.columns:
            raise ValueError(f"{path}: suite column {name!r} missing")
        if df.schema[name] != dtype:
            raise ValueError(f"{path}: suite column {name!r} has type {df.schema[name]}, expected {dtype}")
    return df
