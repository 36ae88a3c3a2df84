"""Odometry drift of the prior query position (paper A.5.4).

    p_bar_t = p_t + delta_t,   delta_t = clip_r(delta_{t-1} + eps_t),   eps_t ~ N(0, sigma^2 I),  delta_{-1} = 0

``clip_r`` projects onto the disc of radius r (0.1 m and 0.4 m in the paper). The data loader (training,
``odometry.train_radius``) and the environment loop (inference, ``odometry.infer_radius``) query the
static prior at p_bar instead of p; the model never sees positions. Deterministic: a seed in, the same
offsets out.

Seeds (explicit integers, never Python's salted ``hash``):

- training, :func:`episode_drift`: ``default_rng([train.seed, SALT_TRAIN, name_key(episode_id)])``, one
  walk delta_0..delta_{n-1} over the episode's frames. It is drawn once and is the same in every epoch
  ("drift applied to the training data", A.5.4, read as a fixed drifted copy of the data set: this also
  keeps the frozen encoder's Z_g cacheable, ``geomamba.data``). The map variants of an episode share
  the walk: the drift is an error of the agent's odometry along its one physical trajectory, not of
  the map. A clip starting at frame k sees delta_k..delta_{k+T-1}, the walk's state at those frames.
- inference, :func:`rollout_drift`: ``default_rng([seed, layout_id, SALT_INFER, name_key(job_id)])``
  for the rollout (job, seed): delta_b for the observation after b blocks (b = 0 at reset).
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
