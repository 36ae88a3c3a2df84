"""Visual noise ``distortion``: radial lens distortion of the RGB stream (paper A.1.4).

Task card
- Changes: output pixel (i, j), at normalised ``x = (2 j + 1) / W - 1``, ``y = (2 i + 1) / H - 1``,
  samples the input at ``(x, y) * (1 - s r^2)``, ``r^2 = x^2 + y^2``: bilinear with border padding,
  exactly ``torch.nn.functional.grid_sample(mode="bilinear", padding_mode="border",
  align_corners=False)``. Same on every frame; boxes, map and prior are untouched.
- Randomised: ``|s| ~ U(0.03, 0.12)`` once per layout ("its severity is sampled only once per
  layout"), from ``default_rng([SALT, 2, layout_id])``; the seed plays no part. Even layout ids get
  pincushion (s > 0: edges magnified), odd ones barrel (s < 0: edges shrunk, corners border-filled).
  At 256 px the boundary shift is ``|s| * 128``: 3.8 to 15.4 px (the paper's "about 4 to 15").
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7); the SoftSPL geodesic is the
  clean scene's, since noise changes pixels only.
"""

from __future__ import annotations

import functools

import numpy as np

from goinav_sim.noises.base import CorruptionParams, Noise, register

DISTORTION_STRENGTH_RANGE = (0.03, 0.12)  # |s|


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


@register
class Distortion(Noise):
    name = "distortion"
    stream = 2
    per_layout = True

    def sample(self, rng, layout_id):
        magnitude = float(rng.uniform(*DISTORTION_STRENGTH_RANGE))
        sign = 1.0 if layout_id % 2 == 0 else -1.0
        return CorruptionParams(kind=self.name, strength=sign * magnitude)

    def check(self, params):
        if not -0.5 < params.strength < 1.0 / 6.0:
            # From s = 1/6 the inverse map r (1 - s r^2) stops increasing before the corners (r^2 = 2)
            # and the image folds over; the paper's |s| <= 0.12 stays well inside.
            raise ValueError(f"strength must lie in (-0.5, 1/6), got {params.strength}")

    def corrupt(self, img, params, frame_index):
        h, w, _ = img.shape
        idx, wts = _distortion_tables(params.strength, h, w)
        flat = img.reshape(-1)
        out = np.take(flat, idx[0])
        out *= wts[0]
        for k in range(1, 4):  # the other three bilinear neighbours
            out += np.take(flat, idx[k]) * wts[k]
        return out.reshape(h, w, 3)
