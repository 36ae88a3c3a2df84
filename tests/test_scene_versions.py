"""Scene versions (docs/scene.md): scene 1 stays goinav-v1's room byte for byte, scene 2's views tell
positions apart (the identifiability check, small), and the version travels from recipe to dataset."""

import hashlib
import json

import gymnasium as gym
import numpy as np
import pytest

from goinav_sim import textures as T
from tests.data_factories import tiny_dataset  # noqa: F401  (a session fixture)

# sha256 of the texture bytes. Scene 1's are the textures goinav-v1 was rendered with (the code before
# scene versions gave the same arrays); a change to any of these is a new scene version, not an edit.
GOLDEN_TEXTURES = {
    "brick": "4ecb2312014da209326cf473b02aa55ae0dc9ef48aa5a0b8053b8059b9b08ea9",
    "floor": "fd5e8e03d14aae85d424ea4feff93e9dfc9154268c3c6c8359903bb1829a92e6",
    "room_brick": "400d5c0ddceed37c4fd23bbe50f33503d63787ed900cfcb262fb0977a7c3778c",
    "room_floor": "4c1256af8d546fccfba1d85f7c93afd85fdc53fd28b46eaf135837bde72066c4",
    "wall_+z": "e4f98edf33a8dcec69557907335fed10a543e2d1cfd5ef08cf9aaefb3d33be00",
    "wall_+x": "b7affe3e3282de6eee3c3ac47273e61c242afd5a7d98be2e378c586aabe3d603",
    "wall_-x": "2be730f97e5056cad7634fa70e7c80247656127790cabb6bc05d84db55ae1304",
    "wall_-z": "5c555c2571cff26a5379b3a6422e0cfd087a7be9591ffa926e44c4571393f3e8",
}


def _texture(name: str) -> np.ndarray:
    makers = {
        "brick": T.brick_texture,
        "floor": T.floor_texture,
        "room_brick": T.room_brick_texture,
        "room_floor": T.room_floor_texture,
    }
    return makers[name]() if name in makers else T.wall_texture(name)


@pytest.mark.parametrize("name", sorted(GOLDEN_TEXTURES))
def test_textures_are_golden(name):
    tex = _texture(name)
    assert tex.dtype == np.uint8 and tex.ndim == 3 and tex.shape[2] == 4
    assert hashlib.sha256(tex.tobytes()).hexdigest() == GOLDEN_TEXTURES[name]


def _shift_diff(tex: np.ndarray, metres: float, extent: float, axis: int) -> float:
    k = int(round(metres / extent * tex.shape[axis]))
    a = tex[..., :3].astype(np.float64)
    return float(np.mean(np.abs(a - np.roll(a, k, axis=axis))))


def test_scene_1_floor_repeats_every_half_metre_and_scene_2_never_does():
    # scene 1: one 0.5 m tile repeated, so any 0.5 m shift of the floor is the same floor
    assert _shift_diff(T.floor_texture(), 0.5, T.TEXTURE_TILE_M, 0) == 0.0
    # scene 2: one texture over the whole floor; shifts by a tile, by 0.5 m or by 1 m change it a lot
    # (the mean |difference| of two unrelated tiles is about 25 levels; a 1-texel shift is the floor)
    floor = T.room_floor_texture()
    one_texel = _shift_diff(floor, T.ROOM_EXTENT_M / floor.shape[0], T.ROOM_EXTENT_M, 1)
    for metres in (T.FLOOR_TILE_M, 0.5, 1.0, 2.0):
        for axis in (0, 1):
            assert _shift_diff(floor, metres, T.ROOM_EXTENT_M, axis) > 3 * one_texel + 10
    # scene 2's bricks keep scene 1's colours and shade range but no 0.5 m period
    bricks = T.room_brick_texture()
    assert _shift_diff(bricks, 0.5, T.ROOM_EXTENT_M, 1) > 5
    # (mean colour within 5 %: scene 1's tile draws only 16 brick shades, scene 2 thousands)
    mean1 = T.brick_texture()[..., :3].reshape(-1, 3).mean(axis=0)
    mean2 = bricks[..., :3].reshape(-1, 3).mean(axis=0)
    assert np.all(np.abs(mean2 / mean1 - 1) < 0.05)


def test_every_wall_has_its_own_colour_and_landmarks():
    walls = [T.wall_texture(w.name) for w in T.WALL_STYLES]
    means = np.array([w[..., :3].reshape(-1, 3).mean(axis=0) for w in walls])
    for i in range(len(walls)):
        for j in range(i + 1, len(walls)):
            assert np.abs(means[i] - means[j]).max() > 5, (T.WALL_STYLES[i].name, T.WALL_STYLES[j].name)
    for style in T.WALL_STYLES:
        assert {lm.kind for lm in style.landmarks} >= {"door", "poster"}
    # the skirting is at the floor (row 0 is v = 0, the bottom of the wall)
    rows = walls[0][..., :3].astype(int).sum(axis=2).mean(axis=1)
    assert rows[:5].mean() < 0.6 * rows[-5:].mean()
    with pytest.raises(ValueError, match="unknown wall"):
        T.wall_texture("wall_up")


def test_scene_version_is_checked_and_registered():
    from goinav_sim.env import ENV_IDS, GoinavEnv

    with pytest.raises(ValueError, match="scene version must be one of"):
        GoinavEnv(scene_version=3)
    with pytest.raises(ValueError, match="scene version must be one of"):
        GoinavEnv(scene_version=True)
    assert GoinavEnv().scene_version == 2
    for version, env_id in ENV_IDS.items():
        if version == max(ENV_IDS):
            env = gym.make(env_id)
        else:  # Gymnasium points users of an older id to the newest
            with pytest.warns(DeprecationWarning, match="out of date"):
                env = gym.make(env_id)
        assert env.unwrapped.scene_version == version
        env.close()


def test_scene_1_and_2_differ_only_in_pixels():
    from goinav_sim.env import GoinavEnv
    from goinav_sim.jobs import make_job

    job = make_job(81, "surprise_static_obstacle+deformable")
    out = {}
    for version in (1, 2):
        env = GoinavEnv(scene_version=version)
        obs, info = env.reset(seed=3, options={"job": job})
        trace = [info["position"]]
        for a in ([0.0, 0.4], [0.3, 0.2], [-0.2, 0.3]):
            obs, _, _, _, info = env.step(np.array(a))
            trace.append(info["position"])
        out[version] = (obs, trace, env.curtain_angles)
        env.close()
    (o1, t1, c1), (o2, t2, c2) = out[1], out[2]
    assert t1 == t2 and np.array_equal(c1, c2) and np.array_equal(o1["prior"], o2["prior"])
    assert np.mean(np.abs(o1["rgb"].astype(int) - o2["rgb"].astype(int))) > 10


def test_identifiability_check_passes_in_scene_2_and_fails_in_scene_1():
    """A small version of ``goinav sim identify``: one validation layout, goal views on a 0.5 m grid
    (every pair is a far pair; in scene 1 they alias exactly) and the oracle's routes."""
    from goinav_sim.identifiability import check

    by_scene = {v: check(v, layouts=[81], spacing=0.5) for v in (1, 2)}
    for r in by_scene[2]:
        assert r.ok, r
        assert r.far_min_mse > r.near_median_mse
    goal_1 = next(r for r in by_scene[1] if r.views == "goal")
    assert not goal_1.ok and goal_1.far_min_mse < 1.0  # bit-identical views 0.5 m apart


def test_pairwise_mse_matches_the_direct_computation():
    from goinav_sim.identifiability import pairwise_mse

    rng = np.random.default_rng(0)
    x = rng.integers(0, 256, (6, 300), dtype=np.uint8)
    direct = np.mean((x[:, None, :].astype(float) - x[None, :, :].astype(float)) ** 2, axis=2)
    assert np.allclose(pairwise_mse(x), direct, atol=1e-8)


def test_recipe_scene_key():
    from goinav_data.recipe import RecipeError, load_recipe, parse_recipe
    from goinav_data.suite import build_suite
    from tests.data_factories import tiny_recipe_dict

    d = tiny_recipe_dict()
    d.pop("scene", None)
    assert parse_recipe(d).scene_version == 1  # recipes made before scene versions are scene 1
    with pytest.raises(RecipeError, match="scene: must be one of"):
        parse_recipe({**d, "scene": 3})
    v1, v2 = load_recipe("datasets/goinav-v1.toml"), load_recipe("datasets/goinav-v2.toml")
    assert (v1.scene_version, v2.scene_version) == (1, 2)
    assert build_suite(v1).equals(build_suite(v2))  # same jobs: only the pixels differ
    m1, m2 = load_recipe("datasets/goinav-mini.toml"), load_recipe("datasets/goinav-mini-v2.toml")
    assert (m1.scene_version, m2.scene_version) == (1, 2) and build_suite(m1).equals(build_suite(m2))


def test_scene_version_travels_into_the_dataset(tiny_dataset, tmp_path):  # noqa: F811
    import shutil

    from goinav_data.manifest import MANIFEST, scene_version_of
    from goinav_data.mcap_io import scan_episode
    from goinav_data.validate import validate

    manifest = json.loads((tiny_dataset / MANIFEST).read_text())
    assert scene_version_of(manifest) == 2
    ep = next((tiny_dataset / "episodes").rglob("*.mcap"))
    assert scan_episode(ep.read_bytes(), str(ep)).meta["scene_version"] == 2
    assert "scene version 2" in (tiny_dataset / "README.md").read_text()
    # a manifest that disagrees with its episodes is refused, one line per episode
    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root)
    (root / MANIFEST).write_text(json.dumps({**manifest, "scene_version": 1}))
    problems = validate(root)
    assert problems and all("rendered in scene 2" in p for p in problems)
    (root / MANIFEST).write_text(json.dumps({**manifest, "scene_version": 7}))
    assert any("scene_version 7 is not a known scene version" in p for p in validate(root))
    with pytest.raises(ValueError):
        scene_version_of({"scene_version": "2"})
    assert scene_version_of({}) == 1  # goinav-v1 datasets carry no scene_version
