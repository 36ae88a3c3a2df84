"""The egocentric camera against the paper's intrinsics and extrinsics (A.1.1; issue 2 "camera test").

Known world points (the goal marker's sphere, barrier corners) are projected with
``goinav_sim.camera.CameraModel`` (75 degree fov, (0, 0.72, 0.05) m from the base, 12 degrees down,
facing +z) and looked up in what SAPIEN drew: per pixel, the entity id (``Segmentation`` channel 1)
and the camera-space position (``Position``, OpenGL axes, metres) of the default render setting.
"""

import math

import numpy as np
import pytest

from goinav_sim import constants as C
from goinav_sim.camera import OVERHEAD_HALF, CameraModel, overhead_pixel
from goinav_sim.jobs import make_job
from goinav_sim.scene import GOAL_POST_HEIGHT, GOAL_SPHERE_RADIUS

START = (0.0, -1.5)


def job_with(boxes, start=START, goal=(0.0, 1.1)):
    job = make_job(0, "aligned-canonical")
    job["physical_boxes"] = [dict(b) for b in boxes]
    job["start_x"], job["start_z"] = start
    job["goal_x"], job["goal_z"] = goal
    return job


BARRIER = {"kind": "rigid", "cx": 0.2, "cz": 0.0, "size_x": 1.0, "size_z": 0.04, "height": 2.0}
ASIDE = {"kind": "rigid", "cx": 3.0, "cz": 3.0, "size_x": 0.4, "size_z": 0.4, "height": 1.0}


@pytest.fixture(scope="module")
def env():
    from goinav_sim.env import GoinavEnv

    e = GoinavEnv()
    yield e
    e.close()


def buffers(env):
    """(entity id (H, W) int, world points (H, W, 3) contract frame) of the last egocentric render."""
    ps = env.sim.scene  # noqa: F841  (the scene must stay alive while we read the camera)
    cam = env._camera.component
    ids = cam.get_picture("Segmentation")[..., 1].astype(np.int64)
    gl = cam.get_picture("Position")[..., :3].astype(
        np.float64
    )  # camera space, OpenGL: x right, y up, z back
    cv = gl * np.array([1.0, -1.0, -1.0])  # -> (right, down, forward)
    model = CameraModel()
    R = model.rotation()
    world = (cv @ R) + model.centre(env.position)  # R is orthonormal: P = R^T cv + C
    return ids, world


def entity_id(env, name):
    (e,) = [e for e in env.sim.scene.entities if e.name == name]
    return e.per_scene_id


def test_intrinsics_match_the_paper():
    m = CameraModel()
    K = m.intrinsics()
    assert K[0, 0] == pytest.approx(128.0 / math.tan(math.radians(37.5)))
    assert K[0, 2] == 128.0 and K[1, 2] == 128.0 and K[0, 0] == K[1, 1]
    # the optical axis points 12 degrees below the horizon, along +z
    forward = m.rotation()[2]
    assert forward == pytest.approx([0.0, -math.sin(math.radians(12)), math.cos(math.radians(12))])
    assert m.centre((1.0, 2.0)) == pytest.approx([1.0, 0.72, 2.05])


def test_renderer_uses_the_stated_intrinsics(env):
    env.reset(seed=0, options={"job": job_with([BARRIER])})
    K = np.asarray(env._camera.component.get_intrinsic_matrix(), dtype=np.float64)
    assert np.allclose(K, CameraModel().intrinsics(), atol=1e-3)


def test_goal_marker_is_drawn_where_projected(env):
    env.reset(seed=0, options={"job": job_with([ASIDE], goal=(0.4, 1.2))})
    ids, world = buffers(env)
    goal = entity_id(env, "goal_marker")
    centre = np.array([0.4, GOAL_POST_HEIGHT, 1.2])
    u, v, depth = CameraModel().project(centre, env.position)
    assert depth[0] > 0 and 0 <= u[0] < 256 and 0 <= v[0] < 256
    j, i = int(u[0]), int(v[0])
    assert ids[i, j] == goal
    # the surface SAPIEN drew at that pixel lies on the sphere (within a pixel's footprint + 1 mm)
    assert np.linalg.norm(world[i, j] - centre) == pytest.approx(GOAL_SPHERE_RADIUS, abs=0.01)
    # and the sphere's silhouette is centred on the projection: the marker's pixels in a window
    # around it are symmetric about (u, v) horizontally (the post continues below, so only u)
    r = 4
    cols = np.nonzero(ids[i, j - 3 * r : j + 3 * r + 1] == goal)[0] + (j - 3 * r) + 0.5
    assert cols.mean() == pytest.approx(u[0], abs=1.0)
    # +x is on the image's right: the goal lies at x = 0.4 > 0, right of the centre column
    assert u[0] > 128 + 10


def test_barrier_corners_are_drawn_where_projected(env):
    env.reset(seed=0, options={"job": job_with([BARRIER])})
    ids, world = buffers(env)
    bid = entity_id(env, "box0_rigid")
    model = CameraModel()
    hx, near_z = BARRIER["size_x"] / 2, BARRIER["cz"] - BARRIER["size_z"] / 2
    for side in (-1, 1):
        x = BARRIER["cx"] + side * hx
        for y in (0.0, 0.3, 1.0):  # the top corners (y = 2) are above the 37.5 degree half-fov
            u, v, depth = model.project([x, y, near_z], env.position)
            assert depth[0] > 0 and 2 <= u[0] < 254 and 0 <= v[0] < 256
            i = min(int(v[0] - 2 if y == 0.0 else v[0]), 255)  # just above a bottom corner
            inside = int(u[0] - 2 * side)
            outside = int(u[0] + 2 * side)
            assert ids[i, inside] == bid, (side, y)
            assert ids[i, outside] != bid, (side, y)
            # the surface at the inside pixel is the barrier's near face, at the projected point
            assert world[i, inside, 2] == pytest.approx(near_z, abs=0.005)
            assert abs(world[i, inside, 0] - x) < 0.03
    # the bottom edge: below the projected bottom corners' row there is floor, above it barrier
    u, v, _ = model.project([BARRIER["cx"], 0.0, near_z], env.position)
    assert ids[int(v[0]) - 2, int(u[0])] == bid and ids[int(v[0]) + 2, int(u[0])] != bid


def test_camera_translates_but_never_rotates(env):
    env.reset(seed=0, options={"job": job_with([BARRIER])})
    pose0 = env._camera.entity.get_pose()
    env.step(np.array([0.3, -0.2]))
    pose1 = env._camera.entity.get_pose()
    assert np.allclose(pose0.q, pose1.q) or np.allclose(pose0.q, -pose1.q)
    moved = np.asarray(pose1.p) - np.asarray(pose0.p)  # SAPIEN axes: (x, z_contract, y_up)
    assert np.allclose(moved, [0.3, -0.2, 0.0], atol=1e-3)


def test_agent_never_shows_in_its_own_camera(env):
    env.reset(seed=0, options={"job": job_with([ASIDE])})
    agent = entity_id(env, "agent")
    for a in ([0.0, 0.0], [0.4, 0.0], [0.0, -0.4]):
        env.step(np.array(a))
        ids, _ = buffers(env)
        assert not np.any(ids == agent)
    # the overhead view does show it (blue), and no other pixel of that view is agent-blue
    top = env.render()
    u, v = overhead_pixel(*env.position, top.shape[0])
    r, g, b = top[int(v), int(u)].astype(int)
    assert b > r + 60 and b > g + 40
    blue = (top[..., 2].astype(int) > top[..., 0].astype(int) + 60) & (
        top[..., 2].astype(int) > top[..., 1].astype(int) + 40
    )
    rows, cols = np.nonzero(blue)
    px = C.AGENT_RADIUS * top.shape[0] / (2 * OVERHEAD_HALF)
    assert np.all(np.hypot(cols + 0.5 - u, rows + 0.5 - v) <= px + 1.5)


def test_frame_swap_and_box_mesh_are_consistent():
    from goinav_sim.meshes import box_mesh
    from goinav_sim.scene import from_sapien, to_sapien
    from goinav_sim.textures import brick_texture

    p = np.array([[1.0, 2.0, 3.0], [-0.5, 0.72, 0.05]])
    assert np.array_equal(to_sapien(p), [[1.0, 3.0, 2.0], [-0.5, 0.05, 0.72]])
    assert np.array_equal(from_sapien(to_sapien(p)), p)
    v, t, n, uv = box_mesh([0.5, 0.02, 1.0], uv_origin=[0.1, 0.0, 1.0])
    assert v.shape == (24, 3) and t.shape == (12, 3) and uv.shape == (24, 2)
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    face_normals = np.cross(b - a, c - a)
    # counter-clockwise seen from outside: the winding normal points along the stored outward normal
    assert np.all(np.einsum("ij,ij->i", face_normals, n[t[:, 0]]) > 0)
    assert np.all(np.einsum("ij,ij->i", (a + b + c) / 3, n[t[:, 0]]) > 0)
    # UVs are world metres / 0.5 m: the front face spans 1.0 m wide and 2.0 m high -> 2 x 4 tiles
    front = n[:, 1] < -0.5
    span = uv[front].max(axis=0) - uv[front].min(axis=0)
    assert np.allclose(span, [2.0, 4.0])
    tex = brick_texture()
    assert (
        tex.shape == (256, 256, 4)
        and tex.dtype == np.uint8
        and np.array_equal(tex, brick_texture.__wrapped__())
    )
