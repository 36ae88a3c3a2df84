"""Odometry drift of the prior query position (paper A.5.4).

``p_bar_t = p_t + delta_t``, ``delta_t = clip_r(delta_{t-1} + eps_t)``, ``eps_t ~ N(0, sigma^2 I)``,
``delta_{-1} = 0``, with ``clip_r`` the projection onto the disc of radius r. The data loader
(``odometry.train_radius``) and the environment loop (``odometry.infer_radius``) query the static
prior at p_bar instead of p. :func:`episode_drift` draws one walk per training episode (the same in
every epoch, shared by its map variants); :func:`rollout_drift` one per evaluation rollout.
Seeds are explicit integers, never Python's salted ``hash``.

The seed keys and why the training walk is fixed: docs/model.md, section "Odometry drift".
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from goinav_sim.seeding import name_key

SALT_TRAIN = 0x44524654  # "DRFT"
SALT_INFER = 0x44524649  # "DRFI"


def drift_offsets(steps: int, radius: float, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """(steps, 2) planar (x, z) offsets delta_0..delta_{steps-1}; all zeros when radius <= 0."""
    out = np.zeros((steps, 2), dtype=np.float64)
    if radius <= 0.0 or steps == 0:
        return out
    eps = rng.normal(0.0, sigma, size=(steps, 2))
    delta = np.zeros(2)
    for t in range(steps):  # a recurrence over time steps, not per point: cannot be vectorised
        delta = delta + eps[t]
        norm = float(np.hypot(delta[0], delta[1]))
        if norm > radius:
            delta = delta * (radius / norm)
        out[t] = delta
    return out


def episode_drift(seed: int, episode_id: str, steps: int, radius: float, sigma: float) -> np.ndarray:
    """The training drift walk of one episode (module docstring): (steps, 2) float64."""
    rng = np.random.default_rng([int(seed), SALT_TRAIN, name_key(episode_id)])
    return drift_offsets(int(steps), float(radius), float(sigma), rng)


def rollout_drift(seed: int, job: Mapping, steps: int, radius: float, sigma: float) -> np.ndarray:
    """The inference drift walk of the rollout (job, seed) (module docstring): (steps, 2) float64."""
    rng = np.random.default_rng([int(seed), int(job["layout_id"]), SALT_INFER, name_key(job["job_id"])])
    return drift_offsets(int(steps), float(radius), float(sigma), rng)
