"""Homing probe (docs/diagnostics.md, ``ranking.homing``): within a metre of the goal, does the world
model's cost prefer the plans that end on the goal over the plan its own CEM chooses (3.6, A.2.6)?

The states: around the job's goal, :data:`DISTANCES` along each of :data:`DIRECTIONS` (the goal's
axes in the camera's terms, :data:`eval.diagnose.landscape.AXES`, and the diagonals between them),
kept where the cell is free and the straight line to the goal is (so every goal-ending plan does
end on it). There the observation is encoded from a fresh state (docs/evaluation.md, "In the loop,
block by block": the loop's SSM history changes none of the ratios below) and the probe's CEM
preset is solved :data:`eval.diagnose.plans.SOLVES` times, warm-started as ``ranking.plans`` does:
its last plan is ``chosen``. Beside it :data:`PLANS` of the same horizon H: ``home`` (straight at
the goal, stopping on it), ``spread`` (the offset in H equal blocks), ``last`` (standing, then
straight at the goal in the last blocks) and ``stay`` (zeros).
Per plan: the model's cost of its predicted final latent, the cost of the observation at the end
it really reaches on the scorer's grid (encoded as :func:`~eval.diagnose.landscape.encoded_costs`:
a perfect predictor) and whether it enters the success radius on the way. Per state:
``goal_ratio_*``, the cheapest goal-ending plan's cost over ``chosen``'s (above 1: that cost prefers
the chosen plan), ``goal_first_*`` (below 1), where ``chosen`` ends, and ``home_error``: the squared
distance of ``home``'s predicted final latent from the latent encoded at the goal, over that of the
latent encoded at the state (1: the prediction of driving home is no nearer the goal's latent than
standing still is).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from eval.diagnose import landscape as L
from eval.diagnose.blocked import squared_distance
from eval.diagnose.planar import execute_planar
from eval.diagnose.plans import SOLVES, STEP, _concentration, _cosines, job_scene
from eval.geodesic import WALL_LIMIT, containing_cells

DIRECTIONS = {
    **L.AXES,
    **{f"{a}-{b}": tuple(np.add(L.AXES[a], L.AXES[b]) / np.sqrt(2.0))
       for a in ("behind", "ahead") for b in ("left", "right")},
}  # fmt: skip
"""Unit offsets from the goal: ``behind`` (-z, the side every start lies on), ``ahead``, ``left``,
``right`` and the four diagonals (``behind-left`` ...). The closed loop's failing rollouts linger
behind the goal, within 45 degrees of its axis (docs/evaluation.md, "In the loop, block by block")."""
DISTANCES = (0.5, 0.8)
"""Metres from the goal of the probe's states: inside the near-miss metre, outside the 0.35 m radius."""
GOAL_PLANS = ("home", "spread", "last")
"""The plans that end on the goal."""
PLANS = ("chosen", *GOAL_PLANS, "stay")
"""The plans costed at each state, in the order of a row's lists."""
LINE_STEP = 0.02
"""Metres between the checked points of a state's straight line to the goal."""


def homing_states(job: dict, oracle) -> tuple[np.ndarray, list[str], list[float]]:
    """The probe's states (S, 2) around the job's goal, with each one's direction and distance (module
    docstring): free on the scorer's grid, inside the walls, with a free straight line to the goal."""
    _, occ, goal, _ = job_scene(job, oracle)
    states, names, dists = [], [], []
    for name, unit in DIRECTIONS.items():
        for d in DISTANCES:
            p = goal + d * np.asarray(unit, np.float64)
            if np.abs(p).max() > WALL_LIMIT:
                continue
            line = p + np.linspace(0.0, 1.0, int(math.ceil(d / LINE_STEP)) + 1)[:, None] * (goal - p)
            i, j = containing_cells(line)
            if occ[i, j].any():
                continue
            states.append(p)
            names.append(name)
            dists.append(float(d))
    return np.array(states, np.float64).reshape(-1, 2), names, dists


def goal_plans(state: np.ndarray, goal: np.ndarray, horizon: int) -> np.ndarray:
    """``home``, ``spread``, ``last`` and ``stay`` at ``state`` (4, horizon, 2); each of the first
    three ends on the goal when it is within ``horizon`` blocks of :data:`STEP`."""
    off = np.asarray(goal, np.float64) - state
    dist = float(np.linalg.norm(off))
    n = max(1, math.ceil(dist / STEP - 1e-9))  # blocks of at most STEP that cover it
    unit = off / max(dist, 1e-12)
    home = np.zeros((horizon, 2))
    for t in range(min(n, horizon)):
        home[t] = unit * min(STEP, dist - t * STEP)
    spread = np.tile(off / horizon, (horizon, 1))
    spread *= min(1.0, STEP / max(float(np.linalg.norm(spread[0])), 1e-12))
    last = np.zeros((horizon, 2))
    last[horizon - min(n, horizon) :] = home[: min(n, horizon)]
    return np.stack([home, spread, last, np.zeros((horizon, 2))])


def homing_probe(
    adapter, env, job: dict, oracle, key, obs0: dict, info0: dict, cem_cfg, seed: int
) -> list[dict]:
    """The job's rows, one per state (module docstring); ``adapter`` plans and costs as ``goinav
    eval`` would (the config's ``planning.target``); ``env`` is reset at the job with ``obs0``, ``info0``."""
    from eval.cem import seed_generator, solve

    states, names, dists = homing_states(job, oracle)
    if not len(states):
        return []
    _, occ, goal, radius = job_scene(job, oracle)
    z_goal = adapter.goal_item((key, "homing-goal"), job, obs0, info0)
    adapter.end_episode((key, "homing-goal"))
    z0 = L.encoded_latents(adapter, env, (key, "homing"), states)
    gens = [seed_generator(seed, str(job["job_id"]), "homing", i) for i in range(len(states))]
    goal_z = z_goal[None].expand(len(states), *z_goal.shape)
    res = None
    for _ in range(SOLVES):
        res = solve(adapter, cem_cfg, list(z0), None, gens, z_goal=goal_z,
                    init_mean=None if res is None else res.plan)  # fmt: skip
    h = int(cem_cfg.horizon)
    plans = np.stack([np.concatenate([res.plan[i].double().cpu().numpy()[None], goal_plans(s, goal, h)])
                      for i, s in enumerate(states)])  # fmt: skip
    pred = adapter.rollout(z0, torch.as_tensor(plans, dtype=z0.dtype))
    c_pred = adapter.cost(pred, goal_z).double().cpu().numpy()
    ends, reach = [], []
    for s, p in zip(states, plans, strict=True):
        ends.append(execute_planar(s, p, occ, goal, -1.0)[0])  # no stop inside the radius: the plan's own end
        reach.append(execute_planar(s, p, occ, goal, radius)[1])
    ends, reach = np.stack(ends), np.stack(reach)
    enc = L.encoded_latents(adapter, env, (key, "homing-ends"), ends.reshape(-1, 2))
    enc = enc.reshape(len(states), len(PLANS), *enc.shape[1:])
    c_enc = adapter.cost(enc, goal_z).double().cpu().numpy()
    gp, home, stay = [PLANS.index(g) for g in GOAL_PLANS], PLANS.index("home"), PLANS.index("stay")
    rows = []
    for i, s in enumerate(states):
        row = {"job_id": str(job["job_id"]), "group": str(job.get("group", "")), "goal": goal.tolist(), "direction": names[i],
               "distance": dists[i], "state": s.round(4).tolist(), "plans": list(PLANS),
               "predicted": c_pred[i].round(6).tolist(), "encoded": c_enc[i].round(6).tolist(),
               "reaches": reach[i].tolist(), "chosen_plan": plans[i, 0].round(4).tolist(),
               "chosen_offset": (ends[i, 0] - goal).round(4).tolist(),
               "chosen_end_distance": float(np.linalg.norm(ends[i, 0] - goal)),
               "home_error": squared_distance(pred[i, home], enc[i, home])
                             / max(squared_distance(enc[i, stay], enc[i, home]), 1e-12)}  # fmt: skip
        for k, c in (("predicted", c_pred[i]), ("encoded", c_enc[i])):
            row[f"goal_ratio_{k}"] = float(c[gp].min() / max(c[0], 1e-12))
            row[f"goal_first_{k}"] = bool(c[gp].min() < c[0])
        rows.append(row)
    return rows


def homing_summary(rows: list[dict], horizon: int, preset: str) -> dict:
    """``ranking.homing``: over the states, overall and per direction (``directions``), the median goal
    ratios and ``home_error``, the shares where a goal-ending plan is the cheaper and where ``chosen``
    enters the radius, ``chosen``'s median end, the median cosine of its whole displacement to the
    direction of the goal (``chosen_cosine``), and the heading concentration (the length of the mean
    unit vector) of those displacements and of the directions to the goal: a planner that drives one
    heading wherever the goal lies has ``chosen_concentration`` near 1 over a ``goal_concentration``
    near 0."""

    def summary(sel: list[dict]) -> dict:
        out: dict = {"states": len(sel)}
        for k in ("predicted", "encoded"):
            out[f"goal_ratio_{k}"] = float(np.median([r[f"goal_ratio_{k}"] for r in sel]))
            out[f"goal_first_{k}"] = float(np.mean([r[f"goal_first_{k}"] for r in sel]))
        out["home_error"] = float(np.median([r["home_error"] for r in sel]))
        out["chosen_reaches"] = float(np.mean([r["reaches"][0] for r in sel]))
        out["chosen_end_distance"] = float(np.median([r["chosen_end_distance"] for r in sel]))
        out["chosen_offset_median"] = np.median([r["chosen_offset"] for r in sel], axis=0).round(4).tolist()
        moved = np.array([np.sum(r["chosen_plan"], 0) for r in sel]).reshape(-1, 2)
        to_goal = np.array([np.subtract(r["goal"], r["state"]) for r in sel]).reshape(-1, 2)
        cos = _cosines(moved, to_goal)
        out["chosen_cosine"] = float(np.median(cos)) if cos.size else None
        out["chosen_concentration"] = _concentration(moved)
        out["goal_concentration"] = _concentration(to_goal)
        return out

    seen = [a for a in DIRECTIONS if any(r["direction"] == a for r in rows)]
    return {"preset": preset, "horizon": int(horizon), "goals": len({r["job_id"] for r in rows}),
            **summary(rows), "directions": {a: summary([r for r in rows if r["direction"] == a]) for a in seen},
            "jobs": rows}  # fmt: skip


def plot(homing: dict, title: str, path, n: int = 6) -> bool:
    """``homing.png``: for the first ``n`` goals, in the goal's frame, each state (o) with its chosen
    plan's path (red, as planned; its end on the grid x) and the goal (*) with its success radius.
    Returns whether it wrote one (False without a state)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eval.plots import panel_grid

    goals = list(dict.fromkeys(r["job_id"] for r in homing["jobs"]))[:n]
    if not goals:
        return False
    fig, axes = panel_grid(len(goals), 3.0, 3.2)
    for ax, gid in zip(axes, goals, strict=True):
        sel = [r for r in homing["jobs"] if r["job_id"] == gid]
        ax.add_patch(plt.Circle((0, 0), 0.35, fill=False, ls="--", color="0.5"))
        for r in sel:
            rel = np.asarray(r["state"]) - np.asarray(r["goal"])
            way = np.vstack([rel, rel + np.cumsum(np.asarray(r["chosen_plan"]), 0)])
            ax.plot(way[:, 0], way[:, 1], "-", color="tab:red", lw=1)
            ax.plot(*rel, "o", mfc="w", mec="k", ms=4)
            ax.plot(*r["chosen_offset"], "x", color="tab:red", ms=4)
        ax.plot(0, 0, "*", mfc="w", mec="k", ms=11, zorder=5)
        ax.set_xlim(-1.6, 1.6)
        ax.set_ylim(-1.6, 1.6)
        ax.set_aspect("equal")
        first = np.mean([r["goal_first_predicted"] for r in sel])
        ax.set_title(f"{gid}\ngoal plan cheaper (predicted) {first:.0%}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(
        f"{title}: plans chosen within a metre of the goal (red), preset {homing['preset']}", fontsize=9
    )
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True
