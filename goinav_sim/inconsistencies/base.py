"""The small base every scene variant builds on: boxes, the two hooks, the registry, shared placements.

A scene variant (an aligned variant of A.1.5, a geometric inconsistency of A.1.2, or the deformable
barrier of A.1.3) is a subclass of :class:`SceneVariant` with two hooks:

* ``physical(layout, boxes)`` edits what the simulator builds (and what the oracle plans on);
* ``map(layout, boxes)`` edits what the static semantic prior contains.

Both start from the canonical scene: one box, the primary barrier of the layout, always first in
each list (``boxes[0]``) so later hooks (the deformable one) and the simulator can find it. Hooks are
pure: they return new lists and never draw from global random state; anything randomised is a
deterministic function of ``layout.layout_id`` (helpers below). Variants register by name with
:func:`register` (into :mod:`goinav_sim.registry`, which also orders them by ``order``); :func:`get`
returns the registered instance. ``build_scene`` in ``goinav_sim.inconsistencies`` composes a
geometry (or aligned) variant with the deformable one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from goinav_sim import constants as C
from goinav_sim import registry
from goinav_sim.layout import Layout, routes_around_both_ends

SHUFFLE_SALT = 0x5F0FF1E  # the per-layout barrier displacement stream (A.1.2), independent of layouts
MAX_SHUFFLE_ATTEMPTS = 1000


@dataclass(frozen=True)
class Box:
    """One axis-aligned box of a job (docs/contracts.md): footprint centre (cx, cz), sizes, height; metres.

    For ``kind == "dynamic"`` the centre is the one at action block 0.
    """

    kind: str
    cx: float
    cz: float
    size_x: float
    size_z: float
    height: float

    def __post_init__(self) -> None:
        if self.kind not in C.BOX_KINDS:
            raise ValueError(f"box kind must be one of {C.BOX_KINDS}, got {self.kind!r}")

    def to_dict(self) -> dict:
        return {
            "kind": str(self.kind),
            "cx": float(self.cx),
            "cz": float(self.cz),
            "size_x": float(self.size_x),
            "size_z": float(self.size_z),
            "height": float(self.height),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Box:
        return cls(
            str(d["kind"]),
            float(d["cx"]),
            float(d["cz"]),
            float(d["size_x"]),
            float(d["size_z"]),
            float(d["height"]),
        )

    def moved(self, dx: float, dz: float) -> Box:
        return replace(self, cx=float(self.cx + dx), cz=float(self.cz + dz))


class SceneVariant:
    """Base of every registered variant. Subclasses set ``name``/``axis`` and override the hooks they need.

    ``order`` places the variant in its axis's vocabulary (the built-ins follow the paper's listing;
    ties go by name). ``family`` is the recipe's physical source family the variant's physical scene
    belongs to (``goinav_data.recipe.physical_kind``); a variant that keeps the canonical physical
    scene (it overrides only ``map``) belongs to the aligned family and may leave it unset.
    """

    name: ClassVar[str] = ""
    axis: ClassVar[str] = ""  # "aligned", "geometry" or "deformable"
    order: ClassVar[int] = 1000
    family: ClassVar[str | None] = None

    def physical(self, layout: Layout, boxes: list[Box]) -> list[Box]:
        """What the simulator builds. Default: unchanged."""
        return list(boxes)

    def map(self, layout: Layout, boxes: list[Box]) -> list[Box]:
        """What the static prior contains. Default: unchanged."""
        return list(boxes)

    @classmethod
    def physical_family(cls) -> str | None:
        """``family``, or the aligned family when the physical hook is the base's (None otherwise)."""
        if cls.family is not None:
            return cls.family
        return registry.ALIGNED_FAMILY if cls.physical is SceneVariant.physical else None


class _RegistryView(Mapping):
    """Read-only name -> instance view of the registered scene variants (the registry holds them)."""

    def __getitem__(self, name: str) -> SceneVariant:
        return registry.scene_variant(name)

    def __iter__(self):
        return iter([v.name for v in registry.scene_variants()])

    def __len__(self) -> int:
        return len(registry.scene_variants())


REGISTRY: Mapping[str, SceneVariant] = _RegistryView()


def register(cls: type[SceneVariant]) -> type[SceneVariant]:
    """Class decorator: register one instance under ``cls.name`` in :mod:`goinav_sim.registry`."""
    registry.register_scene_variant(cls())
    return cls


def get(name: str) -> SceneVariant:
    return registry.scene_variant(name)


# ---- shared, deterministic placements --------------------------------------------------------------


def primary_barrier(layout: Layout) -> Box:
    """The canonical central barrier of a layout (A.1.1): width r_w, thickness 0.04, height 2.0, at z = 0."""
    return Box("rigid", layout.barrier_x, 0.0, layout.barrier_width, C.BARRIER_THICKNESS, C.BARRIER_HEIGHT)


def shuffle_displacement(layout: Layout) -> tuple[float, float]:
    """Per-layout barrier displacement Delta_l = (dx, dz) of the shuffled conditions (A.1.2).

    Each component is uniform in [-SHUFFLE_MAX, SHUFFLE_MAX] = [-0.4, 0.4] m, drawn from
    ``default_rng([layout_id, SHUFFLE_SALT])``, the same for the physical shuffle, the map shuffle and
    the matched (aligned) shuffle of one layout. A draw is kept only if the displaced barrier leaves
    start and goal at least ``AGENT_RADIUS + PLANNER_CLEARANCE`` from it and a route around each of
    its ends (:func:`goinav_sim.layout.routes_around_both_ends`); otherwise the next pair is drawn from
    the same generator. With the paper's ranges no draw is ever refused (the displaced barrier stays
    within |z| <= 0.42 m while start and goal are at |z| >= 1.05 m), so in practice the displacement is
    simply the first uniform pair; the check keeps the promise if the ranges change.
    """
    rng = np.random.default_rng([layout.layout_id, SHUFFLE_SALT])
    for _ in range(MAX_SHUFFLE_ATTEMPTS):
        dx, dz = (float(v) for v in rng.uniform(-C.SHUFFLE_MAX, C.SHUFFLE_MAX, size=2))
        if routes_around_both_ends(
            layout.start, layout.goal, layout.barrier_x + dx, layout.barrier_width, barrier_z=dz
        ):
            return dx, dz
    raise RuntimeError(f"layout {layout.layout_id}: no admissible shuffle")  # pragma: no cover


# s_l over layout_id mod 5: two left, one centre, two right = the 40/20/40 cycle of A.1.2.
STATIC_OBSTACLE_CYCLE = (-1, -1, 0, 1, 1)


def static_obstacle_side(layout_id: int) -> int:
    """s_l in {-1, 0, 1} (left, centre, right) of the static obstacle (A.1.2): ``CYCLE[layout_id % 5]``.

    Any five consecutive layout ids hold exactly 40% left, 20% centre and 40% right.
    """
    return STATIC_OBSTACLE_CYCLE[int(layout_id) % len(STATIC_OBSTACLE_CYCLE)]


def static_obstacle(layout: Layout) -> Box:
    """The static obstacle of the surprise/phantom/matched conditions (A.1.2): rigid, 0.7 x 0.08 x 2.0 m,
    centre z = 0.55 m, x = x_w + s_l * 0.95 m where x_w is the layout's canonical barrier centre."""
    size_x, size_z, height = C.STATIC_OBSTACLE_SIZE
    s = static_obstacle_side(layout.layout_id)
    return Box(
        "rigid",
        float(layout.barrier_x + s * C.STATIC_OBSTACLE_OFFSET),
        C.STATIC_OBSTACLE_Z,
        size_x,
        size_z,
        height,
    )


def clearance_radius() -> float:
    """Radius of the disk that must stay free of rigid geometry: agent radius plus planning clearance."""
    return C.AGENT_RADIUS + C.PLANNER_CLEARANCE


def point_box_distance(x: float, z: float, box: Box) -> float:
    """Euclidean distance from (x, z) to the box footprint."""
    dx = max(abs(x - box.cx) - box.size_x / 2.0, 0.0)
    dz = max(abs(z - box.cz) - box.size_z / 2.0, 0.0)
    return math.hypot(dx, dz)
