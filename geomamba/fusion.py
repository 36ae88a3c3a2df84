"""Fusion of visual tokens with (corrected) geometry tokens (paper 3.4, A.2.3; ablations A.5.1).

Every variant maps Z_o (B, N, d) and Z_g (B, K, d) to Z_f (B, N, d) (the visual token count and width
are preserved) and ``pool`` mean-pools it to z_f (B, d).

- ``CrossAttentionFusion`` (ours, A.2.3): the N visual tokens query the K geometry tokens in a four-head
  cross-attention layer, added residually, then a pre-norm feed-forward block (ratio 4, dropout 0.1).
- ``AdaLNFusion`` (A.5.1): mean-pooled geometry -> zero-initialised MLP -> (scale, shift) modulating
  every layer-normalised visual token, then the same feed-forward block.
- ``ConcatFusion`` (A.5.1): mean-pooled geometry repeated and concatenated to every visual token,
  reprojected to d by a linear layer initialised to [I 0], then the same feed-forward block.
The shared feed-forward block keeps capacity equal, so the ablation changes only the mixing.
"""

from __future__ import annotations

import torch
from torch import nn

from geomamba.layers import CrossAttentionBlock, FeedForward


class CrossAttentionFusion(nn.Module):
    def __init__(self, dim: int, heads: int = 4, mlp_ratio: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        self.block = CrossAttentionBlock(dim, heads, mlp_ratio, dropout)

    def forward(self, z_o: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        return self.block(z_o, z_g)


class _FFNTail(nn.Module):
    def __init__(self, dim: int, mlp_ratio: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, mlp_ratio, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ff(self.norm(x))


class AdaLNFusion(nn.Module):
    def __init__(self, dim: int, heads: int = 4, mlp_ratio: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, 2 * dim))
        nn.init.zeros_(self.mlp[-1].weight)  # zero-initialised: no modulation at init (A.5.1)
        nn.init.zeros_(self.mlp[-1].bias)
        self.tail = _FFNTail(dim, mlp_ratio, dropout)

    def forward(self, z_o: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        scale, shift = self.mlp(z_g.mean(-2)).unsqueeze(-2).chunk(2, dim=-1)
        return self.tail(self.norm(z_o) * (1 + scale) + shift)


class ConcatFusion(nn.Module):
    def __init__(self, dim: int, heads: int = 4, mlp_ratio: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        self.proj = nn.Linear(2 * dim, dim)
        with torch.no_grad():  # [I 0]: preserves the observation at init (A.5.1)
            self.proj.weight.zero_()
            self.proj.weight[:, :dim].copy_(torch.eye(dim))
            self.proj.bias.zero_()
        self.tail = _FFNTail(dim, mlp_ratio, dropout)

    def forward(self, z_o: torch.Tensor, z_g: torch.Tensor) -> torch.Tensor:
        g = z_g.mean(-2, keepdim=True).expand(*z_o.shape[:-1], z_g.shape[-1])
        return self.tail(self.proj(torch.cat([z_o, g], dim=-1)))


FUSIONS = {"cross_attention": CrossAttentionFusion, "adaln": AdaLNFusion, "concat": ConcatFusion}


def build_fusion(kind: str, dim: int, heads: int = 4, mlp_ratio: int = 4, dropout: float = 0.1) -> nn.Module:
    if kind not in FUSIONS:
        raise ValueError(f"unknown fusion {kind!r}: expected one of {', '.join(FUSIONS)}")
    return FUSIONS[kind](dim, heads, mlp_ratio, dropout)


def pool(z_f: torch.Tensor) -> torch.Tensor:
    """z_f = MeanPool(Z_f) over the token axis (3.4)."""
    return z_f.mean(-2)
