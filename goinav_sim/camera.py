"""The egocentric RGB camera and the overhead view (paper A.1.1 "Egocentric RGB Camera").

Egocentric: 256 x 256 RGB, 75 degree vertical field of view, mounted at (0, 0.72, 0.05) m from the
agent's base, pitched 12 degrees down, always looking along world +z; the agent's own body is hidden
while it renders. :func:`project` is its pinhole model in the contract frame (world +x on the image's
right). Overhead (``GoinavEnv.render()``): orthographic, straight down over the whole room,
image right = +x, image up = +z (:func:`overhead_pixel`).

The pinhole equations and the near-plane choice: docs/simulator.md, section "Camera".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from goinav_sim import constants as C
from goinav_sim.scene import to_sapien

OVERHEAD_HALF = C.ROOM_HALF + C.WALL_THICKNESS + 0.1
"""Half the side, in metres, of the square the overhead view shows (room, walls and a margin)."""
NEAR = 0.01
FAR = 20.0


@dataclass(frozen=True)
class CameraModel:
    """The egocentric camera's paper parameters (A.1.1)."""

    width: int = C.IMAGE_SIZE
    height: int = C.IMAGE_SIZE
    fovy_deg: float = C.CAMERA_FOVY_DEG
    offset: tuple[float, float, float] = C.CAMERA_OFFSET
    pitch_deg: float = C.CAMERA_PITCH_DEG

    @property
    def focal(self) -> float:
        return (self.height / 2.0) / math.tan(math.radians(self.fovy_deg) / 2.0)

    def intrinsics(self) -> np.ndarray:
        """K (3, 3) float64: [[f, 0, W/2], [0, f, H/2], [0, 0, 1]]."""
        f = self.focal
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    def rotation(self) -> np.ndarray:
        """World (contract) -> camera rows (right, down, forward), float64 (3, 3)."""
        p = math.radians(self.pitch_deg)
        return np.array(
            [[1.0, 0.0, 0.0], [0.0, -math.cos(p), -math.sin(p)], [0.0, -math.sin(p), math.cos(p)]]
        )

    def centre(self, agent_xz) -> np.ndarray:
        """Camera centre (x, y, z) in the contract frame for an agent at ``agent_xz``."""
        ox, oy, oz = self.offset
        return np.array([float(agent_xz[0]) + ox, oy, float(agent_xz[1]) + oz])

    def extrinsics(self, agent_xz) -> np.ndarray:
        """[R | t] (3, 4): camera coordinates = R @ P + t for a contract-frame point P."""
        R = self.rotation()
        t = -R @ self.centre(agent_xz)
        return np.concatenate([R, t[:, None]], axis=1)

    def project(self, points, agent_xz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(u, v, depth) of contract-frame points (N, 3); depth = z_c (<= 0 means behind the camera)."""
        P = np.atleast_2d(np.asarray(points, dtype=np.float64))
        E = self.extrinsics(agent_xz)
        cam = P @ E[:, :3].T + E[:, 3]
        f = self.focal
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.width / 2.0 + f * cam[:, 0] / cam[:, 2]
            v = self.height / 2.0 + f * cam[:, 1] / cam[:, 2]
        return u, v, cam[:, 2]

    def sapien_pose(self, agent_xz):
        """The SAPIEN pose of the camera entity (local x forward, y left, z up; SAPIEN axes)."""
        import sapien

        R = self.rotation()
        forward, left, up = to_sapien(R[2]), to_sapien(-R[0]), to_sapien(-R[1])
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = forward, left, up
        T[:3, 3] = to_sapien(self.centre(agent_xz))
        return sapien.Pose(T.astype(np.float32))


def project(points, agent_xz, model: CameraModel | None = None):
    """:meth:`CameraModel.project` with the paper's camera."""
    return (model or CameraModel()).project(points, agent_xz)


def overhead_pixel(x, z, size: int, half_extent: float = OVERHEAD_HALF) -> tuple[np.ndarray, np.ndarray]:
    """(u, v) pixel coordinates of contract points (x, z) in a ``size`` x ``size`` overhead view
    centred on the room's centre and ``2 * half_extent`` metres wide."""
    x, z = np.asarray(x, dtype=np.float64), np.asarray(z, dtype=np.float64)
    s = size / (2.0 * half_extent)
    return (x + half_extent) * s, (half_extent - z) * s


class _Camera:
    def __init__(self, scene, name: str, width: int, height: int, shader_dir: str) -> None:
        import sapien

        self.scene = scene
        self.entity = sapien.Entity()
        self.entity.name = name
        self.component = sapien.render.RenderCameraComponent(width, height, shader_dir)
        self.entity.add_component(self.component)
        scene.add_entity(self.entity)

    def picture(self, name: str = "Color") -> np.ndarray:
        """Render the scene now and return one picture buffer."""
        self.submit()
        return self.component.get_picture(name)

    def submit(self) -> None:
        """Start rendering the scene as it is now. ``take_picture`` is asynchronous (docs/facts.md): the
        renderer's threads work while the caller does other things, until :meth:`collect_rgb`."""
        self.scene.update_render()
        self.component.take_picture()

    def collect_rgb(self) -> np.ndarray:
        """Wait for the picture started by :meth:`submit` and return it as uint8 (H, W, 3)."""
        img = self.component.get_picture("Color")
        if img.dtype != np.uint8:  # another process-wide picture format; convert like SAPIEN's viewer
            img = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.ascontiguousarray(img[..., :3])

    def rgb(self) -> np.ndarray:
        self.submit()
        return self.collect_rgb()


class EgoCamera(_Camera):
    """The agent's egocentric camera in one scene."""

    def __init__(self, scene, shader_dir: str, model: CameraModel | None = None) -> None:
        self.model = model or CameraModel()
        super().__init__(scene, "ego_camera", self.model.width, self.model.height, shader_dir)
        self.component.set_fovy(math.radians(self.model.fovy_deg), compute_x=True)
        self.component.near = NEAR
        self.component.far = FAR

    def place(self, agent_xz) -> None:
        self.entity.set_pose(self.model.sapien_pose(agent_xz))


class OverheadCamera(_Camera):
    """An orthographic top-down camera over the whole room."""

    def __init__(self, scene, shader_dir: str, size: int, half_extent: float = OVERHEAD_HALF) -> None:
        import sapien

        super().__init__(scene, f"overhead_camera_{size}_{half_extent:g}", size, size, shader_dir)
        self.size = size
        self.half_extent = half_extent
        self.component.set_orthographic_parameters(0.1, 20.0, half_extent)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = [0, 0, -1], [-1, 0, 0], [0, 1, 0]
        T[:3, 3] = [0, 0, 10.0]
        self.entity.set_pose(sapien.Pose(T.astype(np.float32)))
