"""Visual corruptions of the egocentric RGB stream (paper A.1.4): Gaussian noise, occlusion, distortion.

Pure array functions on uint8 (H, W, 3) frames, computed as float32 in [0, 1] and rounded back with
``rint(clip(y, 0, 1) * 255)``. :func:`sample_corruption` draws a rollout's parameters once
(``gaussian`` and ``occlusion`` from the seed and the layout, ``distortion`` from the layout only);
:func:`apply_corruption` with the same parameters and frame index gives the same bytes in the
simulator and in any data loader.

- ``gaussian``: sigma ~ U(0.10, 0.40) per rollout, fresh per-frame noise;
- ``occlusion``: a soft, textured elliptical smudge covering 10 % of the image, the same on every frame;
- ``distortion``: radial, |s| ~ U(0.03, 0.12), pincushion on even layouts and barrel on odd ones.

Every distribution, salt and formula, and the measured cost per frame: docs/simulator.md, section
"Visual corruptions".
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from goinav_sim.condition import NOISES

SALT = 0x474F4931  # "GOI1": parameter draws
NOISE_SALT = 0x474F4932  # "GOI2": per-frame Gaussian noise
TEXTURE_SALT = 0x474F4933  # "GOI3": occlusion texture

GAUSSIAN_SIGMA_RANGE = (0.10, 0.40)
OCCLUSION_ASPECT_RANGE = (2.0, 5.0)  # log-uniform
OCCLUSION_ANGLE_RANGE_DEG = (-20.0, 20.0)
OCCLUSION_OPACITY_RANGE = (0.90, 0.99)
OCCLUSION_CENTER_Y_SD = 0.23  # fraction of the image height, about the middle
OCCLUSION_FEATHER_RANGE = (0.08, 0.18)
OCCLUSION_AREA_FRACTION = 0.10
"""Share of the image inside the smudge's boundary (our choice: the paper states no size)."""
OCCLUSION_TEXTURE_GRID = 9
OCCLUSION_GREY = 0.28
OCCLUSION_GREY_AMPLITUDE = 0.10
OCCLUSION_TINT = (1.00, 0.96, 0.90)
DISTORTION_STRENGTH_RANGE = (0.03, 0.12)  # |s|

_KIND_INDEX = {kind: i for i, kind in enumerate(NOISES)}
_FLOAT_FIELDS = ("sigma", "aspect", "angle_deg", "opacity", "center_x", "center_y", "feather", "strength")
_U8_SCALE = np.float32(255.0)


@dataclass(frozen=True)
class CorruptionParams:
    """One rollout's corruption (paper A.1.4). Only the fields of ``kind`` are meaningful; the rest
    stay 0.

    Fields: ``kind`` (``gaussian``, ``occlusion`` or ``distortion``); ``seed`` (gaussian: seeds each
    frame's noise; occlusion: seeds the texture; distortion: 0); ``sigma``; ``aspect``, ``angle_deg``,
    ``opacity``, ``center_x`` and ``center_y`` (fractions of width and height), ``feather``;
    ``strength`` (the signed s: > 0 pincushion, < 0 barrel). ``dataclasses.asdict(p)`` and
    ``CorruptionParams(**d)`` round-trip it (for episode metadata).
    """

    kind: str
    seed: int = 0
    sigma: float = 0.0
    aspect: float = 0.0
    angle_deg: float = 0.0
    opacity: float = 0.0
    center_x: float = 0.0
    center_y: float = 0.0
    feather: float = 0.0
    strength: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in _KIND_INDEX:
            raise ValueError(f"unknown corruption {self.kind!r} (expected one of {NOISES})")
        seed = self.seed
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or not 0 <= seed < 2**63:
            raise ValueError(f"seed must be an int in [0, 2**63), got {seed!r}")
        # Normalise numpy scalars (parameters read back from Parquet or JSON) to Python numbers, so
        # equal parameters compare and hash equal whatever they were stored as.
        object.__setattr__(self, "seed", int(seed))
        for name in _FLOAT_FIELDS:
            try:
                value = float(getattr(self, name))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{name} must be a number, got {getattr(self, name)!r}") from exc
            if not math.isfinite(value):
                raise ValueError(f"non-finite corruption parameter {name} in {self!r}")
            object.__setattr__(self, name, value)
        if self.sigma < 0:
            raise ValueError("sigma must be >= 0")
        if self.kind == "occlusion" and not (
            self.aspect >= 1 and 0 < self.feather <= 1 and 0 <= self.opacity <= 1
        ):
            raise ValueError(f"occlusion needs aspect >= 1, feather in (0, 1], opacity in [0, 1]: {self!r}")
        if self.kind == "distortion" and not -0.5 < self.strength < 1.0 / 6.0:
            # From s = 1/6 the inverse map r (1 - s r^2) stops increasing before the corners (r^2 = 2)
            # and the image folds over; the paper's |s| <= 0.12 stays well inside.
            raise ValueError(f"strength must lie in (-0.5, 1/6), got {self.strength}")


def _check_index(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    return int(value)


def sample_corruption(noise: str | None, seed: int, layout_id: int) -> CorruptionParams | None:
    """The corruption of a rollout (paper A.1.4): ``None`` for no noise, else its fixed parameters.

    ``gaussian`` and ``occlusion`` depend on (seed, layout_id), ``distortion`` on layout_id alone
    (module docstring). Deterministic: the same arguments give equal parameters in any process.
    """
    if noise is None:
        return None
    if noise not in _KIND_INDEX:
        raise ValueError(f"unknown corruption {noise!r} (expected one of {NOISES} or None)")
    seed = _check_index("seed", seed)
    layout_id = _check_index("layout_id", layout_id)
    kind = _KIND_INDEX[noise]
    if noise == "distortion":
        rng = np.random.default_rng([SALT, kind, layout_id])
        magnitude = float(rng.uniform(*DISTORTION_STRENGTH_RANGE))
        sign = 1.0 if layout_id % 2 == 0 else -1.0
        return CorruptionParams(kind=noise, strength=sign * magnitude)
    rng = np.random.default_rng([SALT, kind, seed, layout_id])
    if noise == "gaussian":
        sigma = float(rng.uniform(*GAUSSIAN_SIGMA_RANGE))
        return CorruptionParams(kind=noise, seed=int(rng.integers(0, 2**63 - 1)), sigma=sigma)
    lo, hi = OCCLUSION_ASPECT_RANGE
    aspect = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
    angle = float(rng.uniform(*OCCLUSION_ANGLE_RANGE_DEG))
    opacity = float(rng.uniform(*OCCLUSION_OPACITY_RANGE))
    center_x = float(rng.uniform(0.0, 1.0))
    center_y = float(np.clip(0.5 + OCCLUSION_CENTER_Y_SD * rng.standard_normal(), 0.0, 1.0))
    feather = float(rng.uniform(*OCCLUSION_FEATHER_RANGE))
    texture_seed = int(rng.integers(0, 2**63 - 1))
    return CorruptionParams(
        kind=noise,
        seed=texture_seed,
        aspect=aspect,
        angle_deg=angle,
        opacity=opacity,
        center_x=center_x,
        center_y=center_y,
        feather=feather,
    )


# --------------------------------------------------------------------------------------------------
# The three corruptions on float32 frames in [0, 1]


def gaussian_noise(params: CorruptionParams, frame_index: int, shape: tuple[int, ...]) -> np.ndarray:
    """The additive noise of frame ``frame_index``: float32 ``sigma * N(0, 1)`` of ``shape``."""
    frame_index = _check_index("frame_index", frame_index)
    rng = np.random.default_rng([NOISE_SALT, params.seed, frame_index])
    eps = rng.standard_normal(shape, dtype=np.float32)
    eps *= np.float32(params.sigma)
    return eps


def _bilinear_upsample(grid: np.ndarray, h: int, w: int) -> np.ndarray:
    """Stretch a (g, g) grid over (h, w) pixel centres, corners on corners (float32)."""
    g = grid.shape[0]
    yi = (np.arange(h, dtype=np.float64) + 0.5) / h * (g - 1)
    xi = (np.arange(w, dtype=np.float64) + 0.5) / w * (g - 1)
    y0 = np.minimum(np.floor(yi).astype(np.int64), g - 2)
    x0 = np.minimum(np.floor(xi).astype(np.int64), g - 2)
    fy = (yi - y0)[:, None]
    fx = (xi - x0)[None, :]
    top = grid[y0][:, x0] * (1 - fx) + grid[y0][:, x0 + 1] * fx
    bottom = grid[y0 + 1][:, x0] * (1 - fx) + grid[y0 + 1][:, x0 + 1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def occlusion_ellipse(params: CorruptionParams, height: int, width: int) -> tuple[float, float, float, float]:
    """(centre column, centre row, major semi-axis, minor semi-axis) in pixels."""
    major = math.sqrt(OCCLUSION_AREA_FRACTION * width * height * params.aspect / math.pi)
    return params.center_x * width, params.center_y * height, major, major / params.aspect


@functools.lru_cache(maxsize=32)
def occlusion_layers(params: CorruptionParams, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(alpha (H, W, 1), colour (H, W, 3)) float32 of the smudge; read-only, cached per frame size."""
    if params.kind != "occlusion":
        raise ValueError(f"occlusion_layers needs occlusion parameters, got {params.kind!r}")
    cx, cy, major, minor = occlusion_ellipse(params, height, width)
    theta = math.radians(params.angle_deg)
    dx = (np.arange(width, dtype=np.float64) + 0.5 - cx)[None, :]
    dy = (np.arange(height, dtype=np.float64) + 0.5 - cy)[:, None]
    along = dx * math.cos(theta) - dy * math.sin(theta)
    across = dx * math.sin(theta) + dy * math.cos(theta)
    rho = np.sqrt((along / major) ** 2 + (across / minor) ** 2)
    t = np.clip((1.0 - rho) / params.feather, 0.0, 1.0)
    alpha = (params.opacity * t * t * (3.0 - 2.0 * t)).astype(np.float32)[..., None]
    rng = np.random.default_rng([TEXTURE_SALT, params.seed])
    texture = _bilinear_upsample(rng.uniform(-1.0, 1.0, (OCCLUSION_TEXTURE_GRID,) * 2), height, width)
    grey = OCCLUSION_GREY + OCCLUSION_GREY_AMPLITUDE * texture
    colour = np.clip(grey[..., None] * np.asarray(OCCLUSION_TINT, dtype=np.float32), 0.0, 1.0).astype(
        np.float32
    )
    alpha.setflags(write=False)
    colour.setflags(write=False)
    return alpha, colour


@functools.lru_cache(maxsize=8)
def _occlusion_blend(params: CorruptionParams, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    alpha, colour = occlusion_layers(params, height, width)
    keep = (np.float32(1.0) - alpha).astype(np.float32)
    add = (alpha * colour).astype(np.float32)
    return keep, add


def distortion_grid(strength: float, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Source pixel coordinates (u: column, v: row), float64 (H, W), before border clamping."""
    x = (2.0 * np.arange(width, dtype=np.float64) + 1.0) / width - 1.0
    y = (2.0 * np.arange(height, dtype=np.float64) + 1.0) / height - 1.0
    xx, yy = np.meshgrid(x, y)
    scale = 1.0 - strength * (xx * xx + yy * yy)
    u = ((xx * scale + 1.0) * width - 1.0) / 2.0
    v = ((yy * scale + 1.0) * height - 1.0) / 2.0
    return u, v


@functools.lru_cache(maxsize=4)  # ~9 MB per 256 x 256 entry
def _distortion_tables(strength: float, height: int, width: int):
    """Flat gather indices and float32 bilinear weights of the four neighbours of every output pixel."""
    u, v = distortion_grid(strength, height, width)
    # Border padding as grid_sample(align_corners=False): clamp the source coordinate into the frame.
    u = np.clip(u, 0.0, width - 1.0)
    v = np.clip(v, 0.0, height - 1.0)
    u0 = np.floor(u).astype(np.int64)
    v0 = np.floor(v).astype(np.int64)
    fu = u - u0
    fv = v - v0
    u1 = np.minimum(u0 + 1, width - 1)
    v1 = np.minimum(v0 + 1, height - 1)
    pix = np.stack([v0 * width + u0, v0 * width + u1, v1 * width + u0, v1 * width + u1]).reshape(4, -1)
    # Gather on the flat (H * W * 3) frame, one index per pixel and channel: a 1-D take is several
    # times faster than fancy-indexing (H * W, 3) rows.
    idx = (pix[:, :, None] * 3 + np.arange(3)).reshape(4, -1).astype(np.intp)
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv]).reshape(4, -1)
    w = np.repeat(w, 3, axis=1).astype(np.float32)
    idx.setflags(write=False)
    w.setflags(write=False)
    return idx, w


def _to_unit(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) / _U8_SCALE


def _to_u8(img: np.ndarray) -> np.ndarray:
    np.clip(img, 0.0, 1.0, out=img)
    img *= _U8_SCALE
    np.rint(img, out=img)
    return img.astype(np.uint8)


def _check_frames(frames: np.ndarray, ndim: int) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.dtype != np.uint8 or arr.ndim != ndim or arr.shape[-1] != 3 or 0 in arr.shape:
        want = "(H, W, 3)" if ndim == 3 else "(T, H, W, 3)"
        raise ValueError(f"expected uint8 frames {want}, got {arr.dtype} {arr.shape}")
    return arr


def _corrupt_unit(img: np.ndarray, params: CorruptionParams, frame_index: int) -> np.ndarray:
    """Corrupt one float32 (H, W, 3) frame in [0, 1]; may work in place."""
    h, w, _ = img.shape
    if params.kind == "gaussian":
        img += gaussian_noise(params, frame_index, img.shape)
        return img
    if params.kind == "occlusion":
        keep, add = _occlusion_blend(params, h, w)
        img *= keep
        img += add
        return img
    idx, wts = _distortion_tables(params.strength, h, w)
    flat = img.reshape(-1)
    out = np.take(flat, idx[0])
    out *= wts[0]
    for k in range(1, 4):  # the other three bilinear neighbours
        out += np.take(flat, idx[k]) * wts[k]
    return out.reshape(h, w, 3)


def apply_corruption(rgb: np.ndarray, params: CorruptionParams | None, frame_index: int) -> np.ndarray:
    """Corrupt one uint8 (H, W, 3) frame; ``frame_index`` is the frame's index in its rollout
    (only Gaussian noise uses it). ``params=None`` returns ``rgb`` itself, unchanged."""
    if params is None:
        return rgb
    arr = _check_frames(rgb, 3)
    _check_index("frame_index", frame_index)
    return _to_u8(_corrupt_unit(_to_unit(arr), params, frame_index))


def apply_corruption_batch(
    frames: np.ndarray, params: CorruptionParams | None, first_frame_index: int = 0
) -> np.ndarray:
    """Corrupt T frames (T, H, W, 3) uint8, frame t having index ``first_frame_index + t``; equal to
    :func:`apply_corruption` frame by frame. ``params=None`` returns ``frames`` unchanged."""
    if params is None:
        return frames
    arr = _check_frames(frames, 4)
    first = _check_index("first_frame_index", first_frame_index)
    out = np.empty_like(arr)
    for t in range(arr.shape[0]):  # per frame: each frame has its own noise generator
        out[t] = _to_u8(_corrupt_unit(_to_unit(arr[t]), params, first + t))
    return out
