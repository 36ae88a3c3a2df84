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

Contact probes. Phase 1 pushes along a fixed direction u until the agent is past the primary barrier
(its centre beyond the barrier's far face by the agent radius) or has been stalled for
``PROBE_STALL_BLOCKS`` blocks (moved less than ``PROBE_STALL_EPS`` while pushing); phase 2 then heads
straight for the goal. The direct probe's u points from the start to the goal (which the layout rule
makes cross the barrier). An oblique probe aims at the point where its body centre would touch the
barrier's near face, ``PROBE_OBLIQUE_DEG`` = 30 degrees off the barrier normal toward -x (``probe_left``)
or +x (``probe_right``), pulled inside the barrier's extent by ``PROBE_END_MARGIN`` so the body meets
the barrier rather than its end (the angle shrinks when the barrier is too narrow for 30 degrees).
In rigid scenes the probe pushes into the barrier (and may slide along it, as physics allows) and
stops once stalled; in deformable scenes it passes through the curtain and continues to the goal.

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
PROBE_END_MARGIN = 0.10  # m inside the barrier end: the whole body front meets the barrier
PROBE_STALL_EPS = 0.02  # m per block: less than this while pushing counts as stalled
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


def probe_direction(job: dict, approach: str) -> np.ndarray:
    """Unit push direction of the contact probe: "direct", "left" or "right" (see the module docstring)."""
    start = np.array([job["start_x"], job["start_z"]], dtype=np.float64)
    goal = np.array([job["goal_x"], job["goal_z"]], dtype=np.float64)
    if approach == "direct":
        return _unit(goal - start)
    b = job["physical_boxes"][0]
    near_z = b["cz"] - math.copysign(b["size_z"] / 2.0 + C.AGENT_RADIUS, b["cz"] - start[1])
    sign = -1.0 if approach == "left" else 1.0
    x = start[0] + sign * math.tan(math.radians(PROBE_OBLIQUE_DEG)) * abs(near_z - start[1])
    lo = b["cx"] - b["size_x"] / 2.0 + PROBE_END_MARGIN
    hi = b["cx"] + b["size_x"] / 2.0 - PROBE_END_MARGIN
    x = min(max(x, lo), hi) if lo <= hi else b["cx"]
    return _unit(np.array([x, near_z]) - start)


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
        self.phase = "push"
        self.stalled = 0
        self.push_blocks = 0
        self.contact_suspected = False  # set when a push was stopped short
        self._last: tuple[float, float] | None = None
        self._last_cmd = 0.0
        self._final = WaypointFollower([self.goal], tolerance=FOLLOW_TOLERANCE)
        self._done = False

    def act(self, position_xz, block):
        pos = (float(position_xz[0]), float(position_xz[1]))
        if self._done:
            return np.zeros(2)
        if self.phase == "push":
            if self._last is not None and self._last_cmd > 0.1:
                moved = math.hypot(pos[0] - self._last[0], pos[1] - self._last[1])
                if moved < 0.5 * self._last_cmd:
                    self.contact_suspected = True
                self.stalled = self.stalled + 1 if moved < PROBE_STALL_EPS else 0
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
