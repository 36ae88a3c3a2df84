"""Condition sheets: one PNG that shows what a job looks like to the agent, to the map and from above.

``goinav sim show`` writes them (paper Fig. 2, 4-7 show the same kinds of views), in any scene
version (docs/scene.md). Panels: (1) the egocentric RGB at the start, with the job's corruption
(episode seed ``seed``); (2) the goal image; (3) an overhead view of the room's centre (4.8 m wide),
start ringed blue and goal green; (4) the static prior from the job's ``map_boxes`` (walkable light,
non-walkable dark, deformable orange) with the *physical* boxes dashed red on top, so a disagreement
between map and physics (A.1.2) shows; (5, 6) the 1024-point local query at the probe point 0.45 m in
front of the mapped barrier on the start's x, from above and from the front. matplotlib Agg only.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from goinav_sim import constants as C
from goinav_sim.condition import ALIGNED_VARIANTS, GEOMETRIES, NOISES, Condition

WALKABLE_RGB = (0.85, 0.92, 0.80)
BLOCKED_RGB = (0.25, 0.25, 0.28)
DEFORMABLE_RGB = (0.98, 0.55, 0.10)
PHYSICAL_EDGE = "#d62728"
OVERHEAD_SIZE = 480
OVERHEAD_SHEET_HALF = 2.4
PROBE_DISTANCE = 0.45


def family_conditions() -> list[Condition]:
    """One condition per family and axis value: the three aligned variants, the five geometries, the
    deformable barrier, the three noises, and one three-factor combination (the README's sheets)."""
    out = [Condition(aligned_variant=v) for v in ALIGNED_VARIANTS]
    out += [Condition(geometry=g) for g in GEOMETRIES]
    out.append(Condition(deformable=True))
    out += [Condition(noise=n) for n in NOISES]
    out.append(Condition(geometry="surprise_static_obstacle", deformable=True, noise="occlusion"))
    return out


def prior_image(points: np.ndarray, cell: float = 0.025) -> np.ndarray:
    """Top-down float RGB image (rows = z from +4 at the top, columns = x from -4) of a prior array.

    Each cell shows its most salient label: deformable over non-walkable over walkable; empty cells
    (outside the room) are white.
    """
    n = int(round(2 * C.ROOM_HALF / cell))
    pts = np.asarray(points, dtype=np.float64)
    j = np.clip(((pts[:, 0] + C.ROOM_HALF) / cell).astype(int), 0, n - 1)
    i = np.clip(((C.ROOM_HALF - pts[:, 2]) / cell).astype(int), 0, n - 1)
    # salience 1 walkable, 2 non-walkable, 3 deformable; keep the max per cell
    sal = np.where(pts[:, 4] > 0.5, 3, np.where(pts[:, 3] > 0.5, 1, 2))
    grid = np.zeros(n * n, dtype=np.int64)
    np.maximum.at(grid, i * n + j, sal)
    palette = np.array([(1.0, 1.0, 1.0), WALKABLE_RGB, BLOCKED_RGB, DEFORMABLE_RGB])
    return palette[grid.reshape(n, n)]


def _label_colours(rows: np.ndarray) -> np.ndarray:
    return np.where(
        (rows[:, 4] > 0.5)[:, None],
        np.array(DEFORMABLE_RGB),
        np.where((rows[:, 3] > 0.5)[:, None], np.array((0.35, 0.7, 0.3)), np.array(BLOCKED_RGB)),
    )


def _box_patches(ax, boxes: Iterable[dict], **kw) -> None:
    from matplotlib.patches import Rectangle

    for b in boxes:
        ax.add_patch(
            Rectangle(
                (b["cx"] - b["size_x"] / 2, b["cz"] - b["size_z"] / 2),
                b["size_x"],
                b["size_z"],
                fill=False,
                **kw,
            )
        )


def make_sheet(
    job: dict,
    out: str | os.PathLike,
    seed: int = 0,
    render_config: str = "default",
    env=None,
    scene_version: int | None = None,
) -> Path:
    """Write the condition sheet of ``job`` (episode seed ``seed``) to the PNG ``out``; returns the path.

    ``env``: an existing :class:`~goinav_sim.env.GoinavEnv` to reuse (saves the renderer start when
    writing many sheets); its render setting and scene version are then used instead of
    ``render_config`` and ``scene_version`` (default: the latest scene, docs/scene.md).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from goinav_sim.env import GoinavEnv
    from goinav_sim.scene import LATEST_SCENE

    own = env is None
    if own:
        env = GoinavEnv(
            render_mode="rgb_array", render_config=render_config, scene_version=scene_version or LATEST_SCENE
        )
    try:
        obs, info = env.reset(seed=seed, options={"job": job})
        job = env.job
        top = env.render_overhead(size=OVERHEAD_SIZE, half_extent=OVERHEAD_SHEET_HALF)
        version = env.scene_version
    finally:
        if own:
            env.close()
    fig, axes = plt.subplots(2, 3, figsize=(13.5, 9.2), dpi=100)
    cond = job["job_id"].split("-", 1)[-1]
    fig.suptitle(f"{job['job_id']}   (seed {seed}; group {job['group']}; scene {version})", fontsize=13)
    _camera_panels(axes[0], job, obs, info, top)
    _prior_panels(axes[1], job, info)
    fig.text(
        0.5,
        0.01,
        f"condition: {cond}    walkable = light green, non-walkable = dark, deformable = orange",
        ha="center",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.02, 1, 0.97))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def _camera_panels(axes, job: dict, obs: dict, info: dict, top: np.ndarray) -> None:
    """Panels 1-3: the start view, the goal image and the overhead view with start and goal rings."""
    from matplotlib.patches import Circle

    from goinav_sim.camera import overhead_pixel

    axes[0].imshow(obs["rgb"])
    axes[0].set_title(f"egocentric RGB at the start ({job['noise'] or 'no noise'})")
    axes[1].imshow(obs["goal_rgb"])
    axes[1].set_title("goal image (clean view from the goal)")
    ax = axes[2]
    ax.imshow(top)
    size = top.shape[0]
    for (x, z), colour in ((info["position"], "#1f77b4"), (info["goal"], "#2ca02c")):
        u, v = overhead_pixel(x, z, size, OVERHEAD_SHEET_HALF)
        ax.add_patch(Circle((u, v), 0.3 * size / (2 * OVERHEAD_SHEET_HALF), fill=False, color=colour, lw=2))
    ax.set_title("overhead view (start blue, goal green)")
    for a in axes:
        a.set_xticks([])
        a.set_yticks([])


def _prior_panels(axes, job: dict, info: dict) -> None:
    """Panels 4-6: the prior map with the physical boxes dashed, and the local query at the probe point."""
    from matplotlib.patches import Circle

    from goinav_sim.prior import PriorQuery

    sx, sz = info["position"]
    gx, gz = info["goal"]
    barrier = job["map_boxes"][0]
    px, pz = sx, barrier["cz"] - barrier["size_z"] / 2 - PROBE_DISTANCE
    pq = PriorQuery.from_boxes(job["map_boxes"])
    query = pq.query(px, pz)
    ax = axes[0]
    ax.imshow(prior_image(pq.points), extent=(-C.ROOM_HALF, C.ROOM_HALF, -C.ROOM_HALF, C.ROOM_HALF))
    _box_patches(ax, job["physical_boxes"], edgecolor=PHYSICAL_EDGE, lw=1.5, ls="--")
    ax.add_patch(Circle((px, pz), C.PRIOR_QUERY_RADIUS, fill=False, color="#9467bd", lw=1))
    ax.plot([px], [pz], "+", color="#9467bd", ms=8)
    ax.plot([sx], [sz], "o", color="#1f77b4", ms=5)
    ax.plot([gx], [gz], "*", color="#2ca02c", ms=12)
    ax.set_xlim(-2.2, 2.2)
    ax.set_ylim(-2.2, 2.2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title("static prior (map), red dashes: physical boxes")
    colours = _label_colours(query)
    order = np.argsort(-query[:, 2])  # front view: far points first, near ones drawn over them
    for ax, (cols, ylim, ylabel, view) in zip(
        axes[1:],
        (((0, 2), (-1.05, 1.05), "z - z_t (m)", "top"), ((0, 1), (-0.05, 1.05), "y (m)", "front")),
        strict=True,
    ):
        pts, c = (query, colours) if view == "top" else (query[order], colours[order])
        ax.scatter(pts[:, cols[0]], pts[:, cols[1]], c=c, s=4)
        ax.set_aspect("equal")
        ax.set_xlim(-1.05, 1.05)
        ax.set_ylim(*ylim)
        ax.set_xlabel("x - x_t (m)")
        ax.set_ylabel(ylabel)
        where = f" ({px:.2f}, {pz:.2f})" if view == "top" else ""
        ax.set_title(f"local query at the probe point{where}, {view}")


def make_family_sheets(
    directory: str | os.PathLike,
    layout_id: int = 3,
    seed: int = 0,
    render_config: str = "default",
    scene_version: int | None = None,
) -> list[Path]:
    """One sheet per :func:`family_conditions` entry, ``<directory>/<condition name>.png``."""
    from goinav_sim.env import GoinavEnv
    from goinav_sim.jobs import make_job
    from goinav_sim.scene import LATEST_SCENE

    directory = Path(directory)
    env = GoinavEnv(
        render_mode="rgb_array", render_config=render_config, scene_version=scene_version or LATEST_SCENE
    )
    try:
        return [
            make_sheet(make_job(layout_id, c), directory / f"{c.name}.png", seed=seed, env=env)
            for c in family_conditions()
        ]
    finally:
        env.close()
