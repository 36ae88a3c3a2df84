"""Cost landscape (docs/diagnostics.md, "What is measured", ``ranking.landscape``): a model's planning
cost (3.6) of the observation at every free cell of a grid over the room, against the geodesic
distance to the goal, for a few start states of the ranking study.

Each grid point is rendered with ``GoinavEnv.observe_at`` (the view and local query there, under the
job's condition) and encoded from a fresh state, as the encoded finals are
(:func:`encoded_costs`); cells the scorer's occupancy grid marks occupied
(rigid boxes inflated by the agent radius, walls) are left out. Per job: Spearman of cost against
distance over the whole free room and within :data:`NEAR_RADIUS` of the start (what the first CEM
iteration's eight blocks reach); the grids themselves go into the JSON and ``landscape.png``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from eval.diagnose import metrics as M
from eval.score import NEAR_MISS

NEAR_RADIUS = 1.2
"""Metres around the start: about where the first iteration's candidates end (8 blocks, 0.15 m sd)."""
NEAR_GOAL_RADIUS = NEAR_MISS
"""Metres around the goal of ``ranking.near_goal``: the score's near-miss distance, where the closed
loop's failing rollouts stop (docs/evaluation.md, "Homing: where the failing rollouts stop")."""
AXES = {"behind": (0.0, -1.0), "ahead": (0.0, 1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}
"""The goal's four axes in the camera's terms (every view looks along +z, image right = +x):
``behind`` is the side the start lies on (A.1), so a rollout closes in along it."""
EXTENT = 3.6
"""Half side of the square grid, metres (the room is 3.84 inside its walls)."""


def encoded_latents(adapter, env, key, finals: np.ndarray, seen=None) -> torch.Tensor:
    """The latent of the observation rendered at each final position (N, 2), encoded from a fresh
    state at the episode's block 0 (as a goal is): (N, ...). ``seen``, if given, is called with each
    batch of rendered observations (the landscape's latent parts)."""
    out = []
    for lo in range(0, len(finals), 64):
        part = finals[lo : lo + 64]
        keys = [(key, "encoded", lo + i) for i in range(len(part))]
        obs = [env.observe_at(float(x), float(z)) for x, z in part]
        if seen is not None:
            seen(obs)
        infos = [{"position": (float(x), float(z)), "block": 0} for x, z in part]
        out.append(torch.stack(adapter.observation_items(keys, obs, infos)))
        for k in keys:
            adapter.end_episode(k)
    return torch.cat(out)


def encoded_costs(adapter, env, key, finals: np.ndarray, z_goal: torch.Tensor, seen=None) -> np.ndarray:
    """The planning cost against ``z_goal`` of :func:`encoded_latents` at ``finals`` (N, 2): (N,)."""
    z = encoded_latents(adapter, env, key, finals, seen)
    return adapter.cost(z[None], z_goal[None]).double().cpu().numpy()[0]


def _free_cells(oracle, job: dict, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(the points (N, 2) that are free, their geodesic distance to the goal): reachable, and in a cell
    the scorer's occupancy grid leaves free (eval.geodesic.containing_cells, the scorer's mapping)."""
    from eval.geodesic import containing_cells

    fid = oracle.add(job["physical_boxes"], (job["goal_x"], job["goal_z"]))
    occ = oracle.grid(oracle.grid_id(job["physical_boxes"]))
    dist = oracle.distances(np.full(len(pts), fid), pts)
    free = np.isfinite(dist) & ~occ[containing_cells(pts)]
    return pts[free], dist[free]


def _disc_cells(
    oracle, job: dict, centre: np.ndarray, radius: float, step: float
) -> tuple[np.ndarray, np.ndarray]:
    """The free cells (N, 2) of a ``step`` grid within ``radius`` of ``centre`` and inside the grid's
    :data:`EXTENT`, with their geodesic distance to the goal (:func:`_free_cells`)."""
    offs = np.arange(-radius, radius + 1e-9, step)
    pts = np.array([centre + (x, z) for z in offs for x in offs if x * x + z * z <= radius**2 + 1e-9])
    return _free_cells(oracle, job, pts[(np.abs(pts) <= EXTENT).all(axis=1)])


def cost_landscape(adapter, env, job: dict, oracle, key: Any, z_goal, goal_rgb, step: float) -> dict:
    """One job's landscape (module docstring); the environment must be reset at the job's start,
    ``goal_rgb`` its goal image (as the reset observation carries it)."""
    xs = np.arange(-EXTENT, EXTENT + 1e-9, step)
    pts = np.array([(x, z) for z in xs for x in xs], dtype=np.float64)
    pts, dist = _free_cells(oracle, job, pts)
    parts: dict[str, list] = {}
    goal = _parts(goal_diagnostic_parts(adapter, job, goal_rgb))
    cost = encoded_costs(adapter, env, key, pts, z_goal,
                          seen=lambda obs: _part_costs(adapter, obs, goal, parts))  # fmt: skip
    start = np.array([float(job["start_x"]), float(job["start_z"])])
    near = np.linalg.norm(pts - start, axis=1) <= NEAR_RADIUS

    def near_rho(c: np.ndarray) -> float | None:
        return M.spearman(c[near], dist[near]) if near.sum() > 2 else None

    def ranked(c: np.ndarray) -> dict:
        return {"room_spearman": M.spearman(c, dist), "near_start_spearman": near_rho(c)}

    return {
        "job_id": str(job["job_id"]),
        "condition": str(job.get("condition", job.get("group", ""))),
        "points": int(len(pts)),
        "room_spearman": M.spearman(cost, dist),
        "near_points": int(near.sum()),
        "near_start_spearman": near_rho(cost),
        "parts": {name: ranked(np.concatenate(chunks)) for name, chunks in parts.items()},
        "start": start.tolist(),
        "goal": [float(job["goal_x"]), float(job["goal_z"])],
        "boxes": [{k: b[k] for k in ("kind", "cx", "cz", "size_x", "size_z")} for b in job["physical_boxes"]],
        "x": pts[:, 0].round(4).tolist(),
        "z": pts[:, 1].round(4).tolist(),
        "distance": dist.round(4).tolist(),
        "cost": cost.tolist(),
    }


def goal_view_costs(adapter, job: dict, goal_rgb, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """At each position (N, 2), with the view held at the goal's (the goal image's tokens) and only
    the local query taken there: (the mean raw geometry token's squared distance to the goal's,
    the planning cost of the latent the model forms from them, fresh state, against z_goal); None
    for a model without a geometry branch or a vision encoder."""
    from geomamba.data import prior_inputs

    wm = adapter.wm
    if getattr(wm, "vision", None) is None:
        return None
    rgb, goal_prior = _goal_inputs(adapter, job, goal_rgb)
    with torch.no_grad():
        tokens = wm.vision(rgb)
        goal = wm.diagnostic_parts(tokens, goal_prior)
        if goal is None or goal.get("z_g") is None:
            return None
        z_goal = wm.encode_goal(rgb, goal_prior=goal_prior)
    raw, fused = [], []
    for lo in range(0, len(pts), 64):
        prior = torch.as_tensor(prior_inputs(job["map_boxes"], pts[lo : lo + 64]), device=adapter.device)
        with torch.no_grad():
            got = wm.diagnostic_parts(tokens.expand(len(prior), *tokens.shape[1:]), prior)
        raw.append((got["z_g"].double().mean(1) - goal["z_g"].double().mean(1)).pow(2).sum(1).cpu().numpy())
        fused.append(adapter.cost(got["z_f"][None], z_goal)[0].cpu().numpy())
    return np.concatenate(raw), np.concatenate(fused)


def near_start_geometry(adapter, job: dict, oracle, goal_rgb, step: float) -> dict | None:
    """The geometry's share of the planning cost near one start (``ranking.near_start_geometry``),
    None for a model without a geometry branch: at each free cell of a ``step`` grid within
    :data:`NEAR_RADIUS` of the start, :func:`goal_view_costs`, and the Spearman of each against the
    geodesic distance (``z_g_pooled``, ``fused``). No rendering: cheap for every start."""
    start = np.array([float(job["start_x"]), float(job["start_z"])])
    pts, dist = _disc_cells(oracle, job, start, NEAR_RADIUS, step)
    got = goal_view_costs(adapter, job, goal_rgb, pts)
    if got is None:
        return None
    ok = len(pts) > 2
    return {
        "job_id": str(job["job_id"]),
        "points": int(len(pts)),
        "z_g_pooled": M.spearman(got[0], dist) if ok else None,
        "fused": M.spearman(got[1], dist) if ok else None,
    }


def near_goal(adapter, env, job: dict, oracle, key: Any, z_goal, step: float) -> dict:
    """The planning cost around one goal (``ranking.near_goal``): at each free cell of a ``step`` grid
    within :data:`NEAR_GOAL_RADIUS` of the goal, the cost of the observation there
    (:func:`encoded_costs`: what a perfect predictor would give), its Spearman against the geodesic
    distance, and where the cheapest cell lies from the goal (``argmin_offset``, x and z, metres).
    The environment must be reset at the job; the goal's own cell is on the grid."""
    goal = np.array([float(job["goal_x"]), float(job["goal_z"])])
    pts, dist = _disc_cells(oracle, job, goal, NEAR_GOAL_RADIUS, step)
    cost = encoded_costs(adapter, env, key, pts, z_goal) if len(pts) else np.zeros(0)
    radius = float(job.get("success_radius", 0.35))
    row = {"job_id": str(job["job_id"]), "condition": str(job.get("condition", job.get("group", ""))),
           "points": int(len(pts)), "spearman": M.spearman(cost, dist) if len(pts) > 2 else None}  # fmt: skip
    if not len(pts):
        return {
            **row,
            "argmin_offset": None,
            "argmin_distance": None,
            "argmin_in_radius": None,
            "axis_rise": None,
        }
    off = pts[int(np.argmin(cost))] - goal
    d = float(np.linalg.norm(off))
    return {
        **row,
        "argmin_offset": off.round(4).tolist(),
        "argmin_distance": d,
        "argmin_in_radius": d <= radius,
        "axis_rise": _axis_rise(pts - goal, cost, step),
    }


def _axis_rise(off: np.ndarray, cost: np.ndarray, step: float) -> dict[str, list] | None:
    """The cost's rise over the goal cell's along each of :data:`AXES`, at 1, 2, ... ``step`` from the
    goal up to :data:`NEAR_GOAL_RADIUS`, in units of the mean cost over the disc (so goals compare);
    None where that cell is occupied, and None altogether when the goal's own cell is not among the
    cells (occupied, or off a grid whose ``step`` does not divide the radius) or every cost is 0."""
    at_goal = np.flatnonzero(np.abs(off).max(1) < 1e-6)
    if not at_goal.size or not cost.mean() > 0:
        return None
    rise = (cost - cost[at_goal[0]]) / cost.mean()
    out = {}
    for name, axis in AXES.items():
        vals = []
        for k in range(1, int(NEAR_GOAL_RADIUS / step + 1e-9) + 1):
            hit = np.flatnonzero(np.abs(off - k * step * np.array(axis)).max(1) < 1e-6)
            vals.append(round(float(rise[hit[0]]), 4) if hit.size else None)
        out[name] = vals
    return out


def near_goal_summary(rows: list[dict]) -> dict:
    """Over the goals: the Spearman's mean, median, standard error and share below zero; the cheapest
    cell's median distance from the goal, the share inside the success radius and the median offset."""
    at = [r for r in rows if r["argmin_offset"] is not None]
    d = np.array([r["argmin_distance"] for r in at], dtype=np.float64)
    off = np.array([r["argmin_offset"] for r in at], dtype=np.float64).reshape(-1, 2)
    return {
        "goals": len(rows),
        "radius": NEAR_GOAL_RADIUS,
        "spearman": _over_jobs(rows, "spearman"),
        "argmin_distance_median": float(np.median(d)) if d.size else None,
        "argmin_in_radius": float(np.mean([r["argmin_in_radius"] for r in at])) if at else None,
        "argmin_offset_median": np.median(off, axis=0).round(4).tolist() if len(off) else None,
        "axis_rise": _axis_rise_mean([r["axis_rise"] for r in at if r["axis_rise"] is not None]),
        "jobs": rows,
    }


def _axis_rise_mean(rises: list[dict]) -> dict[str, list] | None:
    """Per axis and distance, the mean of the goals' :func:`_axis_rise` (their free cells only)."""
    if not rises:
        return None
    out = {}
    for name in AXES:
        cols = zip(*(r[name] for r in rises), strict=True)
        out[name] = [
            round(float(np.mean(v)), 4) if (v := [x for x in col if x is not None]) else None for col in cols
        ]
    return out


def near_start_summary(rows: list[dict]) -> dict:
    """Mean, median, standard error and share below zero of each Spearman over the starts."""
    return {
        "starts": len(rows),
        "jobs": rows,
        **{part: _over_jobs(rows, part) for part in ("z_g_pooled", "fused")},
    }


def _over_jobs(rows: list[dict], key: str) -> dict:
    """Mean, median, standard error and share below zero of the rows' ``key`` (a Spearman; rows
    without one left out)."""
    v = np.array([r[key] for r in rows if r[key] is not None], dtype=np.float64)
    return {
        "mean": float(v.mean()) if v.size else None,
        "median": float(np.median(v)) if v.size else None,
        "se": float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else None,
        "below_zero": float((v < 0).mean()) if v.size else None,
    }


def goal_diagnostic_parts(adapter, job: dict, goal_rgb) -> dict | None:
    """``diagnostic_parts`` of the goal: its image with the static-map query at the goal, fresh state
    (A.2.6's z_goal inputs; the hidden ranking targets and the landscape's parts use it)."""
    rgb, prior = _goal_inputs(adapter, job, goal_rgb)
    with torch.no_grad():
        return adapter.wm.diagnostic_parts(rgb, prior)


def _goal_inputs(adapter, job: dict, goal_rgb) -> tuple[torch.Tensor, torch.Tensor]:
    """(the goal image as a batch of one, the static-map query at the goal), on the adapter's device."""
    from eval.wm_adapter import goal_prior_query

    rgb = torch.as_tensor(np.asarray(goal_rgb)[None], device=adapter.device)
    prior = torch.as_tensor(goal_prior_query(job)[None], dtype=torch.float32, device=adapter.device)
    return rgb, prior


def _parts(got: dict | None) -> dict[str, torch.Tensor]:
    """The latent parts whose squared distance to the goal's is also ranked, from a
    ``diagnostic_parts`` dict: ``z_o_tokens`` (the frozen visual tokens), ``z_o_pooled`` (their mean),
    ``z_g_pooled`` (the mean raw geometry token, a function of position and map only); a part the
    model lacks is left out."""
    got = got or {}
    out = {}
    if got.get("z_o") is not None:
        out["z_o_tokens"] = got["z_o"].double()
        out["z_o_pooled"] = got["z_o"].double().mean(1)
    if got.get("z_g") is not None:
        out["z_g_pooled"] = got["z_g"].double().mean(1)
    return out


def _part_costs(adapter, obs: list[dict], goal: dict, into: dict[str, list]) -> None:
    rgb = torch.as_tensor(np.stack([o["rgb"] for o in obs]), device=adapter.device)
    prior = torch.as_tensor(np.stack([o["prior"] for o in obs]), dtype=torch.float32, device=adapter.device)
    with torch.no_grad():
        got = _parts(adapter.wm.diagnostic_parts(rgb, prior))
    for name, z in got.items():
        into.setdefault(name, []).append((z - goal[name]).pow(2).flatten(1).sum(1).cpu().numpy())


def plot(land: dict, title: str, path) -> None:
    """``landscape.png``: per job, the geodesic distance and log10(1 + cost) over the free room."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    jobs = land["jobs"]
    fig, axes = plt.subplots(
        len(jobs), 2, figsize=(6.6, 3.3 * len(jobs)), squeeze=False, constrained_layout=True
    )
    step = float(land["step"])
    for row, job in zip(axes, jobs, strict=True):
        x, z = np.asarray(job["x"]), np.asarray(job["z"])
        n = int(round(2 * EXTENT / step)) + 1
        i = np.rint((x + EXTENT) / step).astype(int)
        j = np.rint((z + EXTENT) / step).astype(int)
        near = job["near_start_spearman"]
        panels = (
            (np.asarray(job["distance"]), "viridis", "geodesic distance to the goal (m)"),
            (np.log10(1.0 + np.asarray(job["cost"])), "magma",
             f"log10(1 + cost); Spearman room {job['room_spearman']:+.2f}, "
             f"near start {'n/a' if near is None else f'{near:+.2f}'}"),
        )  # fmt: skip
        for ax, (v, cmap, label) in zip(row, panels, strict=True):
            img = np.full((n, n), np.nan)
            img[j, i] = v  # rows: z, columns: x
            ext = (-EXTENT - step / 2, EXTENT + step / 2, -EXTENT - step / 2, EXTENT + step / 2)
            ax.imshow(img, origin="lower", extent=ext, cmap=cmap)
            for b in job["boxes"]:
                ax.add_patch(Rectangle((b["cx"] - b["size_x"] / 2, b["cz"] - b["size_z"] / 2), b["size_x"],
                                       b["size_z"], fill=False, ec="w", lw=1.2,
                                       ls="-" if b["kind"] == "rigid" else "--"))  # fmt: skip
            ax.plot(*job["start"], "o", mfc="w", mec="k", ms=7)
            ax.plot(*job["goal"], "*", mfc="w", mec="k", ms=12)
            ax.add_patch(Circle(job["start"], NEAR_RADIUS, fill=False, ec="w", lw=1, ls=":"))
            ax.set_title(f"{job['job_id']}\n{label}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(
        f"{title}: start o (dotted: {NEAR_RADIUS} m), goal *; the camera looks along +z (up)", fontsize=9
    )
    fig.savefig(path, dpi=90)
    plt.close(fig)
