"""Do clean views tell where the agent is? The scene check of goinav-v2 (docs/scene.md).

Task card
    For each layout (aligned canonical job) two sets of clean egocentric views are rendered:
    * ``goal``: a grid of free positions (``spacing`` apart, at least the agent's radius from every
      box and wall), each rendered as a goal image is (agent hidden, goal marker at the position);
    * ``route``: the positions the oracle's ``shortest`` and ``alternate`` routes visit, block by block
      (``GoinavEnv`` physics), rendered as the agent sees them (the job's goal marker in view).
    Each position is also rendered ``NEAR_M`` = 0.05 m away along +x and along +z. The check passes
    when, in every layout and set, no pair of positions at least ``FAR_M`` = 0.35 m apart (the success
    radius) has a pixel MSE below the median MSE of the 0.05 m pairs. Judged by :func:`check`.
Pixel MSE is over uint8 RGB (0-255), averaged over pixels and channels. Use layouts outside the suite
(the default: validation layouts 80-83), never the suite's (docs/scene.md).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from goinav_sim import constants as C

NEAR_M = 0.05
FAR_M = C.SUCCESS_RADIUS
DEFAULT_LAYOUTS = (80, 81, 82, 83)
SETS = ("goal", "route")


@dataclass(frozen=True)
class SetResult:
    """One scene version, layout and view set: the 0.05 m baseline and the closest far pair."""

    scene: int
    layout_id: int
    views: str
    positions: int
    far_pairs: int
    near_median_mse: float
    far_min_mse: float
    violations: int
    """Far pairs whose MSE is below ``near_median_mse``."""
    closest_pair: tuple[tuple[float, float], tuple[float, float]]
    """The positions (x, z) of the far pair with the lowest MSE."""

    @property
    def ok(self) -> bool:
        return self.violations == 0


def free_grid(job: dict, spacing: float) -> np.ndarray:
    """(N, 2) positions on a ``spacing`` grid centred in the room where the agent fits (clear of the
    walls and of every physical box by the agent's radius, with ``NEAR_M`` to spare for the near views)."""
    clear = C.AGENT_RADIUS + NEAR_M + 0.01
    half = C.ROOM_HALF - clear
    n = int(math.floor(2 * half / spacing)) + 1
    axis = (np.arange(n) - (n - 1) / 2) * spacing
    xs, zs = np.meshgrid(axis, axis, indexing="ij")
    pts = np.stack([xs.ravel(), zs.ravel()], axis=1)
    keep = np.ones(len(pts), bool)
    for b in job["physical_boxes"]:
        dx = np.maximum(np.abs(pts[:, 0] - b["cx"]) - b["size_x"] / 2, 0.0)
        dz = np.maximum(np.abs(pts[:, 1] - b["cz"]) - b["size_z"] / 2, 0.0)
        keep &= np.hypot(dx, dz) >= clear
    return pts[keep]


def route_positions(env, job: dict) -> np.ndarray:
    """(N, 2) positions the oracle's ``shortest`` and ``alternate`` routes visit (one per block)."""
    from goinav_sim.policies import make_policy

    out = []
    for name in ("shortest", "alternate"):
        _, info = env.reset(seed=0, options={"job": job})
        policy = make_policy(name, job, 0)
        out.append(info["position"])
        for _ in range(job["max_blocks"]):
            a = policy.act(info["position"], info["block"])
            if policy.done:
                break
            _, _, terminated, truncated, info = env.step(a)
            out.append(info["position"])
            if terminated or truncated:
                break
    return np.asarray(out, dtype=np.float64)


def _views(env, positions: np.ndarray, move_goal: bool) -> np.ndarray:
    """(N, 3, H*W*3) uint8: each position's view, then the views NEAR_M along +x and along +z."""
    import sapien

    marker = env.sim.goal_entity
    home = marker.pose
    out = []
    for x, z in positions:
        row = []
        for dx, dz in ((0.0, 0.0), (NEAR_M, 0.0), (0.0, NEAR_M)):
            if move_goal:  # a goal image is rendered with the marker at the goal
                marker.set_pose(sapien.Pose([x + dx, z + dz, 0.0]))
            row.append(env._render_ego((x + dx, z + dz)).reshape(-1))
        out.append(row)
    marker.set_pose(home)
    return np.asarray(out, dtype=np.uint8)


def pairwise_mse(flat: np.ndarray) -> np.ndarray:
    """(N, N) pixel MSE between the rows of ``flat`` (N, D), exact in float64 after centring."""
    x = flat.astype(np.float64)
    x -= x.mean(axis=0, keepdims=True)
    sq = np.einsum("nd,nd->n", x, x)
    d = (sq[:, None] + sq[None, :] - 2.0 * (x @ x.T)) / x.shape[1]
    return np.maximum(d, 0.0)


def assess(scene: int, layout_id: int, views: str, positions: np.ndarray, stack: np.ndarray) -> SetResult:
    """Compare the far pairs of ``positions`` with their 0.05 m pairs (``stack`` from :func:`_views`)."""
    base = stack[:, 0].astype(np.float64)
    near = np.concatenate([np.mean((base - stack[:, k].astype(np.float64)) ** 2, axis=1) for k in (1, 2)])
    d = pairwise_mse(stack[:, 0])
    dist = np.hypot(*(positions[:, None, :] - positions[None, :, :]).transpose(2, 0, 1))
    far = np.triu(dist >= FAR_M - 1e-9, k=1)
    threshold = float(np.median(near))
    if not far.any():
        raise ValueError(f"layout {layout_id} {views}: no pair of positions is {FAR_M} m apart")
    i, j = np.argwhere(far)[np.argmin(d[far])]
    return SetResult(
        scene=int(scene),
        layout_id=int(layout_id),
        views=views,
        positions=len(positions),
        far_pairs=int(far.sum()),
        near_median_mse=threshold,
        far_min_mse=float(d[i, j]),
        violations=int((d[far] < threshold).sum()),
        closest_pair=(tuple(map(float, positions[i])), tuple(map(float, positions[j]))),
    )


def check(
    scene_version: int,
    layouts: Sequence[int] = DEFAULT_LAYOUTS,
    spacing: float = FAR_M,
    sets: Sequence[str] = SETS,
    progress=None,
) -> list[SetResult]:
    """Run the check for ``scene_version`` (see the task card); one :class:`SetResult` per layout and set.

    ``progress``: an optional callable taking a one-line status, called before each layout and set.
    """
    from goinav_sim.env import GoinavEnv
    from goinav_sim.jobs import make_job

    unknown = set(sets) - set(SETS)
    if unknown:
        raise ValueError(f"unknown view sets {sorted(unknown)}; choose from {SETS}")
    if not spacing >= FAR_M - 1e-9:
        raise ValueError(f"spacing must be at least {FAR_M} m (the far-pair distance), got {spacing}")
    env = GoinavEnv(scene_version=scene_version)
    results = []
    for layout_id in layouts:
        job = make_job(int(layout_id), "aligned-canonical")
        for views in sets:
            if progress is not None:
                progress(f"scene {scene_version}, layout {layout_id}, {views} views")
            if views == "goal":
                positions = free_grid(job, spacing)
                env.reset(seed=0, options={"job": job})
            else:
                positions = route_positions(env, job)
            stack = _views(env, positions, move_goal=views == "goal")
            results.append(assess(scene_version, layout_id, views, positions, stack))
    env.close()
    return results


def as_rows(results: Sequence[SetResult]) -> list[dict]:
    """JSON-ready rows (with ``ok``) for ``goinav sim identify --json``."""
    return [{**asdict(r), "ok": r.ok} for r in results]
