"""Kinematic execution of planar displacements on the scorer's occupancy grid, for the diagnostics'
physical oracle (``goinav diagnose``'s ranking study and plan probe; docs/diagnostics.md).

A kinematic stand-in for the drive: each displacement is walked in sub-steps of at most 1 cm on the
scorer's occupancy grid (rigid boxes inflated by the agent radius, walls at |x|, |z| > 3.84;
deformable and dynamic boxes free, as for the scorer); a blocked sub-step slides along x, else z,
else stays; a candidate within the success radius after a block stops there.
"""

from __future__ import annotations

import numpy as np

from eval.geodesic import containing_cells

SUBSTEP = 0.01
"""Metres per collision-checked sub-step of :func:`execute_planar`."""


def execute_planar(
    start, actions, occ: np.ndarray, goal, success_radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """Execute candidates ``actions`` (N, H, 2) from ``start`` (x, z) on occupancy grid ``occ``
    (160, 160) (module docstring for contact): final positions (N, 2) and whether each reached the goal."""
    a = np.asarray(actions, dtype=np.float64)
    n, h = a.shape[:2]
    pos = np.repeat(np.asarray(start, np.float64).reshape(1, 2), n, 0)
    goal = np.asarray(goal, np.float64).reshape(1, 2)
    done = np.zeros(n, bool)

    def free(p: np.ndarray) -> np.ndarray:
        i, j = containing_cells(p)
        return ~occ[i, j]

    for t in range(h):
        steps = int(np.ceil(np.linalg.norm(a[:, t], axis=1).max() / SUBSTEP)) if n else 0
        if steps == 0:
            continue
        d = a[:, t] / steps
        for _ in range(steps):
            move = np.where(done[:, None], 0.0, d)
            full, only_x, only_z = pos + move, pos + move * [1.0, 0.0], pos + move * [0.0, 1.0]
            ok, ok_x, ok_z = free(full), free(only_x), free(only_z)
            pos = np.where(
                ok[:, None], full, np.where(ok_x[:, None], only_x, np.where(ok_z[:, None], only_z, pos))
            )
        done |= np.linalg.norm(pos - goal, axis=1) <= success_radius
    return pos, done
