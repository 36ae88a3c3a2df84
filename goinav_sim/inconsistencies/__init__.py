"""Scene variants of GOI-NAV: the aligned variants (A.1.5), the five geometric inconsistencies (A.1.2)
and the deformable barrier (A.1.3), one module each with its task card, behind
:class:`~goinav_sim.inconsistencies.base.SceneVariant`. Each registers itself by name in
:mod:`goinav_sim.registry`, which discovers every module of this package: a new variant is one file.

:func:`build_scene` turns a layout and a condition into the job's ``(physical_boxes, map_boxes)``.
Visual noise (A.1.4) changes pixels only and has no scene variant here.
"""

from __future__ import annotations

from goinav_sim.condition import Condition
from goinav_sim.inconsistencies.base import (
    REGISTRY,
    Box,
    SceneVariant,
    get,
    primary_barrier,
    register,
    shuffle_displacement,
    static_obstacle,
    static_obstacle_side,
)
from goinav_sim.layout import Layout
from goinav_sim.registry import DEFORMABLE

__all__ = [
    "REGISTRY",
    "Box",
    "SceneVariant",
    "build_scene",
    "get",
    "primary_barrier",
    "register",
    "shuffle_displacement",
    "static_obstacle",
    "static_obstacle_side",
]


def build_scene(layout: Layout, condition: Condition) -> tuple[list[Box], list[Box]]:
    """The condition's physical and map boxes for a layout.

    Both start as ``[primary_barrier(layout)]``; the aligned variant or the geometry (if any) applies
    its hooks, then the deformable variant (if the condition is deformable). Noise changes no box.
    """
    physical = [primary_barrier(layout)]
    mapped = [primary_barrier(layout)]
    stages = []
    if condition.aligned_variant is not None:
        stages.append(get(condition.aligned_variant))
    if condition.geometry is not None:
        stages.append(get(condition.geometry))
    if condition.deformable:
        stages.append(get(DEFORMABLE))
    for stage in stages:
        physical, mapped = stage.physical(layout, physical), stage.map(layout, mapped)
    return physical, mapped
