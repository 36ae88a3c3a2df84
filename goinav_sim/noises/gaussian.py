"""Visual noise ``gaussian``: sensor noise on the RGB stream (paper A.1.4).

Task card
- Changes: every frame gets additive float32 ``sigma * N(0, 1)`` noise per pixel and channel (on
  ``rgb / 255``), then is clipped to [0, 1]; boxes, map and prior are untouched.
- Randomised: ``sigma ~ U(0.10, 0.40)`` once per rollout, from ``default_rng([SALT, 0, seed,
  layout_id])`` (the seed and the layout, so the jobs of one evaluation seed do not share one level);
  frame t's noise comes from ``default_rng([NOISE_SALT, params.seed, t])``, ``params.seed`` a 63-bit
  integer drawn from the rollout's generator.
- Success: within 0.35 m of the goal within 60 action blocks (A.1.7); the SoftSPL geodesic is the
  clean scene's, since noise changes pixels only.
"""

from __future__ import annotations

import numpy as np

from goinav_sim.noises.base import CorruptionParams, Noise, check_index, register

NOISE_SALT = 0x474F4932  # "GOI2": per-frame Gaussian noise
GAUSSIAN_SIGMA_RANGE = (0.10, 0.40)


def gaussian_noise(params: CorruptionParams, frame_index: int, shape: tuple[int, ...]) -> np.ndarray:
    """The additive noise of frame ``frame_index``: float32 ``sigma * N(0, 1)`` of ``shape``."""
    frame_index = check_index("frame_index", frame_index)
    rng = np.random.default_rng([NOISE_SALT, params.seed, frame_index])
    eps = rng.standard_normal(shape, dtype=np.float32)
    eps *= np.float32(params.sigma)
    return eps


@register
class Gaussian(Noise):
    name = "gaussian"
    stream = 0

    def sample(self, rng, layout_id):
        sigma = float(rng.uniform(*GAUSSIAN_SIGMA_RANGE))
        return CorruptionParams(kind=self.name, seed=int(rng.integers(0, 2**63 - 1)), sigma=sigma)

    def corrupt(self, img, params, frame_index):
        img += gaussian_noise(params, frame_index, img.shape)
        return img
