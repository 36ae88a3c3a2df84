"""Variance and covariance floor on the fused latent (VICReg: Bardes, Ponce and LeCun, ICLR 2022).

Not in the paper: an option of the world-model phases (``floor.*``, off by default) against the
collapse of the pooled fused latent z_f that `goinav diagnose` measures on the ``cpu`` recipe
(docs/model.md, "Latent floor"). Over the batch's latents z (n, d):

- variance: mean_j relu(std - sqrt(Var(z_j) + eps)), a hinge that keeps every feature's spread
  at or above ``std`` without pulling wider features in;
- covariance: sum_{i != j} C_ij^2 / d of the batch covariance C, which spreads the variance over
  more directions (raises the effective rank) instead of along a few.

Both are computed in float32 whatever autocast gave the latents; both have gradients only to z.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def variance_floor(z: torch.Tensor, std: float = 1.0, eps: float = 1e-4) -> torch.Tensor:
    """VICReg's variance term over the rows of ``z`` (n, d): mean_j relu(std - sqrt(Var(z_j) + eps))."""
    if z.shape[0] < 2:
        raise ValueError(f"the variance floor needs at least 2 latents, got {z.shape[0]}")
    z = z.float()
    return F.relu(std - torch.sqrt(z.var(dim=0) + eps)).mean()


def covariance_penalty(z: torch.Tensor) -> torch.Tensor:
    """VICReg's covariance term over the rows of ``z`` (n, d): the squared off-diagonal entries of
    the batch covariance, summed and divided by d."""
    if z.shape[0] < 2:
        raise ValueError(f"the covariance penalty needs at least 2 latents, got {z.shape[0]}")
    z = z.float()
    zc = z - z.mean(dim=0)
    cov = zc.T @ zc / (z.shape[0] - 1)
    off = cov - torch.diag(torch.diagonal(cov))
    return off.pow(2).sum() / z.shape[1]


__all__ = ["covariance_penalty", "variance_floor"]
