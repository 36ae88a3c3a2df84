"""The five privileged behaviour policies of GOI-NAV's training data (paper A.1.5).

1. ``shortest``: the shortest collision-free detour (the shorter end route around the barrier);
2. ``alternate``: the alternate-side detour (around the other end);
3. ``shortest_noisy``: the shortest detour with its intermediate keypoints perturbed by zero-mean
   Gaussian noise of sd 0.035 m, redrawn until the route keeps the planner clearance;
4. ``alternate_noisy``: the same for the alternate detour;
5. the direct contact probe, which "moves directly toward the goal and intentionally attempts
   interaction with the central barrier", in three approaches ("direct, oblique right, and oblique
   left", used for deformable scenes): ``probe``, ``probe_left``, ``probe_right``.

Interface: ``make_policy(name, job, seed)`` returns a :class:`Policy`; ``policy.act(position_xz, block)``
gives the next world-frame displacement (float64, norm <= 0.4 m) from the agent's *measured* position,
and ``policy.done`` turns true when it has nothing more to do. A policy is a deterministic function of
``(name, job, seed)`` and the positions it is shown; only the noisy detours use the seed (through
``np.random.default_rng([POLICY_SALT, seed, policy index])``).

Detours plan with :mod:`goinav_sim.oracle` on the job's physical geometry (rigid boxes and the
deformable curtain block; see the oracle's module docstring) and follow the keypoints with
:class:`~goinav_sim.oracle.WaypointFollower`. They are done once the goal keypoint is reached.

Contact probes. The direct probe (``probe``) pushes from the start along the fixed start-goal direction
u, which the layout rule makes cross the barrier. An oblique probe first walks to a staging point and
pushes from there along u at ``PROBE_OBLIQUE_DEG`` = 30 degrees off the barrier normal, heading toward
-x (``probe_left``) or +x (``probe_right``); the line of u meets the barrier's centre line at X, the
point where the direct line crosses it pulled at least ``PROBE_END_MARGIN`` (one agent radius) inside
the barrier's ends so the whole body meets the barrier and not an end, and the staging point is
``PROBE_STAGE_DISTANCE`` = 0.8 m back from X along u. The push goes on until the agent is past the
primary barrier (its centre beyond the far face by the agent radius) or has been stalled for
``PROBE_STALL_BLOCKS`` = 4 consecutive blocks (a block is blocked when it advances less than
``PROBE_BLOCKED_FRACTION`` = half of the commanded push along u; sliding along a face counts as
blocked), at most ``PROBE_MAX_PUSH_BLOCKS`` pushes; once past, the probe heads straight for the goal.
In rigid scenes it pushes into the barrier and stops once stalled. In GoinavEnv a push held at the
face slides along it by about the push's tangential part (2-20 cm a block), so an oblique probe often
slides off the barrier's end within its four blocked pushes and then goes on to the goal (measured on
layouts 0-9: the direct probe stops at the face after 6 blocks; the oblique ones reach the goal in
40-70% of layouts, contact made in all). In deformable scenes it passes through the curtain and goes
on to the goal.

Dynamic-obstacle scenes: the oracle has no space-time planning (A.1.7), so every policy ignores the
moving obstacle: detours plan on the static geometry and follow their keypoints, probes push as
usual. Meetings with the obstacle (pushes, blocked blocks) are kept as contact data, as A.1.5 keeps
routes that collide with surprise obstacles. The closed-loop follower re-aims from wherever a push
leaves the agent.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod

import numpy as np

from goinav_sim import constants as C
from goinav_sim.oracle import WaypointFollower, plan_route

POLICIES = (
    "shortest",
    "alternate",
    "shortest_noisy",
    "alternate_noisy",
    "probe",
    "probe_left",
    "probe_right",
)
# The five behaviours of A.1.5 and the names that realise each.
PAPER_POLICIES = {
    "shortest detour": ("shortest",),
    "alternate-side detour": ("alternate",),
    "perturbed shortest detour": ("shortest_noisy",),
    "perturbed alternate detour": ("alternate_noisy",),
    "direct contact probe": ("probe", "probe_left", "probe_right"),
}
POLICY_SALT = 0x9011C7
PROBE_OBLIQUE_DEG = 30.0
PROBE_END_MARGIN = C.AGENT_RADIUS  # the centre crosses the barrier line this far inside its end
PROBE_STAGE_DISTANCE = 0.8  # m from the staging point to the barrier line, along the push
PROBE_BLOCKED_FRACTION = 0.5  # a push that advances less than this share of its length along u is blocked
PROBE_STALL_BLOCKS = 4
PROBE_MAX_PUSH_BLOCKS = 30  # phase 1 never outlasts half the episode budget
FOLLOW_TOLERANCE = 0.03


class Policy(ABC):
    """A behaviour policy bound to one job."""

    name: str

    def __init__(self, name: str, job: dict):
        self.name = name
        self.job = job
        self.goal = (float(job["goal_x"]), float(job["goal_z"]))

    @abstractmethod
    def act(self, position_xz: tuple[float, float], block: int) -> np.ndarray:
        """The displacement for action block ``block`` from the measured ``position_xz``; norm <= 0.4 m."""

    @property
    @abstractmethod
    def done(self) -> bool:
        """True when the policy has nothing more to do (the caller ends the episode)."""


class DetourPolicy(Policy):
    """Follows an oracle detour (possibly perturbed) to the goal."""

    def __init__(self, name: str, job: dict, route: list[tuple[float, float]]):
        super().__init__(name, job)
        self.route = route
        self.follower = WaypointFollower(route, tolerance=FOLLOW_TOLERANCE)

    def act(self, position_xz, block):
        return self.follower.act((float(position_xz[0]), float(position_xz[1])))

    @property
    def done(self) -> bool:
        return self.follower.done


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(*v))
    return v / n if n > 0 else np.array([0.0, 1.0])


def _crossing(job: dict) -> np.ndarray:
    """X: where the direct start-goal line meets the barrier's centre line, clamped inside its ends."""
    start = np.array([job["start_x"], job["start_z"]], dtype=np.float64)
    goal = np.array([job["goal_x"], job["goal_z"]], dtype=np.float64)
    b = job["physical_boxes"][0]
    t = (b["cz"] - start[1]) / (goal[1] - start[1]) if goal[1] != start[1] else 0.0
    x = start[0] + t * (goal[0] - start[0])
    lo = b["cx"] - b["size_x"] / 2.0 + PROBE_END_MARGIN
    hi = b["cx"] + b["size_x"] / 2.0 - PROBE_END_MARGIN
    x = min(max(x, lo), hi) if lo <= hi else b["cx"]
    return np.array([x, b["cz"]], dtype=np.float64)


def probe_direction(job: dict, approach: str) -> np.ndarray:
    """Unit push direction of the contact probe: "direct", "left" or "right" (see the module docstring)."""
    if approach == "direct":
        start = np.array([job["start_x"], job["start_z"]], dtype=np.float64)
        goal = np.array([job["goal_x"], job["goal_z"]], dtype=np.float64)
        return _unit(goal - start)
    if approach not in ("left", "right"):
        raise ValueError(f"approach must be 'direct', 'left' or 'right', got {approach!r}")
    angle = math.radians(PROBE_OBLIQUE_DEG) * (-1.0 if approach == "left" else 1.0)
    toward_goal = 1.0 if job["goal_z"] >= job["physical_boxes"][0]["cz"] else -1.0
    return np.array([math.sin(angle), toward_goal * math.cos(angle)], dtype=np.float64)


def probe_staging_point(job: dict, approach: str) -> tuple[float, float] | None:
    """Where an oblique probe starts its push (None for the direct probe, which pushes from the start)."""
    if approach == "direct":
        return None
    p = _crossing(job) - PROBE_STAGE_DISTANCE * probe_direction(job, approach)
    return (float(p[0]), float(p[1]))


class ProbePolicy(Policy):
    """Pushes along a fixed direction into the primary barrier, then (once past it) heads for the goal."""

    def __init__(self, name: str, job: dict, approach: str):
        super().__init__(name, job)
        self.approach = approach
        self.direction = probe_direction(job, approach)
        b = job["physical_boxes"][0]
        start_z = float(job["start_z"])
        side = 1.0 if b["cz"] >= start_z else -1.0
        # Past the barrier: the body centre beyond its far face by the agent radius.
        self._far = float(b["cz"] + side * (b["size_z"] / 2.0 + C.AGENT_RADIUS))
        self._side = side
        stage = probe_staging_point(job, approach)
        self._stage = None if stage is None else WaypointFollower([stage], tolerance=FOLLOW_TOLERANCE)
        self.phase = "push" if stage is None else "stage"
        self.stalled = 0
        self.push_blocks = 0
        self._last: tuple[float, float] | None = None
        self._last_cmd = 0.0
        self._final = WaypointFollower([self.goal], tolerance=FOLLOW_TOLERANCE)
        self._done = False

    def act(self, position_xz, block):
        pos = (float(position_xz[0]), float(position_xz[1]))
        if self._done:
            return np.zeros(2)
        if self.phase == "stage":
            a = self._stage.act(pos)
            if not self._stage.done:
                return a
            self.phase = "push"
        if self.phase == "push":
            if self._last is not None and self._last_cmd > 0.1:
                # Progress along the push, not distance: sliding along a face is still being blocked.
                progress = (pos[0] - self._last[0]) * self.direction[0] + (
                    pos[1] - self._last[1]
                ) * self.direction[1]
                self.stalled = self.stalled + 1 if progress < PROBE_BLOCKED_FRACTION * self._last_cmd else 0
            if (pos[1] - self._far) * self._side >= 0.0:
                self.phase = "goal"
            elif self.stalled >= PROBE_STALL_BLOCKS or self.push_blocks >= PROBE_MAX_PUSH_BLOCKS:
                self._done = True
                return np.zeros(2)
        if self.phase == "goal":
            a = self._final.act(pos)
            self._done = self._final.done
            return a
        self.push_blocks += 1
        self._last = pos
        a = self.direction * C.MAX_ACTION
        self._last_cmd = float(np.hypot(*a))
        return a

    @property
    def done(self) -> bool:
        return self._done


def make_policy(name: str, job: dict, seed: int) -> Policy:
    """The behaviour policy ``name`` (one of :data:`POLICIES`) for ``job``; deterministic in (name, job, seed)."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose from {POLICIES}")
    if name.startswith("probe"):
        return ProbePolicy(name, job, {"probe": "direct", "probe_left": "left", "probe_right": "right"}[name])
    side = "shortest" if name.startswith("shortest") else "alternate"
    if name.endswith("_noisy"):
        rng = np.random.default_rng([POLICY_SALT, int(seed), POLICIES.index(name)])
        route = plan_route(job, side, rng=rng, noise_sd=C.WAYPOINT_NOISE_SD)
    else:
        route = plan_route(job, side)
    return DetourPolicy(name, job, route)
