"""Point-cloud geometry encoder E_G and its autoencoder (paper 3.2, A.2.2, A.2.3, A.5.3, A.5.5).

E_G: the prior query (x, y, z, walkable, deformable) -> point tokens -> two transformer layers -> 16
query tokens cross-attending -> LayerNorm: Z_g (B, 16, 384). The point tokens and the queries have two
readings (``geometry.embedding``, ``geometry.queries``): ``groups`` + ``fps`` (the default: Point-MAE
local groups of farthest-point-sampled centres, each encoded by a mini-PointNet and given a sinusoidal
position embedding; queries = learned + the embedding of the first 16 FPS centres) and ``points`` +
``learned`` (one token per point from a point-wise MLP, learned queries: the reading until 2026-12,
whose decoder ignored Z_g). D_G decodes 100 points with 100 learned queries (self-, then cross-
attention to Z_g); the stage-0 loss is Chamfer plus 0.1 and 0.01 BCE on the labels of the Chamfer
pairs. :func:`latent_probe` tells whether the decoder reads the latent at all.

Why, the architecture and the measurements: docs/model.md, section "Geometry encoder".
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


def fourier_features(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """x (..., c) in metres -> (..., 2 c F): sin and cos of 2^k pi x, k < F (NeRF / Perceiver's
    features: an MLP on raw coordinates resolves positions poorly, its spectral bias)."""
    f = (2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device)) * torch.pi
    a = x[..., None] * f
    return torch.cat([a.sin(), a.cos()], -1).flatten(-2)


def farthest_point_sample(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """Indices (B, m) of ``m`` farthest-point-sampled points of ``xyz`` (B, P, 3), starting from the
    point nearest the query centre in the x-z plane. Deterministic (ties go to the lowest index),
    and each prefix of the result is itself a farthest-point sample."""
    b, p, _ = xyz.shape
    idx = torch.empty(b, m, dtype=torch.long, device=xyz.device)
    cur = (xyz[..., 0] ** 2 + xyz[..., 2] ** 2).argmin(1)
    dist = torch.full((b, p), float("inf"), dtype=xyz.dtype, device=xyz.device)
    rows = torch.arange(b, device=xyz.device)
    for i in range(m):
        idx[:, i] = cur
        dist = torch.minimum(dist, ((xyz - xyz[rows, cur][:, None]) ** 2).sum(-1))
        cur = dist.argmax(1)
    return idx


class PositionEmbedding(nn.Module):
    """(..., 3) metres (+ optional extra columns) -> (..., d): an MLP on xyz and its Fourier features."""

    def __init__(self, dim: int, frequencies: int, extra: int = 0) -> None:
        super().__init__()
        self.frequencies = frequencies
        self.mlp = nn.Sequential(nn.Linear(3 + 6 * frequencies + extra, dim), nn.GELU(), nn.Linear(dim, dim))

    def forward(self, xyz: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        parts = [xyz, fourier_features(xyz, self.frequencies)]
        return self.mlp(torch.cat(parts if extra is None else [*parts, extra], -1))


class GroupTokenizer(nn.Module):
    """Point-MAE / Point-BERT local groups: ``groups`` FPS centres, the ``group_size`` nearest points
    of each (offsets from the centre, their Fourier features and the two labels) through a two-stage
    mini-PointNet (shared MLP, max-pool, concat, MLP, max-pool), plus the centre's position
    embedding: tokens (B, G, d) and the centres (B, G, 3)."""

    LOCAL_SCALE = 4.0
    """Offsets are multiplied by this before their Fourier features: a group spans about 0.25 m."""

    def __init__(self, dim: int, groups: int, group_size: int, frequencies: int) -> None:
        super().__init__()
        self.groups, self.group_size = groups, group_size
        self.local = nn.Sequential(nn.Linear(3 + 6 * 3 + 2, 128), nn.GELU(), nn.Linear(128, 128))
        self.merge = nn.Sequential(nn.Linear(256, 256), nn.GELU(), nn.Linear(256, 256))
        self.out = nn.Linear(256, dim)
        self.position = PositionEmbedding(dim, frequencies)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        xyz = x[..., :3]
        b, p, c = x.shape
        centres = torch.gather(xyz, 1, farthest_point_sample(xyz, self.groups)[..., None].expand(-1, -1, 3))
        near = torch.cdist(centres, xyz).topk(min(self.group_size, p), largest=False).indices  # (B, G, k)
        grp = torch.gather(
            x[:, None].expand(-1, self.groups, -1, -1), 2, near[..., None].expand(-1, -1, -1, c)
        )
        rel = grp[..., :3] - centres[:, :, None]
        f = self.local(torch.cat([rel, fourier_features(rel * self.LOCAL_SCALE, 3), grp[..., 3:5]], -1))
        f = torch.cat([f, f.max(2, keepdim=True).values.expand_as(f)], -1)
        return self.out(self.merge(f).max(2).values) + self.position(centres), centres


def encoder_state(state: dict) -> dict:
    """The ``GeometryEncoder`` keys of a stage-0 state: an encoder's own, or the autoencoder's
    ``encoder.*`` without its decoder and occupancy read-out (both dropped after stage 0)."""
    return {
        k.removeprefix("encoder."): v
        for k, v in state.items()
        if not k.startswith(("decoder.", "occupancy."))
    }


class GeometryEncoder(nn.Module):
    """E_G (module docstring). ``embedding`` "groups" | "points", ``queries`` "fps" | "learned"."""

    def __init__(
        self,
        dim: int = 384,
        tokens: int = 16,
        layers: int = 2,
        heads: int = 4,
        mlp_ratio: int = 4,
        features: int = 5,
        deformable_label: bool = True,
        embedding: str = "points",
        queries: str = "learned",
        groups: int = 64,
        group_size: int = 16,
        frequencies: int = 6,
    ) -> None:
        super().__init__()
        if embedding not in ("points", "groups") or queries not in ("learned", "fps"):
            raise ValueError(f"unknown geometry encoder reading {embedding!r} / {queries!r}")
        self.features = features
        self.deformable_label = deformable_label
        self.embedding, self.query_kind, self.tokens = embedding, queries, tokens
        if embedding == "points":  # keeps the attribute names of the points reading's checkpoints
            self.embed = nn.Sequential(nn.Linear(features, dim), nn.GELU(), nn.Linear(dim, dim))
        else:
            self.group = GroupTokenizer(dim, groups, group_size, frequencies)
        self.layers = nn.ModuleList(SelfAttentionBlock(dim, heads, mlp_ratio, 0.0) for _ in range(layers))
        self.queries = nn.Parameter(torch.randn(tokens, dim) * 0.02)
        if queries == "fps":
            self.query_position = PositionEmbedding(dim, frequencies)
        self.pool = CrossAttentionBlock(dim, heads, mlp_ratio, 0.0)
        self.norm = nn.LayerNorm(dim)

    @classmethod
    def from_config(cls, cfg) -> GeometryEncoder:
        """The encoder a ``GeoMambaConfig`` describes (its width ``cfg.dim``, its ``geometry`` section)."""
        g = cfg.geometry
        return cls(
            cfg.dim, g.tokens, g.layers, g.heads, g.mlp_ratio, g.features, g.deformable_label,
            g.embedding, g.queries, g.groups, g.group_size, g.frequencies,
        )  # fmt: skip

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (..., P, 5) -> Z_g (..., K, d); leading dims are flattened and restored."""
        if points.shape[-1] != self.features:
            raise ValueError(f"prior points must have {self.features} columns, got {tuple(points.shape)}")
        lead = points.shape[:-2]
        x = points.reshape(-1, *points.shape[-2:]).float()
        if not self.deformable_label:
            x = torch.cat([x[..., :4], torch.zeros_like(x[..., 4:])], -1)
        if self.embedding == "points":
            h, centres = self.embed(x), x[..., :3]
        else:
            h, centres = self.group(x)
        for layer in self.layers:
            h = layer(h)
        q = self.queries.expand(h.shape[0], -1, -1)
        if self.query_kind == "fps":
            # group centres are already an FPS order: their prefix is an FPS sample of `tokens` points
            seeds = (
                centres
                if self.embedding == "groups"
                else torch.gather(
                    centres, 1, farthest_point_sample(centres, self.tokens)[..., None].expand(-1, -1, 3)
                )
            )
            q = q + self.query_position(seeds[:, : self.tokens])
        z = self.norm(self.pool(q, h))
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
    """D_G: ``queries`` learned queries of width ``width`` (0: ``dim``, the paper's 384) self-attend,
    then cross-attend to Z_g (projected to ``width`` when narrower), per layer; a linear head."""

    def __init__(
        self,
        dim: int = 384,
        queries: int = 100,
        layers: int = 2,
        heads: int = 4,
        mlp_ratio: int = 4,
        width: int = 0,
    ) -> None:
        super().__init__()
        width = width or dim
        self.context = nn.Linear(dim, width) if width != dim else None
        self.queries = nn.Parameter(torch.randn(queries, width) * 0.02)
        self.layers = nn.ModuleList(_DecoderLayer(width, heads, mlp_ratio) for _ in range(layers))
        self.norm = nn.LayerNorm(width)
        self.head = nn.Linear(width, 5)

    def forward(self, z_g: torch.Tensor) -> torch.Tensor:
        """Z_g (B, K, d) -> (B, Q, 5): x, y, z, walkable logit, deformable logit."""
        if self.context is not None:
            z_g = self.context(z_g)
        q = self.queries.expand(z_g.shape[0], -1, -1)
        for layer in self.layers:
            q = layer(q, z_g)
        return self.head(self.norm(q))


def reconstruction_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    lambda_walk: float = 0.1,
    lambda_deform: float = 0.01,
    obstacle_weight: float = 1.0,
) -> dict[str, torch.Tensor]:
    """Chamfer + lambda_walk BCE(walkable) + lambda_deform BCE(deformable) on Chamfer neighbours (A.2.2).

    pred (B, Q, 5) with logits in columns 3, 4; target (B, P, 5) with 0/1 labels in columns 3, 4.
    ``obstacle_weight`` weighs the non-walkable input points in the input-to-prediction term of the
    training loss (1: the paper's plain Chamfer); the reported ``chamfer`` is always the plain one.
    """
    d = torch.cdist(pred[..., :3].float(), target[..., :3].float()) ** 2  # (B, Q, P)
    d_pt, nn_pt = d.min(dim=2)  # each predicted point -> nearest input
    d_tp, nn_tp = d.min(dim=1)  # each input point -> nearest prediction
    chamfer = d_pt.mean() + d_tp.mean()
    fit = chamfer
    if obstacle_weight != 1.0:
        w = 1.0 + (obstacle_weight - 1.0) * (target[..., 3] < 0.5).float()
        fit = d_pt.mean() + (w * d_tp).sum() / w.sum()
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
    total = fit + lambda_walk * bce[0] + lambda_deform * bce[1]
    return {"loss": total, "chamfer": chamfer, "bce_walk": bce[0], "bce_deform": bce[1]}


OCCUPANCY_CELLS = 8
"""Cells per side of the stage-0 occupancy target over the query's 2 m x 2 m square (0.25 m cells)."""


def occupancy_grid(points: torch.Tensor, radius: float = 1.0) -> torch.Tensor:
    """(B, P, 5) agent-centred query -> (B, 8, 8) float: 1 where a cell of the x-z square of side
    2 ``radius`` holds a non-walkable point."""
    n = OCCUPANCY_CELLS
    ij = ((points[..., [0, 2]] + radius) / (2 * radius) * n).floor().long().clamp(0, n - 1)
    flat = ij[..., 0] * n + ij[..., 1]
    obstacle = (points[..., 3] < 0.5).float()
    grid = torch.zeros(points.shape[0], n * n, device=points.device)
    grid.scatter_reduce_(1, flat, obstacle, reduce="amax")
    return grid.view(-1, n, n)


class PointAutoencoder(nn.Module):
    """E_G + D_G for stage 0. After pretraining the decoder is dropped and ``encoder`` frozen."""

    def __init__(self, cfg) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = GeometryEncoder.from_config(cfg)
        g = cfg.geometry
        self.decoder = PointDecoder(
            cfg.dim, g.decoder_queries, g.decoder_layers, g.heads, g.mlp_ratio, g.decoder_width
        )
        # a linear read-out of the mean-pooled Z_g, dropped with the decoder (docs/model.md)
        self.occupancy = nn.Linear(cfg.dim, OCCUPANCY_CELLS**2) if g.occupancy_weight > 0 else None

    def target(self, points: torch.Tensor) -> torch.Tensor:
        """The reconstruction target: the input, its deformable label zeroed when the encoder is
        configured without it."""
        target = points.float()
        if not self.encoder.deformable_label:
            target = torch.cat([target[..., :4], torch.zeros_like(target[..., 4:])], -1)
        return target

    def forward(self, points: torch.Tensor) -> dict[str, torch.Tensor]:
        g = self.cfg.geometry
        target = self.target(points)
        z = self.encoder(points)
        pred = self.decoder(z)
        out = reconstruction_loss(pred, target, g.lambda_walk, g.lambda_deform, g.obstacle_weight)
        if self.occupancy is not None:
            logits = self.occupancy(z.mean(1)).view(-1, OCCUPANCY_CELLS, OCCUPANCY_CELLS)
            out["occupancy"] = F.binary_cross_entropy_with_logits(logits, occupancy_grid(target))
            out["loss"] = out["loss"] + g.occupancy_weight * out["occupancy"]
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
