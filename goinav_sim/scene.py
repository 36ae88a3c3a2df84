"""The SAPIEN scene of one GOI-NAV job: room, walls, floor, barriers, obstacles, goal marker (paper A.1.1-A.1.3).

Task card
    :class:`GoinavScene` builds a validated job's bodies in SAPIEN (z-up; :func:`to_sapien` /
    :func:`from_sapien` swap to and from the contract frame, docs/contracts.md, section "Coordinates and
    units"). The look of the room is a scene version (:data:`SCENE_VERSIONS`: 1 is goinav-v1's, 2
    goinav-v2's aperiodic room); jobs, physics and the prior are the same in every version, only the
    pixels differ. Textures come from ``goinav_sim.textures`` (numpy, fixed seeds, no assets) and are
    uploaded once per process and version (:func:`get_materials`); one SapienRenderer lives for the
    whole process (:func:`get_renderer`). Render presets: :class:`RenderConfig`.
What is built, the frame swap and the versions in detail: docs/scene.md, sections "What is built
(GoinavScene)" and "Scene versions".
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from goinav_sim import constants as C
from goinav_sim.meshes import textured_box_shape
from goinav_sim.textures import TEXTURE_TILE_M

# ---- frames ---------------------------------------------------------------------------------------


def to_sapien(p) -> np.ndarray:
    """Contract (x, y_up, z) -> SAPIEN (x, y, z_up). Works on (3,) or (..., 3) arrays."""
    a = np.asarray(p, dtype=np.float64)
    return a[..., [0, 2, 1]]


def from_sapien(p) -> np.ndarray:
    """SAPIEN (x, y, z_up) -> contract (x, y_up, z). The swap is its own inverse."""
    a = np.asarray(p, dtype=np.float64)
    return a[..., [0, 2, 1]]


# ---- render settings ------------------------------------------------------------------------------


SHADERS = ("trivial", "lit", "minimal", "default")
_PACKAGE_SHADERS = ("lit",)  # shipped in goinav_sim/shaders/


@dataclass(frozen=True)
class RenderConfig:
    """How the cameras render. ``default`` is what GoinavEnv uses unless told otherwise.

    Presets (:meth:`preset`), CPU time per 256 x 256 frame on lavapipe (bench/sim.py, loaded machine):

    * ``cheapest``: SAPIEN's ``trivial`` shader: unlit base colour and textures, one pass, no shadows
      (about 6 ms; flat-looking images, still textured);
    * ``default``: goinav's ``lit`` shader (``goinav_sim/shaders/lit``): the trivial shader's single
      pass plus Lambert lighting from the scene's ambient and directional lights (about 7 ms; looks
      like SAPIEN's ``minimal`` shader at less than half its cost);
    * ``minimal``: SAPIEN's ``minimal`` forward shader (two passes, PBR lighting; about 15 ms);
    * ``quality``: SAPIEN's deferred ``default`` shader with directional shadows (about 40 ms; for
      sheets and README pictures).

    Observations of a job are deterministic under each preset, and differ between presets: a dataset
    and the evaluation that uses it must name the same one.
    """

    shader: str = "lit"
    """Shader: "trivial" (unlit), "lit" (goinav's one-pass Lambert), "minimal" (SAPIEN forward) or
    "default" (SAPIEN deferred)."""
    shadows: bool = False
    """Directional-light shadows (costly on CPU: about +10 ms per frame)."""
    overhead_size: int = 384
    """Side in pixels of the square overhead view returned by ``render()``."""

    def __post_init__(self) -> None:
        if self.shader not in SHADERS:
            raise ValueError(f"shader must be one of {SHADERS}, got {self.shader!r}")
        if not (16 <= int(self.overhead_size) <= 2048):
            raise ValueError(f"overhead_size must be in [16, 2048], got {self.overhead_size}")

    @classmethod
    def preset(cls, name: str) -> RenderConfig:
        presets = {
            "cheapest": cls(shader="trivial"),
            "default": cls(),
            "minimal": cls(shader="minimal"),
            "quality": cls(shader="default", shadows=True),
        }
        if name not in presets:
            raise ValueError(f"unknown render preset {name!r}; choose one of {sorted(presets)}")
        return presets[name]

    @property
    def shader_dir(self) -> str:
        if self.shader in _PACKAGE_SHADERS:
            return os.path.join(os.path.dirname(__file__), "shaders", self.shader)
        import sapien

        return os.path.join(os.path.dirname(sapien.__file__), "vulkan_shader", self.shader)


@functools.lru_cache(maxsize=1)
def get_renderer():
    """The process's one SapienRenderer (kept alive for reuse across scenes; see module docstring)."""
    import sapien

    # uint8 colour straight from the GPU buffer: no float conversion per frame.
    sapien.render.set_picture_format("Color", "r8g8b8a8unorm")
    return sapien.render.SapienRenderer()


# ---- textures and meshes --------------------------------------------------------------------------


SCENE_VERSIONS = (1, 2)
"""Looks of the room (``goinav_sim.textures``): 1 is goinav-v1's repeating tiles and flat walls, 2 the
aperiodic floor, distinct walls and landmarks of goinav-v2 (docs/scene.md). Jobs, physics and the
prior are the same in both; only the pixels differ."""
LATEST_SCENE = 2


def check_scene_version(version) -> int:
    if (
        isinstance(version, bool)
        or not isinstance(version, int | np.integer)
        or version not in SCENE_VERSIONS
    ):
        raise ValueError(f"scene version must be one of {SCENE_VERSIONS}, got {version!r}")
    return int(version)


def _texture(R, rgba: np.ndarray):
    # One mip level, as in scene 1: mipmaps cost lavapipe about 20 % more render time per frame
    # (docs/scene.md, section "Rendering cost"); scene 2's textures keep little detail finer than a texel.
    return R.RenderTexture2D(rgba, "R8G8B8A8Unorm", srgb=True)


class Materials:
    """Render materials of one scene version, shared by every scene of the process (textures upload
    once). ``brick_tile`` and ``floor_tile`` are the metres one texture covers (``box_mesh``'s tile);
    ``walls`` maps a wall's name to its material (scene 2) or is empty (scene 1: one flat colour)."""

    def __init__(self, version: int = LATEST_SCENE) -> None:
        import sapien

        from goinav_sim import textures as T

        R = sapien.render
        self.version = check_scene_version(version)
        big = self.version >= 2
        self.brick = R.RenderMaterial(base_color=[1, 1, 1, 1], roughness=0.9)
        brick = T.room_brick_texture() if big else T.brick_texture()
        self.brick.base_color_texture = _texture(R, brick)
        self.floor = R.RenderMaterial(base_color=[1, 1, 1, 1], roughness=0.8)
        floor = T.room_floor_texture() if big else T.floor_texture()
        self.floor.base_color_texture = _texture(R, floor)
        self.brick_tile = self.floor_tile = T.ROOM_EXTENT_M if big else T.TEXTURE_TILE_M
        self.wall = R.RenderMaterial(base_color=[0.72, 0.78, 0.86, 1], roughness=0.9)
        self.wall_cap = R.RenderMaterial(base_color=[0.80, 0.79, 0.76, 1], roughness=0.9)
        self.walls = {}
        for style in T.WALL_STYLES if big else ():
            m = R.RenderMaterial(base_color=[1, 1, 1, 1], roughness=0.9)
            m.base_color_texture = _texture(R, T.wall_texture(style.name))
            self.walls[style.name] = m
        self.dynamic = R.RenderMaterial(base_color=[0.62, 0.2, 0.78, 1], roughness=0.6)
        self.goal = R.RenderMaterial(base_color=[0.1, 0.85, 0.2, 1], roughness=0.5)
        self.goal.emission = [0.05, 0.4, 0.1, 1]
        self.agent = R.RenderMaterial(base_color=[0.2, 0.35, 0.9, 1], roughness=0.5)
        self.ceiling = R.RenderMaterial(base_color=[0.9, 0.9, 0.88, 1], roughness=0.9)
        self.rail = R.RenderMaterial(base_color=[0.85, 0.45, 0.1, 1], roughness=0.5)


@functools.lru_cache(maxsize=len(SCENE_VERSIONS))
def get_materials(version: int = LATEST_SCENE) -> Materials:
    get_renderer()
    return Materials(check_scene_version(version))


# ---- the scene ------------------------------------------------------------------------------------

GOAL_POST_RADIUS = 0.04
GOAL_POST_HEIGHT = 1.0
GOAL_SPHERE_RADIUS = 0.09


def _entity(scene, name: str, pose, render_shapes=(), physx=None):
    import sapien

    e = sapien.Entity()
    e.name = name
    if render_shapes:
        body = sapien.render.RenderBodyComponent()
        for s in render_shapes:
            body.attach(s)
        e.add_component(body)
    if physx is not None:
        e.add_component(physx)
    e.set_pose(pose)
    scene.add_entity(e)
    return e


def _static_box(scene, name, centre_sapien, half_size, material, physx_material, tile=None, textured=True):
    """A static collider box; ``tile``: the metres its texture covers (``box_mesh``)."""
    import sapien

    shape = (
        textured_box_shape(half_size, material, centre_sapien, TEXTURE_TILE_M if tile is None else tile)
        if textured
        else sapien.render.RenderShapeBox(half_size, material)
    )
    body = sapien.physx.PhysxRigidStaticComponent()
    body.attach(sapien.physx.PhysxCollisionShapeBox(half_size=list(half_size), material=physx_material))
    return _entity(scene, name, sapien.Pose(list(centre_sapien)), [shape], body)


class GoinavScene:
    """The SAPIEN scene of one job (physical boxes, walls, floor, goal marker, lights).

    ``job`` must already be validated (``goinav_sim.jobs.validate_job``). The agent and cameras are
    added by their own modules (``goinav_sim.agent``, ``goinav_sim.camera``).
    """

    def __init__(
        self, job: Mapping, render: RenderConfig | None = None, scene_version: int = LATEST_SCENE
    ) -> None:
        import sapien

        from goinav_sim.curtain import Curtain

        self.render_config = render or RenderConfig()
        get_renderer()  # keeps the Vulkan engine alive across scenes
        mats = get_materials(scene_version)
        self.scene_version = mats.version
        self.scene = sapien.Scene([sapien.physx.PhysxCpuSystem(), sapien.render.RenderSystem()])
        self.scene.set_timestep(1.0 / C.SIM_HZ)
        self.scene.set_ambient_light([0.45, 0.45, 0.45])
        shadows = self.render_config.shadows
        self.scene.add_directional_light(
            [0.3, 0.6, -1.0],
            [0.75, 0.73, 0.7],
            shadow=shadows,
            position=[0, 0, 3],
            shadow_scale=6.0,
            shadow_map_size=1024,
        )
        self.scene.add_directional_light([-0.4, -0.2, -0.6], [0.25, 0.25, 0.28])
        self.wall_material = self.scene.create_physical_material(0.4, 0.4, 0.0)
        self.curtain_material = self.scene.create_physical_material(0.02, 0.02, 0.0)
        self._build_room(mats)
        self.curtains: list[Curtain] = []
        self.dynamic: list[tuple[object, dict]] = []
        self._dynamic_bodies: list = []
        self.rigid_entities = []
        for i, box in enumerate(job["physical_boxes"]):
            self._build_box(i, box, mats)
        self.goal_entity = self._build_goal(
            float(job["goal_x"]), float(job["goal_z"]), float(job["success_radius"]), mats
        )
        self.set_block_time(0.0)

    # -- building

    def _build_room(self, mats: Materials) -> None:
        import sapien

        h = C.ROOM_HALF + C.WALL_THICKNESS
        floor = textured_box_shape([h, h, 0.005], mats.floor, [0.0, 0.0, -0.005], mats.floor_tile)
        _entity(self.scene, "floor", sapien.Pose([0, 0, -0.005]), [floor])
        ceiling = sapien.render.RenderShapeBox([h, h, 0.005], mats.ceiling)
        self.ceiling = _entity(self.scene, "ceiling", sapien.Pose([0, 0, C.WALL_HEIGHT + 0.005]), [ceiling])
        t, H, R = C.WALL_THICKNESS, C.WALL_HEIGHT, C.ROOM_HALF
        walls = {
            "wall_+x": ([R + t / 2, 0, H / 2], [t / 2, R + t, H / 2]),
            "wall_-x": ([-R - t / 2, 0, H / 2], [t / 2, R + t, H / 2]),
            "wall_+z": ([0, R + t / 2, H / 2], [R + t, t / 2, H / 2]),
            "wall_-z": ([0, -R - t / 2, H / 2], [R + t, t / 2, H / 2]),
        }
        if not mats.walls:  # scene 1: flat plaster
            self.walls = [
                _static_box(self.scene, name, c, hs, mats.wall, self.wall_material, textured=False)
                for name, (c, hs) in walls.items()
            ]
            return
        from goinav_sim.textures import ROOM_EXTENT_M

        self.walls = [
            _static_box(self.scene, name, c, hs, mats.walls[name], self.wall_material, (ROOM_EXTENT_M, H))
            for name, (c, hs) in walls.items()
        ]
        # The wall texture's UVs are meant for the inner face; a plain cap hides what the top face
        # would sample (only the overhead view sees wall tops, the ceiling covers them otherwise).
        for name, (c, hs) in walls.items():
            cap = sapien.render.RenderShapeBox([hs[0], hs[1], 0.0005], mats.wall_cap)
            _entity(self.scene, f"{name}_cap", sapien.Pose([c[0], c[1], H + 0.0005]), [cap])

    def _build_box(self, i: int, box: Mapping, mats: Materials) -> None:
        import sapien

        from goinav_sim.curtain import Curtain

        kind = box["kind"]
        half = [box["size_x"] / 2, box["size_z"] / 2, box["height"] / 2]  # SAPIEN (x, y=z_c, z=up)
        centre = [box["cx"], box["cz"], box["height"] / 2]
        if kind == "rigid":
            self.rigid_entities.append(
                _static_box(
                    self.scene, f"box{i}_rigid", centre, half, mats.brick, self.wall_material, mats.brick_tile
                )
            )
        elif kind == "deformable":
            self.curtains.append(
                Curtain(self.scene, box, mats, self.curtain_material, name=f"box{i}_curtain")
            )
        elif kind == "dynamic":
            body = sapien.physx.PhysxRigidDynamicComponent()
            body.kinematic = True
            body.attach(sapien.physx.PhysxCollisionShapeBox(half_size=half, material=self.wall_material))
            shape = sapien.render.RenderShapeBox(half, mats.dynamic)
            e = _entity(self.scene, f"box{i}_dynamic", sapien.Pose(centre), [shape], body)
            self.dynamic.append((e, dict(box)))
            self._dynamic_bodies.append(body)
        else:  # validate_job rules this out; keep a clear message for hand-made jobs
            raise ValueError(f"unknown box kind {kind!r}")

    def _build_goal(self, gx: float, gz: float, radius: float, mats: Materials):
        import sapien

        R = sapien.render
        up = sapien.Pose(q=_Q_X_TO_Z)
        disc = R.RenderShapeCylinder(radius, 0.002, mats.goal)
        disc.local_pose = sapien.Pose([0, 0, 0.003]) * up
        post = R.RenderShapeCylinder(GOAL_POST_RADIUS, GOAL_POST_HEIGHT / 2, mats.goal)
        post.local_pose = sapien.Pose([0, 0, GOAL_POST_HEIGHT / 2]) * up
        ball = R.RenderShapeSphere(GOAL_SPHERE_RADIUS, mats.goal)
        ball.local_pose = sapien.Pose([0, 0, GOAL_POST_HEIGHT])
        return _entity(self.scene, "goal_marker", sapien.Pose([gx, gz, 0.0]), [disc, post, ball])

    # -- time

    def set_block_time(self, t: float) -> None:
        """Place every dynamic obstacle at (fractional) action block ``t`` (A.1.2).

        Its centre is ``cx(t) = cx0 + dynamic_obstacle_x(t) - dynamic_obstacle_x(0)`` with the paper's
        formula evaluated at the fractional block: at integer t the obstacle is exactly where the paper
        puts it at block t, and within a block it moves smoothly along the same sine. The kinematic
        target is set for the coming physics frame, so a body in its way is pushed.
        """
        import sapien

        for (entity, box), body in zip(self.dynamic, self._dynamic_bodies, strict=True):
            x = box["cx"] + dynamic_obstacle_x_continuous(t) - dynamic_obstacle_x_continuous(0.0)
            pose = sapien.Pose([x, box["cz"], box["height"] / 2])
            if t == 0.0:
                entity.set_pose(pose)
            body.kinematic_target = pose

    def dynamic_positions(self) -> list[tuple[float, float]]:
        """Current (x, z) centres of the dynamic obstacles (contract frame)."""
        return [(float(e.pose.p[0]), float(e.pose.p[1])) for e, _ in self.dynamic]

    def set_ceiling_visible(self, visible: bool) -> None:
        import sapien

        body = self.ceiling.find_component_by_type(sapien.render.RenderBodyComponent)
        body.visibility = 1.0 if visible else 0.0

    def rigid_bodies(self) -> Iterable:
        return [*self.walls, *self.rigid_entities]


def dynamic_obstacle_x_continuous(t: float) -> float:
    """:func:`goinav_sim.constants.dynamic_obstacle_x` at a fractional block time (equal at integers)."""
    return C.DYNAMIC_OBSTACLE_AMPLITUDE * math.sin(2.0 * math.pi * t / C.DYNAMIC_OBSTACLE_PERIOD_BLOCKS)


# Rotations (w, x, y, z). SAPIEN cylinders lie along their local x; this turns local x to +z (up).
_Q_X_TO_Z = [math.sqrt(0.5), 0.0, -math.sqrt(0.5), 0.0]
