"""The small base every visual noise builds on: its parameters, the three hooks and registration.

A noise (A.1.4) changes pixels only: no box, no prior, no geodesic. It is a subclass of
:class:`Noise` with a unique ``name`` and ``stream`` and three hooks:

* ``sample(rng, layout_id)``: the rollout's :class:`CorruptionParams`, drawn once from ``rng``, which
  :func:`goinav_sim.corruptions.sample_corruption` seeds with ``[SALT, stream, seed, layout_id]`` (or
  ``[SALT, stream, layout_id]`` when ``per_layout``); the parameters are held fixed over the rollout;
* ``check(params)``: reject parameters that are out of range (raise ``ValueError``);
* ``corrupt(img, params, frame_index)``: corrupt one float32 (H, W, 3) frame in [0, 1], in place if it
  likes; the caller converts from and to uint8.

Noises register with :func:`register`; ``stream`` is fixed forever once data exist (it seeds draws).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from goinav_sim import registry

SALT = 0x474F4931  # "GOI1": parameter draws

_FLOAT_FIELDS = ("sigma", "aspect", "angle_deg", "opacity", "center_x", "center_y", "feather", "strength")


@dataclass(frozen=True)
class CorruptionParams:
    """One rollout's corruption (paper A.1.4). Only the fields of ``kind`` are meaningful; the rest
    stay 0.

    Fields: ``kind`` (a registered noise: ``gaussian``, ``occlusion``, ``distortion``, ...); ``seed``
    (gaussian: seeds each frame's noise; occlusion: seeds the texture; distortion: 0); ``sigma``;
    ``aspect``, ``angle_deg``, ``opacity``, ``center_x`` and ``center_y`` (fractions of width and
    height), ``feather``; ``strength`` (the signed s: > 0 pincushion, < 0 barrel).
    ``dataclasses.asdict(p)`` and ``CorruptionParams(**d)`` round-trip it (for episode metadata).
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
        kinds = registry.noises()
        if self.kind not in kinds:
            raise ValueError(f"unknown corruption {self.kind!r} (expected one of {kinds})")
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
        registry.noise(self.kind).check(self)


def check_index(name: str, value: int) -> int:
    """``value`` as an int, or ``ValueError`` unless it is a non-negative integer (not a bool)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name} must be a non-negative int, got {value!r}")
    return int(value)


class Noise:
    """Base of every registered noise. Subclasses set ``name`` and ``stream`` and define the hooks."""

    name: ClassVar[str] = ""
    stream: ClassVar[int] = -1
    """Unique id in the parameter draws' seed; also the noise's place in the vocabulary."""
    per_layout: ClassVar[bool] = False
    """True: parameters depend on the layout only (the evaluation seed plays no part)."""

    def sample(self, rng: np.random.Generator, layout_id: int) -> CorruptionParams:
        raise NotImplementedError

    def check(self, params: CorruptionParams) -> None:
        """Raise ``ValueError`` for out-of-range parameters. Default: accept."""

    def corrupt(self, img: np.ndarray, params: CorruptionParams, frame_index: int) -> np.ndarray:
        raise NotImplementedError


def register(cls: type[Noise]) -> type[Noise]:
    """Class decorator: register one instance under ``cls.name`` in :mod:`goinav_sim.registry`."""
    registry.register_noise(cls())
    return cls
