"""Plan probe (docs/diagnostics.md, ``ranking.plans``): the whole planner's first action at the states
along a job's geodesic path, against the physical oracle's best one-block action there (3.6, A.2.6).

The states: the job's start and the points the oracle reaches block by block, each block the best of
:data:`HEADINGS` displacements of 0.4 m (executed with :func:`~eval.diagnose.planar.execute_planar`
on the scorer's grid, judged by the scorer's geodesic distance) until the goal's success radius.
The observations there (``GoinavEnv.observe_at``, under the episode's block-0 condition) are
encoded in order, each after the oracle's move to it: the latent an agent that had followed the
oracle would hold (GeoMamba-WM's SSM state carries the path so far). At each, the probe's CEM preset
is solved :data:`SOLVES` times, each warm-started from the last plan (unshifted), as the closed
loop's blocks start from the previous plan; the last solve's first action is the plan (the first
solve's, from the zero mean, is kept as ``fresh``). Per state: ``progress`` = (d - d(plan)) /
(d - d(oracle)), the geodesic progress of the executed first action over the oracle's (1: as good,
0: none, < 0: away). Over all states: its mean, the share below zero, the cosine to the oracle's
action, the mean step, and the heading concentration (the length of the mean unit first action: 1
when every state gets the same heading, the fault of docs/evaluation.md, "The h = 8 rollout forgets
where it starts"), beside the oracle's.
"""

from __future__ import annotations

import numpy as np
import torch

from eval.diagnose.planar import execute_planar
from eval.score import NEAR_MISS

STEP = 0.4
"""Metres per oracle block (the action bound, A.1.1)."""
HEADINGS = 32
"""Displacement directions the oracle chooses from at each state."""
SOLVES = 4
"""Solves per state: one from the zero mean, three warm-started (a fresh `cpu` solve of three rounds
barely leaves the zero mean, so it says little about the plan the closed loop converges to)."""
MAX_STATES = 16
"""States per job at most (the geodesic paths of A.1's layouts take 6 to 9 blocks)."""
NEAR_GOAL = NEAR_MISS
"""Metres: the states of ``near_goal`` (the score's near-miss distance, docs/contracts.md "Near miss")."""


def job_scene(job: dict, oracle) -> tuple[int, np.ndarray, np.ndarray, float]:
    """(the job's geodesic field key, its occupancy grid, the goal (2,), the success radius)."""
    fid = oracle.add(job["physical_boxes"], (job["goal_x"], job["goal_z"]))
    occ = oracle.grid(oracle.grid_id(job["physical_boxes"]))
    return (
        fid,
        occ,
        np.array([float(job["goal_x"]), float(job["goal_z"])]),
        float(job.get("success_radius", 0.35)),
    )


def headings(n: int) -> np.ndarray:
    """``n`` displacements of :data:`STEP` (n, 2), evenly spread; heading 0 = +z, the camera's axis."""
    ang = 2 * np.pi * np.arange(n) / n
    return STEP * np.stack([np.sin(ang), np.cos(ang)], 1)


def straight_moves(states: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``--policy straight``'s move at each state (S, 2): at the goal, at most :data:`STEP`."""
    to_goal = np.asarray(goal, np.float64) - states
    dist = np.linalg.norm(to_goal, axis=1, keepdims=True)
    return to_goal / np.maximum(dist, 1e-9) * np.minimum(dist, STEP)


def oracle_path(job: dict, oracle) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(states (S, 2), the oracle's best displacement at each (S, 2), where executing it ends (S, 2))
    from the job's start, greedy on the geodesic field, stopping inside the success radius, after
    :data:`MAX_STATES` or without progress."""
    fid, occ, goal, radius = job_scene(job, oracle)
    moves = headings(HEADINGS)
    pos = np.array([float(job["start_x"]), float(job["start_z"])])
    states, best, ends = [], [], []
    while len(states) < MAX_STATES and np.linalg.norm(pos - goal) > radius:
        final, _ = execute_planar(pos, moves[:, None], occ, goal, radius)
        d = oracle.distances(np.full(len(final), fid), final)
        k = int(np.argmin(d))
        if not d[k] < oracle.distances(np.array([fid]), pos[None])[0] - 1e-6:
            break
        states.append(pos)
        best.append(moves[k])
        ends.append(final[k])
        pos = final[k]
    return tuple(np.array(v).reshape(-1, 2) for v in (states, best, ends))


def step_progress(job: dict, oracle, states: np.ndarray, actions: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Per state (S, 2): the geodesic progress of executing ``actions`` (S, 2) there, over the progress
    of the oracle's moves that end at ``ends`` (S, 2) (module docstring): a one-block plan's
    :func:`horizon_progress`."""
    return horizon_progress(job, oracle, states, np.asarray(actions)[:, None], ends)


def horizon_progress(
    job: dict, oracle, states: np.ndarray, plans: np.ndarray, ends: np.ndarray
) -> np.ndarray:
    """Per state: the geodesic progress of executing the whole plan (S, H, 2) there, over the oracle's
    progress in as many blocks along its path (its end ``ends`` H - 1 states on, or its last)."""
    fid, occ, target, radius = job_scene(job, oracle)
    h = plans.shape[1]
    moved = np.array(
        [execute_planar(p, a[None], occ, target, radius)[0][0] for p, a in zip(states, plans, strict=True)]
    )
    ref = ends[np.minimum(np.arange(len(states)) + h - 1, len(states) - 1)]
    d0, d_plan, d_ref = (oracle.distances(np.full(len(states), fid), q) for q in (states, moved, ref))
    return (d0 - d_plan) / np.maximum(d0 - d_ref, 1e-6)


def plan_probe(adapter, env, job: dict, oracle, key, obs0: dict, info0: dict, cem_cfg, seed: int) -> dict:
    """One job's row (module docstring): ``adapter`` plans as ``goinav eval`` would (the config's
    ``planning.target``), ``env`` is reset at the job with ``obs0``, ``info0``."""
    from eval.cem import seed_generator, solve

    states, best, ends = oracle_path(job, oracle)
    row = {"job_id": str(job["job_id"]), "group": str(job.get("group", "")),
           "condition": str(job.get("condition", job.get("group", ""))), "states": states.round(4).tolist(),
           "goal": [float(job["goal_x"]), float(job["goal_z"])],
           **{f"{m}_boxes": [{k: b[k] for k in ("kind", "cx", "cz", "size_x", "size_z")} for b in job[f"{m}_boxes"]]
              for m in ("physical", "map")}}  # fmt: skip
    if not len(states):
        return {**row, "plan": [], "oracle": [], **{k + sfx: [] for k in ("progress", "horizon_progress", "plan")
                                                    for sfx in ("", "_fresh")}, "straight_progress": []}  # fmt: skip
    z_goal = adapter.goal_item((key, "plan-goal"), job, obs0, info0)
    adapter.end_episode((key, "plan-goal"))
    items, path = [], (key, "plan-path")
    for i, (x, z) in enumerate(states):  # the observations of an agent that follows the oracle
        info = {"position": (float(x), float(z)), "block": i}
        items.append(adapter.observation_item(path, env.observe_at(float(x), float(z)), info))
        adapter.observe_action(path, torch.as_tensor(best[i], dtype=torch.float32))
    adapter.end_episode(path)
    gens = [seed_generator(seed, str(job["job_id"]), "plan", i) for i in range(len(states))]
    goal = z_goal[None].expand(len(states), *z_goal.shape)
    plans = []
    for _ in range(SOLVES):
        init = plans[-1].plan if plans else None
        plans.append(solve(adapter, cem_cfg, items, None, gens, z_goal=goal, init_mean=init))
    row["oracle"] = best.round(4).tolist()
    straight = straight_moves(states, np.array([float(job["goal_x"]), float(job["goal_z"])]))
    row["straight_progress"] = step_progress(job, oracle, states, straight, ends).round(4).tolist()
    for sfx, res in (("", plans[-1]), ("_fresh", plans[0])):
        whole = res.plan.double().cpu().numpy()
        row["plan" + sfx] = whole[:, 0].round(4).tolist()
        row["progress" + sfx] = step_progress(job, oracle, states, whole[:, 0], ends).round(4).tolist()
        row["horizon_progress" + sfx] = horizon_progress(job, oracle, states, whole, ends).round(4).tolist()
    return row


def _concentration(actions: np.ndarray) -> float | None:
    """Length of the mean unit vector of the non-zero ``actions`` (N, 2); None without any."""
    norm = np.linalg.norm(actions, axis=1)
    keep = norm > 1e-6
    return float(np.linalg.norm((actions[keep] / norm[keep, None]).mean(0))) if keep.any() else None


def _cosines(plan: np.ndarray, best: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(plan, axis=1) * np.linalg.norm(best, axis=1)
    return (plan * best).sum(1)[norm > 1e-9] / norm[norm > 1e-9]


def _progress(prog: np.ndarray, horizon: np.ndarray) -> dict:
    """The progress measures of a set of states: the first action's (``progress``) and the whole
    plan's (``horizon_progress``), their means, the first action's se and the shares that move away."""
    return {
        "states": int(prog.size),
        "horizon_progress": float(horizon.mean()) if horizon.size else None,
        "horizon_away": float((horizon < 0).mean()) if horizon.size else None,
        "progress": float(prog.mean()) if prog.size else None,
        "progress_se": float(prog.std(ddof=1) / np.sqrt(prog.size)) if prog.size > 1 else None,
        "away": float((prog < 0).mean()) if prog.size else None,
    }


def _near_goal(sel: list[dict]) -> dict:
    """:func:`_progress` at the states within :data:`NEAR_GOAL` of the goal (straight-line): where a
    terminal cost leaves the first action free (a plan that backs off and comes back ends as near as
    one that closes in) and the receding horizon executes only it."""
    near = [
        np.linalg.norm(np.asarray(r["states"], np.float64).reshape(-1, 2) - r["goal"], axis=1) < NEAR_GOAL
        for r in sel
    ]

    def pick(key: str) -> np.ndarray:
        return np.array(
            [v for r, n in zip(sel, near, strict=True) for v, k in zip(r[key], n, strict=True) if k]
        )

    return _progress(pick("progress"), pick("horizon_progress"))


def plans_summary(rows: list[dict], cem_cfg, preset: str) -> dict:
    """``ranking.plans``: the per-state measures over every row, overall and per group."""

    def summary(sel: list[dict], suffix: str = "") -> dict:
        prog = np.array([p for r in sel for p in r["progress" + suffix]], dtype=np.float64)
        plan = np.array([a for r in sel for a in r["plan" + suffix]], dtype=np.float64).reshape(-1, 2)
        best = np.array([a for r in sel for a in r["oracle"]], dtype=np.float64).reshape(-1, 2)
        cos = _cosines(plan, best)
        horizon = np.array([p for r in sel for p in r["horizon_progress" + suffix]], dtype=np.float64)
        out = {
            **_progress(prog, horizon),
            "cosine": float(cos.mean()) if cos.size else None,
            "step": float(np.linalg.norm(plan, axis=1).mean()) if prog.size else None,
            "heading_concentration": _concentration(plan),
        }
        if suffix:
            return out
        straight = np.array([p for r in sel for p in r["straight_progress"]], dtype=np.float64)
        return {**out, "oracle_concentration": _concentration(best), "fresh": summary(sel, "_fresh"),
                "straight_progress": float(straight.mean()) if straight.size else None,
                "near_goal": _near_goal(sel)}  # fmt: skip

    groups = sorted({r["group"] for r in rows if r["group"]})
    return {"preset": preset, "horizon": int(cem_cfg.horizon), "jobs_n": len(rows), **summary(rows),
            "groups": {g: summary([r for r in rows if r["group"] == g]) for g in groups}, "jobs": rows}  # fmt: skip


def plot(plans: dict, title: str, path, n: int = 6) -> bool:
    """``plans.png``: for the first ``n`` jobs, the oracle's path (grey arrows) and the planner's first
    action at each of its states (red), start o, goal *, over the job's boxes and its map
    (``eval.plots.draw_boxes``). Returns whether it wrote one (False when no job has a state)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eval.plots import draw_boxes, panel_grid

    jobs = [j for j in plans["jobs"] if j["states"]][:n]
    if not jobs:
        return False
    fig, axes = panel_grid(len(jobs), 3.2, 3.4)
    for ax, job in zip(axes, jobs, strict=True):
        s, o, p = (np.asarray(job[k], dtype=float) for k in ("states", "oracle", "plan"))
        draw_boxes(ax, job)
        for v, colour, width in ((o, "0.6", 0.012), (p, "tab:red", 0.008)):
            ax.quiver(s[:, 0], s[:, 1], v[:, 0], v[:, 1], angles="xy", scale_units="xy", scale=1, color=colour,
                      width=width, zorder=4)  # fmt: skip
        ax.plot(*s[0], "o", mfc="w", mec="k", ms=6)
        ax.plot(*job["goal"], "*", mfc="w", mec="k", ms=11)
        ax.set_xlim(-2.0, 2.0)
        ax.set_ylim(-1.6, 1.8)
        ax.set_aspect("equal")
        ax.set_title(f"{job['job_id']}\nmean progress {np.mean(job['progress']):+.2f}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(
        f"{title}: first action (red) against the oracle's (grey), preset {plans['preset']}", fontsize=9
    )
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True
