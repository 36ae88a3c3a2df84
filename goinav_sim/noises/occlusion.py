"""Visual noise ``occlusion``: a lens smudge, "a soft, textured elliptical artifact" (paper A.1.4).

Task card
- Changes: a dark, slightly warm, textured ellipse covering 10 % of the image is alpha-blended over
  every frame, the same on each (:class:`Occlusion` gives the exact blend); pixels outside it and
  boxes, map and prior are untouched.
- Randomised: once per rollout, from ``default_rng([SALT, 1, seed, layout_id])``: aspect log-uniform
  in [2, 5], angle ``U(-20, 20)`` degrees, opacity ``U(0.90, 0.99)``, centre x ``U(0, 1) * W``,
  centre y ``clip(0.5 + 0.23 N(0, 1), 0, 1) * H``, feather ``U(0.08, 0.18)`` and a texture seed.
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7); the SoftSPL geodesic is the
  clean scene's, since noise changes pixels only.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from goinav_sim.noises.base import CorruptionParams, Noise, register

TEXTURE_SALT = 0x474F4933  # "GOI3": occlusion texture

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


@register
class Occlusion(Noise):
    """The smudge. Size (the paper gives none): semi-axes ``A = sqrt(0.10 W H a / pi)`` and ``B = A / a``
    pixels for aspect ``a`` (at 256 x 256: A from 65 to 102 px, B from 32 to 20 px); major axis along
    ``(cos t, -sin t)`` for angle t, counter-clockwise as displayed (x right, y down). With ``rho`` the
    elliptical radius of a pixel centre (1 on the boundary) the weight is 1 for ``rho <= 1 - f``, 0 for
    ``rho >= 1`` and the smoothstep ``t^2 (3 - 2 t)``, ``t = (1 - rho) / f``, between; ``alpha =
    opacity * weight`` and ``out = (1 - alpha) * I + alpha * C``. The colour ``C`` is ``(0.28 + 0.10 T)
    * (1.00, 0.96, 0.90)``, with ``T`` in [-1, 1] a value-noise texture: a 9 x 9 grid of ``U(-1, 1)``
    from ``default_rng([TEXTURE_SALT, params.seed])``, bilinearly stretched over the image.
    """

    name = "occlusion"
    stream = 1

    def sample(self, rng, layout_id):
        lo, hi = OCCLUSION_ASPECT_RANGE
        aspect = float(math.exp(rng.uniform(math.log(lo), math.log(hi))))
        angle = float(rng.uniform(*OCCLUSION_ANGLE_RANGE_DEG))
        opacity = float(rng.uniform(*OCCLUSION_OPACITY_RANGE))
        center_x = float(rng.uniform(0.0, 1.0))
        center_y = float(np.clip(0.5 + OCCLUSION_CENTER_Y_SD * rng.standard_normal(), 0.0, 1.0))
        feather = float(rng.uniform(*OCCLUSION_FEATHER_RANGE))
        texture_seed = int(rng.integers(0, 2**63 - 1))
        return CorruptionParams(
            kind=self.name,
            seed=texture_seed,
            aspect=aspect,
            angle_deg=angle,
            opacity=opacity,
            center_x=center_x,
            center_y=center_y,
            feather=feather,
        )

    def check(self, params):
        if not (params.aspect >= 1 and 0 < params.feather <= 1 and 0 <= params.opacity <= 1):
            raise ValueError(f"occlusion needs aspect >= 1, feather in (0, 1], opacity in [0, 1]: {params!r}")

    def corrupt(self, img, params, frame_index):
        keep, add = _occlusion_blend(params, *img.shape[:2])
        img *= keep
        img += add
        return img
