"""Action-conditioned causal transformer predictor with a KV cache (paper 3.1, 3.6, A.2.3).

Four causal blocks (four heads, feed-forward ratio four, dropout 0.1, width 256 inside a 384
latent); the action (normalised by 0.4 m) enters every block through AdaLN-Zero.
``forward(z (B, T, D) or (B, T, N, D), a (B, T, 2))`` predicts frame t + 1 from frames <= t and
a_t (frame-causal over N tokens per frame for DINO-WM). Time enters only through rotary embeddings
over frame indices, and each layer attends over a band of ``window`` frames, so offsets stay in the
trained range however long a rollout is. ``init_cache`` / ``step`` keep exactly that band: in eval
mode ``step`` reproduces ``forward`` to float rounding, which the CEM planner relies on.

Why the band and how the cache keeps it: docs/model.md, section "Predictor".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from geomamba.layers import FeedForward
from goinav_sim.constants import MAX_ACTION


def _rope(x: torch.Tensor, pos: torch.Tensor, base: float = 10000.0) -> torch.Tensor:
    """Rotate (B, H, L, hd) by frame positions ``pos`` (L,) (rotate-half form)."""
    hd = x.shape[-1]
    inv = 1.0 / (base ** (torch.arange(0, hd, 2, device=x.device, dtype=torch.float32) / hd))
    ang = pos.to(torch.float32)[:, None] * inv[None, :]
    cos = torch.cat([ang.cos(), ang.cos()], -1).to(x.dtype)
    sin = torch.cat([ang.sin(), ang.sin()], -1).to(x.dtype)
    x1, x2 = x.chunk(2, dim=-1)
    return x * cos + torch.cat([-x2, x1], -1) * sin


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale) + shift


class AdaLNBlock(nn.Module):
    """Causal self-attention + feed-forward, each AdaLN-modulated by the action embedding."""

    def __init__(self, dim: int, heads: int, mlp_ratio: int, dropout: float) -> None:
        super().__init__()
        if (dim // heads) % 2:
            raise ValueError("rotary embeddings need an even head width")
        self.heads = heads
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.ff = FeedForward(dim, mlp_ratio, dropout)
        self.drop = nn.Dropout(dropout)
        self.dropout = dropout
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        nn.init.zeros_(self.ada[-1].weight)  # AdaLN-Zero: every block starts as the identity
        nn.init.zeros_(self.ada[-1].bias)

    def forward(
        self,
        x: torch.Tensor,
        cond: torch.Tensor,
        pos: torch.Tensor,
        mask: torch.Tensor | None,
        past: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """x, cond: (B, L, D); pos: (L,) frame index of each new token. ``past`` = (k, v, pos) of cached
        tokens, already rotated. Returns the output and the new tokens' rotated (k, v)."""
        b, n, d = x.shape
        sh1, sc1, g1, sh2, sc2, g2 = self.ada(cond).chunk(6, dim=-1)
        h = _modulate(self.norm1(x), sh1, sc1)
        q, k, v = self.qkv(h).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k = _rope(q, pos), _rope(k, pos)
        kk, vv = k, v
        if past is not None:
            kk, vv = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        att = F.scaled_dot_product_attention(
            q, kk, vv, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0
        )
        x = x + g1 * self.drop(self.proj(att.transpose(1, 2).reshape(b, n, d)))
        x = x + g2 * self.ff(_modulate(self.norm2(x), sh2, sc2))
        return x, (k, v)


@dataclass
class KVCache:
    """Rotated keys and values per block, for the last ``window`` frames; ``next_frame`` is the index the
    next ``step`` gets. ``expand(n)`` repeats a batch-1 cache for n candidates."""

    keys: list[torch.Tensor] = field(default_factory=list)
    values: list[torch.Tensor] = field(default_factory=list)
    frames: torch.Tensor | None = None  # (L,) frame index of each cached token
    next_frame: int = 0

    def expand(self, n: int) -> KVCache:
        return KVCache(
            [k.expand(n, -1, -1, -1) for k in self.keys],
            [v.expand(n, -1, -1, -1) for v in self.values],
            self.frames,
            self.next_frame,
        )


class Predictor(nn.Module):
    """P_theta. ``tokens_per_frame`` = 1 for GeoMamba-WM's pooled latents, N for DINO-WM patch tokens."""

    def __init__(
        self,
        in_dim: int = 384,
        dim: int = 256,
        layers: int = 4,
        heads: int = 4,
        mlp_ratio: int = 4,
        dropout: float = 0.1,
        window: int = 3,
        tokens_per_frame: int = 1,
        max_action: float = MAX_ACTION,
    ) -> None:
        super().__init__()
        self.window = window
        self.tokens_per_frame = tokens_per_frame
        self.max_action = float(max_action)
        self.in_proj = nn.Linear(in_dim, dim)
        self.spatial = nn.Parameter(torch.zeros(tokens_per_frame, dim)) if tokens_per_frame > 1 else None
        if self.spatial is not None:
            nn.init.normal_(self.spatial, std=0.02)
        self.action_mlp = nn.Sequential(nn.Linear(2, dim), nn.SiLU(), nn.Linear(dim, dim))
        self.blocks = nn.ModuleList(AdaLNBlock(dim, heads, mlp_ratio, dropout) for _ in range(layers))
        self.final_norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        nn.init.zeros_(self.final_ada[-1].weight)
        nn.init.zeros_(self.final_ada[-1].bias)
        self.out_proj = nn.Linear(dim, in_dim)

    # --- helpers ---------------------------------------------------------------------------------
    def _embed(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """z (B, T, N, Din), a (B, T, 2) -> tokens (B, T*N, D), cond (B, T*N, D)."""
        b, t, n, _ = z.shape
        x = self.in_proj(z)
        if self.spatial is not None:
            x = x + self.spatial
        cond = self.action_mlp(a.to(x.dtype) / self.max_action)
        cond = cond.unsqueeze(2).expand(b, t, n, cond.shape[-1])
        return x.reshape(b, t * n, -1), cond.reshape(b, t * n, -1)

    def _head(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        shift, scale = self.final_ada(cond).chunk(2, dim=-1)
        return self.out_proj(_modulate(self.final_norm(x), shift, scale))

    def _as_frames(self, z: torch.Tensor) -> tuple[torch.Tensor, bool]:
        if z.ndim == 3 and self.tokens_per_frame == 1:
            return z.unsqueeze(2), True
        if z.ndim == 4 and z.shape[2] == self.tokens_per_frame:
            return z, False
        raise ValueError(
            f"predictor expects (B, T, D) or (B, T, {self.tokens_per_frame}, D), got {tuple(z.shape)}"
        )

    def frame_mask(self, t: int, device=None) -> torch.Tensor:
        """Boolean (T*N, T*N) mask: token of frame i sees frame j iff i - window < j <= i."""
        f = torch.arange(t, device=device).repeat_interleave(self.tokens_per_frame)
        diff = f[:, None] - f[None, :]
        return (diff >= 0) & (diff < self.window)

    # --- full sequence ---------------------------------------------------------------------------
    def forward(self, z_seq: torch.Tensor, a_seq: torch.Tensor) -> torch.Tensor:
        """Teacher-forced prediction: output[:, t] estimates frame t + 1 from frames <= t and a_t."""
        z, squeeze = self._as_frames(z_seq)
        b, t, n, _ = z.shape
        if a_seq.shape[:2] != (b, t):
            raise ValueError(f"actions {tuple(a_seq.shape)} must be (B, T, 2) with B, T = {b}, {t}")
        x, cond = self._embed(z, a_seq)
        pos = torch.arange(t, device=x.device).repeat_interleave(n)
        mask = self.frame_mask(t, x.device)
        for blk in self.blocks:
            x, _ = blk(x, cond, pos, mask)
        out = self._head(x, cond).reshape(b, t, n, -1)
        return out.squeeze(2) if squeeze else out

    # --- incremental -----------------------------------------------------------------------------
    def init_cache(self, batch_size: int = 0) -> KVCache:
        """An empty cache (the batch size is taken from the first ``step``)."""
        return KVCache()

    def step(self, z_t: torch.Tensor, a_t: torch.Tensor, cache: KVCache) -> tuple[torch.Tensor, KVCache]:
        """One frame: z_t (B, D_in) or (B, N, D_in), a_t (B, 2) -> (prediction of the next frame, cache).

        Keys and values of frames older than ``window`` are dropped, matching ``forward``'s band mask.
        The input cache is not modified.
        """
        z = z_t.unsqueeze(1) if z_t.ndim == 2 else z_t
        if z.shape[1] != self.tokens_per_frame:
            raise ValueError(f"step expects {self.tokens_per_frame} tokens per frame, got {tuple(z_t.shape)}")
        b, n, _ = z.shape
        x, cond = self._embed(z.unsqueeze(1), a_t.unsqueeze(1))
        p = cache.next_frame
        pos = torch.full((n,), p, device=x.device, dtype=torch.long)
        keep = None
        if cache.frames is not None:
            keep = cache.frames > p - self.window  # frames still inside the window
        new = KVCache(next_frame=p + 1)
        for i, blk in enumerate(self.blocks):
            past = None
            if cache.frames is not None:
                k, v = cache.keys[i][:, :, keep], cache.values[i][:, :, keep]
                if k.shape[0] != b:
                    k, v = k.expand(b, -1, -1, -1), v.expand(b, -1, -1, -1)
                past = (k, v, cache.frames[keep])
            x, (k_new, v_new) = blk(x, cond, pos, None, past)
            if past is not None:
                k_new, v_new = torch.cat([past[0], k_new], 2), torch.cat([past[1], v_new], 2)
            new.keys.append(k_new)
            new.values.append(v_new)
        new.frames = pos if cache.frames is None else torch.cat([cache.frames[keep], pos])
        out = self._head(x, cond)
        return (out.squeeze(1) if z_t.ndim == 2 else out), new

    def rollout(
        self,
        z_context: torch.Tensor,
        actions: torch.Tensor,
        context_actions: torch.Tensor | None = None,
        use_cache: bool = True,
    ) -> torch.Tensor:
        """Autoregressive rollout.

        z_context: (B, T0, D) or (B, T0, N, D) observed frames (B may be 1 and broadcast to the
        candidates); context_actions: (B, T0 - 1, 2) actions executed between them; actions: (Bc, H, 2)
        the candidate sequence, actions[:, 0] executed after the last context frame. Returns the
        predicted frames 1..H after the context, (Bc, H, D) or (Bc, H, N, D). ``use_cache=False``
        recomputes the whole window every step (the reference the cache is measured against).
        """
        if z_context.ndim == 2 or (z_context.ndim == 3 and self.tokens_per_frame > 1):
            z_context = z_context.unsqueeze(1)
        bc, h = actions.shape[:2]
        t0 = z_context.shape[1]
        if context_actions is None:
            if t0 != 1:
                raise ValueError("context_actions are needed with more than one context frame")
            context_actions = actions[:, :0]
        ctx_a = (
            context_actions.expand(z_context.shape[0], t0 - 1, 2)
            if context_actions.shape[0] == 1
            else context_actions
        )
        preds = []
        if use_cache:
            cache = self.init_cache()
            for k in range(t0 - 1):
                _, cache = self.step(z_context[:, k], ctx_a[:, k], cache)
            zt = z_context[:, t0 - 1]
            if zt.shape[0] != bc:
                zt = zt.expand(bc, *zt.shape[1:])
            for k in range(h):
                zt, cache = self.step(zt, actions[:, k], cache)
                preds.append(zt)
            return torch.stack(preds, 1)
        zs = z_context.expand(bc, *z_context.shape[1:]) if z_context.shape[0] != bc else z_context
        a_hist = ctx_a.expand(bc, *ctx_a.shape[1:]) if ctx_a.shape[0] != bc else ctx_a
        for k in range(h):
            a_all = torch.cat([a_hist, actions[:, : k + 1]], 1)
            nxt = self(zs, a_all)[:, -1]  # the whole sequence again: O(T^2), the cache's reference
            preds.append(nxt)
            zs = torch.cat([zs, nxt.unsqueeze(1)], 1)
        return torch.stack(preds, 1)


def open_loop_loss(
    predictor: Predictor, z_seq: torch.Tensor, actions: torch.Tensor, targets: torch.Tensor
) -> torch.Tensor:
    """Open-loop L2 over a clip: the predictor starts from frame 0 of ``z_seq`` (B, T, ...) and predicts
    frames 2..T-1 from its own earlier predictions under ``actions`` (B, T-1, 2), against ``targets``
    (B, T, ...) frames 2..T-1. Frame 1 is left out: it is the teacher-forced prediction itself.
    Gradients flow through the chain. Zero for clips shorter than 3 frames. Why: docs/model.md."""
    if z_seq.shape[1] < 3:
        return z_seq.new_zeros(())
    roll = predictor.rollout(z_seq[:, :1], actions, use_cache=False)  # (B, T-1, ...), with grad
    return F.mse_loss(roll[:, 1:], targets[:, 2:])
