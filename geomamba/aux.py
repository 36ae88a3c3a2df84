"""Hidden-state auxiliary head (paper 3.5, A.2.3, A.6).

A single head A_psi (LayerNorm, then a two-layer MLP with hidden 256 and GELU) maps a fused latent
z_f (.., 384) to the SSM hidden-state summary. Its target is ``hidden_target``: the stop-gradient EMA
hidden state H^EMA_t (.., K, d), mean-pooled over the K tokens and layer-normalised (no affine).

Gradient rules (A.2.3): ``encoded_loss`` (L_aux^enc) updates only the head (its input is detached);
``predicted_loss`` (L_aux^pred) runs the head with detached parameters, so it shapes the predictor and
fusion but never the head. The coupled ablation (A.6.1) adds ``predicted_loss(z_f)`` on the encoded
latent, i.e. the encoded aux gradient reaching fusion and SSM while the head still learns from
``encoded_loss`` alone.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call


class AuxHead(nn.Module):
    def __init__(self, dim: int = 384, hidden: int = 256, out_dim: int | None = None) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim or dim)
        )

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.net(z)

    def frozen_forward(self, z: torch.Tensor) -> torch.Tensor:
        """The head with its parameters stopped: gradients flow to ``z`` only."""
        params = {k: v.detach() for k, v in self.named_parameters()}
        return functional_call(self, params, (z,))

    def encoded_loss(self, z_f: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """L_aux^enc = ||hbar_t - A_psi(sg(z_f,t))||^2 (mean squared error): trains the head only."""
        return F.mse_loss(self(z_f.detach()), target.detach())

    def predicted_loss(self, z_hat: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """L_aux^pred = ||hbar_{t+1} - A_sg(psi)(zhat_{t+1})||^2: never updates the head."""
        return F.mse_loss(self.frozen_forward(z_hat), target.detach())


def hidden_target(h_ema: torch.Tensor) -> torch.Tensor:
    """hbar = LN(MeanPool_K(H^EMA)), stop-gradient: (.., K, d) -> (.., d)."""
    h = h_ema.detach().mean(-2)
    return F.layer_norm(h, h.shape[-1:])
