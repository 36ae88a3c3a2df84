"""The GOI-NAV score: SR, SoftSPL and the barrier crossing rate from stored rollouts (paper A.1.6,
A.1.7, Table 3).

Implements docs/contracts.md, sections "Scoring", "Barrier crossing", "Groups" and "Score JSON":
success within ``success_radius`` ends a rollout, SoftSPL = P * E against the physical-scene geodesic
oracle (:mod:`eval.geodesic`), ``crossed`` for deformable jobs (:mod:`eval.crossing`), per-seed means
over a group's jobs in percent, mean and sample sd over seeds. The contract's decisions for d0 = 0,
an unreachable start and infinite distances (``null`` in JSON) are taken here. :func:`score_directory`
reads and checks every run below a folder before scoring any (format tags, seeds, starts, files
inside the folder, the suite by sha256: contracts.md lists them); :func:`contract_json` is the JSON.

This module imports only numpy, pyarrow and polars (and the numpy-only :mod:`eval.geodesic` and
:mod:`eval.crossing`, and :mod:`eval.rollouts`, pyarrow only), so another lab can score its
rollouts without SAPIEN or torch; a subprocess test keeps it so.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from eval.crossing import rollout_crosses
from eval.geodesic import ROOM_HALF, GeodesicOracle
from eval.rollouts import JOB_FILES, JOB_SOURCES, SCORED_COLUMNS, SIDE_CAR, format_problem

# The condition vocabulary is the simulator's registry, read at call time; importing it loads numpy
# only (no SAPIEN, torch or open3d: tests/test_score.py checks in a fresh process).
from goinav_sim.condition import aligned_variants, all_conditions, geometries, noises
from goinav_sim.files import sha256_file  # stdlib only: the scorer stays numpy, pyarrow and polars

BOX_KINDS = ("rigid", "deformable", "dynamic")

#: The reported groups, in Table 1's order (docs/contracts.md, section "Groups").
GROUPS = ("aligned", "inconsistent", "geometry", "deformation", "noise", "multi_factor")
#: The disjoint composition of A.1.6.
DISJOINT_GROUPS = (
    "aligned",
    "geometry-only",
    "deformation-only",
    "noise-only",
    "two-factor",
    "three-factor",
)
COST_KEYS = (
    "latency_ms_median",
    "latency_ms_p95",
    "gflops_per_action",
    "params_loaded",
    "model_evals_per_action",
    "peak_mem_mb",
)

# Column kinds: "str", "str?" (nullable string), "bool", "int64", "float64", "boxes", "positions".
SUITE_COLUMNS = {
    "job_id": "str",
    "group": "str",
    "aligned_variant": "str?",
    "geometry": "str?",
    "deformable": "bool",
    "noise": "str?",
    "layout_id": "int64",
    "start_x": "float64",
    "start_z": "float64",
    "goal_x": "float64",
    "goal_z": "float64",
    "physical_boxes": "boxes",
    "map_boxes": "boxes",
    "max_blocks": "int64",
    "success_radius": "float64",
}
BOX_FIELDS = {
    "kind": "str",
    "cx": "float64",
    "cz": "float64",
    "size_x": "float64",
    "size_z": "float64",
    "height": "float64",
}
ROLLOUT_COLUMNS = SCORED_COLUMNS  # the columns a rollouts file must have: one definition, eval.rollouts
START_TOLERANCE = 1e-3
"""metres: a rollout's first position must be its job's start to within this (the simulator's float32
pose is about 1e-7 m off)."""
MAX_SEED = 2**63 - 1  # rollouts.parquet stores seeds as int64


class ScoreInputError(Exception):
    """Bad input: ``problems`` holds one line per problem, each naming the file it is about."""

    def __init__(self, problems: Sequence[str]):
        super().__init__("\n".join(problems))
        self.problems = list(problems)


# ----------------------------------------------------------------------------------------- types


def _is_str(t: pa.DataType) -> bool:
    return pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_string_view(t)


def _is_list(t: pa.DataType) -> bool:
    return (
        pa.types.is_list(t)
        or pa.types.is_large_list(t)
        or pa.types.is_fixed_size_list(t)
        or pa.types.is_list_view(t)
        or pa.types.is_large_list_view(t)
    )


def _type_ok(kind: str, t: pa.DataType) -> bool:
    if kind == "str":
        return _is_str(t)
    if kind == "str?":
        return _is_str(t) or pa.types.is_null(t)
    if kind == "bool":
        return pa.types.is_boolean(t)
    if kind == "int64":
        return pa.types.is_int64(t)
    if kind == "float64":
        return pa.types.is_float64(t)
    if kind == "boxes":
        if not _is_list(t) or not pa.types.is_struct(t.value_type):
            return False
        st = t.value_type
        names = {st.field(k).name: st.field(k).type for k in range(st.num_fields)}
        return all(n in names and _type_ok(k, names[n]) for n, k in BOX_FIELDS.items())
    if kind == "positions":
        return _is_list(t) and _is_list(t.value_type) and pa.types.is_float64(t.value_type.value_type)
    raise ValueError(kind)


_KIND_TEXT = {
    "str": "string",
    "str?": "string or null",
    "bool": "bool",
    "int64": "int64",
    "float64": "float64",
    "boxes": "list of struct<kind string, cx, cz, size_x, size_z, height float64>",
    "positions": "list of [x, z] float64",
}


def _check_columns(table: pa.Table, spec: dict[str, str], name: str) -> list[str]:
    problems = []
    for col, kind in spec.items():
        if col not in table.column_names:
            problems.append(f"{name}: missing column {col!r}")
        elif not _type_ok(kind, table.schema.field(col).type):
            problems.append(
                f"{name}: column {col!r} has type {table.schema.field(col).type}, expected {_KIND_TEXT[kind]}"
            )
    return problems


def _read_parquet(path: Path, name: str) -> pa.Table:
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException, ValueError) as exc:
        raise ScoreInputError([f"{name}: not a readable Parquet file ({str(exc).splitlines()[0]})"]) from None
    # Dictionary-encoded top-level columns (pandas/polars categoricals) are their values' type.
    for i, f in enumerate(table.schema):
        if pa.types.is_dictionary(f.type):
            table = table.set_column(i, f.name, table.column(i).cast(f.type.value_type))
    return table


def _examples(items: Sequence, limit: int = 3) -> str:
    shown = ", ".join(str(x) for x in items[:limit])
    return shown + (f" and {len(items) - limit} more" if len(items) > limit else "")


# ----------------------------------------------------------------------------------------- suite


@dataclass
class Suite:
    """The evaluation jobs (docs/contracts.md, section "The job"): scalar columns in ``jobs``, box lists
    beside them."""

    path: Path
    sha256: str
    jobs: pl.DataFrame  # scalar columns plus "condition", "factors" and "row"
    physical_boxes: list[list[dict]]
    map_boxes: list[list[dict]]

    @property
    def job_ids(self) -> list[str]:
        return self.jobs["job_id"].to_list()

    def job(self, row: int) -> dict:
        """Row ``row`` as a job dict (docs/contracts.md)."""
        out = {k: v for k, v in self.jobs.row(row, named=True).items() if k in SUITE_COLUMNS}
        out["physical_boxes"] = self.physical_boxes[row]
        out["map_boxes"] = self.map_boxes[row]
        return out


def condition_name(
    aligned_variant: str | None, geometry: str | None, deformable: bool, noise: str | None
) -> str:
    """A job's condition name, the same rule as ``goinav_sim.condition.Condition.name``.

    Aligned jobs are ``aligned-<variant>``; inconsistent ones join geometry, ``deformable`` and noise
    (in that order, absent factors left out) with ``+``.
    """
    if aligned_variant is not None:
        return f"aligned-{aligned_variant}"
    return "+".join(p for p in (geometry, "deformable" if deformable else None, noise) if p)


def condition_order() -> list[str]:
    """All condition names in report order: the aligned variants, then the inconsistent conditions by
    factor count and name (``goinav_sim.condition.all_conditions``; 3 + 47 = 50 for the built-ins)."""
    return [c.name for c in all_conditions()]


def with_conditions(jobs: pl.DataFrame) -> pl.DataFrame:
    """Add ``condition`` (name) and ``factors`` (active inconsistency axes; 0 for aligned) columns."""
    names = [
        condition_name(a, g, bool(d), n)
        for a, g, d, n in zip(
            jobs["aligned_variant"].to_list(),
            jobs["geometry"].to_list(),
            jobs["deformable"].to_list(),
            jobs["noise"].to_list(),
            strict=True,
        )
    ]
    factors = (
        jobs["geometry"].is_not_null().cast(pl.Int64)
        + jobs["deformable"].cast(pl.Int64)
        + jobs["noise"].is_not_null().cast(pl.Int64)
    )
    return jobs.with_columns(pl.Series("condition", names, dtype=pl.String), factors.alias("factors"))


def group_masks(jobs: pl.DataFrame) -> pl.DataFrame:
    """Boolean membership of each job in the six reported groups (docs/contracts.md, section "Groups", A.1.6).

    ``aligned``; ``inconsistent`` (every non-aligned job); the overlapping marginals over the
    inconsistent jobs: ``geometry`` (a geometry set), ``deformation`` (deformable), ``noise`` (a noise
    set) and ``multi_factor`` (two or more factors).
    """
    aligned = jobs["group"] == "aligned"
    inc = ~aligned
    factors = (
        jobs["geometry"].is_not_null().cast(pl.Int64)
        + jobs["deformable"].cast(pl.Int64)
        + jobs["noise"].is_not_null().cast(pl.Int64)
    )
    return pl.DataFrame(
        {
            "job_id": jobs["job_id"],
            "aligned": aligned,
            "inconsistent": inc,
            "geometry": inc & jobs["geometry"].is_not_null(),
            "deformation": inc & jobs["deformable"],
            "noise": inc & jobs["noise"].is_not_null(),
            "multi_factor": inc & (factors >= 2),
        }
    )


def disjoint_groups(jobs: pl.DataFrame) -> pl.Series:
    """The disjoint group of A.1.6's composition table for each job."""
    out = []
    for grp, g, d, n in zip(
        jobs["group"].to_list(),
        jobs["geometry"].to_list(),
        jobs["deformable"].to_list(),
        jobs["noise"].to_list(),
        strict=True,
    ):
        f = (g is not None) + bool(d) + (n is not None)
        if grp == "aligned":
            out.append("aligned")
        elif f == 1:
            out.append("geometry-only" if g else "deformation-only" if d else "noise-only")
        else:
            out.append("two-factor" if f == 2 else "three-factor")
    return pl.Series("disjoint_group", out, dtype=pl.String)


def _boxes_problems(boxes: list, name: str, column: str, job_ids: list) -> list[str]:
    bad_kind, bad_num = [], []
    for job_id, bl in zip(job_ids, boxes, strict=True):
        if bl is None:
            bad_num.append(job_id)
            continue
        for b in bl:
            if b is None or b["kind"] not in BOX_KINDS:
                bad_kind.append(job_id)
                break
            vals = [b[k] for k in ("cx", "cz", "size_x", "size_z", "height")]
            if any(v is None or not math.isfinite(v) for v in vals) or min(vals[2:]) <= 0:
                bad_num.append(job_id)
                break
    problems = []
    if bad_kind:
        problems.append(
            f"{name}: {column} with an unknown box kind (not one of {BOX_KINDS}) in jobs {_examples(bad_kind)}"
        )
    if bad_num:
        problems.append(
            f"{name}: {column} null, with null or non-finite numbers, or sizes <= 0 in jobs {_examples(bad_num)}"
        )
    return problems


def _curtain_problems(physical: list, deformable: list, job_ids: list, name: str) -> list[str]:
    """The ``deformable`` flag must say whether the physical scene holds the curtain (a ``deformable``
    box): the crossing rate is over the flagged jobs and measured on that box."""
    off = [
        j
        for j, bl, d in zip(job_ids, physical, deformable, strict=True)
        if bool(d) != any(b["kind"] == "deformable" for b in bl)
    ]
    if not off:
        return []
    return [
        f"{name}: 'deformable' disagrees with physical_boxes (a deformable job has a box of kind "
        f"'deformable', no other job has one) in jobs {_examples(off)}"
    ]


def validate_suite_table(table: pa.Table, name: str) -> list[str]:
    """Problems with a suite table (columns, types, values), one line each, naming ``name``."""
    problems = _check_columns(table, SUITE_COLUMNS, name)
    if problems:
        return problems
    df = pl.from_arrow(table.select([c for c in SUITE_COLUMNS if c not in ("physical_boxes", "map_boxes")]))
    assert isinstance(df, pl.DataFrame)
    for c in ("aligned_variant", "geometry", "noise"):
        if df[c].dtype == pl.Null:
            df = df.with_columns(pl.col(c).cast(pl.String))
    if df.height == 0:
        return [f"{name}: the suite has no jobs"]
    for c in ("job_id", "group", "deformable", "layout_id", "max_blocks", "success_radius"):
        if df[c].null_count():
            problems.append(f"{name}: column {c!r} has {df[c].null_count()} null values")
    if problems:
        return problems
    dup = df.filter(pl.col("job_id").is_duplicated())["job_id"].unique().sort().to_list()
    if dup:
        problems.append(f"{name}: duplicate job_id {_examples(dup)}")
    ids = df["job_id"].to_list()
    grp = df["group"].to_list()
    av, geo, dfm, noi = (df[c].to_list() for c in ("aligned_variant", "geometry", "deformable", "noise"))
    bad = []
    known_aligned, known_geometries, known_noises = aligned_variants(), geometries(), noises()
    for k, job_id in enumerate(ids):
        if grp[k] == "aligned":
            ok = av[k] in known_aligned and geo[k] is None and not dfm[k] and noi[k] is None
        elif grp[k] == "inconsistent":
            ok = (
                av[k] is None
                and (geo[k] is None or geo[k] in known_geometries)
                and (noi[k] is None or noi[k] in known_noises)
                and (geo[k] is not None or dfm[k] or noi[k] is not None)
            )
        else:
            ok = False
        if not ok:
            bad.append(job_id)
    if bad:
        problems.append(
            f"{name}: group/aligned_variant/geometry/deformable/noise do not form a valid condition in jobs {_examples(bad)}"
        )
    xy = df.select(["start_x", "start_z", "goal_x", "goal_z"]).to_numpy()
    bad_xy = [ids[k] for k in np.flatnonzero(~np.all(np.isfinite(xy) & (np.abs(xy) <= ROOM_HALF), axis=1))]
    if bad_xy:
        problems.append(
            f"{name}: start or goal null, non-finite or outside the room in jobs {_examples(bad_xy)}"
        )
    if (df["max_blocks"] < 1).any():
        problems.append(f"{name}: max_blocks < 1")
    sr = df["success_radius"].to_numpy()
    if not np.all(np.isfinite(sr) & (sr > 0)):
        problems.append(f"{name}: success_radius must be finite and > 0")
    box_problems = []
    for col in ("physical_boxes", "map_boxes"):
        box_problems += _boxes_problems(table.column(col).to_pylist(), name, col, ids)
    problems += box_problems or _curtain_problems(table.column("physical_boxes").to_pylist(), dfm, ids, name)
    if "condition" in table.column_names and _is_str(table.schema.field("condition").type):
        # goinav's suites also store the condition name; it must agree with the factor columns.
        stored = table.column("condition").to_pylist()
        derived = [condition_name(a, g, bool(d), n) for a, g, d, n in zip(av, geo, dfm, noi, strict=True)]
        off = [ids[k] for k in range(len(ids)) if stored[k] != derived[k]]
        if off:
            problems.append(
                f"{name}: column 'condition' disagrees with group/geometry/deformable/noise in jobs {_examples(off)}"
            )
    return problems


def read_suite(path: str | Path) -> Suite:
    """Read and validate a ``suite.parquet``; raises :class:`ScoreInputError` with every problem."""
    path = Path(path)
    name = str(path)
    if not path.is_file():
        raise ScoreInputError([f"{name}: suite file not found"])
    table = _read_parquet(path, name)
    problems = validate_suite_table(table, name)
    if problems:
        raise ScoreInputError(problems)
    scalars = [c for c in table.column_names if c not in ("physical_boxes", "map_boxes")]
    jobs = pl.from_arrow(table.select(scalars))
    assert isinstance(jobs, pl.DataFrame)
    for c in ("aligned_variant", "geometry", "noise"):
        if jobs[c].dtype == pl.Null:
            jobs = jobs.with_columns(pl.col(c).cast(pl.String))
    jobs = with_conditions(jobs).with_row_index("row")

    def boxes(col: str) -> list[list[dict]]:
        return [[{k: b[k] for k in BOX_FIELDS} for b in bl] for bl in table.column(col).to_pylist()]

    return Suite(path, sha256_file(path), jobs, boxes("physical_boxes"), boxes("map_boxes"))


# -------------------------------------------------------------------------------------- rollouts


@dataclass
class Rollouts:
    """Rollouts as flat arrays: rollout r has points ``points[offsets[r]:offsets[r + 1]]``."""

    job_id: list[str]
    seed: np.ndarray  # (n,) int64
    offsets: np.ndarray  # (n + 1,) int64
    points: np.ndarray  # (m, 2) float64
    reported_success: np.ndarray  # (n,) bool

    def __len__(self) -> int:
        return len(self.job_id)

    def positions(self, r: int) -> np.ndarray:
        return self.points[self.offsets[r] : self.offsets[r + 1]]


def rollouts_from_table(table: pa.Table, name: str) -> Rollouts:
    """Validate column types and structure of a rollouts table and flatten it."""
    problems = _check_columns(table, ROLLOUT_COLUMNS, name)
    if problems:
        raise ScoreInputError(problems)
    for c in ROLLOUT_COLUMNS:
        if table.column(c).null_count:
            problems.append(f"{name}: column {c!r} has {table.column(c).null_count} null values")
    if problems:
        raise ScoreInputError(problems)
    pos = table.column("positions").combine_chunks()
    if isinstance(pos, pa.ChunkedArray):  # an empty table
        pos = pos.combine_chunks() if pos.num_chunks else pa.array([], type=pos.type)
    counts = pc.list_value_length(pos).to_numpy(zero_copy_only=False).astype(np.int64)
    inner = pos.flatten()
    if inner.null_count:
        problems.append(f"{name}: positions hold null points")
    inner_len = pc.list_value_length(inner).to_numpy(zero_copy_only=False)
    values = inner.flatten()
    ids = table.column("job_id").to_pylist()
    seeds = table.column("seed").to_numpy()
    if inner_len.size and not np.all(inner_len == 2):
        problems.append(
            f"{name}: positions must be [x, z] pairs (found points of length {sorted(set(inner_len.tolist()) - {2})})"
        )
    if values.null_count:
        problems.append(f"{name}: positions hold null coordinates")
    empty = np.flatnonzero(counts == 0)
    if empty.size:
        problems.append(
            f"{name}: rollouts with no positions: {_examples([(ids[r], int(seeds[r])) for r in empty])}"
        )
    problems += _blocks_problems(table, counts, ids, seeds, name)
    if problems:
        raise ScoreInputError(problems)
    offsets = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    points = values.to_numpy(zero_copy_only=False).astype(np.float64, copy=False).reshape(-1, 2)
    success = table.column("success").to_numpy()
    return Rollouts(ids, seeds.astype(np.int64), offsets, points, np.asarray(success, dtype=bool))


def _blocks_problems(
    table: pa.Table, counts: np.ndarray, ids: list, seeds: np.ndarray, name: str
) -> list[str]:
    """The optional ``blocks`` column (goinav's runner writes it) must count the positions' blocks:
    a file whose diagnostics disagree with its positions was edited or written by a broken writer."""
    if "blocks" not in table.column_names:
        return []
    col = table.column("blocks")
    if not pa.types.is_integer(col.type):
        return [f"{name}: column 'blocks' has type {col.type}, expected an integer type"]
    if col.null_count:
        return [f"{name}: column 'blocks' has {col.null_count} null values"]
    # Rollouts without positions are reported on their own.
    off = np.flatnonzero((col.to_numpy().astype(np.int64) != counts - 1) & (counts > 0))
    if not off.size:
        return []
    return [
        f"{name}: column 'blocks' disagrees with positions (blocks != len(positions) - 1) in {off.size} "
        f"rollouts: {_examples([(ids[r], int(seeds[r])) for r in off])}"
    ]


def _start_problems(ro: Rollouts, suite: Suite, name: str) -> list[str]:
    """Every rollout must start at its job's start: a moved start changes d0 and so SoftSPL."""
    row_of = dict(zip(suite.job_ids, suite.jobs["row"].to_list(), strict=True))
    rs = [r for r in range(len(ro)) if ro.job_id[r] in row_of and ro.offsets[r + 1] > ro.offsets[r]]
    if not rs:
        return []
    rows = np.array([row_of[ro.job_id[r]] for r in rs], dtype=np.int64)
    start = suite.jobs.select(["start_x", "start_z"]).to_numpy().astype(np.float64)[rows]
    first = ro.points[ro.offsets[np.array(rs, dtype=np.int64)]]
    with np.errstate(invalid="ignore"):
        off = np.hypot(*(first - start).T) > START_TOLERANCE
    bad = sorted((ro.job_id[r], int(ro.seed[r])) for r, o in zip(rs, off, strict=True) if o)
    if not bad:
        return []
    return [
        f"{name}: first position is not the job's start (off by more than {START_TOLERANCE * 1000:g} mm) "
        f"in {len(bad)} rollouts: {_examples(bad)}"
    ]


def validate_rollouts(
    ro: Rollouts, suite: Suite, name: str, run_seeds: Sequence[int] | None
) -> tuple[list[str], int]:
    """Problems with rollouts against their suite; returns (problems, number of suite jobs covered).
    Coverage (every suite job played, unless ``--partial``) is judged per run by :func:`merge_parts`."""
    problems = []
    rid = np.repeat(np.arange(len(ro)), np.diff(ro.offsets))
    finite = np.isfinite(ro.points).all(axis=1)
    if not finite.all():
        bad = sorted({(ro.job_id[r], int(ro.seed[r])) for r in np.unique(rid[~finite])})
        problems.append(f"{name}: NaN or infinite positions in {len(bad)} rollouts: {_examples(bad)}")
    outside = finite & (np.abs(ro.points) > ROOM_HALF).any(axis=1)
    if outside.any():
        bad = sorted({(ro.job_id[r], int(ro.seed[r])) for r in np.unique(rid[outside])})
        problems.append(
            f"{name}: positions outside the room (|x| or |z| > {ROOM_HALF} m) in {len(bad)} rollouts: {_examples(bad)}"
        )
    negative = sorted({(ro.job_id[r], int(ro.seed[r])) for r in np.flatnonzero(ro.seed < 0)})
    if negative:
        problems.append(f"{name}: negative seeds in {len(negative)} rollouts: {_examples(negative)}")
    problems += _start_problems(ro, suite, name)
    df = pl.DataFrame({"job_id": ro.job_id, "seed": ro.seed}, schema={"job_id": pl.String, "seed": pl.Int64})
    dup = df.filter(pl.struct("job_id", "seed").is_duplicated()).unique().sort(["job_id", "seed"]).rows()
    if dup:
        problems.append(f"{name}: duplicate (job_id, seed) rows: {_examples(dup)}")
    known = set(suite.job_ids)
    unknown = sorted(set(ro.job_id) - known)
    if unknown:
        problems.append(f"{name}: job_id not in the suite {suite.path}: {_examples(unknown)}")
    seed_sets = (
        df.unique()
        .group_by("job_id")
        .agg(pl.col("seed").sort())
        .with_columns(pl.col("seed").cast(pl.List(pl.String)).list.join(","))
    )
    distinct = seed_sets["seed"].unique().sort().to_list()
    if len(distinct) > 1:
        problems.append(
            f"{name}: jobs have different seed sets: {_examples(['{' + s + '}' for s in distinct])}"
        )
    elif distinct and run_seeds is not None and not negative:  # negative seeds: reported above
        have = [int(s) for s in distinct[0].split(",")]
        if sorted(set(run_seeds)) != have:
            problems.append(
                f"{name}: rollout seeds {have} differ from run.json seeds {sorted(set(run_seeds))}"
            )
    if len(ro) == 0:
        problems.append(f"{name}: no rollouts")
    return problems, len(set(ro.job_id) & known)


# -------------------------------------------------------------------------------------- scoring

NEAR_MISS = 1.0
"""Metres (geodesic) within which a failing rollout's end counts as a near miss: about the local
map's radius (A.2.2) and three success radii (docs/contracts.md, "Near miss")."""


def score_rollouts(suite: Suite, ro: Rollouts, oracle: GeodesicOracle | None = None) -> pl.DataFrame:
    """Per-rollout metrics (one row per rollout, input order): job_id, seed, success, softspl, d0, dT,
    L, K, P, E, crossed, receded, near_miss. Vectorised over all rollouts; the oracle's fields are
    computed in one batch. ``receded``: the rollout ends farther from the goal than it started
    (dT > d0, geodesic); ``near_miss``: it fails within :data:`NEAR_MISS` of the goal (dT <=
    NEAR_MISS); both null for an unreachable start: the closed-loop diagnostics of
    docs/contracts.md, "Receded" and "Near miss"."""
    oracle = oracle if oracle is not None else GeodesicOracle()
    n = len(ro)
    jobs = suite.jobs
    row_of = dict(zip(jobs["job_id"].to_list(), jobs["row"].to_list(), strict=True))
    rows = np.fromiter((row_of[j] for j in ro.job_id), dtype=np.int64, count=n)
    goal_xz = jobs.select(["goal_x", "goal_z"]).to_numpy().astype(np.float64)
    # Only the scenes of jobs that have rollouts get a field (a --partial run may cover few jobs).
    field_of_job = np.full(jobs.height, -1, dtype=np.int64)
    for r in np.unique(rows):
        field_of_job[r] = oracle.add(suite.physical_boxes[r], goal_xz[r])
    goal = goal_xz[rows]
    radius = jobs["success_radius"].to_numpy()[rows]
    max_blocks = jobs["max_blocks"].to_numpy()[rows]
    counts = np.diff(ro.offsets)
    starts = ro.offsets[:-1]
    rid = np.repeat(np.arange(n), counts)
    k = np.arange(ro.points.shape[0]) - np.repeat(starts, counts)  # block index of each position
    k_max = np.minimum(counts - 1, max_blocks)
    diff = ro.points - goal[rid]
    to_goal = np.sqrt(diff[:, 0] ** 2 + diff[:, 1] ** 2)
    hit = (k >= 1) & (k <= k_max[rid]) & (to_goal <= radius[rid])
    never = np.iinfo(np.int64).max
    first = np.minimum.reduceat(np.where(hit, k, never), starts) if n else np.zeros(0, np.int64)
    success = first != never
    K = np.where(success, first, k_max)
    step = np.zeros(ro.points.shape[0])
    if ro.points.shape[0] > 1:
        d = ro.points[1:] - ro.points[:-1]
        step[1:] = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2)
    counted = (k >= 1) & (k <= K[rid])
    L = np.bincount(rid, weights=np.where(counted, step, 0.0), minlength=n)
    fids = field_of_job[rows]
    dist = oracle.distances(
        np.concatenate([fids, fids]), np.concatenate([ro.points[starts], ro.points[starts + K]])
    )
    d0, dT = dist[:n], dist[n:]
    with np.errstate(divide="ignore", invalid="ignore"):
        P = np.maximum(0.0, 1.0 - dT / d0)
        E = d0 / np.maximum(d0, L)
    P = np.where(np.isinf(dT), 0.0, P)
    zero = d0 == 0.0
    P = np.where(zero, (dT == 0.0).astype(np.float64), P)
    E = np.where(zero, 1.0, E)
    unreachable = np.isinf(d0)
    P = np.where(unreachable, 0.0, P)
    E = np.where(unreachable, 0.0, E)
    return pl.DataFrame(
        {
            "job_id": ro.job_id,
            "seed": ro.seed,
            "success": success,
            "softspl": P * E,
            "d0": d0,
            "dT": dT,
            "L": L,
            "K": K,
            "P": P,
            "E": E,
            "crossed": _crossed(suite, ro, rows, K),
            "receded": [None if u else bool(r) for u, r in zip(unreachable, dT > d0, strict=True)],
            "near_miss": [
                None if u else bool(m) for u, m in zip(unreachable, ~success & (dT <= NEAR_MISS), strict=True)
            ],
            "reported_success": ro.reported_success,
        },
        schema_overrides={
            "job_id": pl.String,
            "crossed": pl.Boolean,
            "receded": pl.Boolean,
            "near_miss": pl.Boolean,
        },
    )


def _crossed(suite: Suite, ro: Rollouts, rows: np.ndarray, K: np.ndarray) -> list[bool | None]:
    """Per rollout: whether positions[0..K] cross a deformable physical box of its job
    (:mod:`eval.crossing`); None for a job that is not deformable (docs/contracts.md, "Barrier crossing")."""
    deformable = suite.jobs["deformable"].to_list()
    return [
        rollout_crosses(ro.positions(r)[: K[r] + 1], suite.physical_boxes[rows[r]])
        if deformable[rows[r]]
        else None
        for r in range(len(ro))
    ]


@dataclass(frozen=True)
class GroupScore:
    """One group's figures in percent: mean over seeds and sample sd over seeds (ddof = 1)."""

    sr: float | None
    sr_std: float | None
    softspl: float | None
    softspl_std: float | None
    jobs: int
    seeds: tuple[int, ...] = ()
    sr_per_seed: tuple[float, ...] = ()
    softspl_per_seed: tuple[float, ...] = ()
    crossing: float | None = None
    """Percent of the group's deformable jobs whose rollout crossed the curtain (Table 3), mean over
    seeds; None when the group has no deformable job."""
    crossing_std: float | None = None
    crossing_jobs: int = 0
    """The group's deformable jobs (those the crossing rate is over)."""
    crossing_per_seed: tuple[float, ...] = ()
    receded: float | None = None
    """Percent of the group's rollouts that end farther from the goal than they started (dT > d0),
    mean over seeds; None when no rollout has a reachable start (docs/contracts.md, "Receded")."""
    receded_std: float | None = None
    near_miss: float | None = None
    """Percent of the group's rollouts that fail within :data:`NEAR_MISS` of the goal (dT <=
    NEAR_MISS), mean over seeds; None as ``receded`` (docs/contracts.md, "Near miss")."""
    near_miss_std: float | None = None


def mean_sd(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1; 0 for one value): the paper's "mean +- sd over seeds"."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("no values")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def group_score(per_rollout: pl.DataFrame, job_ids: Iterable[str]) -> GroupScore:
    """SR, SoftSPL and the crossing rate of the rollouts of ``job_ids``: per-seed means over jobs
    (the crossing rate over the deformable ones), then mean/sd over seeds."""
    ids = pl.Series("job_id", list(job_ids), dtype=pl.String)
    sel = per_rollout.filter(pl.col("job_id").is_in(ids.implode()))
    jobs = sel["job_id"].n_unique()
    if jobs == 0:
        return GroupScore(None, None, None, None, 0)
    per_seed = (
        sel.group_by("seed")
        .agg(
            (pl.col("success").cast(pl.Float64).mean() * 100.0).alias("sr"),
            (pl.col("softspl").mean() * 100.0).alias("softspl"),
        )
        .sort("seed")
    )
    sr, sr_sd = mean_sd(per_seed["sr"].to_list())
    sp, sp_sd = mean_sd(per_seed["softspl"].to_list())
    # The crossing rate is over the deformable jobs only (crossed is null elsewhere), per seed like SR:
    # every job of a suite group has the same seeds (validate_rollouts, merge_parts), so the mean over
    # seeds is also the pooled rate.
    deformable = sel.filter(pl.col("crossed").is_not_null())
    crossing_jobs = deformable["job_id"].n_unique()
    crossing, crossing_sd, crossing_per_seed = None, None, ()
    if crossing_jobs:
        rates = _percent_per_seed(deformable, "crossed")
        crossing, crossing_sd = mean_sd(rates)
        crossing_per_seed = tuple(rates)
    receded, receded_sd = _reachable_share(sel, "receded")
    near_miss, near_miss_sd = _reachable_share(sel, "near_miss")
    return GroupScore(
        sr,
        sr_sd,
        sp,
        sp_sd,
        jobs,
        tuple(int(s) for s in per_seed["seed"]),
        tuple(per_seed["sr"].to_list()),
        tuple(per_seed["softspl"].to_list()),
        crossing,
        crossing_sd,
        crossing_jobs,
        crossing_per_seed,
        receded,
        receded_sd,
        near_miss,
        near_miss_sd,
    )


def _reachable_share(sel: pl.DataFrame, flag: str) -> tuple[float | None, float | None]:
    """Mean and sd over seeds of the percent of rollouts with ``flag`` (``receded``, ``near_miss``)
    true; rollouts from unreachable starts (the flag null) are left out."""
    reachable = sel.filter(pl.col(flag).is_not_null())
    if reachable.height == 0:
        return None, None
    return mean_sd(_percent_per_seed(reachable, flag))


def _percent_per_seed(sel: pl.DataFrame, flag: str) -> list[float]:
    """Percent of ``sel``'s rollouts with the boolean column ``flag`` true, per seed in seed order
    (the crossing rate, the receded and near-miss shares; nulls already filtered out by the caller)."""
    return (
        sel.group_by("seed")
        .agg((pl.col(flag).cast(pl.Float64).mean() * 100.0).alias(flag))
        .sort("seed")[flag]
        .to_list()
    )


def score_groups(suite: Suite, per_rollout: pl.DataFrame) -> dict[str, GroupScore]:
    """The six reported groups of docs/contracts.md, in :data:`GROUPS` order."""
    masks = group_masks(suite.jobs)
    return {g: group_score(per_rollout, masks.filter(pl.col(g))["job_id"]) for g in GROUPS}


def score_conditions(suite: Suite, per_rollout: pl.DataFrame) -> dict[str, GroupScore]:
    """One score per condition present in the suite, in :func:`condition_order`."""
    jobs = suite.jobs
    out = {}
    order = condition_order()
    present = set(jobs["condition"].to_list())
    for name in [c for c in order if c in present] + sorted(present - set(order)):
        out[name] = group_score(per_rollout, jobs.filter(pl.col("condition") == name)["job_id"])
    return out


# ---------------------------------------------------------------------------------- runs on disk


@dataclass
class RunScore:
    """Everything scored for one run folder."""

    name: str
    dir: Path
    meta: dict
    suite: Suite
    per_rollout: pl.DataFrame
    groups: dict[str, GroupScore]
    conditions: dict[str, GroupScore]
    jobs_covered: int
    jobs_in_suite: int
    rollouts: Rollouts

    @property
    def costs(self) -> dict[str, float | None]:
        c = self.meta.get("costs") or {}
        return {k: c.get(k) for k in COST_KEYS}


@dataclass
class ScoreReport:
    root: Path
    runs: list[RunScore]
    fields_computed: int = 0
    notes: list[str] = field(default_factory=list)


def _real(path: Path) -> Path:
    return Path(os.path.realpath(path))


def _holds_run(folder: Path) -> bool:
    return folder.is_dir() and next(folder.rglob("run.json"), None) is not None


def _symlinked_folder(link: Path, root: Path, base: Path) -> tuple[str | None, str | None]:
    """(problem, note) of a symlinked folder below ``root`` (``base`` = its real path). Never followed:
    leading outside, its runs would be scored from files outside DIR (refused); leading inside, its
    target is scored where it lies (noted, so a run is never skipped without a word)."""
    target = _real(link)
    if not _holds_run(target):
        return None, None
    if target.is_relative_to(base):
        return None, f"{link}: a symlink to {target}, not followed (the runs there are scored where they lie)"
    return (
        f"{link}: a symlinked run folder leading to {target}, outside {root}: move it into {root} or score it there",
        None,
    )


def _run_file_problems(run_dir: Path, root: Path, base: Path) -> list[str]:
    """A run's run.json and rollouts.parquet must be files that resolve inside DIR (no symlink out)."""
    problems = []
    for leaf in ("run.json", "rollouts.parquet"):
        p = run_dir / leaf
        if p.is_symlink() and not p.exists():
            problems.append(f"{p}: a broken symlink (to {os.readlink(p)})")
        elif p.exists() and not _real(p).is_relative_to(base):
            problems.append(f"{p}: resolves to {_real(p)}, outside {root}: scored files must lie inside it")
        elif leaf == "rollouts.parquet" and not p.is_file():
            unfinished = (run_dir / SIDE_CAR).is_file()  # goinav eval writes the Parquet file at the end
            problems.append(
                f"{p}: missing rollouts file for run {run_dir / 'run.json'}"
                + (
                    "; the run is unfinished (rollouts.partial.jsonl): finish it with goinav eval --resume"
                    if unfinished
                    else ""
                )
            )
    return problems


def find_runs(root: Path) -> tuple[list[Path], list[str], list[str]]:
    """Run folders at or below ``root`` (folders holding run.json) whose files are sound, the discovery
    problems and notes. Symlinked folders are never followed (:func:`_symlinked_folder`)."""
    if not root.exists():
        return [], [f"{root}: no such file or directory"], []
    if root.is_file():
        return [], [f"{root}: expected a results directory or a run folder"], []
    base = _real(root)
    if (root / "run.json").exists() or (root / "run.json").is_symlink():
        problems = _run_file_problems(root, root, base)
        return ([] if problems else [root]), problems, []
    runs, problems, notes = [], [], []
    # os.walk lists symlinked folders among dirnames but does not enter them (followlinks=False).
    for dirpath, dirnames, filenames in os.walk(root):
        d = Path(dirpath)
        dirnames.sort()
        for sub in dirnames:
            if (d / sub).is_symlink():
                problem, note = _symlinked_folder(d / sub, root, base)
                problems += [problem] if problem else []
                notes += [note] if note else []
        if "run.json" in filenames:
            run_problems = _run_file_problems(d, root, base)
            problems += run_problems
            runs += [] if run_problems else [d]
        elif "rollouts.parquet" in filenames:
            problems.append(f"{d / 'run.json'}: missing run.json beside {d / 'rollouts.parquet'}")
    if not runs and not problems:
        problems.append(f"{root}: no run.json found (expected {root}/<run>/run.json or {root}/run.json)")
    return sorted(runs), problems, notes


def _seed_problems(seeds: object, name: str) -> list[str]:
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        return [f"{name}: 'seeds' must be a non-empty list of integers"]
    bad = [s for s in seeds if not 0 <= s <= MAX_SEED]
    if bad:
        return [f"{name}: 'seeds' must be non-negative integers below 2**63 (found {_examples(bad)})"]
    if len(set(seeds)) != len(seeds):
        return [f"{name}: 'seeds' must be distinct (found {sorted(seeds)})"]
    return []


def _costs_problems(costs: object, name: str) -> list[str]:
    if costs is None:
        return []
    if not isinstance(costs, dict):
        return [f"{name}: 'costs' must be an object"]
    bad = [
        k
        for k in COST_KEYS
        if costs.get(k) is not None
        and (
            isinstance(costs[k], bool) or not isinstance(costs[k], int | float) or not math.isfinite(costs[k])
        )
    ]
    return [f"{name}: costs {bad} must be finite numbers"] if bad else []


def read_run_json(path: Path) -> tuple[dict, list[str]]:
    """Parse and check run.json: ``format`` a goinav-rollouts/1 tag, ``name`` string, ``suite_sha256``
    hex string, ``seeds`` distinct non-negative integers, optional ``costs`` mapping of numbers."""
    name = str(path)
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return {}, [f"{name}: not valid JSON ({exc})"]
    if not isinstance(meta, dict):
        return {}, [f"{name}: expected a JSON object"]
    problems = []
    fmt = format_problem(meta.get("format"))
    if fmt:
        problems.append(f"{name}: {fmt}")
    if not isinstance(meta.get("name"), str) or not meta.get("name"):
        problems.append(f"{name}: missing or empty string field 'name'")
    sha = meta.get("suite_sha256")
    if not isinstance(sha, str) or len(sha) != 64 or any(c not in "0123456789abcdefABCDEF" for c in sha):
        problems.append(f"{name}: 'suite_sha256' must be the 64-hex-digit sha256 of the suite file")
    problems += _seed_problems(meta.get("seeds"), name)
    problems += _costs_problems(meta.get("costs"), name)
    for key in ("suite", "suite_from_run", "dataset"):
        if key in meta and not isinstance(meta[key], str):
            problems.append(f"{name}: {key!r} must be a path string")
    return meta, problems


def suite_candidates(run_dir: Path, meta: dict) -> list[Path]:
    """Where a run's suite may be, in lookup order: run.json ``suite`` (absolute as goinav writes it;
    an older relative one against the run folder, then the current directory), ``suite_from_run``
    (relative to the run folder), then ``dataset``'s suite.parquet (relative: as ``suite``)."""
    out: list[Path] = []
    for key, leaf in (("suite", None), ("suite_from_run", None), ("dataset", "suite.parquet")):
        value = meta.get(key)
        if not isinstance(value, str) or not value:
            continue
        p = Path(value)
        if p.is_absolute():
            bases = [p]
        else:
            bases = [run_dir / p] if key == "suite_from_run" else [run_dir / p, Path.cwd() / p]
        out += [b / leaf if leaf else b for b in bases]
    return list(dict.fromkeys(out))


def _sha(path: Path, hashes: dict[Path, str | None]) -> str | None:
    key = _real(path)
    if key not in hashes:
        try:
            hashes[key] = sha256_file(path)
        except OSError:
            hashes[key] = None  # unreadable: reported by read_suite if it is the one chosen
    return hashes[key]


def resolve_suite_path(
    run_dir: Path, meta: dict, override: Path | None, hashes: dict[Path, str | None] | None = None
) -> tuple[Path | None, str | None]:
    """The run's suite: ``--suite`` if given, else the first of :func:`suite_candidates` that exists
    and whose sha256 is run.json's ``suite_sha256``, else the first that exists (the caller reads it
    and reports its problems or the hash mismatch); (None, one line) when none exists."""
    hashes = {} if hashes is None else hashes
    if override is not None:
        return (override, None) if override.is_file() else (None, f"{override}: suite file not found")
    cands = suite_candidates(run_dir, meta)
    if not cands:
        return (
            None,
            f"{run_dir / 'run.json'}: names no suite: record 'suite' (file) or 'dataset' (root), or pass --suite FILE",
        )
    found = [c for c in cands if c.is_file()]
    for c in found:
        if _sha(c, hashes) == meta["suite_sha256"].lower():
            return c, None
    if found:
        return found[0], None
    return None, f"{run_dir / 'run.json'}: no suite file at {', '.join(map(str, cands))} (pass --suite FILE)"


def _read_run_rollouts(run_dir: Path) -> tuple[Rollouts | None, list[str]]:
    """rollouts.parquet of a run: its format tag (schema metadata ``format``) and columns checked."""
    rname = str(run_dir / "rollouts.parquet")
    try:
        table = _read_parquet(run_dir / "rollouts.parquet", rname)
        # The file's key-value metadata: pyarrow puts schema metadata there, polars' `metadata=` too.
        try:
            tag = (pq.read_metadata(run_dir / "rollouts.parquet").metadata or {}).get(b"format")
        except (OSError, pa.ArrowException) as exc:
            return None, [f"{rname}: not a readable Parquet file ({str(exc).splitlines()[0]})"]
        fmt = format_problem(None if tag is None else tag.decode("utf-8", "replace"))
        if fmt:
            return None, [f"{rname}: {fmt} in the Parquet schema metadata key 'format'"]
        return rollouts_from_table(table, rname), []
    except ScoreInputError as exc:
        return None, exc.problems


def _load_run(
    run_dir: Path,
    override: Path | None,
    suites: dict[Path, Suite | None],
    hashes: dict[Path, str | None],
) -> tuple[tuple | None, list[str]]:
    """(run_dir, meta, suite, rollouts, jobs covered) of one run folder, or None, and its problems.
    ``suites`` caches the suites read so far (None: unreadable), ``hashes`` the suite candidates'
    sha256."""
    meta, problems = read_run_json(run_dir / "run.json")
    if problems:
        return None, problems
    spath, err = resolve_suite_path(run_dir, meta, override, hashes)
    if err:
        return None, [err]
    assert spath is not None
    key = _real(spath)
    if key not in suites:
        try:
            suites[key] = read_suite(spath)
        except ScoreInputError as exc:
            problems += exc.problems
            suites[key] = None
    st = suites[key]
    if st is None:
        return None, problems
    if st.sha256 != meta["suite_sha256"].lower():
        return None, [
            f"{run_dir / 'run.json'}: suite_sha256 {meta['suite_sha256']} does not match {spath} (sha256 {st.sha256})"
        ]
    ro, ro_problems = _read_run_rollouts(run_dir)
    if ro is None:
        return None, problems + ro_problems
    ro_problems, covered = validate_rollouts(ro, st, str(run_dir / "rollouts.parquet"), meta["seeds"])
    if ro_problems:
        return None, problems + ro_problems
    return (run_dir, meta, st, ro, covered), problems


# run.json keys that may differ between the parts of one run: which jobs each played, where from, how
# fast. Everything else (suite hash, seeds, policy, model, checkpoint, planner, precision) must agree.
PART_KEYS = frozenset(
    {
        "suite_group",
        "limit",
        "per_condition",
        "shard",
        "suite",
        "suite_from_run",
        "dataset",
        "runtime",
        "costs",
        "summary",
    }
)


def _concat_rollouts(parts: Sequence[Rollouts]) -> Rollouts:
    starts = np.cumsum([0] + [len(p.points) for p in parts[:-1]])
    return Rollouts(
        [j for p in parts for j in p.job_id],
        np.concatenate([p.seed for p in parts]),
        np.concatenate([[0]] + [p.offsets[1:] + o for p, o in zip(parts, starts, strict=True)]).astype(
            np.int64
        ),
        np.concatenate([p.points for p in parts]).reshape(-1, 2),
        np.concatenate([p.reported_success for p in parts]),
    )


def merge_parts(loaded: list[tuple], partial: bool) -> tuple[list[tuple], list[str]]:
    """Runs that share a name are parts of one run played in several folders (say, the aligned group
    in one, the stratified inconsistent sample in another, and seeds 43 44 of both in two more,
    ``goinav eval --name``): one row, their rollouts together. Parts must agree on everything but
    their jobs and seeds (:data:`PART_KEYS` and ``seeds`` may differ), play disjoint (job, seed)
    pairs, and together give every job of a suite group the same seeds (SR's mean and sd over seeds
    need them); the coverage rule (``--partial``) applies to the union."""
    by_name: dict[str, list[tuple]] = {}
    for run in loaded:
        by_name.setdefault(run[1]["name"], []).append(run)
    merged, problems = [], []
    for name, parts in by_name.items():
        part_problems = _part_problems(name, parts)
        if part_problems:
            problems += part_problems
            continue
        (d0, m0, st0, _, _) = parts[0]
        ro = parts[0][3] if len(parts) == 1 else _concat_rollouts([p[3] for p in parts])
        if len(parts) > 1:
            m0 = {**m0, "seeds": sorted({int(s) for p in parts for s in p[1]["seeds"]})}
            uneven = _uneven_seed_groups(st0, ro)
            if uneven:
                problems.append(
                    f"run {name!r} ({', '.join(str(p[0]) for p in parts)}): jobs of one suite group have "
                    f"different seeds across the parts: {_examples(uneven)}"
                )
                continue
        played = set(ro.job_id)
        missing = [j for j in st0.job_ids if j not in played]
        if missing and not partial and len(ro):
            where = (
                str(d0 / "rollouts.parquet")
                if len(parts) == 1
                else f"run {name!r} ({', '.join(str(p[0]) for p in parts)})"
            )
            problems.append(
                f"{where}: {len(missing)} of {len(st0.job_ids)} suite jobs have no rollouts "
                f"(score with --partial to accept): {_examples(missing)}"
            )
            continue
        merged.append((d0, m0, st0, ro, len(played & set(st0.job_ids))))
    return merged, problems


def _identity(meta: dict) -> dict:
    """What parts of one run must share: run.json less its jobs and seeds."""
    return {k: v for k, v in meta.items() if k not in PART_KEYS | {"seeds"}}


LATER_KEYS = ("checkpoint_file",)
"""run.json keys older builds did not write: compared between two parts only when both have them."""


def _comparable(a: dict, b: dict) -> tuple[dict, dict]:
    """Two parts' identities, their ``model_config`` read as this build reads it where the two
    differ as written: a part recorded before a config field existed (so with that field's default,
    the behaviour its build had) then equals one that records the default. geomamba.config is
    torch-free, and is read only in that case, so plain scoring never loads the model package.
    :data:`LATER_KEYS` one of them lacks are not compared."""
    for k in LATER_KEYS:
        if (k in a) != (k in b):
            a, b = {x: v for x, v in a.items() if x != k}, {x: v for x, v in b.items() if x != k}
    ca, cb = a.get("model_config"), b.get("model_config")
    if ca == cb or not (isinstance(ca, dict) and isinstance(cb, dict)):
        return a, b
    from geomamba.config import with_defaults

    try:
        return {**a, "model_config": with_defaults(ca)}, {**b, "model_config": with_defaults(cb)}
    except (ValueError, TypeError):
        return a, b  # a config this build cannot read: compared as written


def _part_problems(name: str, parts: list[tuple]) -> list[str]:
    """Why the folders named ``name`` cannot be parts of one run: a field other than the jobs and
    seeds differs, or two parts play the same (job, seed)."""
    (d0, m0, st0, _, _) = parts[0]
    ident = _identity(m0)
    seen: dict[tuple[str, int], Path] = {}
    problems = []
    for d, m, st, ro, _ in parts:
        first, other = _comparable(ident, _identity(m))
        if other != first or st.sha256 != st0.sha256:
            keys = sorted(k for k in set(first) | set(other) if first.get(k) != other.get(k))
            problems.append(
                f"{d / 'run.json'}: run name {name!r} is also used by {d0 / 'run.json'}, and the two differ "
                f"in {', '.join(keys) or 'their suite'} (parts of one run differ only in their jobs and seeds)"
            )
            continue
        for key in dict.fromkeys(zip(ro.job_id, (int(s) for s in ro.seed), strict=True)):
            if key in seen and seen[key] != d:
                problems.append(
                    f"{d / 'run.json'}: run name {name!r} is also used by {seen[key] / 'run.json'}, and both "
                    f"play job {key[0]} with seed {key[1]} (parts of one run play disjoint jobs or seeds)"
                )
                break
            seen[key] = d
    return problems


def _uneven_seed_groups(suite: Suite, ro: Rollouts) -> list[str]:
    """Suite groups (``aligned``, ``inconsistent``) whose played jobs do not all have one seed set,
    each as 'group: {seeds}, {seeds}'."""
    df = pl.DataFrame({"job_id": ro.job_id, "seed": ro.seed}, schema={"job_id": pl.String, "seed": pl.Int64})
    sets = (
        df.group_by("job_id")
        .agg(pl.col("seed").sort().cast(pl.String).str.join(",").alias("seeds"))
        .join(suite.jobs.select("job_id", "group"), on="job_id")
    )
    out = []
    for group in sorted(set(sets["group"].to_list())):
        distinct = sets.filter(pl.col("group") == group)["seeds"].unique().sort().to_list()
        if len(distinct) > 1:
            out.append(f"{group}: " + ", ".join("{" + s + "}" for s in distinct))
    return out


def score_directory(root: str | Path, suite: str | Path | None = None, partial: bool = False) -> ScoreReport:
    """Score every run at or below ``root`` (docs/contracts.md, sections "Rollouts and results", "Scoring").

    Everything is read and validated before anything is scored; any problem raises
    :class:`ScoreInputError` listing them all (one line each, naming the file).
    """
    root = Path(root)
    override = Path(suite) if suite is not None else None
    run_dirs, problems, notes = find_runs(root)
    suites: dict[Path, Suite | None] = {}
    hashes: dict[Path, str | None] = {}
    loaded = []
    for run_dir in run_dirs:
        run, run_problems = _load_run(run_dir, override, suites, hashes)
        problems += run_problems
        if run is not None:
            loaded.append(run)
    loaded, merge_problems = merge_parts(loaded, partial)
    problems += merge_problems
    if problems:
        raise ScoreInputError(list(dict.fromkeys(problems)))  # one --suite's problem, once for all runs
    oracle = GeodesicOracle()
    report = ScoreReport(root, [], notes=list(notes))
    for run_dir, meta, st, ro, covered in loaded:
        per = score_rollouts(st, ro, oracle)
        report.runs.append(
            RunScore(
                meta["name"],
                run_dir,
                meta,
                st,
                per,
                score_groups(st, per),
                score_conditions(st, per),
                covered,
                st.jobs.height,
                ro,
            )
        )
        groups = report.runs[-1].groups
        by_seeds = {g: groups[g].seeds for g in ("aligned", "inconsistent") if groups[g].seeds}
        if len(set(by_seeds.values())) > 1:  # parts with other seeds for one group (merge_parts)
            report.notes.append(
                f"{meta['name']}: "
                + ", ".join(
                    f"the {g} group is over seed{'s' * (len(s) > 1)} {' '.join(map(str, s))}"
                    for g, s in by_seeds.items()
                )
            )
        if meta.get("jobs") in JOB_FILES:  # goinav eval --jobs val...: for model choice, never a test result
            report.notes.append(
                f"{meta['name']}: plays {JOB_SOURCES[meta['jobs']]} (goinav eval --jobs {meta['jobs']}), "
                "not its suite"
            )
        mismatch = int((per["success"] != per["reported_success"]).sum())
        if mismatch:
            report.notes.append(
                f"{meta['name']}: {mismatch} rollouts whose reported success differs from the recomputed one "
                "(the score uses the recomputed one)"
            )
    report.fields_computed = oracle.fields_computed
    return report


def _num(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def contract_json(report: ScoreReport) -> dict:
    """The score JSON of docs/contracts.md, section "Score JSON":
    {"runs": {name: {"groups": {...}, "jobs": {job_id: {seed: {...}}}}}}.

    Group figures are percent; per-rollout ``softspl`` is P * E in [0, 1]; ``d0``, ``dT`` and ``L``
    are metres (``null`` when infinite). Empty groups have null figures and ``jobs`` 0; a group
    without deformable jobs has a null ``crossing`` and ``crossing_jobs`` 0, a rollout of a job
    that is not deformable a null ``crossed``; ``receded`` and ``near_miss`` (percent per group, a
    bool per rollout) are null for unreachable starts.
    """
    runs = {}
    for run in report.runs:
        groups = {
            g: {
                "sr": s.sr,
                "sr_std": s.sr_std,
                "softspl": s.softspl,
                "softspl_std": s.softspl_std,
                "jobs": s.jobs,
                "crossing": s.crossing,
                "crossing_std": s.crossing_std,
                "crossing_jobs": s.crossing_jobs,
                "receded": s.receded,
                "receded_std": s.receded_std,
                "near_miss": s.near_miss,
                "near_miss_std": s.near_miss_std,
            }
            for g, s in run.groups.items()
        }
        jobs: dict[str, dict[str, dict]] = {}
        per = run.per_rollout.sort(["job_id", "seed"])
        for job_id, seed, success, softspl, d0, dT, L, crossed, receded, near_miss in per.select(
            ["job_id", "seed", "success", "softspl", "d0", "dT", "L", "crossed", "receded", "near_miss"]
        ).iter_rows():
            jobs.setdefault(job_id, {})[str(seed)] = {
                "success": bool(success),
                "softspl": float(softspl),
                "d0": _num(d0),
                "dT": _num(dT),
                "L": float(L),
                "crossed": crossed,
                "receded": receded,
                "near_miss": near_miss,
            }
        runs[run.name] = {"groups": groups, "jobs": jobs}
    return {"runs": runs}
