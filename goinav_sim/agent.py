"""The GOI-NAV agent and its controller (paper A.1.1 "Agent Embodiment", "Action Space").

Body: a cylinder (radius 0.16 m, height 0.8 m, 10 kg) on a three-link articulation with prismatic
joints along world x and z, so it translates in the x-z plane only and never touches the floor.
Controller: :func:`clip_action` projects an action (dx, dz) onto the 0.4 m disk; the block then
drives each joint towards the target over 24 physics frames at 60 Hz with a velocity drive limited to
150 N, at speed ``min(2.0 m/s, |e| / 0.05 s, sqrt(2 * 12 m/s^2 * |e|))`` along the remaining error e.
Rigid bodies stall it, walls make it slide, the curtain slows it.

Why these numbers (the 150 N force, the speed profile, the paper's TDW drive unit):
docs/simulator.md, section "Agent and controller".
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from goinav_sim import constants as C


@dataclass(frozen=True)
class ControllerConfig:
    """Agent drive parameters (defaults: the paper's where it gives them, else calibrated; see module)."""

    max_speed: float = C.MAX_DRIVE_SPEED
    """Cap on the commanded speed, m/s (A.1.1)."""
    drive_force: float = 150.0
    """Force limit of each axis drive, N."""
    drive_damping: float = 1.0e4
    """Velocity-drive gain, N s/m (stiff velocity tracking)."""
    settle_time: float = 0.05
    """Time constant of the final approach, s."""
    braking: float = 12.0
    """Deceleration the speed profile plans with, m/s^2 (below 150 N / 10 kg = 15 m/s^2)."""
    floor_gap: float = 0.005
    """Height of the cylinder's base above the floor, m."""

    def __post_init__(self) -> None:
        for name in ("max_speed", "drive_force", "drive_damping", "settle_time", "braking"):
            if not (getattr(self, name) > 0 and math.isfinite(getattr(self, name))):
                raise ValueError(f"{name} must be a positive finite number, got {getattr(self, name)}")


ACTION_TOLERANCE = 1e-6
"""Metres by which an action may exceed 0.4 m (float32 rounding) before it counts as clipped."""


def clip_action(action) -> tuple[np.ndarray, bool]:
    """The action as float64 (2,), projected onto the 0.4 m disk, and whether it was clipped.

    Raises ``ValueError`` for anything that is not two finite numbers.
    """
    try:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"an action is two numbers (dx, dz), got {action!r}") from None
    if a.shape != (2,):
        raise ValueError(f"an action is two numbers (dx, dz), got shape {np.shape(action)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"an action must be finite, got {a.tolist()}")
    n = math.hypot(a[0], a[1])
    # float32 inputs of norm 0.4 round to 0.4000000059...: within 1 um is not a clip
    if n > C.MAX_ACTION + ACTION_TOLERANCE:
        return a * (C.MAX_ACTION / n), True
    return a, False


_Q_X_TO_Z = [math.sqrt(0.5), 0.0, -math.sqrt(0.5), 0.0]  # cylinders lie along local x (docs/facts.md)
_Q_YAW_90 = [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]  # joint frame x -> SAPIEN y (= contract z)
AGENT_NAME = "agent"


class Agent:
    """The cylinder agent in a SAPIEN scene, driven in the contract frame's x-z plane."""

    def __init__(self, scene, x: float, z: float, material_render, config: ControllerConfig | None = None):
        import sapien

        self.config = cfg = config or ControllerConfig()
        self.scene = scene
        phys = scene.create_physical_material(C.AGENT_FRICTION, C.AGENT_FRICTION, C.AGENT_RESTITUTION)
        ab = scene.create_articulation_builder()
        root = ab.create_link_builder()
        root.set_name("agent_root")
        lx = ab.create_link_builder(root)
        lx.set_name("agent_x")
        lx.set_joint_name("agent_joint_x")
        lx.set_joint_properties("prismatic", [[-C.ROOM_HALF, C.ROOM_HALF]], sapien.Pose(), sapien.Pose())
        lx.set_mass_and_inertia(0.01, sapien.Pose(), [1e-4, 1e-4, 1e-4])
        body = ab.create_link_builder(lx)
        body.set_name(AGENT_NAME)
        body.set_joint_name("agent_joint_z")
        body.set_joint_properties(
            "prismatic", [[-C.ROOM_HALF, C.ROOM_HALF]], sapien.Pose(q=_Q_YAW_90), sapien.Pose(q=_Q_YAW_90)
        )
        half_h = C.AGENT_HEIGHT / 2
        body.add_cylinder_collision(
            sapien.Pose([0, 0, half_h], _Q_X_TO_Z), radius=C.AGENT_RADIUS, half_length=half_h, material=phys
        )
        body.add_cylinder_visual(
            sapien.Pose([0, 0, half_h], _Q_X_TO_Z),
            radius=C.AGENT_RADIUS,
            half_length=half_h,
            material=material_render,
        )
        r, h, m = C.AGENT_RADIUS, C.AGENT_HEIGHT, C.AGENT_MASS
        i_side, i_axis = m * (3 * r * r + h * h) / 12.0, m * r * r / 2.0
        body.set_mass_and_inertia(m, sapien.Pose([0, 0, half_h]), [i_side, i_side, i_axis])
        ab.set_initial_pose(sapien.Pose([0.0, 0.0, cfg.floor_gap]))
        self.articulation = ab.build(fix_root_link=True)
        for link in self.articulation.links:
            link.disable_gravity = True
        self.joints = self.articulation.active_joints
        for j in self.joints:
            j.set_drive_property(0.0, cfg.drive_damping, cfg.drive_force)
            j.set_drive_velocity_target(0.0)
        self.link = self.articulation.links[-1]
        self.render_body = self.link.entity.find_component_by_type(sapien.render.RenderBodyComponent)
        self.teleport(x, z)

    # -- state (contract frame)

    @property
    def position(self) -> tuple[float, float]:
        """(x, z) of the agent's base centre, metres."""
        q = self.articulation.qpos
        return float(q[0]), float(q[1])

    def teleport(self, x: float, z: float) -> None:
        """Put the agent at (x, z) at rest."""
        self.articulation.set_qpos(np.array([x, z], dtype=np.float32))
        self.articulation.set_qvel(np.zeros(2, dtype=np.float32))
        for j in self.joints:
            j.set_drive_velocity_target(0.0)

    def set_visible(self, visible: bool) -> None:
        """Show or hide the body in renders (hidden from its own egocentric camera)."""
        self.render_body.visibility = 1.0 if visible else 0.0

    # -- control

    def command(self, target: np.ndarray) -> None:
        """Set this frame's velocity command towards ``target`` (x, z) (see module docstring)."""
        cfg = self.config
        q = self.articulation.qpos
        ex, ez = float(target[0]) - float(q[0]), float(target[1]) - float(q[1])
        dist = math.hypot(ex, ez)
        if dist < 1e-9:
            vx = vz = 0.0
        else:
            speed = min(cfg.max_speed, dist / cfg.settle_time, math.sqrt(2.0 * cfg.braking * dist))
            vx, vz = ex / dist * speed, ez / dist * speed
        self.joints[0].set_drive_velocity_target(vx)
        self.joints[1].set_drive_velocity_target(vz)

    def stop(self) -> None:
        for j in self.joints:
            j.set_drive_velocity_target(0.0)


@dataclass(frozen=True)
class BlockResult:
    """What one action block did."""

    action: tuple[float, float]
    """The executed (clipped) action."""
    clipped: bool
    collided: bool
    """The agent touched a body (wall, barrier, curtain, obstacle) during the block."""
    start: tuple[float, float]
    end: tuple[float, float]


CONTACT_TOLERANCE = 2e-3
"""A contact point counts as touching when its separation is at most this (m); PhysX reports pairs
within its contact offset (1 cm) before they touch."""


def agent_touching(scene, agent: Agent) -> bool:
    """Whether any contact point of the agent's body is within :data:`CONTACT_TOLERANCE`."""
    for c in scene.get_contacts():
        b0, b1 = c.bodies
        if b0.entity.name == AGENT_NAME or b1.entity.name == AGENT_NAME:
            if any(p.separation <= CONTACT_TOLERANCE for p in c.points):
                return True
    return False


def run_block(gscene, agent: Agent, action, block: int, step_times: list | None = None) -> BlockResult:
    """Execute one action block (24 frames at 60 Hz) in ``gscene`` (a ``goinav_sim.scene.GoinavScene``).

    Dynamic obstacles move from their block-``block`` to their block-``block + 1`` position during
    the block (``GoinavScene.set_block_time``). ``step_times``, if given, receives the seconds spent
    inside PhysX's ``scene.step()`` (bench/sim.py separates physics from our Python with it).
    """
    a, clipped = clip_action(action)
    start = agent.position
    target = np.array([start[0] + a[0], start[1] + a[1]])
    collided = False
    scene = gscene.scene
    for k in range(C.FRAMES_PER_BLOCK):
        if gscene.dynamic:
            gscene.set_block_time(block + (k + 1) / C.FRAMES_PER_BLOCK)
        agent.command(target)
        if step_times is None:
            scene.step()
        else:
            t0 = time.perf_counter()
            scene.step()
            step_times.append(time.perf_counter() - t0)
        if not collided:
            collided = agent_touching(scene, agent)
    agent.stop()
    return BlockResult((float(a[0]), float(a[1])), clipped, collided, start, agent.position)
