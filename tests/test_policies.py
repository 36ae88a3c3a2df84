"""Behaviour policies (paper A.1.5): geometry checks with ideal motion, then the real simulator.

Part 1 is pure geometry: the agent moves exactly by each action (detours), or moves until its disk
would touch a rigid box (probes). Part 2 drives ``goinav_sim.env.GoinavEnv``.
"""

import math

import numpy as np
import pytest

from goinav_sim import constants as C
from goinav_sim import oracle as O
from goinav_sim.jobs import make_job
from goinav_sim.policies import (
    PAPER_POLICIES,
    POLICIES,
    PROBE_OBLIQUE_DEG,
    make_policy,
    probe_direction,
    probe_staging_point,
)

LAYOUTS = range(20)
DETOURS = ("shortest", "alternate", "shortest_noisy", "alternate_noisy")
PROBES = ("probe", "probe_left", "probe_right")
DETOUR_SCENES = [
    "aligned-canonical",
    "aligned-matched_shuffled_barrier",
    "aligned-matched_static_obstacle",
    "surprise_static_obstacle",
    "shuffled_physical_barrier+deformable",
    "deformable",
]


def _ideal_rollout(policy, start, max_blocks=C.MAX_BLOCKS):
    pos = np.array(start, dtype=np.float64)
    path = [tuple(pos)]
    for b in range(max_blocks):
        a = policy.act(tuple(pos), b)
        if policy.done:
            break
        assert a.shape == (2,) and a.dtype == np.float64
        assert np.hypot(*a) <= C.MAX_ACTION + 1e-12
        pos = pos + a
        path.append(tuple(pos))
    return path


def _contact_step(pos, a, rigid):
    """Move along a in 1 mm steps until the agent's disk would overlap a rigid footprint."""
    n = max(1, int(math.ceil(np.hypot(*a) / 0.001)))
    p = pos
    for k in range(1, n + 1):
        q = pos + a * (k / n)
        for b in rigid:
            dx = max(abs(q[0] - b["cx"]) - b["size_x"] / 2, 0.0)
            dz = max(abs(q[1] - b["cz"]) - b["size_z"] / 2, 0.0)
            if math.hypot(dx, dz) < C.AGENT_RADIUS:
                return p, True
        p = q
    return p, False


def _contact_rollout(policy, job, max_blocks=C.MAX_BLOCKS):
    rigid = [b for b in job["physical_boxes"] if b["kind"] == "rigid"]
    pos = np.array([job["start_x"], job["start_z"]])
    path, contacts = [tuple(pos)], []
    for b in range(max_blocks):
        a = policy.act(tuple(pos), b)
        if policy.done:
            break
        pos, hit = _contact_step(pos, a, rigid)
        path.append(tuple(pos))
        contacts.append(hit)
    return path, contacts


def test_policy_names_cover_the_five_paper_behaviours():
    assert len(PAPER_POLICIES) == 5
    assert sorted(n for names in PAPER_POLICIES.values() for n in names) == sorted(POLICIES)
    with pytest.raises(ValueError):
        make_policy("random_walk", make_job(0, "aligned-canonical"), 0)


@pytest.mark.parametrize("scene", DETOUR_SCENES)
@pytest.mark.parametrize("name", DETOURS)
def test_detours_reach_the_goal_with_clearance_under_ideal_motion(scene, name):
    blocks = []
    for lid in LAYOUTS:
        job = make_job(lid, scene)
        policy = make_policy(name, job, seed=lid)
        path = _ideal_rollout(policy, (job["start_x"], job["start_z"]))
        assert policy.done, (scene, name, lid)
        assert math.dist(path[-1], (job["goal_x"], job["goal_z"])) < 1e-9
        assert len(path) - 1 <= job["max_blocks"]
        # The whole executed polyline keeps radius + 0.07 m from everything the planner avoids.
        assert O.route_clearance(path, job["physical_boxes"], O.PLAN_BLOCKING) >= O.CLEARANCE - 1e-9
        blocks.append(len(path) - 1)
    assert 6 <= np.mean(blocks) <= 16


def test_detours_take_the_two_different_ends():
    for lid in LAYOUTS:
        job = make_job(lid, "aligned-canonical")
        bx = job["physical_boxes"][0]["cx"]
        mins = {}
        for name in ("shortest", "alternate"):
            path = np.array(make_policy(name, job, 0).route)
            mins[name] = np.sign(path[np.argmax(np.abs(path[:, 0] - bx)), 0] - bx)
        assert mins["shortest"] == -mins["alternate"]


@pytest.mark.parametrize("name", POLICIES)
def test_policies_are_deterministic_in_name_job_seed(name):
    job = make_job(6, "aligned-matched_static_obstacle")
    a = _contact_rollout(make_policy(name, job, 3), job)
    b = _contact_rollout(make_policy(name, job, 3), job)
    assert a == b
    c = _contact_rollout(make_policy(name, job, 4), job)
    if name.endswith("_noisy"):
        assert c != a  # the seed draws the waypoint noise
    else:
        assert c == a  # nothing else is random


def _policy_digest():
    import hashlib

    h = hashlib.sha256()
    for cond in ("aligned-matched_static_obstacle", "shuffled_physical_barrier+deformable"):
        job = make_job(8, cond)
        for name in POLICIES:
            path, _ = _contact_rollout(make_policy(name, job, 42), job)
            h.update(np.asarray(path, dtype=np.float64).tobytes())
    return h.hexdigest()


def test_policies_are_identical_in_a_second_process():
    import subprocess
    import sys

    code = "import tests.test_policies as t; print(t._policy_digest())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == _policy_digest()


def test_dynamic_scene_detours_ignore_the_moving_obstacle():
    # Documented: no space-time planning, so the plan is the one of the scene without the obstacle.
    for lid in range(5):
        dyn = make_job(lid, "surprise_dynamic_obstacle")
        canon = make_job(lid, "aligned-canonical")
        assert make_policy("shortest", dyn, 0).route == make_policy("shortest", canon, 0).route


@pytest.mark.parametrize("name", PROBES)
def test_rigid_probe_pushes_into_the_barrier_and_stops(name):
    for lid in LAYOUTS:
        job = make_job(lid, "aligned-canonical")
        policy = make_policy(name, job, 0)
        path, contacts = _contact_rollout(policy, job)
        assert policy.done and any(contacts), (name, lid)
        arr = np.array(path)
        assert arr[:, 1].max() < 0.0  # never got past a rigid barrier
        # Contact: the body touches the near face, z = -(0.02 + 0.16).
        assert arr[:, 1].max() == pytest.approx(-(0.02 + C.AGENT_RADIUS), abs=2e-3)
        assert len(path) - 1 <= 14


@pytest.mark.parametrize("name", PROBES)
def test_deformable_probe_pushes_through_to_the_goal(name):
    for lid in LAYOUTS:
        job = make_job(lid, "deformable")
        b = job["physical_boxes"][0]
        policy = make_policy(name, job, 0)
        path, contacts = _contact_rollout(policy, job)  # the curtain does not stop the kinematic body
        arr = np.array(path)
        assert policy.done and not any(contacts)
        assert math.dist(path[-1], (job["goal_x"], job["goal_z"])) < 1e-9
        # It crossed the barrier line inside the barrier's extent: through the curtain, not around it.
        k = int(np.nonzero((arr[:-1, 1] < b["cz"]) & (arr[1:, 1] >= b["cz"]))[0][0])
        t = (b["cz"] - arr[k, 1]) / (arr[k + 1, 1] - arr[k, 1])
        x = arr[k, 0] + t * (arr[k + 1, 0] - arr[k, 0])
        assert abs(x - b["cx"]) <= b["size_x"] / 2 - C.AGENT_RADIUS + 1e-9


def test_oblique_probe_directions():
    for lid in range(40):
        job = make_job(lid, "deformable")
        b = job["physical_boxes"][0]
        d, left, right = (probe_direction(job, a) for a in ("direct", "left", "right"))
        goal = np.array([job["goal_x"] - job["start_x"], job["goal_z"] - job["start_z"]])
        assert np.allclose(d, goal / np.hypot(*goal))
        assert probe_staging_point(job, "direct") is None
        for u, sign, approach in ((left, -1, "left"), (right, 1, "right")):
            # 30 degrees off the barrier normal, toward -x for left and +x for right.
            assert np.hypot(*u) == pytest.approx(1.0)
            assert math.degrees(math.atan2(sign * u[0], u[1])) == pytest.approx(PROBE_OBLIQUE_DEG)
            # From the staging point the push line crosses the barrier line one radius inside its ends.
            sx, sz = probe_staging_point(job, approach)
            t = (b["cz"] - sz) / u[1]
            x = sx + t * u[0]
            assert t == pytest.approx(0.8)
            assert abs(x - b["cx"]) <= b["size_x"] / 2 - C.AGENT_RADIUS + 1e-9
            assert sz < b["cz"] - 0.5 and abs(sx) < 1.5


# ---- part 2: the real simulator ------------------------------------------------------------------


def _env_rollout(env, job, name, seed=0):
    obs, info = env.reset(seed=seed, options={"job": job})
    policy = make_policy(name, job, seed)
    positions, collided = [tuple(info["position"])], []
    for _ in range(job["max_blocks"]):
        a = policy.act(tuple(info["position"]), info["block"])
        if policy.done:
            break
        obs, reward, terminated, truncated, info = env.step(a)
        positions.append(tuple(info["position"]))
        collided.append(bool(info["collided"]))
        if terminated or truncated:
            break
    return positions, collided, terminated


def _check_detour(env, job, name, seed):
    pos, col, term = _env_rollout(env, job, name, seed=seed)
    goal = (job["goal_x"], job["goal_z"])
    assert term and math.dist(pos[-1], goal) <= job["success_radius"], (job["job_id"], name)
    assert not any(col), (job["job_id"], name)
    # The measured trajectory keeps the clearance up to the controller's tracking error (< 3 cm).
    assert O.route_clearance(pos, job["physical_boxes"]) >= O.CLEARANCE - 0.03, (job["job_id"], name)


def _check_rigid_probe(env, job, name, seed):
    pos, col, _ = _env_rollout(env, job, name, seed=seed)
    assert any(col), (job["job_id"], name)
    # While pushing it is held at the near face, z = -(0.02 + 0.16), before any slide off an end.
    touching = [z for (_, z), c in zip(pos[1:], col, strict=True) if c]
    assert min(abs(z + 0.02 + C.AGENT_RADIUS) for z in touching) < 0.01, (job["job_id"], name)


def _check_deformable_probe(env, job, name, seed):
    b = job["physical_boxes"][0]
    pos, col, term = _env_rollout(env, job, name, seed=seed)
    assert any(col), (job["job_id"], name)  # it touched the curtain
    # Through the curtain, not round it: it crosses the barrier line within the barrier's extent ...
    k = next(i for i, (_, z) in enumerate(pos) if z > b["cz"])
    assert abs(pos[k][0] - b["cx"]) < b["size_x"] / 2, (job["job_id"], name)
    # ... and reaches the far side (and here the goal, which lies straight ahead).
    assert max(z for _, z in pos) > b["cz"] + 0.02 + C.AGENT_RADIUS, (job["job_id"], name)
    assert term, (job["job_id"], name)


def _sim_checks(env, layouts, policies_per_layout=None):
    """Every policy on every layout, or (fast) a rotating subset of them per layout."""
    for n, lid in enumerate(layouts):
        job, soft = make_job(lid, "aligned-canonical"), make_job(lid, "deformable")
        detours = DETOURS if policies_per_layout is None else [DETOURS[n % 4], DETOURS[(n + 1) % 4]]
        probes = PROBES if policies_per_layout is None else [PROBES[n % 3]]
        soft_probes = PROBES if policies_per_layout is None else [PROBES[(n + 1) % 3]]
        for name in detours:
            _check_detour(env, job, name, lid)
        for name in probes:
            _check_rigid_probe(env, job, name, lid)
        for name in soft_probes:
            _check_deformable_probe(env, soft, name, lid)


@pytest.fixture(scope="module")
def env():
    env_mod = pytest.importorskip("goinav_sim.env")
    try:
        e = env_mod.GoinavEnv()
    except RuntimeError as exc:  # no Vulkan device (make setup installs lavapipe)
        pytest.skip(f"SAPIEN cannot render here: {exc}")
    yield e
    e.close()


def test_policies_in_the_simulator_fast(env):
    _sim_checks(env, range(3), policies_per_layout="rotating")


@pytest.mark.slow
def test_policies_in_the_simulator_twenty_layouts(env):
    _sim_checks(env, LAYOUTS)
