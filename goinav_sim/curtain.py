"""The deformable barrier: a hanging curtain of hinged brick slats (paper A.1.3).

The paper replaces the rigid central barrier by an Obi cloth sheet "tethered along its world-top
edge" with a matched brick texture. CPU SAPIEN has no cloth or soft bodies (PhysX 5 deformables are
CUDA-only and not exposed in 3.0.3, FACTS.md), so the curtain here is one articulation:

* a fixed rail (root link, no collider) along the barrier's top edge, at the barrier height (2.0 m);
* ``n_slats`` = 8 slats, each a box of 1/8 of the barrier width (less a 6 mm gap so neighbours never
  touch), 2 cm thick (half the rigid barrier's 4 cm), hanging from a revolute hinge on the rail whose
  axis is the barrier's long axis (world x), from the rail down to 10 cm above the floor;
* each hinge has a PD drive towards 0 rad (stiffness 3 N m/rad, damping 60 N m s/rad) and limits of
  +-1.5 rad; each slat weighs 4 kg (a heavy strip curtain, about 18 kg/m^2, against the paper's
  cloth at 0.30 kg/m^2, see below); agent-slat friction 0.02, as the paper's agent-cloth friction.

The footprint (centre, width, thickness of the box as the job states it) and the brick look match the
rigid barrier: every slat carries the brick texture laid out in world metres, so the hanging curtain
shows one continuous brick wall; once pushed, the slats swing apart.

Calibration (tests/test_physics.py repeats these measurements). The agent's drive (goinav_sim.agent)
pushes with at most 150 N. FACTS.md's light recipe (0.3 kg slats, stiffness 2, damping 0.5) lets the
agent through unslowed (every 0.4 m action still moves 0.400 m): nothing in the curtain resists more
than a few newtons. The issue asks for a pass-through that is noticeably slowed and a curtain that
swings back, so mass and damping were raised on a grid (mass 0.3-4 kg, damping 0.5-80, stiffness 2-10)
with the agent driven straight through from z = -1.1 in 0.4 m blocks. Measured in GoinavEnv with the
chosen parameters (tests/test_physics.py prints them): the five blocks in contact with the curtain
move 0.23-0.25 m of the commanded 0.4 m (about 40 % slower), the pass from z = -1.1 to z >= 2.3 takes
11 blocks instead of 9, the largest hinge angle peaks at about 0.9 rad (slats riding over the agent's
0.8 m top), and 5.2 s after the agent has left it has fallen to about 0.07 rad. Heavier damping (80)
stalls the agent for several blocks under the slats; lighter (< 30) barely slows it.
The paper's cloth numbers (stretch, bend, drag) have no slat equivalent and are not used.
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

        from goinav_sim.scene import textured_box_shape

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
            body.attach(textured_box_shape(hs, materials.brick, centre_world))
            entity.add_component(body)
        for e in entities:
            scene.add_entity(e)
        link = entities[0].find_component_by_type(sapien.physx.PhysxArticulationLinkComponent)
        self.articulation = link.articulation
        for j in self.articulation.active_joints:
            j.set_drive_property(p.hinge_stiffness, p.hinge_damping)
            j.set_drive_target(0.0)
        # Link poses are zero until set_qpos or a step (FACTS.md).
        self.articulation.set_qpos(np.zeros(p.n_slats, dtype=np.float32))
        self.slats = [lk for lk in self.articulation.links[1:]]

    def angles(self) -> np.ndarray:
        """Hinge angles in radians (0 = hanging), float64 (n_slats,)."""
        return np.asarray(self.articulation.qpos, dtype=np.float64).copy()

    def bodies(self) -> list:
        return list(self.slats)
