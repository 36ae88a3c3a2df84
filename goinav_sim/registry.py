"""The condition registry: every scene variant and visual noise of GOI-NAV, by name (paper A.1.2-A.1.5).

A condition is built from registered entries: aligned variants, geometries and the deformable barrier
(:class:`goinav_sim.inconsistencies.base.SceneVariant`, one file each in ``goinav_sim/inconsistencies/``)
and noises (:class:`goinav_sim.noises.base.Noise`, one file each in ``goinav_sim/noises/``). An entry
registers itself in its own file (``@register``); the files of those two packages are discovered on
first use. Every vocabulary (``goinav_sim.condition``, job validation, the recipe parser, the scorer,
the test factories) is read from here, so a new condition is one file plus its test.

Order: scene variants by ``(order, name)`` within their axis, noises by ``stream``; the built-ins
number themselves in the paper's listing order, which fixes every condition and suite ordering.
This module imports only the standard library; the entries themselves import numpy and nothing
heavier (the scorer imports this registry), so no SAPIEN, torch or open3d is loaded through it.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Any

SCENE_PACKAGE = "goinav_sim.inconsistencies"
NOISE_PACKAGE = "goinav_sim.noises"
AXES = ("aligned", "geometry", "deformable")
DEFORMABLE = "deformable"
"""The name of the deformable barrier variant, which is also the condition factor's name."""
ALIGNED_FAMILY = "aligned"
"""Physical source family of a variant whose physical hook leaves the canonical scene as it is."""

_SCENE: dict[str, Any] = {}
_NOISE: dict[str, Any] = {}
_discovered = False
_vocabularies: dict[str, tuple[str, ...]] = {}  # cleared on every (un)registration


def _discover() -> None:
    """Import every module of the two entry packages once, so that each registers its entry."""
    global _discovered
    if _discovered:
        return
    _discovered = True  # set first: an entry module that reads the registry while loading must not recurse
    for package in (SCENE_PACKAGE, NOISE_PACKAGE):
        pkg = importlib.import_module(package)
        for info in sorted(pkgutil.iter_modules(pkg.__path__), key=lambda m: m.name):
            if info.name != "base" and not info.name.startswith("_"):
                importlib.import_module(f"{package}.{info.name}")


def _check_name(name: str) -> None:
    # Condition names join factors with "+" and prefix aligned ones with "aligned-".
    if not name or not isinstance(name, str) or "+" in name or name.startswith("aligned-"):
        raise ValueError(f"entry name {name!r} must be a non-empty string without '+' or 'aligned-'")
    if name in _SCENE or name in _NOISE:
        raise ValueError(f"condition entry {name!r} is already registered")


def register_scene_variant(variant: Any) -> Any:
    """Register a scene variant instance under ``variant.name`` (unique over variants and noises)."""
    _check_name(variant.name)
    if variant.axis not in AXES:
        raise ValueError(f"scene variant {variant.name!r}: axis must be one of {AXES}, got {variant.axis!r}")
    if variant.axis == "deformable" and variant.name != DEFORMABLE:
        raise ValueError(f"the deformable axis has one entry, {DEFORMABLE!r}; got {variant.name!r}")
    if variant.axis != "deformable" and variant.physical_family() is None:
        raise ValueError(f"scene variant {variant.name!r} changes the physical scene: set its family")
    _SCENE[variant.name] = variant
    _vocabularies.clear()
    return variant


def register_noise(noise: Any) -> Any:
    """Register a noise instance under ``noise.name``; its ``stream`` must be unused."""
    _check_name(noise.name)
    if isinstance(noise.stream, bool) or not isinstance(noise.stream, int) or noise.stream < 0:
        raise ValueError(f"noise {noise.name!r}: stream must be a non-negative int, got {noise.stream!r}")
    taken = {n.stream: n.name for n in _NOISE.values()}
    if noise.stream in taken:
        raise ValueError(f"noise {noise.name!r}: stream {noise.stream} is taken by {taken[noise.stream]!r}")
    _NOISE[noise.name] = noise
    _vocabularies.clear()
    return noise


def unregister(name: str) -> None:
    """Remove an entry (for tests that register a temporary one)."""
    if _SCENE.pop(name, None) is None and _NOISE.pop(name, None) is None:
        raise KeyError(name)
    _vocabularies.clear()


def scene_variants(axis: str | None = None) -> list[Any]:
    """Registered scene variants (of one axis, or all), in vocabulary order."""
    _discover()
    out = [v for v in _SCENE.values() if axis is None or v.axis == axis]
    return sorted(out, key=lambda v: (AXES.index(v.axis), v.order, v.name))


def scene_variant(name: str) -> Any:
    _discover()
    try:
        return _SCENE[name]
    except KeyError:
        raise ValueError(f"unknown scene variant {name!r}; registered: {sorted(_SCENE)}") from None


def noise_entries() -> list[Any]:
    """Registered noises in vocabulary order (by stream)."""
    _discover()
    return sorted(_NOISE.values(), key=lambda n: n.stream)


def noise(name: str) -> Any:
    _discover()
    try:
        return _NOISE[name]
    except KeyError:
        raise ValueError(f"unknown noise {name!r}; registered: {sorted(_NOISE)}") from None


def _vocabulary(key: str) -> tuple[str, ...]:
    # Conditions validate against these on every construction: keep the tuples between registrations.
    if key not in _vocabularies:
        entries = noise_entries() if key == "noise" else scene_variants(key)
        _vocabularies[key] = tuple(e.name for e in entries)
    return _vocabularies[key]


def aligned_variants() -> tuple[str, ...]:
    return _vocabulary("aligned")


def geometries() -> tuple[str, ...]:
    return _vocabulary("geometry")


def noises() -> tuple[str, ...]:
    return _vocabulary("noise")


def source_families() -> tuple[str, ...]:
    """The physical source families (recipe ``geometry`` kinds): the aligned family first, then each
    aligned variant's and geometry's family in vocabulary order, once each."""
    out = [ALIGNED_FAMILY]
    for v in (*scene_variants("aligned"), *scene_variants("geometry")):
        if v.physical_family() not in out:
            out.append(v.physical_family())
    return tuple(out)
