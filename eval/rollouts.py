"""The rollouts file: its columns (the one definition the runner writes and the scorer checks), the
row of one finished (job, seed), and its IO (``rollouts.parquet`` and the resume side-car).

Columns, in file order: ``job_id``, ``seed``, ``positions`` (the start and the position after every
executed block), ``success`` (as the simulator reported it), ``blocks``, ``collided`` and ``clipped``
per block, ``collisions``, and the per-block timings ``policy_ms`` and ``sim_ms``. The scorer needs
only the four marked ``scored``; the rest are diagnostics.

Imports only pyarrow (no torch, no SAPIEN): :mod:`eval.score` reads its columns from here. The
format: docs/contracts.md, section "Rollouts and results".
"""

from __future__ import annotations

import io
import json
import os
import re
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from goinav_sim.files import write_atomic  # stdlib only: the scorer imports this module

FORMAT_NAME = "goinav-rollouts"
FORMAT_MAJOR = 1
"""The major version this code writes and reads; a reader refuses another major, accepts any minor."""
FORMAT = f"{FORMAT_NAME}/{FORMAT_MAJOR}"
"""The tag in run.json ``format`` and in the ``format`` key of rollouts.parquet's schema metadata."""
SIDE_CAR = "rollouts.partial.jsonl"
"""Finished rollouts of an unfinished run, one JSON row a line (appended and flushed each)."""

JOB_SOURCES = {
    "suite": "the dataset's suite",
    "val": "the dataset's validation jobs",
    "val-suite": "the suite's conditions on the validation layouts",
}
"""Where ``goinav eval --jobs`` takes a run's jobs (run.json ``jobs``, absent for the suite, the test
set): the validation sources choose a checkpoint, seed or setting without it (docs/evaluation.md,
"Validation jobs")."""
JOB_FILES = {"val": "val_jobs.parquet", "val-suite": "val_suite_jobs.parquet"}
"""The run-folder file a validation source's jobs are written to (run.json names it as the run's suite)."""


def check_job_source(source: str, option: str = "--jobs") -> str:
    """``source`` if it is one of :data:`JOB_SOURCES`, else a ValueError in the CLI grammar's wording
    ("unknown OPTION 'x' (choose from ...)"), the one check behind ``goinav eval --jobs`` and
    ``goinav diagnose --ranking-jobs``."""
    if source not in JOB_SOURCES:
        raise ValueError(f"unknown {option} {source!r} (choose from {', '.join(JOB_SOURCES)})")
    return source


@dataclass(frozen=True)
class RolloutColumn:
    """One column of ``rollouts.parquet``."""

    name: str
    """Column name."""
    kind: str
    """Logical type, a key of :data:`ARROW_TYPES` (the scorer checks the scored ones by kind)."""
    scored: bool
    """Whether the scorer needs it (another lab's rollouts must carry at least these)."""


ARROW_TYPES: dict[str, pa.DataType] = {
    "str": pa.string(),
    "int64": pa.int64(),
    "bool": pa.bool_(),
    "positions": pa.list_(pa.list_(pa.float64())),
    "bool_list": pa.list_(pa.bool_()),
    "float_list": pa.list_(pa.float64()),
}
"""The arrow type the runner writes for each kind."""

ROLLOUT_COLUMNS: tuple[RolloutColumn, ...] = (
    RolloutColumn("job_id", "str", True),
    RolloutColumn("seed", "int64", True),
    RolloutColumn("positions", "positions", True),
    RolloutColumn("success", "bool", True),
    RolloutColumn("blocks", "int64", False),
    RolloutColumn("collided", "bool_list", False),
    RolloutColumn("clipped", "bool_list", False),
    RolloutColumn("collisions", "int64", False),
    RolloutColumn("policy_ms", "float_list", False),
    RolloutColumn("sim_ms", "float_list", False),
)

ROW_KEYS: tuple[str, ...] = tuple(c.name for c in ROLLOUT_COLUMNS)
SCORED_COLUMNS: dict[str, str] = {c.name: c.kind for c in ROLLOUT_COLUMNS if c.scored}
"""What the scorer requires: column name -> kind."""


def format_problem(tag: object) -> str | None:
    """Why ``tag`` is not a format this code reads (None if it is): ``goinav-rollouts/<major>`` or
    ``goinav-rollouts/<major>.<minor>`` with major :data:`FORMAT_MAJOR`."""
    if tag is None:
        return f"missing format tag (expected {FORMAT})"
    name, _, version = str(tag).partition("/")
    major = version.split(".")[0]
    if name != FORMAT_NAME or not major.isdigit() or not all(p.isdigit() for p in version.split(".")):
        return f"format {str(tag)!r} is not a {FORMAT_NAME}/<version> tag (expected {FORMAT})"
    if int(major) != FORMAT_MAJOR:
        return f"format {str(tag)!r} has major version {int(major)}; this goinav reads {FORMAT} only"
    return None


def rollouts_schema() -> pa.Schema:
    """The schema of the ``rollouts.parquet`` the runner writes."""
    return pa.schema([(c.name, ARROW_TYPES[c.kind]) for c in ROLLOUT_COLUMNS], metadata={"format": FORMAT})


@dataclass
class Rollout:
    """One finished (job, seed): the row of rollouts.parquet."""

    job_id: str
    seed: int
    positions: list[list[float]]
    success: bool
    collided: list[bool] = field(default_factory=list)
    clipped: list[bool] = field(default_factory=list)
    policy_ms: list[float] = field(default_factory=list)
    sim_ms: list[float] = field(default_factory=list)

    @property
    def blocks(self) -> int:
        return len(self.positions) - 1

    def row(self) -> dict[str, Any]:
        return {
            "job_id": self.job_id,
            "seed": int(self.seed),
            "positions": [[float(x), float(z)] for x, z in self.positions],
            "success": bool(self.success),
            "blocks": self.blocks,
            "collided": [bool(c) for c in self.collided],
            "clipped": [bool(c) for c in self.clipped],
            "collisions": int(sum(bool(c) for c in self.collided)),
            "policy_ms": [float(t) for t in self.policy_ms],
            "sim_ms": [float(t) for t in self.sim_ms],
        }


def validate_row(row: Any) -> dict:
    """``row`` if it is a well-formed rollout row (from a worker or the side-car), else ValueError."""
    if not isinstance(row, dict) or set(row) != set(ROW_KEYS):
        raise ValueError("malformed rollout row")
    if not isinstance(row["job_id"], str) or not isinstance(row["seed"], int):
        raise ValueError("malformed rollout row")
    pos = row["positions"]
    if not pos or any(len(p) != 2 for p in pos) or len(row["collided"]) != len(pos) - 1:
        raise ValueError("malformed rollout positions")
    return row


_TEMPORARY = re.compile(r"\.(.+)\.\d+\.tmp(\.\w+)?")  # goinav_sim.files.temporary_name


def write_failure(exc: OSError, path: str | os.PathLike | None = None) -> str:
    """One line for a write that failed (full disk, no permission): ``<reason> writing <path>``, e.g.
    ``no space left on device writing results/a/run.json``; ``path`` defaults to the error's file,
    and a temporary is named by its target (the temporary itself is already removed)."""
    reason = os.strerror(exc.errno).lower() if exc.errno else (str(exc).splitlines() or ["error"])[0]
    target = path if path is not None else exc.filename
    if target is None:
        return reason
    target = Path(os.fsdecode(target))
    m = _TEMPORARY.fullmatch(target.name)
    return f"{reason} writing {target.with_name(m.group(1)) if m else target}"


@contextmanager
def naming(path: str | os.PathLike) -> Iterator[None]:
    """An OSError without a file name (a failed write to an open file has none) gets ``path``, so
    :func:`write_failure` can say what could not be written."""
    try:
        yield
    except OSError as exc:
        if exc.filename is not None or exc.errno is None:
            raise
        raise OSError(exc.errno, exc.strerror, os.fspath(path)) from exc


def write_rollouts(path: Path, rows: Sequence[dict]) -> None:
    """rollouts.parquet, atomically (write to a temporary file, then rename)."""
    table = pa.Table.from_pylist(list(rows), schema=rollouts_schema())
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd", compression_level=3)
    with naming(path):
        write_atomic(path, buf.getvalue())


def read_rollouts(path: Path) -> list[dict]:
    """The rows of a rollouts.parquet this runner wrote (every column, validated)."""
    table = pq.read_table(path)
    if set(table.column_names) != set(ROW_KEYS):
        raise ValueError(f"{path}: unexpected columns {table.column_names}")
    return [validate_row(r) for r in table.to_pylist()]


def read_sidecar(path: Path) -> list[dict]:
    """The complete rows of a side-car; reading stops at the first line an interruption cut short."""
    rows = []
    if not path.exists():
        return rows
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.endswith("\n"):
                break  # a line cut short by an interruption: that rollout is redone
            try:
                rows.append(validate_row(json.loads(line)))
            except (ValueError, json.JSONDecodeError):
                break
    return rows
