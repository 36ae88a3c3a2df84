"""Synthetic suites, rollouts and run folders for the scorer's tests and bench/score.py.

Nothing here touches the simulator: jobs are job dicts of docs/contracts.md written by hand from the paper's
layout rules (A.1.1 barrier and start/goal ranges, A.1.2 conditions, A.1.6 composition), so the
scorer can be tested on its own. ``synthetic_suite_jobs()`` gives the 218-job A.1.6 composition over
30 test layouts; ``make_run`` writes ``run.json`` and ``rollouts.parquet`` the way docs/contracts.md says (format
tags included).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from eval.rollouts import FORMAT

# The vocabulary is the condition registry's (numpy only, no simulator), read at call time.
from goinav_sim.condition import aligned_variants, geometries, noises

TEST_LAYOUTS = tuple(range(90, 120))

BOX_TYPE = pa.struct(
    [
        ("kind", pa.string()),
        ("cx", pa.float64()),
        ("cz", pa.float64()),
        ("size_x", pa.float64()),
        ("size_z", pa.float64()),
        ("height", pa.float64()),
    ]
)
SUITE_SCHEMA = pa.schema(
    [
        ("job_id", pa.string()),
        ("group", pa.string()),
        ("aligned_variant", pa.string()),
        ("geometry", pa.string()),
        ("deformable", pa.bool_()),
        ("noise", pa.string()),
        ("layout_id", pa.int64()),
        ("start_x", pa.float64()),
        ("start_z", pa.float64()),
        ("goal_x", pa.float64()),
        ("goal_z", pa.float64()),
        ("physical_boxes", pa.list_(BOX_TYPE)),
        ("map_boxes", pa.list_(BOX_TYPE)),
        ("max_blocks", pa.int64()),
        ("success_radius", pa.float64()),
    ]
)
ROLLOUT_SCHEMA = pa.schema(
    [
        ("job_id", pa.string()),
        ("seed", pa.int64()),
        ("positions", pa.list_(pa.list_(pa.float64()))),
        ("success", pa.bool_()),
    ]
)


def box(kind: str, cx: float, cz: float, size_x: float, size_z: float, height: float = 2.0) -> dict:
    return {
        "kind": kind,
        "cx": float(cx),
        "cz": float(cz),
        "size_x": float(size_x),
        "size_z": float(size_z),
        "height": float(height),
    }


def condition_name(aligned_variant=None, geometry=None, deformable=False, noise=None) -> str:
    if aligned_variant is not None:
        return f"aligned-{aligned_variant}"
    return "+".join(p for p in (geometry, "deformable" if deformable else None, noise) if p)


def job(
    job_id: str,
    start: tuple[float, float],
    goal: tuple[float, float],
    physical: Sequence[dict],
    map_boxes: Sequence[dict] | None = None,
    aligned_variant: str | None = "canonical",
    geometry: str | None = None,
    deformable: bool = False,
    noise: str | None = None,
    layout_id: int = 0,
    max_blocks: int = 60,
    success_radius: float = 0.35,
) -> dict:
    """A job dict (docs/contracts.md); ``aligned_variant`` defaults to canonical unless a factor is given."""
    if geometry or deformable or noise:
        aligned_variant = None
    return {
        "job_id": job_id,
        "group": "aligned" if aligned_variant else "inconsistent",
        "aligned_variant": aligned_variant,
        "geometry": geometry,
        "deformable": bool(deformable),
        "noise": noise,
        "layout_id": int(layout_id),
        "start_x": float(start[0]),
        "start_z": float(start[1]),
        "goal_x": float(goal[0]),
        "goal_z": float(goal[1]),
        "physical_boxes": list(physical),
        "map_boxes": list(physical if map_boxes is None else map_boxes),
        "max_blocks": int(max_blocks),
        "success_radius": float(success_radius),
    }


def synthetic_job(layout_id: int, aligned_variant=None, geometry=None, deformable=False, noise=None) -> dict:
    """A job over a procedural layout following the paper's rules (A.1.1, A.1.2), no simulator needed."""
    rng = np.random.default_rng([layout_id, 4])
    width = rng.uniform(1.0, 1.3)
    bx = rng.uniform(-0.15, 0.15)
    start = (rng.uniform(-0.2, 0.2), rng.uniform(-1.15, -1.05))
    goal = (rng.uniform(-0.2, 0.2), rng.uniform(1.05, 1.15))
    shift = rng.uniform(-0.4, 0.4, size=2)
    side = (-1, -1, 0, 1, 1)[layout_id % 5]  # the 40/20/40 left/centre/right cycle
    kind = "deformable" if deformable else "rigid"
    barrier = box(kind, bx, 0.0, width, 0.04)
    shifted = box(kind, bx + shift[0], shift[1], width, 0.04)
    static = box("rigid", bx + side * 0.95, 0.55, 0.7, 0.08)
    dynamic = box("dynamic", 0.0, 0.75, 1.10, 0.08)
    physical, mapped = [barrier], [barrier]
    if aligned_variant == "matched_shuffled_barrier":
        physical = mapped = [shifted]
    elif aligned_variant == "matched_static_obstacle":
        physical = mapped = [barrier, static]
    elif geometry == "shuffled_physical_barrier":
        physical = [shifted]
    elif geometry == "shuffled_map_barrier":
        mapped = [shifted]
    elif geometry == "surprise_static_obstacle":
        physical = [barrier, static]
    elif geometry == "phantom_static_obstacle":
        mapped = [barrier, static]
    elif geometry == "surprise_dynamic_obstacle":
        physical = [barrier, dynamic]
    name = condition_name(aligned_variant, geometry, deformable, noise)
    return job(
        f"{name}-L{layout_id:03d}",
        start,
        goal,
        physical,
        mapped,
        aligned_variant=aligned_variant,
        geometry=geometry,
        deformable=deformable,
        noise=noise,
        layout_id=layout_id,
    )


def inconsistent_combinations() -> list[tuple[str | None, bool, str | None]]:
    out = []
    for g in (None, *geometries()):
        for d in (False, True):
            for n in (None, *noises()):
                if g is not None or d or n is not None:
                    out.append((g, d, n))
    return out


def synthetic_suite_jobs() -> list[dict]:
    """The A.1.6 composition: 10 layouts per aligned variant, 4 layouts per inconsistent condition."""
    jobs = []
    for v, variant in enumerate(aligned_variants()):
        for lay in TEST_LAYOUTS[10 * v : 10 * v + 10]:
            jobs.append(synthetic_job(lay, aligned_variant=variant))
    for c, (g, d, n) in enumerate(inconsistent_combinations()):
        for r in range(4):
            jobs.append(synthetic_job(TEST_LAYOUTS[(4 * c + r) % 30], geometry=g, deformable=d, noise=n))
    return jobs


def suite_table(jobs: Iterable[dict], schema: pa.Schema = SUITE_SCHEMA) -> pa.Table:
    jobs = list(jobs)
    return pa.Table.from_pylist([{k: j[k] for k in schema.names} for j in jobs], schema=schema)


def write_suite(path: Path, jobs: Iterable[dict]) -> str:
    """Write suite.parquet; returns the sha256 of its bytes."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(suite_table(jobs), path)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def rollouts_table(
    rows: Iterable[tuple[str, int, Sequence[Sequence[float]], bool]], schema: pa.Schema = ROLLOUT_SCHEMA
) -> pa.Table:
    rows = list(rows)
    return pa.Table.from_pylist(
        [
            {
                "job_id": j,
                "seed": int(s),
                "positions": [[float(x), float(z)] for x, z in np.asarray(p, dtype=float).reshape(-1, 2)],
                "success": bool(ok),
            }
            for j, s, p, ok in rows
        ],
        schema=schema,
    )


def with_format(table: pa.Table, tag: str | None = FORMAT) -> pa.Table:
    """``table`` with the rollouts format tag in its schema metadata (None: without one)."""
    meta = {k: v for k, v in (table.schema.metadata or {}).items() if k != b"format"}
    if tag is not None:
        meta[b"format"] = tag.encode()
    return table.replace_schema_metadata(meta or None)


def make_run(
    run_dir: Path,
    name: str,
    suite_path: Path,
    rows: Iterable[tuple[str, int, Sequence[Sequence[float]], bool]] | pa.Table,
    seeds: Sequence[int],
    costs: dict | None = None,
    suite_key: str = "suite",
    suite_sha256: str | None = None,
) -> Path:
    """Write ``run_dir/run.json`` and ``run_dir/rollouts.parquet`` (docs/contracts.md, "Rollouts and results")."""
    run_dir.mkdir(parents=True, exist_ok=True)
    table = rows if isinstance(rows, pa.Table) else rollouts_table(rows)
    pq.write_table(with_format(table), run_dir / "rollouts.parquet")
    meta = {
        "format": FORMAT,
        "name": name,
        "suite_sha256": suite_sha256 or hashlib.sha256(suite_path.read_bytes()).hexdigest(),
        "seeds": list(seeds),
        "model": "synthetic",
    }
    meta[suite_key] = str(suite_path if suite_key == "suite" else suite_path.parent)
    if costs is not None:
        meta["costs"] = costs
    (run_dir / "run.json").write_text(json.dumps(meta, indent=2))
    return run_dir


def _walk(
    points: Sequence[tuple[float, float]], step: float, rng: np.random.Generator, noise: float
) -> np.ndarray:
    """Positions along a polyline in blocks of about ``step`` m with Gaussian jitter, clipped to the room."""
    pts = [np.asarray(points[0], dtype=float)]
    for a, b in zip(points[:-1], points[1:], strict=True):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        for t in range(1, n + 1):
            pts.append(a + (b - a) * t / n + rng.normal(0.0, noise, 2))
    return np.clip(np.array(pts), -3.8, 3.8)


def synthetic_rollout(j: dict, seed: int, max_len: int = 70) -> np.ndarray:
    """A plausible rollout for a job: a detour round the primary barrier's end (or straight through a
    curtain), sometimes stalling, sometimes overshooting, occasionally longer than 60 blocks."""
    rng = np.random.default_rng([j["layout_id"], seed, len(j["job_id"]), sum(map(ord, j["job_id"]))])
    start = (j["start_x"], j["start_z"])
    goal = (j["goal_x"], j["goal_z"])
    b = j["physical_boxes"][0]
    mode = rng.integers(0, 5)
    if mode == 0 or b["kind"] == "deformable":
        route = [start, goal, (goal[0] + 0.5, goal[1] + 0.8)]
    elif mode == 4:
        route = [start, (start[0], -0.2), (start[0] + 0.1, -0.2)]  # stall against the barrier
    else:
        side = 1 if mode % 2 else -1
        x_end = b["cx"] + side * (b["size_x"] / 2 + 0.3)
        route = [start, (x_end, b["cz"] - 0.3), (x_end, b["cz"] + 0.3), goal]
    pos = _walk(route, rng.uniform(0.2, 0.4), rng, 0.02)
    if mode == 4:
        pos = (
            np.concatenate([pos, np.repeat(pos[-1:], max_len - len(pos) + 1, axis=0)])
            if len(pos) <= max_len
            else pos
        )
    return pos[: max_len + 1]


def synthetic_rollout_rows(
    jobs: Sequence[dict], seeds: Sequence[int]
) -> list[tuple[str, int, np.ndarray, bool]]:
    rows = []
    for j in jobs:
        for s in seeds:
            p = synthetic_rollout(j, s)
            ok = bool(
                np.any(np.hypot(p[1:61, 0] - j["goal_x"], p[1:61, 1] - j["goal_z"]) <= j["success_radius"])
            )
            rows.append((j["job_id"], s, p, ok))
    return rows


TRAINED_SEEDS = (42, 43)
"""The evaluation seeds of :func:`trained_run`."""


def reach(job: dict) -> np.ndarray:
    """A rollout straight from the start to the goal and staying there: a success."""
    a, b = np.array([job["start_x"], job["start_z"]]), np.array([job["goal_x"], job["goal_z"]])
    return np.vstack([a + (b - a) * t for t in np.linspace(0, 1, 11)] + [b] * 50)


def stall(job: dict) -> np.ndarray:
    """A rollout that stays at its start: a failure."""
    return np.repeat([[job["start_x"], job["start_z"]]], 61, axis=0)


def trained_run(
    path,
    name,
    suite,
    jobs,
    reached,
    train_seed,
    corrector=True,
    checkpoint_file=None,
    plays=None,
    seeds=TRAINED_SEEDS,
):
    """A run of a trained model (run.json's model_config with train.seed) that reaches the goal in
    the jobs of ``reached`` at every evaluation seed of ``seeds`` and stalls elsewhere; ``plays``:
    its jobs; ``checkpoint_file``: the checkpoint run.json records it played."""
    played = [j for j in jobs if plays is None or j["job_id"] in plays]
    rows = [(j["job_id"], s, reach(j) if j["job_id"] in reached else stall(j), j["job_id"] in reached)
            for j in played for s in seeds]  # fmt: skip
    run = make_run(path, name, suite, rows, seeds)
    meta = json.loads((run / "run.json").read_text())
    meta.update(
        policy="planner",
        checkpoint=f"runs/{name}",
        planner={"horizon": 4, "num_candidates": 64},
        model_config={
            "model": "geomamba",
            "corrector": {"enabled": corrector},
            "train": {"seed": train_seed},
        },
    )
    if checkpoint_file:
        meta["checkpoint_file"] = checkpoint_file
    (run / "run.json").write_text(json.dumps(meta))
    return run
