"""Odometry drift of the prior query position (paper A.5.4).

    p_bar_t = p_t + delta_t,   delta_t = clip_r(delta_{t-1} + eps_t),   eps_t ~ N(0, sigma^2 I),  delta_{-1} = 0

``clip_r`` projects onto the disc of radius r (0.1 m and 0.4 m in the paper). The data loader (training,
``odometry.train_radius``) and the environment loop (inference, ``odometry.infer_radius``) query the
static prior at p_bar instead of p; the model never sees positions. Deterministic: a seed in, the same
offsets out.
"""

from __future__ import annotations

import numpy as np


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
