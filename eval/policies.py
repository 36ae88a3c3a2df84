"""Closed-loop policies: what the runner (:mod:`eval.runner`) asks for one action block per episode.

- :class:`OraclePolicy`: privileged A* on the physical scene (a sanity check of the pipeline);
- :class:`RandomPolicy`: uniform in the action disk, seeded per (seed, job) (the floor);
- :class:`StraightPolicy`: straight at the goal, blind to the barrier (what ignoring it gets);
- :class:`PlannerPolicy`: a registered planner (:mod:`eval.planners`, CEM by default) over a world model.

A policy is batched: ``act`` gets several episodes at once, so a planner solves many jobs in one
batch. :class:`ReferencePolicyFactory` is the picklable factory worker processes need.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from eval.planners import DEFAULT_PLANNER
from goinav_sim import constants as C
from goinav_sim.agent import clip_action
from goinav_sim.seeding import name_key

RANDOM_SALT = 0x7A11D0

EpisodeKey = tuple[str, int]  # (job_id, seed)


class Policy(Protocol):
    """A batched closed-loop policy. ``begin``/``end`` bracket an episode; ``act`` returns one
    world-frame displacement (norm <= 0.4 m) per given episode, shape (B, 2)."""

    name: str

    def begin(self, key: EpisodeKey, job: Mapping, obs: Mapping, info: Mapping) -> None: ...

    def act(
        self, keys: Sequence[EpisodeKey], obs: Sequence[Mapping], infos: Sequence[Mapping]
    ) -> np.ndarray: ...

    def end(self, key: EpisodeKey) -> None: ...

    def describe(self) -> dict[str, Any]: ...


def xz(info: Mapping) -> tuple[float, float]:
    """The agent's (x, z) from a simulator ``info``."""
    p = info["position"]
    return float(p[0]), float(p[1])


ORACLE_STALL_EPS = 0.02  # m per block: moving less than this while commanding a step counts as stalled
ORACLE_STALL_BLOCKS = 3


@dataclass
class _OracleEpisode:
    job: dict
    seed: int
    act: Callable[[tuple[float, float], int], np.ndarray]
    through_curtain: bool
    last: tuple[float, float] | None = None
    last_cmd: float = 0.0
    stalled: int = 0


class OraclePolicy:
    """Privileged shortest path on the PHYSICAL scene (A.1.5 oracle, A.1.7 geodesic): A* around the
    rigid boxes, followed closed-loop from the measured position. Unlike the data-collection detours
    (which keep the curtain blocked so that passing through it is left to the contact probes), the
    evaluation oracle treats the deformable curtain as passable, as the scorer's geodesic does; the
    dynamic obstacle is ignored (no space-time planning). A sanity check of the whole pipeline.

    The curtain is passable only where its slats can swing: with an obstacle right behind it the
    slats jam. So when the route through the curtain stalls (less than ``ORACLE_STALL_EPS`` of motion
    for ``ORACLE_STALL_BLOCKS`` blocks while commanding a step), the oracle falls back to the detour
    with the curtain blocked (``goinav_sim.policies`` "shortest"), followed from where it stands.
    """

    name = "oracle"

    def __init__(self, curtain_passable: bool = True) -> None:
        self.curtain_passable = curtain_passable
        self._eps: dict[EpisodeKey, _OracleEpisode] = {}

    @staticmethod
    def _blocked_detour(job: dict, seed: int):
        from goinav_sim.policies import make_policy

        return make_policy("shortest", job, seed).act

    def begin(self, key, job, obs, info):
        from goinav_sim.oracle import WaypointFollower, plan_route
        from goinav_sim.policies import FOLLOW_TOLERANCE

        job = dict(job)
        seed = int(key[1])
        if self.curtain_passable and job.get("deformable"):
            try:
                follower = WaypointFollower(
                    plan_route(job, "shortest", blocking=("rigid",)), tolerance=FOLLOW_TOLERANCE
                )
                self._eps[key] = _OracleEpisode(job, seed, lambda pos, block: follower.act(pos), True)
                return
            except ValueError:  # no route with the curtain open: take the blocked one
                pass
        self._eps[key] = _OracleEpisode(job, seed, self._blocked_detour(job, seed), False)

    def _act_one(self, ep: _OracleEpisode, pos: tuple[float, float], block: int) -> np.ndarray:
        if ep.through_curtain and ep.last is not None and ep.last_cmd > 0.1:
            moved = math.hypot(pos[0] - ep.last[0], pos[1] - ep.last[1])
            ep.stalled = ep.stalled + 1 if moved < ORACLE_STALL_EPS else 0
            if ep.stalled >= ORACLE_STALL_BLOCKS:
                ep.act, ep.through_curtain = self._blocked_detour(ep.job, ep.seed), False
        a = np.asarray(ep.act(pos, block), dtype=np.float64)
        ep.last, ep.last_cmd = pos, float(np.hypot(*a))
        return a

    def act(self, keys, obs, infos):
        out = np.zeros((len(keys), 2))
        for i, (k, info) in enumerate(zip(keys, infos, strict=True)):
            out[i] = self._act_one(self._eps[k], xz(info), int(info.get("block", 0)))
        return out

    def end(self, key):
        self._eps.pop(key, None)

    def describe(self):
        return {"policy": self.name, "curtain_passable": self.curtain_passable}


class RandomPolicy:
    """Uniform over the 0.4 m action disk (the floor), seeded per (seed, job)."""

    name = "random"

    def __init__(self) -> None:
        self._rng: dict[EpisodeKey, np.random.Generator] = {}

    def begin(self, key, job, obs, info):
        self._rng[key] = np.random.default_rng([RANDOM_SALT, int(key[1]), name_key(key[0])])

    def act(self, keys, obs, infos):
        out = np.zeros((len(keys), 2))
        for i, k in enumerate(keys):
            u, v = self._rng[k].random(2)
            r, th = C.MAX_ACTION * math.sqrt(u), 2.0 * math.pi * v
            out[i] = (r * math.cos(th), r * math.sin(th))
        return out

    def end(self, key):
        self._rng.pop(key, None)

    def describe(self):
        return {"policy": self.name}


class StraightPolicy:
    """Straight at the goal: each block the displacement towards the goal from the measured position,
    at most 0.4 m (privileged goal position; no map, no view). What a planner that ignores the
    barrier gets: it succeeds only where the straight line is open (a curtain it pushes through, a
    barrier moved off the line). docs/evaluation.md, "The h = 8 rollout forgets where it starts"."""

    name = "straight"

    def __init__(self) -> None:
        self._goal: dict[EpisodeKey, tuple[float, float]] = {}

    def begin(self, key, job, obs, info):
        self._goal[key] = (float(job["goal_x"]), float(job["goal_z"]))

    def act(self, keys, obs, infos):
        out = np.zeros((len(keys), 2))
        for i, (k, info) in enumerate(zip(keys, infos, strict=True)):
            (x, z), (gx, gz) = xz(info), self._goal[k]
            out[i] = clip_action((gx - x, gz - z))[0]  # the simulator's own projection onto the disk
        return out

    def end(self, key):
        self._goal.pop(key, None)

    def describe(self):
        return {"policy": self.name}


class PlannerPolicy:
    """A registered planner (:mod:`eval.planners`, CEM by default) over a world model (paper 3.6,
    A.2.6), receding horizon, batched over episodes.

    ``model`` is a :class:`eval.cem.PlanningModel` that also turns simulator observations into its
    items: ``observation_item(key, obs, info)`` or the batched ``observation_items(keys, obs, infos)``
    (it may keep per-episode memory, e.g. the SSM corrector's hidden state and the previous action),
    ``goal_item(key, job, obs, info)`` and optionally ``observe_action(key, action)``,
    ``end_episode(key)`` and ``modules()`` (for ``params_loaded``). ``cfg``: the planner's
    configuration (e.g. :class:`eval.cem.CEMConfig`), a preset name, or None for its default preset;
    ``naive`` asks for the planner's reference implementation (CEM's ``solve_naive``).
    """

    name = "planner"

    def __init__(
        self,
        model: Any,
        cfg: Any = None,
        *,
        planner: str = DEFAULT_PLANNER,
        naive: bool = False,
        meta: Mapping | None = None,
    ) -> None:
        from eval.planners import make_planner

        self.model = model
        self.planner_name = planner
        # only a planner that has a reference implementation needs to accept the option
        self.ctl = make_planner(planner, model, cfg, **({"naive": True} if naive else {}))
        self.meta = dict(meta or {})

    @property
    def model_evals_per_action(self) -> int | None:
        """Transition predictions per action (A.2.7), as the planner states it (None: unknown)."""
        return getattr(self.ctl, "model_evals_per_action", None)

    def begin(self, key, job, obs, info):
        self.ctl.begin(key, (int(key[1]), str(key[0])), self.model.goal_item(key, job, obs, info))

    def act(self, keys, obs, infos):
        if hasattr(self.model, "observation_items"):  # one batched encoder pass for all episodes
            items = self.model.observation_items(list(keys), list(obs), list(infos))
        else:
            items = [self.model.observation_item(k, o, i) for k, o, i in zip(keys, obs, infos, strict=True)]
        actions = self.ctl.act(list(keys), items)
        if hasattr(actions, "detach"):  # a torch tensor
            import torch

            actions = actions.detach().to("cpu", dtype=torch.float64).numpy()
        actions = np.asarray(actions, dtype=np.float64)
        if actions.shape != (len(keys), 2):
            raise ValueError(
                f"planner {self.planner_name!r} returned actions of shape {actions.shape} for {len(keys)} episodes"
            )
        if hasattr(self.model, "observe_action"):
            for k, a in zip(keys, actions, strict=True):
                self.model.observe_action(k, a)
        return actions

    def end(self, key):
        self.ctl.end(key)
        if hasattr(self.model, "end_episode"):
            self.model.end_episode(key)

    def describe(self):
        return {
            "policy": self.name,
            "planner": self.ctl.describe(),
            "planner_name": self.planner_name,
            **self.meta,
        }


POLICY_NAMES = ("oracle", "random", "straight")


def make_reference_policy(name: str) -> Policy:
    """``oracle``, ``random`` or ``straight``."""
    if name == "oracle":
        return OraclePolicy()
    if name == "random":
        return RandomPolicy()
    if name == "straight":
        return StraightPolicy()
    raise ValueError(f"unknown reference policy {name!r} (choose from {', '.join(POLICY_NAMES)})")


@dataclass(frozen=True)
class ReferencePolicyFactory:
    """Picklable factory of a reference policy (for ``workers`` > 1)."""

    name: str

    def __call__(self) -> Policy:
        return make_reference_policy(self.name)
