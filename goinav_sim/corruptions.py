"""Visual corruptions of the egocentric RGB stream (paper A.1.4): sample a rollout's noise, apply it.

Each noise (Gaussian sensor noise, occlusion, radial distortion, ...) is one file of
``goinav_sim/noises/`` with its task card, registered in :mod:`goinav_sim.registry`. Frames come in as
uint8 (H, W, 3) and are processed as float32 in [0, 1] (``rgb / 255``), as the paper says; the result
goes back to uint8 as ``rint(clip(y, 0, 1) * 255)`` (round half to even). :func:`sample_corruption`
draws a rollout's parameters once ("sampled deterministically from the evaluation seed and held fixed
at the sequence level"); the simulator and any data loader then call :func:`apply_corruption` with
the same parameters and frame index and get the same bytes. Every distribution, salt and formula,
and the measured cost per frame: docs/simulator.md, section "Visual corruptions".
"""

from __future__ import annotations

import numpy as np

from goinav_sim import registry
from goinav_sim.noises.base import SALT, CorruptionParams, check_index
from goinav_sim.noises.distortion import distortion_grid
from goinav_sim.noises.gaussian import gaussian_noise
from goinav_sim.noises.occlusion import occlusion_ellipse, occlusion_layers

__all__ = [
    "CorruptionParams",
    "apply_corruption",
    "apply_corruption_batch",
    "distortion_grid",
    "gaussian_noise",
    "occlusion_ellipse",
    "occlusion_layers",
    "sample_corruption",
]

_U8_SCALE = np.float32(255.0)


def sample_corruption(noise: str | None, seed: int, layout_id: int) -> CorruptionParams | None:
    """The corruption of a rollout (paper A.1.4): ``None`` for no noise, else its fixed parameters.

    The noise's generator is ``default_rng([SALT, stream, seed, layout_id])``, or ``[SALT, stream,
    layout_id]`` for a per-layout noise (distortion). Deterministic: the same arguments give equal
    parameters in any process.
    """
    if noise is None:
        return None
    kinds = registry.noises()
    if noise not in kinds:
        raise ValueError(f"unknown corruption {noise!r} (expected one of {kinds} or None)")
    seed = check_index("seed", seed)
    layout_id = check_index("layout_id", layout_id)
    entry = registry.noise(noise)
    key = [SALT, entry.stream, layout_id] if entry.per_layout else [SALT, entry.stream, seed, layout_id]
    return entry.sample(np.random.default_rng(key), layout_id)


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
    return registry.noise(params.kind).corrupt(img, params, frame_index)


def apply_corruption(rgb: np.ndarray, params: CorruptionParams | None, frame_index: int) -> np.ndarray:
    """Corrupt one uint8 (H, W, 3) frame; ``frame_index`` is the frame's index in its rollout
    (only Gaussian noise uses it). ``params=None`` returns ``rgb`` itself, unchanged."""
    if params is None:
        return rgb
    arr = _check_frames(rgb, 3)
    check_index("frame_index", frame_index)
    return _to_u8(_corrupt_unit(_to_unit(arr), params, frame_index))


def apply_corruption_batch(
    frames: np.ndarray, params: CorruptionParams | None, first_frame_index: int = 0
) -> np.ndarray:
    """Corrupt T frames (T, H, W, 3) uint8, frame t having index ``first_frame_index + t``; equal to
    :func:`apply_corruption` frame by frame. ``params=None`` returns ``frames`` unchanged."""
    if params is None:
        return frames
    arr = _check_frames(frames, 4)
    first = check_index("first_frame_index", first_frame_index)
    out = np.empty_like(arr)
    for t in range(arr.shape[0]):  # per frame: each frame has its own noise generator
        out[t] = _to_u8(_corrupt_unit(_to_unit(arr[t]), params, first + t))
    return out
