"""Jobs: the one scene description of GOI-NAV (paper 4, A.1.1-A.1.6; docs/contracts.md, section "The job").

``make_job(layout_id, condition)`` samples the layout, applies the condition's scene variants
(:mod:`goinav_sim.inconsistencies`) and returns the plain dict every other part reads: the simulator
builds ``physical_boxes``, the prior is built from ``map_boxes``, the scorer's oracle reads
``physical_boxes``. Visual noise is only named here. :func:`validate_job` checks every contract column.

Readers may rely on: ``physical_boxes[0]`` and ``map_boxes[0]`` are the primary barrier; ``job_id``
is ``"L{layout_id:04d}-{condition.name}"``; every value is a plain JSON/Parquet-safe Python value.
More: docs/simulator.md, section "Jobs".
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from goinav_sim import constants as C
from goinav_sim.condition import Condition, aligned_variants, geometries, noises
from goinav_sim.inconsistencies import build_scene
from goinav_sim.inconsistencies.base import Box
from goinav_sim.layout import sample_layout

__all__ = [
    "JOB_COLUMNS",
    "Box",
    "check_job_feasible",
    "default_job",
    "job_boxes",
    "job_condition",
    "job_id",
    "make_job",
    "validate_job",
]

# The docs/contracts.md job columns, in its order.
JOB_COLUMNS = (
    "job_id",
    "group",
    "aligned_variant",
    "geometry",
    "deformable",
    "noise",
    "layout_id",
    "start_x",
    "start_z",
    "goal_x",
    "goal_z",
    "physical_boxes",
    "map_boxes",
    "max_blocks",
    "success_radius",
)
BOX_FIELDS = ("kind", "cx", "cz", "size_x", "size_z", "height")


def job_id(layout_id: int, condition: Condition) -> str:
    """Stable, human-readable id of (layout, condition)."""
    return f"L{int(layout_id):04d}-{condition.name}"


def make_job(layout_id: int, condition: Condition | str) -> dict:
    """The job of ``layout_id`` under ``condition`` (a :class:`Condition` or its ``name``).

    Pure: the same arguments give the same dict (and the same JSON bytes) in any process.
    """
    if isinstance(condition, str):
        condition = Condition.parse(condition)
    if not isinstance(condition, Condition):
        raise ValueError(f"condition must be a Condition or a condition name, got {condition!r}")
    layout = sample_layout(layout_id)
    physical, mapped = build_scene(layout, condition)
    return {
        "job_id": job_id(layout.layout_id, condition),
        "group": condition.group,
        "aligned_variant": condition.aligned_variant,
        "geometry": condition.geometry,
        "deformable": bool(condition.deformable),
        "noise": condition.noise,
        "layout_id": int(layout.layout_id),
        "start_x": float(layout.start_x),
        "start_z": float(layout.start_z),
        "goal_x": float(layout.goal_x),
        "goal_z": float(layout.goal_z),
        "physical_boxes": [b.to_dict() for b in physical],
        "map_boxes": [b.to_dict() for b in mapped],
        "max_blocks": int(C.MAX_BLOCKS),
        "success_radius": float(C.SUCCESS_RADIUS),
    }


def default_job(seed: int) -> dict:
    """The job ``GoinavEnv.reset(seed=seed)`` plays when no job is given: the aligned canonical
    condition on layout ``seed`` itself (the seed *is* the layout id, so any seed names a valid,
    reproducible layout and ``default_job(s) == make_job(s, "aligned-canonical")``).
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    return make_job(int(seed), Condition(aligned_variant="canonical"))


def job_condition(job: dict) -> Condition:
    """The :class:`Condition` a job carries (its name is the ``job_id`` suffix for jobs from make_job)."""
    return Condition(
        aligned_variant=job.get("aligned_variant"),
        geometry=job.get("geometry"),
        deformable=bool(job.get("deformable", False)),
        noise=job.get("noise"),
    )


# ---- validation --------------------------------------------------------------------------------------


def _int(job: dict, key: str) -> int:
    v = job[key]
    if isinstance(v, bool | np.bool_) or not isinstance(v, int | np.integer):
        raise ValueError(f"job column {key!r} must be an integer, got {type(v).__name__} {v!r}")
    return int(v)


def _float(value: Any, what: str) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{what} must be a number, got {type(value).__name__} {value!r}")
    f = float(value)
    if not math.isfinite(f):
        raise ValueError(f"{what} must be finite, got {f!r}")
    return f


def _opt_str(job: dict, key: str, vocabulary: tuple[str, ...]) -> str | None:
    v = job[key]
    if v is None:
        return None
    if not isinstance(v, str) or v not in vocabulary:
        raise ValueError(f"job column {key!r} must be null or one of {vocabulary}, got {v!r}")
    return v


def _boxes(job: dict, key: str, allowed_kinds: tuple[str, ...]) -> list[dict]:
    raw = job[key]
    if isinstance(raw, np.ndarray):
        raw = list(raw)
    if not isinstance(raw, list | tuple) or len(raw) == 0:
        raise ValueError(f"job column {key!r} must be a non-empty list of boxes (the primary barrier first)")
    out = []
    for n, b in enumerate(raw):
        where = f"{key}[{n}]"
        if not isinstance(b, dict):
            raise ValueError(f"{where} must be a mapping with {BOX_FIELDS}, got {type(b).__name__}")
        missing = [f for f in BOX_FIELDS if f not in b]
        extra = [f for f in b if f not in BOX_FIELDS]
        if missing or extra:
            raise ValueError(f"{where}: missing fields {missing}, unknown fields {extra}")
        kind = b["kind"]
        if not isinstance(kind, str) or kind not in allowed_kinds:
            raise ValueError(f"{where}.kind must be one of {allowed_kinds}, got {kind!r}")
        box = {"kind": kind}
        for f in BOX_FIELDS[1:]:
            box[f] = _float(b[f], f"{where}.{f}")
        for f in ("size_x", "size_z", "height"):
            if box[f] <= 0.0:
                raise ValueError(f"{where}.{f} must be > 0, got {box[f]}")
        for f in ("cx", "cz"):
            if abs(box[f]) > C.ROOM_HALF:
                raise ValueError(f"{where}.{f} = {box[f]} lies outside the room [-4, 4]")
        if box["height"] > C.WALL_HEIGHT:
            raise ValueError(f"{where}.height = {box['height']} exceeds the wall height {C.WALL_HEIGHT}")
        out.append(box)
    return out


def validate_job(job: dict) -> dict:
    """Check every docs/contracts.md column of ``job`` (presence, type, vocabulary, range) and return a
    normalised copy (plain Python types, e.g. after a Parquet round trip with numpy scalars).

    Raises ``ValueError`` whose message names the offending column. Columns beyond the contract (a
    suite may carry e.g. a split) are kept unchanged.
    """
    if not isinstance(job, dict):
        raise ValueError(f"a job must be a mapping, got {type(job).__name__}")
    missing = [k for k in JOB_COLUMNS if k not in job]
    if missing:
        raise ValueError(f"job is missing columns {missing}")
    out = dict(job)
    if not isinstance(job["job_id"], str) or not job["job_id"].strip():
        raise ValueError(f"job column 'job_id' must be a non-empty string, got {job['job_id']!r}")
    aligned = _opt_str(job, "aligned_variant", aligned_variants())
    geometry = _opt_str(job, "geometry", geometries())
    noise = _opt_str(job, "noise", noises())
    if not isinstance(job["deformable"], bool | np.bool_):
        raise ValueError(f"job column 'deformable' must be a bool, got {job['deformable']!r}")
    deformable = bool(job["deformable"])
    try:
        condition = Condition(aligned_variant=aligned, geometry=geometry, deformable=deformable, noise=noise)
    except ValueError as e:
        raise ValueError(f"job condition columns are inconsistent: {e}") from None
    if job["group"] != condition.group:
        raise ValueError(f"job column 'group' is {job['group']!r} but the condition is {condition.group!r}")
    layout_id = _int(job, "layout_id")
    if layout_id < 0:
        raise ValueError(f"job column 'layout_id' must be >= 0, got {layout_id}")
    inner = C.ROOM_HALF - C.AGENT_RADIUS
    for k in ("start_x", "start_z", "goal_x", "goal_z"):
        v = _float(job[k], f"job column {k!r}")
        if abs(v) > inner:
            raise ValueError(f"job column {k!r} = {v} puts the agent through a wall (|v| <= {inner})")
        out[k] = v
    max_blocks = _int(job, "max_blocks")
    if max_blocks < 1:
        raise ValueError(f"job column 'max_blocks' must be >= 1, got {max_blocks}")
    radius = _float(job["success_radius"], "job column 'success_radius'")
    if radius <= 0.0:
        raise ValueError(f"job column 'success_radius' must be > 0, got {radius}")
    out["physical_boxes"] = _boxes(job, "physical_boxes", C.BOX_KINDS)
    # The prior is static (A.1.1): a moving obstacle cannot be mapped.
    out["map_boxes"] = _boxes(job, "map_boxes", ("rigid", "deformable"))
    out.update(
        job_id=job["job_id"],
        group=condition.group,
        aligned_variant=aligned,
        geometry=geometry,
        deformable=deformable,
        noise=noise,
        layout_id=layout_id,
        max_blocks=max_blocks,
        success_radius=radius,
    )
    return {k: out[k] for k in (*JOB_COLUMNS, *(k for k in out if k not in JOB_COLUMNS))}


def job_boxes(job: dict, which: str = "physical") -> list[Box]:
    """The job's ``physical_boxes`` or ``map_boxes`` as :class:`Box` objects."""
    if which not in ("physical", "map"):
        raise ValueError(f"which must be 'physical' or 'map', got {which!r}")
    return [Box.from_dict(b) for b in job[f"{which}_boxes"]]


def check_job_feasible(job: dict) -> None:
    """Raise ``ValueError`` unless the job is playable with the planner's clearance (A.1.1, A.1.5):

    start and goal lie at least ``AGENT_RADIUS + PLANNER_CLEARANCE`` from every box of the physical
    scene and of the map (for the dynamic obstacle, from its whole swept band), and A* on the
    planner's grid finds a route from start to goal in both the physical scene and the map.
    Every job ``make_job`` builds passes (tests/test_jobs.py); use it on jobs from elsewhere.
    """
    from goinav_sim.oracle import CLEARANCE, PLAN_BLOCKING, OccupancyGrid, astar

    start = (float(job["start_x"]), float(job["start_z"]))
    goal = (float(job["goal_x"]), float(job["goal_z"]))
    for which in ("physical_boxes", "map_boxes"):
        for n, b in enumerate(job[which]):
            sweep = C.DYNAMIC_OBSTACLE_AMPLITUDE if b["kind"] == "dynamic" else 0.0
            for label, (px, pz) in (("start", start), ("goal", goal)):
                dx = max(abs(px - b["cx"]) - b["size_x"] / 2.0 - sweep, 0.0)
                dz = max(abs(pz - b["cz"]) - b["size_z"] / 2.0, 0.0)
                if math.hypot(dx, dz) < CLEARANCE:
                    raise ValueError(f"{job['job_id']}: the {label} is within {CLEARANCE} m of {which}[{n}]")
        grid = OccupancyGrid.from_boxes(job[which], blocking=PLAN_BLOCKING)
        if astar(grid, start, goal) is None:
            raise ValueError(f"{job['job_id']}: no collision-free route from start to goal in {which}")
