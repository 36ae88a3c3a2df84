"""Point-cloud geometry encoder E_G and its autoencoder (paper 3.2, A.2.2, A.2.3, A.5.3, A.5.5).

E_G: 1024 prior points (x, y, z, walkable, deformable) -> point-wise MLP -> two transformer layers ->
16 learned queries cross-attending -> LayerNorm: Z_g (B, 16, 384). D_G decodes 100 points from the
16 tokens; the stage-0 loss is symmetric Chamfer on xyz plus 0.1 and 0.01 BCE on the labels of the
Chamfer pairs. ``select_points`` gives a frozen encoder the same fixed subset of a query in training
and planning when ``geometry.points`` < 1024; ``deformable_label=False`` (A.5.5) zeroes the
deformability column; ``full_map_input`` builds the A.5.3 full-map inputs.
:func:`latent_probe` tells whether the decoder reads the latent at all.

The architecture and the loss in detail: docs/model.md, section "Geometry encoder".
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from geomamba.layers import CrossAttentionBlock, FeedForward, MultiHeadAttention, SelfAttentionBlock

SUBSET_SEED = 0x53554231  # "SUB1": the fixed point subset (module docstring)


def subset_index(stored: int, n: int) -> np.ndarray:
    """Sorted positions of the ``n`` points a frozen encoder reads out of ``stored`` (fixed for ever)."""
    return np.sort(np.random.default_rng(SUBSET_SEED).permutation(stored)[:n])


def select_points(points, n: int):
    """points (..., P, 5) -> (..., n, 5): the fixed subset ``subset_index(P, n)``; unchanged if P <= n.
    Works on numpy arrays and torch tensors alike."""
    stored = points.shape[-2]
    if stored <= n:
        return points
    idx = subset_index(stored, n)
    if isinstance(points, torch.Tensor):
        return points.index_select(-2, torch.from_numpy(idx).to(points.device))
    return points[..., idx, :]


class GeometryEncoder(nn.Module):
    def __init__(
        self,
        dim: int = 384,
        tokens: int = 16,
        layers: int = 2,
        heads: int = 4,
        mlp_ratio: int = 4,
        features: int = 5,
        deformable_label: bool = True,
    ) -> None:
        super().__init__()
        self.features = features
        self.deformable_label = deformable_label
        self.embed = nn.Sequential(nn.Linear(features, dim), nn.GELU(), nn.Linear(dim, dim))
        self.layers = nn.ModuleList(SelfAttentionBlock(dim, heads, mlp_ratio, 0.0) for _ in range(layers))
        self.queries = nn.Parameter(torch.randn(tokens, dim) * 0.02)
        self.pool = CrossAttentionBlock(dim, heads, mlp_ratio, 0.0)
        self.norm = nn.LayerNorm(dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (..., P, 5) -> Z_g (..., K, d); leading dims are flattened and restored."""
        if points.shape[-1] != self.features:
            raise ValueError(f"prior points must have {self.features} columns, got {tuple(points.shape)}")
        lead = points.shape[:-2]
        x = points.reshape(-1, *points.shape[-2:]).float()
        if not self.deformable_label:
            x = torch.cat([x[..., :4], torch.zeros_like(x[..., 4:])], -1)
        h = self.embed(x)
        for layer in self.layers:
            h = layer(h)
        z = self.pool(self.queries.expand(h.shape[0], -1, -1), h)
        z = self.norm(z)
        return z.reshape(*lead, *z.shape[-2:])


class _DecoderLayer(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.self_block = SelfAttentionBlock(dim, heads, mlp_ratio, 0.0)
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim)
        self.cross = MultiHeadAttention(dim, heads)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = FeedForward(dim, mlp_ratio, 0.0)

    def forward(self, q: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        q = self.self_block(q)
        q = q + self.cross(self.norm_q(q), self.norm_kv(z))
        return q + self.ff(self.norm_ff(q))


class PointDecoder(nn.Module):
    def __init__(
        self, dim: int = 384, queries: int = 100, layers: int = 2, heads: int = 4, mlp_ratio: int = 4
    ) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(queries, dim) * 0.02)
        self.layers = nn.ModuleList(_DecoderLayer(dim, heads, mlp_ratio) for _ in range(layers))
        self.norm = nn.LayerNorm(dim)
        self.head = nn.Linear(dim, 5)

    def forward(self, z_g: torch.Tensor) -> torch.Tensor:
        """Z_g (B, K, d) -> (B, Q, 5): x, y, z, walkable logit, deformable logit."""
        q = self.queries.expand(z_g.shape[0], -1, -1)
        for layer in self.layers:
            q = layer(q, z_g)
        return self.head(self.norm(q))


def reconstruction_loss(
    pred: torch.Tensor, target: torch.Tensor, lambda_walk: float = 0.1, lambda_deform: float = 0.01
) -> dict[str, torch.Tensor]:
    """Chamfer + lambda_walk BCE(walkable) + lambda_deform BCE(deformable) on Chamfer neighbours (A.2.2).

    pred (B, Q, 5) with logits in columns 3, 4; target (B, P, 5) with 0/1 labels in columns 3, 4.
    """
    d = torch.cdist(pred[..., :3].float(), target[..., :3].float()) ** 2  # (B, Q, P)
    d_pt, nn_pt = d.min(dim=2)  # each predicted point -> nearest input
    d_tp, nn_tp = d.min(dim=1)  # each input point -> nearest prediction
    chamfer = d_pt.mean() + d_tp.mean()
    labels_for_pred = torch.gather(target[..., 3:5], 1, nn_pt.unsqueeze(-1).expand(-1, -1, 2))
    logits_for_target = torch.gather(pred[..., 3:5], 1, nn_tp.unsqueeze(-1).expand(-1, -1, 2))
    bce = 0.5 * (
        F.binary_cross_entropy_with_logits(pred[..., 3:5], labels_for_pred.float(), reduction="none").mean(
            (0, 1)
        )
        + F.binary_cross_entropy_with_logits(
            logits_for_target, target[..., 3:5].float(), reduction="none"
        ).mean((0, 1))
    )
    total = chamfer + lambda_walk * bce[0] + lambda_deform * bce[1]
    return {"loss": total, "chamfer": chamfer, "bce_walk": bce[0], "bce_deform": bce[1]}


class PointAutoencoder(nn.Module):
    """E_G + D_G for stage 0. After pretraining the decoder is dropped and ``encoder`` frozen."""

    def __init__(self, cfg) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = GeometryEncoder(
            cfg.dim,
            cfg.geometry.tokens,
            cfg.geometry.layers,
            cfg.geometry.heads,
            cfg.geometry.mlp_ratio,
            cfg.geometry.features,
            cfg.geometry.deformable_label,
        )
        self.decoder = PointDecoder(
            cfg.dim,
            cfg.geometry.decoder_queries,
            cfg.geometry.decoder_layers,
            cfg.geometry.heads,
            cfg.geometry.mlp_ratio,
        )

    def target(self, points: torch.Tensor) -> torch.Tensor:
        """The reconstruction target: the input, its deformable label zeroed when the encoder is
        configured without it."""
        target = points.float()
        if not self.encoder.deformable_label:
            target = torch.cat([target[..., :4], torch.zeros_like(target[..., 4:])], -1)
        return target

    def forward(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        target = self.target(points)
        pred = self.decoder(self.encoder(points))
        out = reconstruction_loss(
            pred, target, self.cfg.geometry.lambda_walk, self.cfg.geometry.lambda_deform
        )
        out["pred"] = pred
        return out


@torch.no_grad()
def latent_probe(ae: PointAutoencoder, points: torch.Tensor) -> dict[str, float]:
    """Does the autoencoder's reconstruction depend on its latent? A health check of stage 0.

    The decoder's 100 learned queries alone can emit the batch's average cloud, a local minimum in
    which the encoder's Z_g no longer matters: then the frozen encoder hands the world model a
    constant and the geometry branch carries nothing. On a batch (B >= 2 clouds):

    - ``latent_use``: (Chamfer of each cloud decoded from another cloud's Z_g (the batch rolled by
      one) - Chamfer from its own) / Chamfer from its own; 0 when the decoder ignores Z_g;
    - ``zg_spread``: mean squared distance of the clouds' Z_g from their batch mean over the mean
      squared norm of Z_g; about 1e-2 for a random-init encoder on local queries.

    No randomness is drawn (dropout is 0 in E_G and D_G), so a probe leaves training bit-exact.
    """
    if points.shape[0] < 2:
        raise ValueError("the latent probe needs a batch of at least 2 clouds")
    target = ae.target(points)
    z = ae.encoder(points)
    g = ae.cfg.geometry
    own = reconstruction_loss(ae.decoder(z), target, g.lambda_walk, g.lambda_deform)["chamfer"]
    other = reconstruction_loss(ae.decoder(z.roll(1, 0)), target, g.lambda_walk, g.lambda_deform)["chamfer"]
    zf = z.double().flatten(1)
    spread = ((zf - zf.mean(0)) ** 2).sum(1).mean() / (zf**2).sum(1).mean()
    return {
        "chamfer": float(own),
        "chamfer_shuffled": float(other),
        "latent_use": float((other - own) / own),
        "zg_spread": float(spread),
    }


LATENT_USE_FLOOR = 0.01
"""Below this ``latent_use`` at the end of stage 0, ``goinav train`` warns that Z_g is near constant."""


def full_map_sample(map_points: np.ndarray, n_points: int = 1024) -> np.ndarray:
    """``n_points`` rows of a whole static map (M, 5), world frame, chosen by the local query's own
    rule (A.1.1: "deterministic voxel-based subsampling when more points are available, and padding
    when fewer are", ``goinav_sim.prior.subsample_or_pad``) applied to the whole map. A pure function
    of the map: the same points every frame, in training and at planning."""
    from goinav_sim.prior import subsample_or_pad

    pts = np.asarray(map_points)
    if pts.ndim != 2 or pts.shape[1] != 5 or len(pts) == 0:
        raise ValueError(f"map points must have shape (M, 5) with M > 0, got {pts.shape}")
    return np.array(pts[subsample_or_pad(pts[:, :3].astype(np.float64), n_points)], dtype=np.float32)


def full_map_input(sample: np.ndarray, position, frame: str) -> np.ndarray:
    """Full-map geometry input of the A.5.3 ablation from a map's :func:`full_map_sample` (n, 5):
    float32 (n, 5), in the world frame (``full_world``) or translated by (-x, 0, -z) so that the agent
    position ``(x, z)`` is the origin (``full_agent``; not rotated, as the local query). The input is
    a pure function of (map, position); ``full_world`` ignores the position: the encoder then sees one
    fixed cloud per map (no localisation, the point of the ablation). The local 1 m query stays the
    simulator's (``goinav_sim.prior.PriorQuery``)."""
    if frame not in ("full_world", "full_agent"):
        raise ValueError(f"frame must be full_world or full_agent, got {frame!r}")
    pts = np.array(sample, dtype=np.float32)
    if frame == "full_agent":
        # float64 subtraction then one rounding, as PriorQuery.query centres its rows
        x, z = float(position[0]), float(position[1])
        pts[:, 0] = (pts[:, 0].astype(np.float64) - x).astype(np.float32)
        pts[:, 2] = (pts[:, 2].astype(np.float64) - z).astype(np.float32)
    return pts
