"""CEM ranking quality (paper A.7, Table 24): how well a world model's objectives order the candidate
sequences of the first CEM iteration, against the physical oracle.

Per start state (a suite job at its start, seed 42, rendered by ``goinav_sim``): the candidates of
the first iteration exactly as ``goinav eval`` draws them (``eval.cem.solve``, the generator seeded
from (seed, job id)), costed by each available target (fused: the model's planning cost; hidden:
||A(zhat_H) - H_goal||^2 with the auxiliary head, H_goal the hidden summary of a reset step at the
goal; fused + hidden: their sum) and by the oracle: the geodesic distance to the goal (the scorer's
field, ``eval.geodesic``, on the physical scene) after :func:`execute_planar`.

Contact: :func:`eval.diagnose.planar.execute_planar`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from eval.diagnose import blocked as B
from eval.diagnose import homing as G
from eval.diagnose import landscape as L
from eval.diagnose import metrics as M
from eval.diagnose import plans as P
from eval.diagnose.planar import execute_planar
from eval.geodesic import GeodesicOracle

TARGETS = ("fused", "fused_hidden", "hidden")
"""The CEM targets of Table 24, as keys of ``ranking``."""


def _starts(jobs: Sequence[dict], n: int) -> list[dict]:
    """``n`` jobs of the aligned and inconsistent suites, dealt round-robin over the conditions in
    file order, so a short study still covers every condition."""
    by: dict[str, list[dict]] = {}
    for j in jobs:
        by.setdefault(str(j.get("condition", j["group"])), []).append(j)
    queues = [list(v) for v in by.values()]
    out: list[dict] = []
    while len(out) < n and any(queues):
        for q in queues:
            if q and len(out) < n:
                out.append(q.pop(0))
    return out


@torch.no_grad()
def ranking_study(
    wm,
    jobs: Sequence[dict],
    env_factory: Callable[[], Any],
    cem_cfg,
    starts: int,
    seed: int = 42,
    encoded: int = 0,
    landscape: int = 0,
    landscape_step: float = 0.2,
    near_start: bool = False,
    near_goal: bool = False,
    plans: int = 0,
    plan_preset: str = "cpu",
    blocked: int = 0,
    homing: int = 0,
) -> dict:
    """Table 24 for ``starts`` start states of ``jobs`` (module docstring): ``{target: metrics}``,
    a target the model cannot form holding ``reason``; plus ``starts`` and ``candidates``.
    ``encoded`` > 0 adds the ``encoded`` target over the first ``encoded`` candidates of each start:
    the planning cost of the observation actually seen at the candidate's final position
    (:func:`eval.diagnose.landscape.encoded_costs`), what a perfect predictor would give. ``landscape`` > 0 adds
    ``landscape``: the cost over a ``landscape_step`` grid of the room at the first ``landscape``
    start states (:mod:`eval.diagnose.landscape`). ``near_start`` adds ``near_start_geometry``: the
    geometry's share of the cost near every start (:func:`eval.diagnose.landscape.near_start_geometry`).
    ``near_goal`` adds ``near_goal``: the encoded cost around every goal (:func:`eval.diagnose.landscape.near_goal`).
    ``plans`` > 0 adds ``plans``: the full CEM planner of preset ``plan_preset`` at the states along
    the oracle's path of the first ``plans`` start states (:mod:`eval.diagnose.plans`). ``blocked`` > 0
    adds ``blocked``: the plans' predicted and encoded costs where driving straight at the goal stops,
    at the first ``blocked`` start states that have one (:mod:`eval.diagnose.blocked`, horizon of
    ``plan_preset``). ``homing`` > 0 adds ``homing``: within a metre of the first ``homing`` goals, the
    planner's chosen plan against the plans that end on the goal (:mod:`eval.diagnose.homing`)."""
    from eval.cem import seed_generator, solve
    from eval.wm_adapter import WorldModelPlanning

    chosen = _starts(jobs, starts)
    if not chosen:
        return {t: {k: M.Missing("the suite lists no jobs") for k in M.RANKING_KEYS} for t in TARGETS}
    # explicit targets: each of TARGETS is ranked whatever planning.target the config plans with
    adapter = WorldModelPlanning(wm, target="fused")
    hidden_adapter = WorldModelPlanning(wm, target="hidden")
    cfg = replace(cem_cfg, iterations=1)
    oracle = GeodesicOracle()
    costs: dict[str, list] = {t: [] for t in TARGETS}
    dist, reached = [], []
    extras = _Extras(adapter, oracle, min(int(encoded), int(cfg.num_candidates)), landscape, landscape_step,
                     near_start, plans=int(plans), plan_preset=plan_preset, seed=seed,
                     blocked=int(blocked), near_goal=near_goal, homing=int(homing))  # fmt: skip
    env = env_factory()
    hidden_reason = None
    try:
        for job in chosen:
            key = (str(job["job_id"]), seed)
            obs, info = env.reset(seed=seed, options={"job": job})
            z_goal = adapter.goal_item(key, job, obs, info)
            z = adapter.observation_item(key, obs, info)
            seen: dict = {}
            solve(adapter, cfg, [z], None, [seed_generator(seed, key[0])], z_goal=z_goal[None],
                  trace=lambda it, _x, d, seen=seen: seen.update(d))  # fmt: skip
            cand = seen["candidates"][0]
            fused = seen["costs"][0].double().cpu().numpy()
            costs["fused"].append(fused)
            hidden = _hidden_costs(hidden_adapter, seen["finals"], key, job, obs, info)
            if isinstance(hidden, str):
                hidden_reason = hidden
            else:
                costs["hidden"].append(hidden)
                costs["fused_hidden"].append(fused + hidden)
            adapter.end_episode(key)
            fid = oracle.add(job["physical_boxes"], (job["goal_x"], job["goal_z"]))
            occ = oracle.grid(oracle.grid_id(job["physical_boxes"]))
            final, ok = execute_planar(
                (job["start_x"], job["start_z"]), cand.double().cpu().numpy(), occ,
                (job["goal_x"], job["goal_z"]), float(job.get("success_radius", 0.35)),
            )  # fmt: skip
            dist.append(oracle.distances(np.full(len(final), fid), final))
            reached.append(ok)
            extras.add(env, job, key, obs, z_goal, final, info)
    finally:
        env.close()
    out: dict[str, Any] = {}
    for t in TARGETS:
        if costs[t]:
            out[t] = M.ranking_metrics(np.stack(costs[t]), np.stack(dist), np.stack(reached), cfg.num_elites)
        else:
            out[t] = {k: M.Missing(hidden_reason or "no hidden target") for k in M.RANKING_KEYS}
    out["candidates"] = int(cfg.num_candidates)
    out["elites"] = int(cfg.num_elites)
    return {**out, **extras.results(cfg, costs["fused"], dist, reached)}


class _Extras:
    """The optional studies at each start (``encoded``, ``near_start_geometry``, ``near_goal``, ``landscape``):
    :meth:`add` per start, :meth:`results` the keys they add to ``ranking``."""

    def __init__(self, adapter, oracle, n_enc: int, landscape: int, step: float, near_start: bool,
                 plans: int = 0, plan_preset: str = "cpu", seed: int = 42, blocked: int = 0,
                 near_goal: bool = False, homing: int = 0) -> None:  # fmt: skip
        self.adapter, self.oracle, self.n_enc, self.landscape, self.step = (
            adapter,
            oracle,
            n_enc,
            landscape,
            step,
        )
        self.near_start = near_start
        self.near_goal, self.goal_rows = near_goal, []
        self.plans, self.plan_preset, self.seed = plans, plan_preset, seed
        self.plan_cem = self.plan_adapter = None
        self.blocked, self.blocked_rows = blocked, []
        self.homing, self.homing_rows, self.homing_goals = homing, [], 0
        if plans or blocked or homing:  # the probes' preset (--blocked takes only its horizon)
            from eval.cem import get_preset

            self.plan_cem = get_preset(plan_preset)
        if plans or homing:  # the planner as goinav eval would run it (the config's planning.target)
            from eval.wm_adapter import WorldModelPlanning

            self.plan_adapter = WorldModelPlanning(adapter.wm)
        self.plan_rows: list[dict] = []
        self.enc_costs: list[np.ndarray] = []
        self.lands: list[dict] = []
        self.near: list[dict] = []
        self.near_reason: str | None = None
        self.reason = (  # every study renders or queries the scene at the true position
            "the adapter builds this model's geometry from drifted odometry, not from the scene's query"
            if adapter.builds_geometry
            else None
        )

    def add(self, env, job: dict, key, obs: dict, z_goal, final: np.ndarray, info: dict) -> None:
        if self.reason is not None:
            return
        if len(self.plan_rows) < self.plans:
            self.plan_rows.append(P.plan_probe(self.plan_adapter, env, job, self.oracle, key, obs, info,
                                               self.plan_cem, self.seed))  # fmt: skip
        if len(self.blocked_rows) < self.blocked:
            row = B.blocked_probe(self.adapter, env, job, self.oracle, key, obs, info, self.plan_cem.horizon)
            self.blocked_rows += [row] if row is not None else []
        if self.homing_goals < self.homing:
            self.homing_goals += 1
            self.homing_rows += G.homing_probe(self.plan_adapter, env, job, self.oracle, key, obs, info,
                                               self.plan_cem, self.seed)  # fmt: skip
        if self.n_enc:
            self.enc_costs.append(L.encoded_costs(self.adapter, env, key, final[: self.n_enc], z_goal))
        if self.near_start and self.near_reason is None:
            row = L.near_start_geometry(self.adapter, job, self.oracle, obs["goal_rgb"], self.step)
            self.near_reason = "the model has no geometry branch" if row is None else None
            self.near += [row] if row is not None else []
        if self.near_goal:
            self.goal_rows.append(L.near_goal(self.adapter, env, job, self.oracle, key, z_goal, self.step))
        if len(self.lands) < self.landscape:
            self.lands.append(L.cost_landscape(self.adapter, env, job, self.oracle, key, z_goal, obs["goal_rgb"],
                                               self.step))  # fmt: skip

    def results(self, cfg, fused: list, dist: list, reached: list) -> dict:
        out: dict[str, Any] = {}
        if self.n_enc:
            out["encoded"] = _encoded_target(
                cfg, self.n_enc, self.enc_costs, fused, dist, reached, self.reason
            )
        if self.near_start:
            why = self.reason or self.near_reason or "no start state"
            out["near_start_geometry"] = (
                L.near_start_summary(self.near) if self.near else {"starts": M.Missing(why)}
            )
        if self.near_goal:
            out["near_goal"] = (
                L.near_goal_summary(self.goal_rows)
                if self.goal_rows
                else {"goals": M.Missing(self.reason or "no start state")}
            )
        if self.plans:
            out["plans"] = (
                P.plans_summary(self.plan_rows, self.plan_cem, self.plan_preset)
                if self.plan_rows
                else {"jobs": M.Missing(self.reason or "no start state")}
            )
        if self.blocked:
            out["blocked"] = (
                B.blocked_summary(self.blocked_rows, self.plan_cem.horizon, self.plan_preset)
                if self.blocked_rows
                else {
                    "states": M.Missing(
                        self.reason or "no start state is blocked driving straight at the goal"
                    )
                }
            )
        if self.homing:
            out["homing"] = (
                G.homing_summary(self.homing_rows, self.plan_cem.horizon, self.plan_preset)
                if self.homing_rows
                else {"states": M.Missing(self.reason or "no goal has a free state within a metre")}
            )
        if self.landscape:
            out["landscape"] = (
                {"step": float(self.step), "near_radius": L.NEAR_RADIUS, "jobs": self.lands}
                if self.lands
                else {"jobs": M.Missing(self.reason or "no start state")}
            )
        return out


def _encoded_target(cfg, n: int, enc_costs, fused, dist, reached, reason) -> dict:
    """``ranking.encoded``: the encoded finals' metrics over the first ``n`` candidates, with the
    model's own Spearman on the same candidates (a like-for-like comparison)."""
    if not enc_costs:
        return {k: M.Missing(reason or "no start state") for k in M.RANKING_KEYS}
    k = max(2, round(cfg.num_elites * n / cfg.num_candidates))  # the same elite fraction
    d, r = np.stack(dist)[:, :n], np.stack(reached)[:, :n]
    own = M.ranking_metrics(np.stack(fused)[:, :n], d, r, k)["spearman"]
    return {**M.ranking_metrics(np.stack(enc_costs), d, r, k), "candidates": n, "fused_spearman": own}


def _hidden_costs(hidden, z_h, key, job, obs, info) -> np.ndarray | str:
    """C_Hidden = ||A(zhat_H) - H_goal||^2 per candidate (A.7) of the final latents ``z_h`` (1, N, d),
    by the planner's own "hidden" target (``hidden``, an adapter), or why the model has none."""
    try:
        goal = hidden.goal_item(key, job, obs, info)
    except ValueError as exc:
        return str(exc)
    finally:
        hidden.end_episode(key)
    return hidden.cost(z_h, goal[None])[0].cpu().numpy()
