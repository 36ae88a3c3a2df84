"""Frozen-encoder registry for the feature cache (docs/architecture.md, section "Extension points").

``goinav_data`` never imports a model package. Encoders are the built-in deterministic ``pixelpool``
family (tests and the demo run without DINOv2 weights) and zero-argument factories registered in the
entry-point group :data:`ENTRY_POINT_GROUP` (``goinav.encoders``) of any installed package.
A :class:`FrozenEncoder` maps uint8 frames (B, 256, 256, 3) to tokens (B, N, D) and states an
``encoder_id`` and ``weight_sha256()``; the cache is keyed by both.

How to register one: docs/data.md, section "Frozen encoders".
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from goinav_sim import constants as C

ENTRY_POINT_GROUP = "goinav.encoders"


class EncoderError(ValueError):
    """An encoder that cannot be found or does not behave as the protocol says (one-line message)."""


@runtime_checkable
class FrozenEncoder(Protocol):
    """What the feature cache needs from an encoder."""

    encoder_id: str

    def weight_sha256(self) -> str:
        """Hex sha256 of the weights (or of the full configuration of a weight-free encoder)."""
        ...

    def encode(self, rgb: np.ndarray) -> Any:
        """Tokens (B, N, D), float, for uint8 frames (B, H, W, 3); deterministic and frozen."""
        ...


# ---------------------------------------------------------------------------- built-in: pixelpool


@dataclass(frozen=True)
class PixelPoolEncoder:
    """A deterministic weight-free test encoder: average pooling of the image into patch tokens.

    The (H, W) image is cut into ``grid`` x ``grid`` patches (one token each, row-major like a ViT's
    patch tokens); each patch is average-pooled into ``cells`` = (rows, cols) cells, and a token's
    features are the cells' mean R, G, B in [0, 1], ordered (cell row, cell col, channel), then
    centred by ``- 0.5`` so features are signed like a ViT's. ``pixelpool`` is (256 tokens, 48);
    ``pixelpool-384`` has DINOv2 ViT-S/14's token shape (256, 384) for cache-size realistic benches.
    Pure numpy float32 sums; the same pixels give the same bytes everywhere.
    """

    name: str = "pixelpool"
    grid: int = 16
    cells: tuple[int, int] = (4, 4)

    @property
    def encoder_id(self) -> str:
        return self.name

    @property
    def token_shape(self) -> tuple[int, int]:
        return self.grid * self.grid, 3 * self.cells[0] * self.cells[1]

    def config(self) -> dict[str, Any]:
        return {
            "kind": "pixelpool",
            "version": 1,
            "name": self.name,
            "grid": self.grid,
            "cells": list(self.cells),
        }

    def weight_sha256(self) -> str:
        # No weights: the configuration is the whole function, so its hash plays the weights' role.
        return hashlib.sha256(json.dumps(self.config(), sort_keys=True).encode()).hexdigest()

    def encode(self, rgb: np.ndarray) -> np.ndarray:
        x = np.asarray(rgb)
        if x.dtype != np.uint8 or x.ndim != 4 or x.shape[3] != 3:
            raise EncoderError(f"pixelpool expects uint8 (B, H, W, 3) frames, got {x.dtype} {x.shape}")
        b, h, w, _ = x.shape
        gy, gx = self.grid * self.cells[0], self.grid * self.cells[1]
        if h % gy or w % gx:
            raise EncoderError(f"pixelpool: image {h}x{w} is not divisible into {gy}x{gx} cells")
        ch, cw = h // gy, w // gx
        # (B, grid, cells_r, ch, grid, cells_c, cw, 3): pool the innermost pixel axes of each cell.
        v = x.reshape(b, self.grid, self.cells[0], ch, self.grid, self.cells[1], cw, 3)
        pooled = v.sum(axis=(3, 6), dtype=np.float32) * np.float32(1.0 / (255.0 * ch * cw))
        # pooled axes: (B, grid_r, cells_r, grid_c, cells_c, 3) -> (B, grid_r, grid_c, cells_r, cells_c, 3)
        tok = pooled.transpose(0, 1, 3, 2, 4, 5).reshape(b, self.grid * self.grid, -1)
        return tok - np.float32(0.5)


_BUILTINS: dict[str, Callable[[], Any]] = {
    "pixelpool": lambda: PixelPoolEncoder(),
    "pixelpool-384": lambda: PixelPoolEncoder(name="pixelpool-384", grid=16, cells=(8, 16)),
}
_REGISTERED: dict[str, Callable[[], Any]] = {}


def register_encoder(name: str, factory: Callable[[], Any], replace: bool = False) -> None:
    """Register an encoder factory in this process (tests, notebooks); entry points need no call."""
    if not replace and (name in _BUILTINS or name in _REGISTERED):
        raise EncoderError(f"encoder {name!r} is already registered")
    _REGISTERED[name] = factory


def unregister_encoder(name: str) -> None:
    _REGISTERED.pop(name, None)


def _entry_points() -> dict[str, Any]:
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_encoders() -> list[str]:
    """Names ``goinav encode --encoder`` accepts: built-ins, in-process registrations, entry points."""
    return sorted({*_BUILTINS, *_REGISTERED, *_entry_points()})


def check_encoder(enc: Any, where: str = "encoder") -> Any:
    """``enc`` if it satisfies :class:`FrozenEncoder` (with a sane id and hash), else EncoderError."""
    if not isinstance(enc, FrozenEncoder):
        raise EncoderError(f"{where} lacks encoder_id, weight_sha256() or encode()")
    eid = enc.encoder_id
    if not isinstance(eid, str) or not eid or any(c in eid for c in "/\\\0 ") or eid.startswith("."):
        raise EncoderError(f"{where}: encoder_id {eid!r} is not a plain name")
    sha = enc.weight_sha256()
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise EncoderError(f"{where}: weight_sha256() must return 64 lowercase hex digits, got {sha!r}")
    return enc


def load_encoder(name: str) -> Any:
    """The encoder registered as ``name`` (built-in first, then in-process, then entry points)."""
    if name in _REGISTERED:
        factory = _REGISTERED[name]
    elif name in _BUILTINS:
        factory = _BUILTINS[name]
    else:
        eps = _entry_points()
        if name not in eps:
            raise EncoderError(f"unknown encoder {name!r}; available: {', '.join(available_encoders())}")
        try:
            factory = eps[name].load()
        except Exception as e:  # an entry point's import can fail in many ways
            raise EncoderError(f"encoder {name!r} ({eps[name].value}) failed to load: {e}") from None
    return check_encoder(factory(), f"encoder {name!r}")


def encode_batch(enc: Any, rgb: np.ndarray) -> np.ndarray:
    """Run ``enc`` on a uint8 batch and return float32 numpy tokens (B, N, D), checked."""
    out = enc.encode(rgb)
    if hasattr(out, "detach"):  # a torch tensor: no torch import needed here
        out = out.detach().to("cpu").float().numpy()
    out = np.asarray(out, dtype=np.float32)
    if out.ndim != 3 or out.shape[0] != len(rgb):
        raise EncoderError(f"{enc.encoder_id}: encode() returned shape {out.shape} for {len(rgb)} frames")
    if not np.isfinite(out).all():
        raise EncoderError(f"{enc.encoder_id}: encode() returned non-finite tokens")
    return out


IMAGE_SHAPE = (C.IMAGE_SIZE, C.IMAGE_SIZE, 3)
