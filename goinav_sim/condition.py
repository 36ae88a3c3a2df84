"""The condition vocabulary of GOI-NAV: which inconsistencies a job carries (paper 4, A.1.2-A.1.6).

A condition is one point of the grid  aligned variant  |  geometry x deformable x noise.
Its ``name`` is stable and human readable; it is what job ids, dataset views and score tables use.
The names of each axis come from :mod:`goinav_sim.registry` (one file per entry), read at call time,
so an entry registered later is part of every vocabulary from then on.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

from goinav_sim.registry import DEFORMABLE, aligned_variants, geometries, noises

__all__ = [
    "Condition",
    "aligned_conditions",
    "aligned_variants",
    "all_conditions",
    "geometries",
    "inconsistent_conditions",
    "noises",
]

# The axis vocabularies under their former constant names, read from the registry on access.
_VOCABULARIES = {"ALIGNED_VARIANTS": aligned_variants, "GEOMETRIES": geometries, "NOISES": noises}


def __getattr__(name: str):
    if name in _VOCABULARIES:
        return _VOCABULARIES[name]()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@dataclass(frozen=True, order=True)
class Condition:
    """One benchmark condition. Aligned conditions set ``aligned_variant`` and nothing else."""

    aligned_variant: str | None = None
    geometry: str | None = None
    deformable: bool = False
    noise: str | None = None

    def __post_init__(self) -> None:
        if self.aligned_variant is not None:
            if self.aligned_variant not in aligned_variants():
                raise ValueError(f"unknown aligned variant {self.aligned_variant!r}")
            if self.geometry or self.deformable or self.noise:
                raise ValueError("an aligned condition carries no inconsistency")
            return
        if self.geometry is not None and self.geometry not in geometries():
            raise ValueError(f"unknown geometry {self.geometry!r}")
        if self.noise is not None and self.noise not in noises():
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
        parts = [p for p in (self.geometry, DEFORMABLE if self.deformable else None, self.noise) if p]
        return "+".join(parts)

    @classmethod
    def parse(cls, name: str) -> Condition:
        """Inverse of :attr:`name`."""
        if name.startswith("aligned-"):
            return cls(aligned_variant=name.removeprefix("aligned-"))
        geometry = noise = None
        deformable = False
        known_geometries, known_noises = geometries(), noises()
        for part in name.split("+"):
            if part in known_geometries and geometry is None:
                geometry = part
            elif part == DEFORMABLE and not deformable:
                deformable = True
            elif part in known_noises and noise is None:
                noise = part
            else:
                raise ValueError(f"unknown condition {name!r}")
        return cls(geometry=geometry, deformable=deformable, noise=noise)


def aligned_conditions() -> list[Condition]:
    """The three aligned conditions of the matched pretraining set (A.1.5)."""
    return [Condition(aligned_variant=v) for v in aligned_variants()]


def inconsistent_conditions() -> list[Condition]:
    """The 47 inconsistent combinations of one, two or three axes (A.1.6), in a fixed order."""
    out = []
    for geometry, deformable, noise in itertools.product(
        (None, *geometries()), (False, True), (None, *noises())
    ):
        if geometry is None and not deformable and noise is None:
            continue
        out.append(Condition(geometry=geometry, deformable=deformable, noise=noise))
    return sorted(out, key=lambda c: (c.factors, c.name))


def all_conditions() -> list[Condition]:
    return aligned_conditions() + inconsistent_conditions()
