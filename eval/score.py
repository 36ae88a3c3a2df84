"""The GOI-NAV score: SR and SoftSPL from stored rollouts (paper A.1.6, A.1.7).

Implements docs/contracts.md, sections "Scoring", "Groups" and "Score JSON": success within
``success_radius`` ends a rollout, SoftSPL = P * E against the physical-scene geodesic oracle
(:mod:`eval.geodesic`), per-seed means over a group's jobs in percent, mean and sample sd over seeds.
The contract's decisions for d0 = 0, an unreachable start and infinite distances (``null`` in JSON)
are taken here. :func:`score_directory` reads and checks every run below a folder before scoring any;
:func:`contract_json` is the JSON.

This module imports only numpy, pyarrow and polars (and :mod:`eval.geodesic`, numpy only, and
:mod:`eval.rollouts`, the rollout columns, pyarrow only), so
another lab can score its rollouts without SAPIEN or torch; a subprocess test keeps it so.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from eval.geodesic import ROOM_HALF, GeodesicOracle
from eval.rollouts import SCORED_COLUMNS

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
    for col in ("physical_boxes", "map_boxes"):
        problems += _boxes_problems(table.column(col).to_pylist(), name, col, ids)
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
    if problems:
        raise ScoreInputError(problems)
    offsets = np.zeros(len(counts) + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    points = values.to_numpy(zero_copy_only=False).astype(np.float64, copy=False).reshape(-1, 2)
    success = table.column("success").to_numpy()
    return Rollouts(ids, seeds.astype(np.int64), offsets, points, np.asarray(success, dtype=bool))


def validate_rollouts(
    ro: Rollouts, suite: Suite, name: str, run_seeds: Sequence[int] | None, partial: bool
) -> tuple[list[str], int]:
    """Problems with rollouts against their suite; returns (problems, number of suite jobs covered)."""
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
    elif distinct and run_seeds is not None:
        have = [int(s) for s in distinct[0].split(",")]
        if sorted(set(run_seeds)) != have:
            problems.append(
                f"{name}: rollout seeds {have} differ from run.json seeds {sorted(set(run_seeds))}"
            )
    if len(ro) == 0:
        problems.append(f"{name}: no rollouts")
    covered = len(set(ro.job_id) & known)
    missing = [j for j in suite.job_ids if j not in set(ro.job_id)]
    if missing and not partial:
        problems.append(
            f"{name}: {len(missing)} of {len(known)} suite jobs have no rollouts (score with --partial to accept): {_examples(missing)}"
        )
    return problems, covered


# -------------------------------------------------------------------------------------- scoring


def score_rollouts(suite: Suite, ro: Rollouts, oracle: GeodesicOracle | None = None) -> pl.DataFrame:
    """Per-rollout metrics (one row per rollout, input order): job_id, seed, success, softspl, d0, dT,
    L, K, P, E. Vectorised over all rollouts; the oracle's fields are computed in one batch."""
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
            "reported_success": ro.reported_success,
        },
        schema_overrides={"job_id": pl.String},
    )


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


def mean_sd(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1; 0 for one value): the paper's "mean +- sd over seeds"."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        raise ValueError("no values")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def group_score(per_rollout: pl.DataFrame, job_ids: Iterable[str]) -> GroupScore:
    """SR and SoftSPL of the rollouts of ``job_ids``: per-seed means over jobs, then mean/sd over seeds."""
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
    return GroupScore(
        sr,
        sr_sd,
        sp,
        sp_sd,
        jobs,
        tuple(int(s) for s in per_seed["seed"]),
        tuple(per_seed["sr"].to_list()),
        tuple(per_seed["softspl"].to_list()),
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


def find_runs(root: Path) -> tuple[list[Path], list[str]]:
    """Run folders at or below ``root`` (folders holding run.json), and discovery problems."""
    if not root.exists():
        return [], [f"{root}: no such file or directory"]
    if root.is_file():
        return [], [f"{root}: expected a results directory or a run folder"]
    if (root / "run.json").is_file():
        runs = [root]
    else:
        runs = sorted(p.parent for p in root.rglob("run.json"))
    problems = []
    for p in sorted(root.rglob("rollouts.parquet")):
        if not (p.parent / "run.json").is_file():
            problems.append(f"{p.parent / 'run.json'}: missing run.json beside {p}")
    for r in runs:
        if not (r / "rollouts.parquet").is_file():
            problems.append(f"{r / 'rollouts.parquet'}: missing rollouts file for run {r / 'run.json'}")
    if not runs and not problems:
        problems.append(f"{root}: no run.json found (expected {root}/<run>/run.json or {root}/run.json)")
    return runs, problems


def read_run_json(path: Path) -> tuple[dict, list[str]]:
    """Parse and check run.json: ``name`` string, ``suite_sha256`` hex string, ``seeds`` list of ints,
    optional ``costs`` mapping of numbers."""
    name = str(path)
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return {}, [f"{name}: not valid JSON ({exc})"]
    if not isinstance(meta, dict):
        return {}, [f"{name}: expected a JSON object"]
    problems = []
    if not isinstance(meta.get("name"), str) or not meta.get("name"):
        problems.append(f"{name}: missing or empty string field 'name'")
    sha = meta.get("suite_sha256")
    if not isinstance(sha, str) or len(sha) != 64 or any(c not in "0123456789abcdefABCDEF" for c in sha):
        problems.append(f"{name}: 'suite_sha256' must be the 64-hex-digit sha256 of the suite file")
    seeds = meta.get("seeds")
    if (
        not isinstance(seeds, list)
        or not seeds
        or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds)
    ):
        problems.append(f"{name}: 'seeds' must be a non-empty list of integers")
    costs = meta.get("costs")
    if costs is not None:
        if not isinstance(costs, dict):
            problems.append(f"{name}: 'costs' must be an object")
        else:
            bad = [
                k
                for k in COST_KEYS
                if costs.get(k) is not None
                and (
                    isinstance(costs[k], bool)
                    or not isinstance(costs[k], int | float)
                    or not math.isfinite(costs[k])
                )
            ]
            if bad:
                problems.append(f"{name}: costs {bad} must be finite numbers")
    for key in ("suite", "dataset"):
        if key in meta and not isinstance(meta[key], str):
            problems.append(f"{name}: {key!r} must be a path string")
    return meta, problems


def resolve_suite_path(run_dir: Path, meta: dict, override: Path | None) -> tuple[Path | None, str | None]:
    """Where a run's suite is: ``--suite``, else run.json ``suite`` (the suite file), else run.json
    ``dataset`` (a dataset root holding suite.parquet). Relative paths are tried against the run
    folder first, then the current directory."""
    if override is not None:
        return override, None
    for key, leaf in (("suite", None), ("dataset", "suite.parquet")):
        value = meta.get(key)
        if isinstance(value, str) and value:
            p = Path(value)
            cands = [p] if p.is_absolute() else [run_dir / p, Path.cwd() / p]
            cands = [c / leaf if leaf else c for c in cands]
            for c in cands:
                if c.is_file():
                    return c, None
            return (
                None,
                f"{run_dir / 'run.json'}: {key} {value!r} does not lead to a suite file (tried {', '.join(map(str, cands))})",
            )
    return (
        None,
        f"{run_dir / 'run.json'}: names no suite: record 'suite' (file) or 'dataset' (root), or pass --suite",
    )


def _load_run(
    run_dir: Path,
    override: Path | None,
    partial: bool,
    suites: dict[Path, Suite | None],
    names: dict[str, Path],
) -> tuple[tuple | None, list[str]]:
    """(run_dir, meta, suite, rollouts, jobs covered) of one run folder, or None, and its problems.
    ``suites`` caches the suites read so far (None: unreadable); ``names`` the run names taken."""
    meta, problems = read_run_json(run_dir / "run.json")
    if problems:
        return None, problems
    if meta["name"] in names:
        return None, [
            f"{run_dir / 'run.json'}: run name {meta['name']!r} is also used by {names[meta['name']] / 'run.json'}"
        ]
    names[meta["name"]] = run_dir
    spath, err = resolve_suite_path(run_dir, meta, override)
    if err:
        return None, [err]
    assert spath is not None
    key = spath.resolve() if spath.exists() else spath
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
    if not (run_dir / "rollouts.parquet").is_file():
        return None, problems  # already reported by find_runs
    rname = str(run_dir / "rollouts.parquet")
    try:
        ro = rollouts_from_table(_read_parquet(run_dir / "rollouts.parquet", rname), rname)
    except ScoreInputError as exc:
        return None, problems + exc.problems
    ro_problems, covered = validate_rollouts(ro, st, rname, meta["seeds"], partial)
    if ro_problems:
        return None, problems + ro_problems
    return (run_dir, meta, st, ro, covered), problems


def score_directory(root: str | Path, suite: str | Path | None = None, partial: bool = False) -> ScoreReport:
    """Score every run at or below ``root`` (docs/contracts.md, sections "Rollouts and results", "Scoring").

    Everything is read and validated before anything is scored; any problem raises
    :class:`ScoreInputError` listing them all (one line each, naming the file).
    """
    root = Path(root)
    override = Path(suite) if suite is not None else None
    run_dirs, problems = find_runs(root)
    suites: dict[Path, Suite | None] = {}
    loaded = []
    names: dict[str, Path] = {}
    for run_dir in run_dirs:
        run, run_problems = _load_run(run_dir, override, partial, suites, names)
        problems += run_problems
        if run is not None:
            loaded.append(run)
    if problems:
        raise ScoreInputError(problems)
    oracle = GeodesicOracle()
    report = ScoreReport(root, [])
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
    are metres (``null`` when infinite). Empty groups have null figures and ``jobs`` 0.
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
            }
            for g, s in run.groups.items()
        }
        jobs: dict[str, dict[str, dict]] = {}
        per = run.per_rollout.sort(["job_id", "seed"])
        for job_id, seed, success, softspl, d0, dT, L in per.select(
            ["job_id", "seed", "success", "softspl", "d0", "dT", "L"]
        ).iter_rows():
            jobs.setdefault(job_id, {})[str(seed)] = {
                "success": bool(success),
                "softspl": float(softspl),
                "d0": _num(d0),
                "dT": _num(dT),
                "L": float(L),
            }
        runs[run.name] = {"groups": groups, "jobs": jobs}
    return {"runs": runs}
