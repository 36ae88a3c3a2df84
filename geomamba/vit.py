"""DINOv2 ViT-S/14 in plain torch, frozen (paper 3.1, A.2.3).

torchvision and timm do not import beside the CPU torch wheel here (docs/facts.md), so the network is written
out. Module names follow the official ``dinov2_vits14`` checkpoint exactly (``patch_embed.proj``,
``blocks.N.attn.qkv``, ``blocks.N.ls1.gamma``, ...), so its state dict loads with ``strict=True``.

Preprocessing (``VisionEncoder``): uint8 RGB (B, 256, 256, 3) -> float in [0, 1] -> resized to 224 x 224
(bicubic with antialiasing by default, like PIL's BICUBIC used by the DINOv2 transforms; bilinear on
request) -> ImageNet normalisation -> 16 x 16 = 256 patch tokens of 384 (the final-norm patch tokens,
``x_norm_patchtokens`` in the official code, which DINO-WM uses). The 37 x 37 position embedding is
interpolated bicubically to 16 x 16 exactly as the official code does (scale factor (16 + 0.1) / 37,
``interpolate_offset=0.1``, no antialiasing).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
PATCH = 14
DIM = 384
DEPTH = 12
HEADS = 6
MLP_RATIO = 4
POS_GRID = 37  # the official checkpoint is trained at 518 = 37 * 14
LN_EPS = 1e-6


class _PatchEmbed(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, DIM, kernel_size=PATCH, stride=PATCH)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class _Attention(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.qkv = nn.Linear(DIM, 3 * DIM)
        self.proj = nn.Linear(DIM, DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).view(b, n, 3, HEADS, d // HEADS).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class _LayerScale(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((DIM,), 1e-5))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class _Mlp(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.fc1 = nn.Linear(DIM, DIM * MLP_RATIO)
        self.fc2 = nn.Linear(DIM * MLP_RATIO, DIM)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class _Block(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(DIM, eps=LN_EPS)
        self.attn = _Attention()
        self.ls1 = _LayerScale()
        self.norm2 = nn.LayerNorm(DIM, eps=LN_EPS)
        self.mlp = _Mlp()
        self.ls2 = _LayerScale()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoV2ViTS14(nn.Module):
    """The DINOv2 ViT-S/14 backbone (no registers). ``forward`` takes normalised (B, 3, H, W) images,
    H and W multiples of 14, and returns the final-norm patch tokens (B, H/14 * W/14, 384)."""

    def __init__(self) -> None:
        super().__init__()
        self.cls_token = nn.Parameter(torch.zeros(1, 1, DIM))
        self.pos_embed = nn.Parameter(torch.zeros(1, POS_GRID * POS_GRID + 1, DIM))
        self.mask_token = nn.Parameter(torch.zeros(1, DIM))
        self.patch_embed = _PatchEmbed()
        self.blocks = nn.ModuleList(_Block() for _ in range(DEPTH))
        self.norm = nn.LayerNorm(DIM, eps=LN_EPS)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)

    def interpolate_pos_encoding(self, h0: int, w0: int) -> torch.Tensor:
        """Position embedding for an h0 x w0 patch grid, as ``DinoVisionTransformer.interpolate_pos_encoding``."""
        pos = self.pos_embed.float()
        n = pos.shape[1] - 1
        if n == h0 * w0 and h0 == w0:
            return pos
        m = int(math.sqrt(n))
        patch_pos = F.interpolate(
            pos[:, 1:].reshape(1, m, m, DIM).permute(0, 3, 1, 2),
            scale_factor=((h0 + 0.1) / m, (w0 + 0.1) / m),
            mode="bicubic",
            antialias=False,
        )
        if patch_pos.shape[-2:] != (h0, w0):
            raise RuntimeError(
                f"position interpolation gave {tuple(patch_pos.shape[-2:])}, wanted {(h0, w0)}"
            )
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, h0 * w0, DIM)
        return torch.cat([pos[:, :1], patch_pos], dim=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        tokens = self.patch_embed(x)
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        tokens = tokens + self.interpolate_pos_encoding(h // PATCH, w // PATCH).to(tokens.dtype)
        for blk in self.blocks:
            tokens = blk(tokens)
        return self.norm(tokens)[:, 1:]


def preprocess(images: torch.Tensor, size: int = 224, resize: str = "bicubic") -> torch.Tensor:
    """uint8 (B, H, W, 3) or float (B, 3, H, W) in [0, 1] -> normalised float (B, 3, size, size)."""
    if images.dtype == torch.uint8:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"uint8 images must be (B, H, W, 3), got {tuple(images.shape)}")
        x = images.permute(0, 3, 1, 2).float().div_(255.0)
    else:
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"float images must be (B, 3, H, W), got {tuple(images.shape)}")
        x = images.float()
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode=resize, align_corners=False, antialias=True)
    mean = torch.tensor(IMAGENET_MEAN, device=x.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std


def pool_patch_tokens(tokens: torch.Tensor, factor: int) -> torch.Tensor:
    """Average-pool a square patch-token grid (..., N, D) by ``factor`` per side (factor 1: unchanged)."""
    if factor == 1:
        return tokens
    *lead, n, d = tokens.shape
    side = int(math.isqrt(n))
    if side * side != n or side % factor:
        raise ValueError(f"cannot pool {n} tokens by {factor}")
    grid = tokens.reshape(-1, side, side, d).permute(0, 3, 1, 2)
    pooled = F.avg_pool2d(grid, factor)
    return pooled.permute(0, 2, 3, 1).reshape(*lead, (side // factor) ** 2, d)


class VisionEncoder(nn.Module):
    """Frozen preprocessing + ViT: images (uint8 (B, H, W, 3) or float (B, 3, H, W)) -> (B, 256, 384).

    Always in eval mode and without gradients; ``info`` carries the encoder id and weight hash
    (``geomamba.weights.encoder_info``) so every run can record them.
    """

    def __init__(self, vit: DinoV2ViTS14, info: dict, size: int = 224, resize: str = "bicubic") -> None:
        super().__init__()
        self.vit = vit
        self.info = dict(info)
        self.size = size
        self.resize = resize
        self.vit.requires_grad_(False)
        self.vit.eval()

    def train(self, mode: bool = True) -> VisionEncoder:
        # Frozen: never let a parent's .train() switch the encoder out of eval mode.
        return super().train(False)

    @torch.no_grad()
    def forward(self, images: torch.Tensor) -> torch.Tensor:
        device = next(self.vit.parameters()).device
        return self.vit(preprocess(images.to(device), self.size, self.resize))


def load_vision_encoder(
    weights: str | None = None, size: int = 224, resize: str = "bicubic", device: str | torch.device = "cpu"
) -> VisionEncoder:
    """Build the frozen encoder with weights resolved by ``geomamba.weights.resolve_weights`` (the named
    checkpoint, else the cached offline default, converting it once). ``encoder.info`` is its
    ``encoder_info`` (id, weight hash, source)."""
    from geomamba.weights import encoder_id, resolve_weights

    state, info = resolve_weights(weights)
    vit = DinoV2ViTS14()
    vit.load_state_dict(state, strict=True)
    info = {"encoder_id": encoder_id(size, resize), **info}
    return VisionEncoder(vit.to(device), info, size, resize)


class FrozenDinoV2:
    """The DINOv2 encoder in ``goinav_data``'s ``FrozenEncoder`` protocol (feature cache, ``goinav encode``):
    ``encoder_id``, ``weight_sha256()`` and ``encode(uint8 (B, 256, 256, 3)) -> float32 (B, 256, 384)``
    (a CPU torch tensor), computed in chunks of ``batch_size`` frames."""

    def __init__(self, encoder: VisionEncoder, batch_size: int = 32) -> None:
        self.encoder = encoder
        self.batch_size = batch_size
        self.encoder_id = encoder.info["encoder_id"]
        self.info = dict(encoder.info)

    def weight_sha256(self) -> str:
        return self.info["weights_sha256"]

    def encode(self, rgb) -> torch.Tensor:
        x = torch.as_tensor(rgb)
        if x.dtype != torch.uint8 or x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"expected uint8 (B, H, W, 3) frames, got {x.dtype} {tuple(x.shape)}")
        chunks = [
            self.encoder(x[i : i + self.batch_size]).float().cpu()
            for i in range(0, x.shape[0], self.batch_size)
        ]
        return torch.cat(chunks) if chunks else torch.empty(0, 256, DIM)


def frozen_dinov2(
    weights: str | None = None, device: str | None = None, batch_size: int = 32
) -> FrozenDinoV2:
    """Factory of the ``goinav.encoders`` entry point (callable without arguments).

    ``weights`` defaults to ``$GOINAV_DINOV2_WEIGHTS`` (a checkpoint path), else the offline default;
    ``device`` to CUDA when available.
    """
    import os

    weights = weights or os.environ.get("GOINAV_DINOV2_WEIGHTS") or None
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    return FrozenDinoV2(load_vision_encoder(weights, device=device), batch_size)
