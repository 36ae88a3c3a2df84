"""Blocked-state probe (docs/diagnostics.md, ``ranking.blocked``): where driving straight at the goal
stops against a rigid box, does the world model tell the plans apart as the observations would (3.6)?

The state: the job's start driven straight at the goal, :data:`PUSH_BLOCKS` blocks of 0.4 m, on the
scorer's grid (:func:`~eval.diagnose.planar.execute_planar`); a job whose drive reaches the goal or
whose last block still moves is not blocked and is skipped (curtains and open rooms). There the
observation is encoded from a fresh state, and :data:`FAMILIES` plans of the probe preset's horizon
H are rolled out: ``push`` (on at the goal), ``stay`` (zero), ``around`` (the oracle's next H moves,
:func:`~eval.diagnose.plans.oracle_path`, zeros past its end) and :data:`HEADINGS` constant headings
of 0.4 m. Per plan: the model's cost of its predicted final latent, the cost of the observation at
the end it really reaches (encoded as :func:`~eval.diagnose.landscape.encoded_costs` does: a perfect
predictor) and the geodesic distance there. Per state: Spearman of each cost against the distance
over the plans; ``spread``, the predicted costs' range over the encoded costs' (1: the model tells
the plans apart as much as the observations do); ``action_effect``, the mean squared distance of
the plans' predicted finals from ``stay``'s over the same for the encoded finals; ``through``,
whether ``push``'s prediction lies nearer the encoded latent H blocks beyond the box than the one
where the agent really stops; ``chosen_stays``, whether the cheapest plan by each cost ends within
:data:`STAY_RADIUS` of the blocked state; ``around_first``, whether ``around`` is the cheapest by
each cost (and by the distance itself: it need not be, a heading can end nearer in H blocks).
"""

from __future__ import annotations

import numpy as np
import torch

from eval.diagnose import landscape as L
from eval.diagnose import metrics as M
from eval.diagnose.planar import execute_planar
from eval.diagnose.plans import headings, job_scene, oracle_path, straight_moves
from eval.geodesic import WALL_LIMIT

PUSH_BLOCKS = 12
"""Blocks of the straight drive that finds the blocked state (the geodesic paths take 6 to 9)."""
STALL = 0.04
"""Metres: a last block that moves less has stalled (sliding along a box converges geometrically)."""
HEADINGS = 16
"""Constant-heading plans beside push, stay and around."""
FAMILIES = ("push", "stay", "around", *(f"heading{k:02d}" for k in range(HEADINGS)))
"""The plans costed at each blocked state; heading k points 360 k / HEADINGS degrees from +z."""
STAY_RADIUS = 0.2
"""Metres: a plan whose end is this close to the blocked state has not left it."""


def blocked_state(job: dict, oracle) -> np.ndarray | None:
    """Where driving straight at the goal from the start (re-aimed every block, as ``--policy
    straight``) stops (2,), or None when that drive reaches the goal or still moves in its last
    block by :data:`STALL` or more (nothing rigid across the line)."""
    _, occ, goal, radius = job_scene(job, oracle)
    path = [np.array([float(job["start_x"]), float(job["start_z"])])]
    for _ in range(PUSH_BLOCKS):
        end, done = execute_planar(path[-1], straight_moves(path[-1][None], goal)[:, None], occ, goal, radius)
        if done[0]:
            return None
        path.append(end[0])
    return path[-1] if np.linalg.norm(path[-1] - path[-2]) < STALL else None


def family_plans(job: dict, oracle, state: np.ndarray, horizon: int) -> np.ndarray:
    """The :data:`FAMILIES` plans (F, horizon, 2) at ``state``."""
    goal = np.array([float(job["goal_x"]), float(job["goal_z"])])
    push = straight_moves(state[None], goal)[0]  # a full block: the blocked state is short of the goal
    _, best, _ = oracle_path({**job, "start_x": float(state[0]), "start_z": float(state[1])}, oracle)
    around = np.zeros((horizon, 2))
    around[: min(horizon, len(best))] = best[:horizon]
    plans = np.zeros((len(FAMILIES), horizon, 2))
    plans[0], plans[2], plans[3:] = push, around, headings(HEADINGS)[:, None]  # plans[1]: stay
    return plans


def blocked_probe(adapter, env, job: dict, oracle, key, obs0: dict, info0: dict, horizon: int) -> dict | None:
    """One job's row (module docstring), or None when the job has no blocked state; ``env`` is reset
    at the job with ``obs0``, ``info0``; ``adapter`` costs as the ranking study does."""
    state = blocked_state(job, oracle)
    if state is None:
        return None
    fid, occ, goal, radius = job_scene(job, oracle)
    plans = family_plans(job, oracle, state, horizon)
    z_goal = adapter.goal_item((key, "blocked-goal"), job, obs0, info0)
    adapter.end_episode((key, "blocked-goal"))
    z0 = L.encoded_latents(adapter, env, (key, "blocked"), state[None])[0]
    pred = adapter.rollout(z0[None], torch.as_tensor(plans, dtype=torch.float32)[None])[0]
    c_pred = adapter.cost(pred[None], z_goal[None]).double().cpu().numpy()[0]
    ends, _ = execute_planar(state, plans, occ, goal, radius)
    # where push would end with nothing in the way, kept inside the walls (a view from inside one is no view)
    beyond = np.clip(state + plans[0].sum(0), -WALL_LIMIT, WALL_LIMIT)
    enc = L.encoded_latents(adapter, env, (key, "blocked-ends"), np.concatenate([ends, beyond[None]]))
    enc, z_beyond = enc[:-1], enc[-1]
    c_enc = adapter.cost(enc[None], z_goal[None]).double().cpu().numpy()[0]
    dist = oracle.distances(np.full(len(ends), fid), ends)

    stay = FAMILIES.index("stay")
    sq = squared_distance
    effect = np.mean([sq(p, pred[stay]) for p in pred]) / max(np.mean([sq(e, enc[stay]) for e in enc]), 1e-12)
    return {
        "job_id": str(job["job_id"]), "group": str(job.get("group", "")), "state": state.round(4).tolist(),
        "families": list(FAMILIES), "predicted": c_pred.round(4).tolist(), "encoded": c_enc.round(4).tolist(),
        "distance": dist.round(4).tolist(),
        "spearman_predicted": _rho(c_pred, dist), "spearman_encoded": _rho(c_enc, dist),
        "spread": float(np.ptp(c_pred) / max(np.ptp(c_enc), 1e-12)), "action_effect": float(effect),
        "through": sq(pred[0], z_beyond) < sq(pred[0], enc[0]),
        **{f"chosen_stays_{k}": bool(np.linalg.norm(ends[int(np.argmin(c))] - state) < STAY_RADIUS)
           for k, c in (("predicted", c_pred), ("encoded", c_enc))},
        **{f"around_first_{k}": int(np.argmin(c)) == FAMILIES.index("around")
           for k, c in (("predicted", c_pred), ("encoded", c_enc), ("distance", dist))},
    }  # fmt: skip


def squared_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    """The squared Euclidean distance of two latents of one shape, in float64."""
    return float((a.double() - b.double()).pow(2).sum())


def _rho(cost: np.ndarray, dist: np.ndarray) -> float | M.Missing:
    rho = M.spearman(cost, dist)
    return M.Missing("a constant cost or distance over the plans") if rho is None else rho


def blocked_summary(rows: list[dict], horizon: int, preset: str) -> dict:
    """``ranking.blocked``: the per-state measures' means over the rows (fractions for the flags)."""
    keys = ("spearman_predicted", "spearman_encoded", "spread", "action_effect", "through",
            "chosen_stays_predicted", "chosen_stays_encoded", "around_first_predicted", "around_first_encoded",
            "around_first_distance")  # fmt: skip
    out = {"preset": preset, "horizon": int(horizon), "states": len(rows)}
    for k in keys:
        vals = [float(r[k]) for r in rows if not isinstance(r[k], M.Missing)]
        out[k] = float(np.mean(vals)) if vals else M.Missing("no blocked state had a finite value")
    return {**out, "jobs": rows}
