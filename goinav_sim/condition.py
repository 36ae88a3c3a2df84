"""The condition vocabulary of GOI-NAV: which inconsistencies a job carries (paper 4, A.1.2-A.1.6).

A condition is one point of the grid  aligned variant  |  geometry x deformable x noise.
Its ``name`` is stable and human readable; it is what job ids, dataset views and score tables use.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

ALIGNED_VARIANTS = ("canonical", "matched_shuffled_barrier", "matched_static_obstacle")
GEOMETRIES = (
    "shuffled_physical_barrier",
    "shuffled_map_barrier",
    "surprise_static_obstacle",
    "phantom_static_obstacle",
    "surprise_dynamic_obstacle",
)
NOISES = ("gaussian", "occlusion", "distortion")


@dataclass(frozen=True, order=True)
class Condition:
    """One benchmark condition. Aligned conditions set ``aligned_variant`` and nothing else."""

    aligned_variant: str | None = None
    geometry: str | None = None
    deformable: bool = False
    noise: str | None = None

    def __post_init__(self) -> None:
        if self.aligned_variant is not None:
            if self.aligned_variant not in ALIGNED_VARIANTS:
                raise ValueError(f"unknown aligned variant {self.aligned_variant!r}")
            if self.geometry or self.deformable or self.noise:
                raise ValueError("an aligned condition carries no inconsistency")
            return
        if self.geometry is not None and self.geometry not in GEOMETRIES:
            raise ValueError(f"unknown geometry {self.geometry!r}")
        if self.noise is not None and self.noise not in NOISES:
            raise ValueError(f"unknown noise {self.noise!r}")
        if self.geometry is None and not self.deformable and self.noise is None:
            raise ValueError("an inconsistent condition needs at least one factor")

    @property
    def group(self) -> str:
        return "aligned" if self.aligned_variant is not None else "inconsistent"

    @property
    def factors(self) -> int:
        """How many inconsistency axes are active (0 for aligned)."""
        return (self.geometry is not None) + self.deformable + (self.noise is not None)

    @property
    def name(self) -> str:
        if self.aligned_variant is not None:
            return f"aligned-{self.aligned_variant}"
        parts = [p for p in (self.geometry, "deformable" if self.deformable else None, self.noise) if p]
        return "+".join(parts)

    @classmethod
    def parse(cls, name: str) -> Condition:
        """Inverse of :attr:`name`."""
        if name.startswith("aligned-"):
            return cls(aligned_variant=name.removeprefix("aligned-"))
        geometry = noise = None
        deformable = False
        for part in name.split("+"):
            if part in GEOMETRIES and geometry is None:
                geometry = part
            elif part == "deformable" and not deformable:
                deformable = True
            elif part in NOISES and noise is None:
                noise = part
            else:
                raise ValueError(f"unknown condition {name!r}")
        return cls(geometry=geometry, deformable=deformable, noise=noise)


def aligned_conditions() -> list[Condition]:
    """The three aligned conditions of the matched pretraining set (A.1.5)."""
    return [Condition(aligned_variant=v) for v in ALIGNED_VARIANTS]


def inconsistent_conditions() -> list[Condition]:
    """The 47 inconsistent combinations of one, two or three axes (A.1.6), in a fixed order."""
    out = []
    for geometry, deformable, noise in itertools.product((None, *GEOMETRIES), (False, True), (None, *NOISES)):
        if geometry is None and not deformable and noise is None:
            continue
        out.append(Condition(geometry=geometry, deformable=deformable, noise=noise))
    return sorted(out, key=lambda c: (c.factors, c.name))


def all_conditions() -> list[Condition]:
    return aligned_conditions() + inconsistent_conditions()
