"""Physics of the GOI-NAV simulator (paper A.1.1-A.1.3; issue 2 "Physics tests").

One env per module (the first render of a process costs seconds). Scenes are small hand-made jobs:
the canonical job of layout 0 with its boxes, start and goal replaced.
"""

import math

import numpy as np
import pytest

from goinav_sim import constants as C
from goinav_sim.agent import clip_action
from goinav_sim.jobs import make_job

FREE = (0.0, C.MAX_ACTION)


def job_with(boxes, start=(0.0, -1.1), goal=(0.0, 1.1), condition="aligned-canonical", map_boxes=None):
    job = make_job(0, condition)
    job["physical_boxes"] = [dict(b) for b in boxes]
    if map_boxes is not None:
        job["map_boxes"] = [dict(b) for b in map_boxes]
    job["start_x"], job["start_z"] = start
    job["goal_x"], job["goal_z"] = goal
    return job


def barrier(kind="rigid", cx=0.0, cz=0.0, width=1.2):
    return {"kind": kind, "cx": cx, "cz": cz, "size_x": width, "size_z": C.BARRIER_THICKNESS, "height": 2.0}


FAR_BOX = {"kind": "rigid", "cx": -3.0, "cz": 3.0, "size_x": 0.5, "size_z": 0.5, "height": 1.0}


@pytest.fixture(scope="module")
def env():
    from goinav_sim.env import GoinavEnv

    e = GoinavEnv()
    yield e
    e.close()


def drive(env, action, blocks):
    infos = []
    for _ in range(blocks):
        _, _, _, _, info = env.step(np.asarray(action, dtype=np.float64))
        infos.append(info)
    return infos


def test_rigid_barrier_stops_at_its_face(env):
    """A.1.1 issue spec: straight at a rigid barrier, the agent stops at z = -(0.02 + 0.16) within 1 cm."""
    env.reset(seed=0, options={"job": job_with([barrier()])})
    infos = drive(env, FREE, 6)
    z = infos[-1]["position"][1]
    expected = -(C.BARRIER_THICKNESS / 2 + C.AGENT_RADIUS)
    print(f"rigid stop z = {z:.5f} (expected {expected})")
    assert abs(z - expected) <= 0.01
    assert abs(infos[-1]["position"][0]) < 1e-4  # a head-on push does not slide
    assert not infos[0]["collided"] and not infos[1]["collided"]  # still free at z = -0.3
    assert infos[-1]["collided"] and infos[-2]["collided"]


def test_curtain_passes_slowed_and_swings_back(env):
    """A.1.3: the agent pushes through the deformable barrier, noticeably slowed; the slats swing back."""
    job = job_with([barrier("deformable")], goal=(0.0, 3.0), condition="deformable")
    env.reset(seed=0, options={"job": job})
    zs = [env.position[1]]
    peak = 0.0
    infos = []
    while zs[-1] < 2.3 and len(zs) < 20:
        _, _, _, _, info = env.step(np.array(FREE))
        infos.append(info)
        zs.append(info["position"][1])
        peak = max(peak, float(np.abs(env.curtain_angles).max()))
    steps = np.diff(zs)
    touching = [s for s, i in zip(steps, infos, strict=True) if i["collided"]]
    print(f"curtain blocks {len(steps)}, per-block moves {np.round(steps, 3)}, peak angle {peak:.2f}")
    assert zs[-1] >= 2.3, "the agent must get through the curtain"
    assert touching and min(touching) < 0.8 * C.MAX_ACTION, "the curtain must slow the agent noticeably"
    assert min(steps) > 0.1, "... but never stall it"
    assert peak > 0.3
    # free blocks before and after the curtain move the full 0.4 m
    assert steps[0] == pytest.approx(C.MAX_ACTION, abs=1e-3) and steps[-1] == pytest.approx(
        C.MAX_ACTION, abs=1e-3
    )
    drive(env, (0.0, 0.0), 13)  # 5.2 s standing still
    settled = float(np.abs(env.curtain_angles).max())
    print(f"curtain max angle 5.2 s after the pass: {settled:.3f} rad")
    assert settled < 0.15 and settled < 0.3 * peak


def test_rigid_and_curtain_differ_on_the_same_drive(env):
    """The same push: stopped by the rigid barrier, through the curtain (physical effect of `deformable`)."""
    ends = {}
    for kind, cond in (("rigid", "aligned-canonical"), ("deformable", "deformable")):
        env.reset(seed=0, options={"job": job_with([barrier(kind)], condition=cond)})
        ends[kind] = drive(env, FREE, 6)[-1]["position"][1]
    assert ends["rigid"] < -0.17 and ends["deformable"] > 0.5


def test_push_into_wall_slides_along_it(env):
    env.reset(seed=0, options={"job": job_with([FAR_BOX], start=(3.7, -1.0), goal=(3.7, 1.0))})
    a = (0.4 / math.sqrt(2), 0.4 / math.sqrt(2))
    infos = drive(env, a, 3)
    x, z = infos[-1]["position"]
    print(f"wall slide: x = {x:.4f}, z moved {z + 1.0:.3f} m in 3 blocks")
    assert x == pytest.approx(C.ROOM_HALF - C.AGENT_RADIUS, abs=0.01)
    assert z + 1.0 > 0.5  # free would be 3 * 0.283 = 0.85; friction on the wall costs some
    assert infos[-1]["collided"]


def test_long_action_moves_at_most_0_4(env):
    env.reset(seed=0, options={"job": job_with([FAR_BOX])})
    p0 = np.array(env.position)
    _, _, _, _, info = env.step(np.array([1.0, 3.0]))
    moved = float(np.linalg.norm(np.array(info["position"]) - p0))
    assert info["clipped"] and moved <= C.MAX_ACTION + 1e-4 and moved > C.MAX_ACTION - 2e-3
    direction = (np.array(info["position"]) - p0) / moved
    assert np.allclose(direction, np.array([1.0, 3.0]) / math.sqrt(10.0), atol=1e-3)
    p1 = np.array(info["position"])
    _, _, _, _, info = env.step(np.array([0.1, -0.05]))
    assert not info["clipped"]
    assert np.allclose(np.array(info["position"]) - p1, [0.1, -0.05], atol=1e-3)


def test_non_finite_and_malformed_actions_raise(env):
    env.reset(seed=0, options={"job": job_with([FAR_BOX])})
    for bad in ([math.nan, 0.0], [0.0, math.inf], [-math.inf, 1.0], [0.1], [0.1, 0.2, 0.3], "ab"):
        with pytest.raises(ValueError):
            env.step(bad)
    assert env.block == 0  # nothing was executed


def test_clip_action_projects_onto_disk():
    a, clipped = clip_action([0.3, 0.4])
    assert clipped and np.allclose(a, [0.24, 0.32])
    a, clipped = clip_action(np.float32([0.4, 0.0]))
    assert not clipped and np.allclose(a, [0.4, 0.0])


def test_dynamic_obstacle_follows_its_formula(env):
    """A.1.2: x_o(b) = 0.85 sin(2 pi b / 16) at action block b, z = 0.75; kinematic, pushes the agent."""
    dyn = {
        "kind": "dynamic",
        "cx": 0.0,
        "cz": C.DYNAMIC_OBSTACLE_Z,
        "size_x": C.DYNAMIC_OBSTACLE_WIDTH,
        "size_z": 0.08,
        "height": 2.0,
    }
    job = job_with(
        [FAR_BOX, dyn],
        start=(2.5, -2.0),
        goal=(2.5, 2.0),
        condition="surprise_dynamic_obstacle",
        map_boxes=[FAR_BOX],
    )
    env.reset(seed=0, options={"job": job})
    for b in range(C.DYNAMIC_OBSTACLE_PERIOD_BLOCKS + 2):
        ((x, z),) = env.dynamic_positions
        assert x == pytest.approx(C.dynamic_obstacle_x(b), abs=1e-5), b
        assert z == pytest.approx(C.DYNAMIC_OBSTACLE_Z, abs=1e-6)
        env.step(np.zeros(2))


def test_dynamic_obstacle_pushes_a_standing_agent(env):
    dyn = {"kind": "dynamic", "cx": 0.0, "cz": 0.75, "size_x": 1.10, "size_z": 0.08, "height": 2.0}
    # the agent stands just right of the obstacle's block-0 edge, in its way as it moves to +x
    job = job_with(
        [FAR_BOX, dyn],
        start=(0.55 + 0.16 + 0.05, 0.75),
        goal=(2.5, 2.0),
        condition="surprise_dynamic_obstacle",
        map_boxes=[FAR_BOX],
    )
    env.reset(seed=0, options={"job": job})
    infos = drive(env, (0.0, 0.0), 3)
    x_edge = C.dynamic_obstacle_x(3) + 0.55
    assert any(i["collided"] for i in infos)
    assert infos[-1]["position"][0] >= x_edge + C.AGENT_RADIUS - 0.02


def test_goal_marker_is_not_a_collider(env):
    """The goal marker (disc, post, sphere) is visual only: the agent drives straight through it."""
    env.reset(seed=0, options={"job": job_with([FAR_BOX], start=(0.0, -1.5), goal=(0.0, -0.7))})
    infos = drive(env, FREE, 4)
    assert [i["collided"] for i in infos] == [False] * 4
    assert infos[-1]["position"][1] == pytest.approx(-1.5 + 4 * C.MAX_ACTION, abs=2e-3)
    assert infos[1]["distance"] < C.SUCCESS_RADIUS  # it passed through the marker's centre region
