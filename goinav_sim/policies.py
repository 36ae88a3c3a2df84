"""The five privileged behaviour policies of GOI-NAV's training data (paper A.1.5).

``shortest`` and ``alternate`` detours around the barrier, their ``_noisy`` variants (keypoints
perturbed by sd 0.035 m, redrawn until the clearance holds) and the contact probes that push into the
barrier (``probe``, ``probe_left``, ``probe_right``: direct, and 30 degrees oblique).
``make_policy(name, job, seed)`` returns a :class:`Policy`; ``policy.act(position_xz, block)`` gives
the next world-frame displacement (norm <= 0.4 m) from the measured position; ``policy.done`` turns
true when it has nothing more to do. A policy is a deterministic function of (name, job, seed) and
the positions it is shown. Detours plan with :mod:`goinav_sim.oracle`; every policy ignores the
dynamic obstacle, whose contacts are kept as data.

How the probes stage, push, stall and go on, and what they do in rigid, deformable and dynamic
scenes (with measurements): docs/simulator.md, section "Behaviour policies".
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
