"""Scene variants of GOI-NAV: the aligned variants (A.1.5), the five geometric inconsistencies (A.1.2)
and the deformable barrier (A.1.3), one module each with its task card, behind
:class:`~goinav_sim.inconsistencies.base.SceneVariant` and registered by name.

:func:`build_scene` turns a layout and a condition into the job's ``(physical_boxes, map_boxes)``.
Visual noise (A.1.4) changes pixels only and has no scene variant here.
"""

from __future__ import annotations

from goinav_sim.condition import Condition
from goinav_sim.inconsistencies import (  # noqa: F401  (importing registers each variant)
    canonical,
    deformable,
    matched_shuffled_barrier,
    matched_static_obstacle,
    phantom_static_obstacle,
    shuffled_map_barrier,
    shuffled_physical_barrier,
    surprise_dynamic_obstacle,
    surprise_static_obstacle,
)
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
        stages.append(get("deformable"))
    for stage in stages:
        physical, mapped = stage.physical(layout, physical), stage.map(layout, mapped)
    return physical, mapped
