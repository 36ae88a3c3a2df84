"""GoinavEnv: Gymnasium conformance, determinism (also across processes), and what every condition
family changes in the physics, the map and the pixels (docs/contracts.md, "Simulator API"; paper A.1.1-A.1.4).
"""

import hashlib
import json
import os
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from goinav_sim import constants as C
from goinav_sim.condition import aligned_variants, geometries, noises
from goinav_sim.jobs import default_job, make_job, validate_job
from goinav_sim.prior import PriorQuery
from goinav_sim.registry import DEFORMABLE

ACTIONS = [(0.0, 0.4), (0.3, 0.2), (-0.1, 0.4), (0.6, 0.6), (0.0, -0.2)]
DET_JOB = (5, "surprise_static_obstacle+deformable+gaussian")

# One condition per family and axis value (A.1.2-A.1.6), over every registered entry (so a new variant
# or noise file is checked too): each aligned variant, each geometry, the curtain, each noise, and a
# three-factor combination.
FAMILIES = [
    *(f"aligned-{v}" for v in aligned_variants()),
    *geometries(),
    DEFORMABLE,
    *noises(),
    "shuffled_physical_barrier+deformable+distortion",
]

_CHILD = textwrap.dedent(
    """
    import hashlib, json, sys
    import numpy as np
    from goinav_sim.env import GoinavEnv
    from goinav_sim.jobs import make_job
    layout, cond, actions = json.loads(sys.argv[1])
    env = GoinavEnv()
    h = hashlib.sha256()
    obs, info = env.reset(seed=7, options={"job": make_job(layout, cond)})
    for k in ("rgb", "prior", "goal_rgb"):
        h.update(obs[k].tobytes())
    h.update(np.float64(info["position"]).tobytes())
    for a in actions:
        obs, _, _, _, info = env.step(np.array(a))
        for k in ("rgb", "prior"):
            h.update(obs[k].tobytes())
        h.update(np.float64(info["position"]).tobytes())
    print(h.hexdigest())
    """
)


def rollout_digest(env, job, seed, actions):
    h = hashlib.sha256()
    obs, info = env.reset(seed=seed, options={"job": job})
    for k in ("rgb", "prior", "goal_rgb"):
        h.update(obs[k].tobytes())
    h.update(np.float64(info["position"]).tobytes())
    for a in actions:
        obs, _, _, _, info = env.step(np.array(a))
        for k in ("rgb", "prior"):
            h.update(obs[k].tobytes())
        h.update(np.float64(info["position"]).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def child():
    """A second process replaying DET_JOB, started first so its renderer start overlaps our tests."""
    env = dict(os.environ, LP_NUM_THREADS="2")  # a different lavapipe thread count on purpose
    arg = json.dumps([DET_JOB[0], DET_JOB[1], ACTIONS])
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, arg],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    yield proc
    if proc.poll() is None:
        proc.kill()


@pytest.fixture(scope="module")
def env(child):
    from goinav_sim.env import GoinavEnv

    e = GoinavEnv(render_mode="rgb_array")
    yield e
    e.close()


def test_registered_and_passes_check_env(env):
    made = gym.make("GoinavNav-v2", render_mode="rgb_array")
    check_env(made.unwrapped, skip_render_check=False)
    obs, info = made.reset(seed=3)
    assert made.observation_space.contains(obs)
    assert set(info) >= {"position", "goal", "block", "collided"}
    made.close()


def test_observation_contract(env):
    job = make_job(2, "phantom_static_obstacle+occlusion")
    obs, info = env.reset(seed=1, options={"job": job})
    assert obs["rgb"].shape == (256, 256, 3) and obs["rgb"].dtype == np.uint8
    assert obs["goal_rgb"].shape == (256, 256, 3) and obs["goal_rgb"].dtype == np.uint8
    assert obs["prior"].shape == (1024, 5) and obs["prior"].dtype == np.float32
    assert info["position"] == pytest.approx((job["start_x"], job["start_z"]), abs=1e-6)
    assert info["goal"] == (job["goal_x"], job["goal_z"]) and info["block"] == 0 and not info["collided"]
    # the prior is the map's local query at the agent, built from map_boxes (not physical_boxes)
    expected = PriorQuery.from_boxes(job["map_boxes"]).query(*info["position"])
    assert obs["prior"].tobytes() == expected.tobytes()
    assert env.job == validate_job(job)
    obs, _, _, _, info = env.step(np.array([0.0, 0.3]))
    assert info["block"] == 1
    assert (
        obs["prior"].tobytes() == PriorQuery.from_boxes(job["map_boxes"]).query(*info["position"]).tobytes()
    )


def test_reset_without_job_plays_default_job(env):
    env.reset(seed=11)
    assert env.job == validate_job(default_job(11))
    with pytest.raises(ValueError):
        env.reset(seed=0, options={"job": {"job_id": "x"}})
    with pytest.raises(ValueError):
        env.reset(seed=0, options={"jobs": None})
    inside = make_job(0, "aligned-canonical")
    b = inside["physical_boxes"][0]
    inside["start_x"], inside["start_z"] = b["cx"], b["cz"] - b["size_z"] / 2 - C.AGENT_RADIUS + 0.01
    with pytest.raises(ValueError, match="inside"):
        env.reset(seed=0, options={"job": inside})


def test_success_terminates_and_budget_truncates(env):
    job = make_job(1, "aligned-canonical")
    job["goal_x"], job["goal_z"] = job["start_x"] + 0.6, job["start_z"]
    env.reset(seed=0, options={"job": job})
    _, r, term, trunc, info = env.step(np.array([0.2, 0.0]))
    assert not term and r == 0.0 and info["distance"] == pytest.approx(0.4, abs=2e-3)
    _, r, term, trunc, info = env.step(np.array([0.2, 0.0]))
    assert term and r == 1.0 and not trunc
    job["max_blocks"] = 3
    job["goal_x"], job["goal_z"] = make_job(1, "aligned-canonical")["goal_x"], 1.1
    env.reset(seed=0, options={"job": job})
    flags = [env.step(np.zeros(2))[3] for _ in range(3)]
    assert flags == [False, False, True]


def test_goal_rgb_is_the_clean_view_from_the_goal(env):
    job = make_job(4, "gaussian")
    obs, _ = env.reset(seed=2, options={"job": job})
    at_goal = dict(make_job(4, "aligned-canonical"), start_x=job["goal_x"], start_z=job["goal_z"])
    clean, _ = env.reset(seed=2, options={"job": at_goal})
    assert obs["goal_rgb"].tobytes() == clean["rgb"].tobytes() == clean["goal_rgb"].tobytes()


@pytest.mark.parametrize("cond", ["aligned-canonical", "gaussian"])
def test_observe_at_is_what_the_agent_sees_there(env, cond):
    """observe_at(x, z) gives the step's own observation at the agent's position, byte for byte (the
    condition's corruption at the current block included), and moves nothing."""
    obs, _ = env.reset(seed=5, options={"job": make_job(6, cond)})
    for a in ACTIONS[:2]:
        obs, *_ = env.step(np.array(a))
    pos, block = env.position, env.block
    there = env.observe_at(*pos)
    for k in ("rgb", "prior", "goal_rgb"):
        assert there[k].dtype == obs[k].dtype and there[k].tobytes() == obs[k].tobytes(), k
    elsewhere = env.observe_at(pos[0] + 0.3, pos[1])
    assert elsewhere["rgb"].tobytes() != obs["rgb"].tobytes()
    assert env.position == pos and env.block == block


def test_noise_changes_pixels_only(env):
    """Visual corruption (A.1.4) changes rgb, never physics, the prior or the goal image."""
    runs = {}
    for cond in ("aligned-canonical", "gaussian", "occlusion", "distortion"):
        obs, _ = env.reset(seed=3, options={"job": make_job(6, cond)})
        frames = [obs]
        for a in ACTIONS[:2]:
            frames.append(env.step(np.array(a))[0])
        runs[cond] = (frames, env.position)
    clean_frames, clean_pos = runs["aligned-canonical"]
    for cond in ("gaussian", "occlusion", "distortion"):
        frames, pos = runs[cond]
        assert pos == clean_pos
        for f, g in zip(frames, clean_frames, strict=True):
            assert f["prior"].tobytes() == g["prior"].tobytes()
            assert f["goal_rgb"].tobytes() == g["goal_rgb"].tobytes()
            diff = np.abs(f["rgb"].astype(int) - g["rgb"].astype(int)).mean()
            assert diff > 1.0, cond
    # Gaussian noise is fresh every frame (frame_index = block), occlusion is fixed in place
    g0 = runs["gaussian"][0][0]["rgb"].astype(int) - runs["aligned-canonical"][0][0]["rgb"].astype(int)
    g1 = runs["gaussian"][0][1]["rgb"].astype(int) - runs["aligned-canonical"][0][1]["rgb"].astype(int)
    assert not np.array_equal(g0, g1)


def _face_probe(env, job, box, seed=0):
    """Start 0.1 m in front of the box's -z face (agent body clear), push 0.2 m along +z. Returns
    (end z, face z, collided)."""
    face = box["cz"] - box["size_z"] / 2
    probe = dict(job, start_x=box["cx"], start_z=face - C.AGENT_RADIUS - 0.1)
    env.reset(seed=seed, options={"job": probe})
    _, _, _, _, info = env.step(np.array([0.0, 0.2]))
    return info["position"][1], face, info["collided"]


def _overlaps(box, x, z0, z1, margin=C.AGENT_RADIUS):
    """Whether the agent's sweep from (x, z0) to (x, z1) meets the box footprint."""
    return abs(x - box["cx"]) < box["size_x"] / 2 + margin and (
        min(z0, z1) - margin < box["cz"] + box["size_z"] / 2
        and max(z0, z1) + margin > box["cz"] - box["size_z"] / 2
    )


@pytest.mark.parametrize("cond", FAMILIES)
def test_condition_physics_matches_its_physical_boxes(env, cond):
    """Every rigid physical box blocks a push into its face; the curtain lets it through; a box that is
    only in the map (phantom obstacle, shifted map barrier) does not block anything."""
    layout = 8
    job = make_job(layout, cond)
    phys = job["physical_boxes"]
    probed = map_probed = 0
    for box in phys:
        if box["kind"] == "dynamic":
            continue
        start_z = box["cz"] - box["size_z"] / 2 - C.AGENT_RADIUS - 0.1
        others = [b for b in phys if b is not box and b["kind"] == "rigid"]
        if any(_overlaps(b, box["cx"], start_z, start_z + 0.2) for b in others):
            continue
        end, face, collided = _face_probe(env, job, box)
        probed += 1
        if box["kind"] == "rigid":
            assert end == pytest.approx(face - C.AGENT_RADIUS, abs=0.01), (cond, box)
            assert collided
        else:  # the curtain: touched, and the agent moves into it
            assert collided and end > face - C.AGENT_RADIUS + 0.02, (cond, box)
    phys_keys = {json.dumps(b, sort_keys=True) for b in phys}
    for box in job["map_boxes"]:
        if json.dumps(box, sort_keys=True) in phys_keys or box["kind"] == "deformable":
            continue
        start_z = box["cz"] - box["size_z"] / 2 - C.AGENT_RADIUS - 0.1
        if any(_overlaps(b, box["cx"], start_z, start_z + 0.2) for b in phys if b["kind"] != "dynamic"):
            continue
        end, face, collided = _face_probe(env, job, box)
        map_probed += 1
        assert end == pytest.approx(face - C.AGENT_RADIUS + 0.1, abs=2e-3) and not collided, (cond, box)
    assert probed >= 1
    if job["geometry"] == "phantom_static_obstacle":
        assert map_probed == 1  # the phantom obstacle is in the map and nowhere in the physics


def test_dynamic_obstacle_is_physical_and_unmapped(env):
    job = make_job(9, "surprise_dynamic_obstacle")
    kinds = [b["kind"] for b in job["physical_boxes"]]
    assert "dynamic" in kinds and all(b["kind"] != "dynamic" for b in job["map_boxes"])
    env.reset(seed=0, options={"job": job})
    xs = []
    for _ in range(5):
        xs.append(env.dynamic_positions[0][0])
        env.step(np.zeros(2))
    dyn = job["physical_boxes"][kinds.index("dynamic")]
    assert xs == pytest.approx([dyn["cx"] + C.dynamic_obstacle_x(b) for b in range(5)], abs=1e-5)


@pytest.mark.parametrize("cond", FAMILIES)
def test_same_job_seed_actions_give_identical_bytes(env, cond):
    job = make_job(3, cond)
    a = rollout_digest(env, job, 4, ACTIONS[:3])
    b = rollout_digest(env, job, 4, ACTIONS[:3])
    assert a == b


def test_noise_depends_on_the_episode_seed(env):
    job = make_job(3, "gaussian")
    assert rollout_digest(env, job, 1, ACTIONS[:1]) != rollout_digest(env, job, 2, ACTIONS[:1])


def test_identical_bytes_in_a_second_process(env, child):
    here = rollout_digest(env, make_job(*DET_JOB), 7, ACTIONS)
    out, err = child.communicate(timeout=300)
    assert child.returncode == 0, err[-2000:]
    assert out.strip().splitlines()[-1] == here


def test_show_writes_a_sheet_and_rejects_mistakes(env, tmp_path):
    from typer.testing import CliRunner

    from goinav_cli import app

    runner = CliRunner()
    out = tmp_path / "sheet.png"
    res = runner.invoke(
        app, ["sim", "show", "--layout", "3", "--condition", "shuffled_map_barrier+occlusion", "-o", str(out)]
    )
    assert res.exit_code == 0, res.output
    from PIL import Image

    with Image.open(out) as im:
        assert im.format == "PNG" and im.size[0] > 800
    for bad in (["--condition", "nonsense"], ["--layout", "-1"], ["-o", str(tmp_path / "x.jpg")]):
        args = ["sim", "show", "-o", str(tmp_path / "y.png"), *bad]
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and "Traceback" not in res.output, bad


@pytest.mark.slow
def test_every_render_preset_renders_deterministically():
    """Each RenderConfig preset gives a valid observation, the same bytes twice, and its own look."""
    from goinav_sim.env import GoinavEnv

    job = make_job(3, "deformable")
    images = {}
    for preset in ("cheapest", "default", "minimal", "quality"):
        e = GoinavEnv(render_config=preset)
        first = rollout_digest(e, job, 0, ACTIONS[:2])
        assert rollout_digest(e, job, 0, ACTIONS[:2]) == first
        obs, _ = e.reset(seed=0, options={"job": job})
        assert e.observation_space.contains(obs)
        images[preset] = obs["rgb"].astype(int)
        e.close()
    assert np.abs(images["cheapest"] - images["default"]).mean() > 1.0
    assert np.abs(images["quality"] - images["default"]).mean() > 1.0
    assert np.abs(images["minimal"] - images["default"]).mean() > 1.0
