"""Building blocks shared by the corrector, the fusion variants, the geometry encoder and the predictor.

Plain torch; every block is pre-norm and residual, as the paper's blocks are (A.2.1-A.2.3).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class FeedForward(nn.Module):
    """Two-layer MLP with GELU and dropout; ``ratio`` is the hidden expansion (4 throughout the paper)."""

    def __init__(self, dim: int, ratio: int = 4, dropout: float = 0.1, out_dim: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, dim * ratio)
        self.fc2 = nn.Linear(dim * ratio, out_dim or dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.fc2(self.drop(F.gelu(self.fc1(x)))))


class MultiHeadAttention(nn.Module):
    """Multi-head attention with separate query and key/value inputs (self-attention when they coincide).

    ``mask`` is a boolean tensor broadcastable to (B, heads, Lq, Lk), True where attention is allowed.
    """

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, kv_dim: int | None = None) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"width {dim} is not divisible by {heads} heads")
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(kv_dim or dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def split(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def forward(
        self, x: torch.Tensor, context: torch.Tensor, mask: torch.Tensor | None = None
    ) -> torch.Tensor:
        q = self.split(self.q(x))
        k, v = self.kv(context).chunk(2, dim=-1)
        out = F.scaled_dot_product_attention(
            q, self.split(k), self.split(v), attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        b, h, n, dh = out.shape
        return self.proj(out.transpose(1, 2).reshape(b, n, h * dh))


class CrossAttentionBlock(nn.Module):
    """Pre-norm residual cross-attention block followed by a pre-norm residual feed-forward block.

    ``forward(x, context)`` returns ``x + Attn(LN(x), LN(context))`` then ``+ FFN(LN(.))``; the output has
    x's shape. Used with query = geometry tokens in the corrector (A.2.1) and query = visual tokens in
    the fusion (A.2.3): four heads, dropout 0.1, MLP ratio four.
    """

    def __init__(self, dim: int, heads: int = 4, mlp_ratio: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads, dropout)
        self.drop = nn.Dropout(dropout)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, mlp_ratio, dropout)

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        x = x + self.drop(self.attn(self.norm_q(x), self.norm_kv(context)))
        return x + self.ff(self.norm_ff(x))


class SelfAttentionBlock(nn.Module):
    """Pre-norm transformer encoder layer (self-attention + feed-forward), used by the geometry encoder."""

    def __init__(self, dim: int, heads: int = 4, mlp_ratio: int = 4, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = MultiHeadAttention(dim, heads, dropout)
        self.drop = nn.Dropout(dropout)
        self.norm2 = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, mlp_ratio, dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.norm1(x)
        x = x + self.drop(self.attn(h, h))
        return x + self.ff(self.norm2(x))


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters of ``module`` (only those with requires_grad when ``trainable_only``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
