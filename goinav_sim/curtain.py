"""The deformable barrier: a hanging curtain of hinged brick slats (paper A.1.3).

The paper's cloth sheet has no CPU SAPIEN equivalent (docs/facts.md, section "SAPIEN gotchas the code
works around"), so the curtain is one articulation: a fixed rail along the barrier's top edge and 8
slats of 4 kg on revolute hinges about world x, each with a PD drive towards hanging (stiffness 3,
damping 60, limits +-1.5 rad) and agent-slat friction 0.02. Its footprint and brick look match the
rigid barrier it replaces. The agent passes through about 40 % slower and the slats swing back
within about 5 s.

The calibration grid and the measurements behind these values (tests/test_physics.py repeats them):
docs/simulator.md, section "The deformable curtain".
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CurtainParams:
    """Physical parameters of the slat curtain (see the module docstring for the calibration)."""

    n_slats: int = 8
    """Number of slats across the barrier width."""
    slat_thickness: float = 0.02
    """Slat thickness in metres."""
    slat_gap: float = 0.006
    """Gap between neighbouring slats in metres (so they never collide with each other)."""
    slat_mass: float = 4.0
    """Mass of one slat in kg."""
    floor_clearance: float = 0.10
    """Height of the slats' lower edge above the floor in metres."""
    hinge_stiffness: float = 3.0
    """Hinge drive stiffness towards the hanging pose, N m / rad."""
    hinge_damping: float = 60.0
    """Hinge drive damping, N m s / rad."""
    hinge_limit: float = 1.5
    """Symmetric hinge limit in radians."""
    friction: float = 0.02
    """Agent-curtain static and dynamic friction (paper A.1.3)."""


class Curtain:
    """The slat curtain of one ``deformable`` job box, built into ``scene`` (SAPIEN axes internally)."""

    def __init__(
        self,
        scene,
        box: Mapping,
        materials,
        physx_material,
        name: str = "curtain",
        params: CurtainParams | None = None,
    ) -> None:
        import sapien

        from goinav_sim.meshes import textured_box_shape

        p = params or CurtainParams()
        self.params = p
        self.box = dict(box)
        width, top = float(box["size_x"]), float(box["height"])
        length = top - p.floor_clearance
        if length <= 0.05:
            raise ValueError(f"a deformable box must be taller than {p.floor_clearance + 0.05} m, got {top}")
        cx, cz = float(box["cx"]), float(box["cz"])
        pitch = width / p.n_slats
        half = np.array([pitch / 2 - p.slat_gap / 2, p.slat_thickness / 2, length / 2])
        inertia = (
            p.slat_mass
            / 12.0
            * np.array(
                [
                    (2 * half[1]) ** 2 + length**2,
                    (2 * half[0]) ** 2 + length**2,
                    (2 * half[0]) ** 2 + (2 * half[1]) ** 2,
                ]
            )
        )
        ab = scene.create_articulation_builder()
        slat_shapes: dict[int, tuple[list, list]] = {}  # link index -> (half size, world centre)
        rail = ab.create_link_builder()
        rail.set_name(f"{name}_rail")
        # the rail covers the barrier's footprint (its thickness), so from above the curtain reads as a
        # barrier of its own colour (orange-bronze, the prior sheets' "deformable" colour)
        rail.add_box_visual(half_size=[width / 2, float(box["size_z"]) / 2, 0.015], material=materials.rail)
        for i in range(p.n_slats):
            sx = -width / 2 + pitch * (i + 0.5)
            lb = ab.create_link_builder(rail)
            lb.set_name(f"{name}_slat{i}")
            lb.set_joint_name(f"{name}_hinge{i}")
            lb.set_joint_properties(
                "revolute",
                [[-p.hinge_limit, p.hinge_limit]],
                sapien.Pose([sx, 0.0, 0.0]),  # on the rail
                sapien.Pose([0.0, 0.0, length / 2]),  # the slat's top edge
            )
            lb.add_box_collision(half_size=half.tolist(), material=physx_material)
            lb.set_mass_and_inertia(p.slat_mass, sapien.Pose(), inertia.tolist())
            slat_shapes[lb.index] = (half.tolist(), [cx + sx, cz, p.floor_clearance + length / 2])
        ab.set_initial_pose(sapien.Pose([cx, cz, top]))
        # Slats need a textured mesh (world-metre UVs), which the builder's visual records cannot carry:
        # build the entities ourselves and attach the meshes before they enter the scene.
        entities = ab.build_entities(fix_root_link=True)
        for index, (hs, centre_world) in slat_shapes.items():
            entity = entities[index]
            body = sapien.render.RenderBodyComponent()
            body.attach(textured_box_shape(hs, materials.brick, centre_world, materials.brick_tile))
            entity.add_component(body)
        for e in entities:
            scene.add_entity(e)
        link = entities[0].find_component_by_type(sapien.physx.PhysxArticulationLinkComponent)
        self.articulation = link.articulation
        for j in self.articulation.active_joints:
            j.set_drive_property(p.hinge_stiffness, p.hinge_damping)
            j.set_drive_target(0.0)
        # Link poses are zero until set_qpos or a step (docs/facts.md).
        self.articulation.set_qpos(np.zeros(p.n_slats, dtype=np.float32))
        self.slats = [lk for lk in self.articulation.links[1:]]

    def angles(self) -> np.ndarray:
        """Hinge angles in radians (0 = hanging), float64 (n_slats,)."""
        return np.asarray(self.articulation.qpos, dtype=np.float64).copy()

    def bodies(self) -> list:
        return list(self.slats)
