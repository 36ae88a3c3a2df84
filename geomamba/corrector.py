"""SSM geometry corrector (paper 3.3, appendix A.2.1), written exactly as A.2.1 states it.

A token-wise recurrent state (K = 16 geometry tokens of d = 384) is initialised from Z_g, updated
each frame from the geometry, the state, the previous action and the observation's cross-attention
error through the gated blocks A, B, C of A.2.1, and adds a bounded residual to the geometry:
``Zhat_g = Z_g + 0.05 C_t``. The residual head is zero-initialised, so at initialisation Zhat_g = Z_g.
``init_state`` is the state before the first observation and ``forward`` runs at every frame
including the first; a reset-state step (A.8) is ``forward(init_state(z_g), z_g, z_o, a_prev)``.

The full equations and the conventions chosen where the paper is silent (phi_a, the a_log ladder):
docs/model.md, section "SSM corrector".
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from geomamba.layers import CrossAttentionBlock
from goinav_sim.constants import MAX_ACTION

GAMMA = 0.05  # A.2.1: fixed bound of the residual correction, deliberately not a parameter


class GeometryCorrector(nn.Module):
    """The SSM geometry corrector of A.2.1.

    ``init_state(z_g0) -> h0`` and ``forward(h_prev, z_g, z_o, a_prev) -> (h, z_g_hat)`` with
    z_g, h: (B, K, d), z_o: (B, N, d), a_prev: (B, 2) in metres. ``forward(..., return_gates=True)``
    also returns ``{"retention": A_t, "candidate": B_t, "correction": C_t, "delta": Delta_t}``.
    """

    def __init__(
        self,
        dim: int = 384,
        tokens: int = 16,
        heads: int = 4,
        mlp_ratio: int = 4,
        dropout: float = 0.1,
        alpha_init: float = 0.1,
        gamma: float = GAMMA,
        max_action: float = MAX_ACTION,
    ) -> None:
        super().__init__()
        self.dim = dim
        self.tokens = tokens
        self.gamma = float(gamma)  # a plain float: not in parameters(), never optimised
        self.max_action = float(max_action)
        self.ln_g = nn.LayerNorm(dim)
        self.ln_h = nn.LayerNorm(dim)
        self.init_proj = nn.Linear(dim, dim)
        self.obs_block = CrossAttentionBlock(dim, heads, mlp_ratio, dropout)
        self.alpha = nn.Parameter(torch.tensor(float(alpha_init)))
        self.phi_a = nn.Sequential(nn.Linear(2, dim), nn.GELU(), nn.Linear(dim, dim))
        self.w_delta = nn.Linear(4 * dim, dim)
        self.a_log = nn.Parameter(torch.log1p(torch.arange(dim, dtype=torch.float32) % 16))
        self.lin_b = nn.Linear(4 * dim, dim)
        self.lin_u = nn.Linear(3 * dim, dim)
        self.lin_c = nn.Linear(4 * dim, dim)
        self.ln_r = nn.LayerNorm(dim)
        self.lin_r = nn.Linear(dim, dim)
        nn.init.zeros_(self.lin_r.weight)  # zero-initialised residual head: the identity at init
        nn.init.zeros_(self.lin_r.bias)

    def init_state(self, z_g0: torch.Tensor) -> torch.Tensor:
        """h_0 = W_init LN_g(Z_g,0) + b_init, (B, K, d)."""
        return self.init_proj(self.ln_g(z_g0))

    def observation_embedding(self, z_g: torch.Tensor, z_o: torch.Tensor) -> torch.Tensor:
        """E_o = tanh(alpha) (CrossAttentionBlock(Z_g, Z_o) - Z_g), (B, K, d)."""
        return torch.tanh(self.alpha) * (self.obs_block(z_g, z_o) - z_g)

    def action_embedding(self, a_prev: torch.Tensor, tokens: int) -> torch.Tensor:
        """E_a = phi_a(a / a_max) broadcast to (B, K, d)."""
        e = self.phi_a(a_prev / self.max_action)
        return e.unsqueeze(-2).expand(*e.shape[:-1], tokens, self.dim)

    def forward(
        self,
        h_prev: torch.Tensor,
        z_g: torch.Tensor,
        z_o: torch.Tensor,
        a_prev: torch.Tensor,
        return_gates: bool = False,
    ):
        if z_g.shape != h_prev.shape or tuple(z_g.shape[-2:]) != (self.tokens, self.dim):
            raise ValueError(
                f"z_g {tuple(z_g.shape)} and h_prev {tuple(h_prev.shape)} must both be (B, {self.tokens}, {self.dim})"
            )
        g = self.ln_g(z_g)
        e_o = self.observation_embedding(z_g, z_o)
        e_a = self.action_embedding(a_prev.to(z_g.dtype), z_g.shape[-2])
        x = torch.cat([g, self.ln_h(h_prev), e_a, e_o], dim=-1)
        i = torch.cat([g, e_a, e_o], dim=-1)
        # Block A: input-dependent step, fixed diagonal decay -> retention in (0, 1).
        delta = torch.clamp(F.softplus(self.w_delta(x) - 2.0), max=1.0)
        retention = torch.exp(-delta * torch.exp(self.a_log))
        # Block B: ReLU gate (A.2.1 says sigma is ReLU) on a tanh-bounded candidate.
        candidate = F.relu(self.lin_b(x)) * torch.tanh(self.lin_u(i))
        h = retention * h_prev + (1.0 - retention) * candidate
        # Block C: sigmoid gate times tanh -> |C| < 1, so |Zhat - Z| < gamma.
        correction = torch.sigmoid(self.lin_c(x)) * torch.tanh(self.lin_r(self.ln_r(h)))
        z_hat = z_g + self.gamma * correction
        if return_gates:
            return (
                h,
                z_hat,
                {"retention": retention, "candidate": candidate, "correction": correction, "delta": delta},
            )
        return h, z_hat

    def scan(
        self,
        z_g: torch.Tensor,
        z_o: torch.Tensor,
        actions: torch.Tensor,
        h_init: torch.Tensor | None = None,
        reset_state: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Run over a clip: z_g (B, T, K, d), z_o (B, T, N, d), actions (B, T-1, 2) with actions[:, t]
        executed between frames t and t+1. Returns hidden states and corrected geometry, (B, T, K, d)."""
        b, t = z_g.shape[:2]
        if actions.shape[1] != t - 1:
            raise ValueError(f"{t} frames need {t - 1} actions, got {actions.shape[1]}")
        h = self.init_state(z_g[:, 0]) if h_init is None else h_init
        zero = torch.zeros(b, 2, dtype=z_g.dtype, device=z_g.device)
        hs, zs = [], []
        for k in range(t):
            if reset_state and k > 0:
                h = self.init_state(z_g[:, k])
            h, z_hat = self(h, z_g[:, k], z_o[:, k], zero if k == 0 else actions[:, k - 1])
            hs.append(h)
            zs.append(z_hat)
        return torch.stack(hs, 1), torch.stack(zs, 1)
