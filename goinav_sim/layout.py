"""Procedural base layouts of GOI-NAV (paper A.1.1, "Base layout").

A layout is the canonical scene before any inconsistency: the 8 m x 8 m room, one central barrier at
z = 0 (height 2.0 m, thickness 0.04 m, width ~ U(1.0, 1.3), centre x ~ U(-0.15, 0.15)), a start with
x ~ U(-0.20, 0.20), z ~ U(-1.15, -1.05) and a goal with x ~ U(-0.20, 0.20), z ~ U(1.05, 1.15).
:func:`sample_layout` is a pure function of ``layout_id``: one generator draws attempt after attempt
until the A.1.1 rejection rule (the start-goal segment crosses the barrier, a 0.23 m route remains
around each end) accepts one.

Why the rule is closed form here and never fires with the paper's ranges: docs/simulator.md, section
"Base layouts".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from goinav_sim import constants as C

SALT = 0x601A7  # "GOI-LAyouT": separates layout draws from every other stream seeded by small ints
MAX_ATTEMPTS = 1000


@dataclass(frozen=True)
class Layout:
    """One accepted base layout (A.1.1). Metres, world frame of docs/contracts.md; the barrier is at z = 0."""

    layout_id: int
    barrier_x: float
    barrier_width: float
    start_x: float
    start_z: float
    goal_x: float
    goal_z: float

    @property
    def start(self) -> tuple[float, float]:
        return (self.start_x, self.start_z)

    @property
    def goal(self) -> tuple[float, float]:
        return (self.goal_x, self.goal_z)


def _draw(rng: np.random.Generator) -> tuple[float, float, float, float, float, float]:
    width = rng.uniform(*C.BARRIER_WIDTH_RANGE)
    centre = rng.uniform(*C.BARRIER_CENTER_X_RANGE)
    sx = rng.uniform(*C.START_X_RANGE)
    sz = rng.uniform(*C.START_Z_RANGE)
    gx = rng.uniform(*C.GOAL_X_RANGE)
    gz = rng.uniform(*C.GOAL_Z_RANGE)
    return float(width), float(centre), float(sx), float(sz), float(gx), float(gz)


def point_rect_distance(x: float, z: float, cx: float, cz: float, hx: float, hz: float) -> float:
    """Euclidean distance from (x, z) to the axis-aligned rectangle of centre (cx, cz), half sizes (hx, hz)."""
    dx = max(abs(x - cx) - hx, 0.0)
    dz = max(abs(z - cz) - hz, 0.0)
    return math.hypot(dx, dz)


def segment_crosses_barrier(
    start: tuple[float, float], goal: tuple[float, float], barrier_x: float, barrier_width: float
) -> bool:
    """Whether the segment start-goal meets the barrier footprint (a thin rectangle at z = 0)."""
    (sx, sz), (gx, gz) = start, goal
    hz = C.BARRIER_THICKNESS / 2.0
    lo, hi = barrier_x - barrier_width / 2.0, barrier_x + barrier_width / 2.0
    if max(sz, gz) < -hz or min(sz, gz) > hz:
        return False
    if sz == gz:  # runs inside the barrier's z band
        return max(sx, gx) >= lo and min(sx, gx) <= hi
    # The x range of the segment inside the band |z| <= hz; it meets the barrier if it overlaps [lo, hi].
    t0 = (-hz - sz) / (gz - sz)
    t1 = (hz - sz) / (gz - sz)
    t0, t1 = sorted((min(max(t0, 0.0), 1.0), min(max(t1, 0.0), 1.0)))
    xa, xb = sorted((sx + t0 * (gx - sx), sx + t1 * (gx - sx)))
    return xb >= lo and xa <= hi


def routes_around_both_ends(
    start: tuple[float, float],
    goal: tuple[float, float],
    barrier_x: float,
    barrier_width: float,
    clearance: float = C.AGENT_RADIUS + C.PLANNER_CLEARANCE,
    barrier_z: float = 0.0,
) -> bool:
    """Whether a disk of radius ``clearance`` can go from start to goal around the left and the right end.

    Exact for the room with one axis-aligned barrier (centre ``(barrier_x, barrier_z)``, thickness
    0.04 m, inside the room): start and goal are free (from barrier and walls) and the gap between
    each barrier end and its side wall admits the disk.
    """
    hx, hz = barrier_width / 2.0, C.BARRIER_THICKNESS / 2.0
    wall = C.ROOM_HALF - clearance
    for x, z in (start, goal):
        if abs(x) > wall or abs(z) > wall:
            return False
        if point_rect_distance(x, z, barrier_x, barrier_z, hx, hz) < clearance:
            return False
    left_gap = (barrier_x - hx) - (-C.ROOM_HALF)
    right_gap = C.ROOM_HALF - (barrier_x + hx)
    return min(left_gap, right_gap) >= 2.0 * clearance


def layout_is_valid(
    barrier_x: float, barrier_width: float, start: tuple[float, float], goal: tuple[float, float]
) -> bool:
    """The A.1.1 rejection rule: the direct segment crosses the barrier and both end routes are open."""
    return segment_crosses_barrier(start, goal, barrier_x, barrier_width) and routes_around_both_ends(
        start, goal, barrier_x, barrier_width
    )


def sample_layout_with_attempts(layout_id: int) -> tuple[Layout, int]:
    """:func:`sample_layout` plus how many draws it took (1 = accepted at once); for rejection statistics."""
    if isinstance(layout_id, bool) or not isinstance(layout_id, int | np.integer) or layout_id < 0:
        raise ValueError(f"layout_id must be a non-negative integer, got {layout_id!r}")
    layout_id = int(layout_id)
    rng = np.random.default_rng([layout_id, SALT])
    for attempt in range(MAX_ATTEMPTS):
        width, centre, sx, sz, gx, gz = _draw(rng)
        if layout_is_valid(centre, width, (sx, sz), (gx, gz)):
            return Layout(layout_id, centre, width, sx, sz, gx, gz), attempt + 1
    raise RuntimeError(f"layout {layout_id}: no valid draw in {MAX_ATTEMPTS} attempts")  # pragma: no cover


def sample_layout(layout_id: int) -> Layout:
    """The base layout of ``layout_id`` (A.1.1): a pure function of the id, see the module docstring."""
    return sample_layout_with_attempts(layout_id)[0]
