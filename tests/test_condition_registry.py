"""The condition registry (goinav_sim.registry): today's orderings, and a geometry and a noise added
ONLY through the registry (one temporary module, nothing else edited) working end to end: the
condition vocabulary, job validation, a short GoinavEnv episode, the recipe parser, the suite builder
and the scorer. The toy entries are removed again afterwards, so other tests see the built-ins only.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import sys
import textwrap

import numpy as np
import pytest

from goinav_sim import condition as C
from goinav_sim import registry

TOY_MODULE = "goinav_toy_condition_entries"
TOY_SOURCE = textwrap.dedent(
    '''
    """A toy geometry (a pillar left of the barrier, absent from the map) and a toy noise (dimming)."""

    from goinav_sim.inconsistencies.base import Box, SceneVariant, register
    from goinav_sim.noises.base import CorruptionParams, Noise
    from goinav_sim.noises.base import register as register_noise


    @register
    class ToyPillar(SceneVariant):
        name = "toy_pillar"
        axis = "geometry"
        family = "toy_pillar"

        def physical(self, layout, boxes):
            return [*boxes, Box("rigid", layout.barrier_x - 1.6, -0.6, 0.3, 0.3, 1.0)]


    @register_noise
    class ToyDim(Noise):
        name = "toy_dim"
        stream = 99

        def sample(self, rng, layout_id):
            return CorruptionParams(kind=self.name, strength=float(rng.uniform(0.2, 0.4)))

        def check(self, params):
            if not 0.0 <= params.strength < 1.0:
                raise ValueError("toy_dim strength must lie in [0, 1)")

        def corrupt(self, img, params, frame_index):
            img *= 1.0 - params.strength
            return img
    '''
)

BUILTIN_GEOMETRIES = (
    "shuffled_physical_barrier",
    "shuffled_map_barrier",
    "surprise_static_obstacle",
    "phantom_static_obstacle",
    "surprise_dynamic_obstacle",
)
BUILTIN_NOISES = ("gaussian", "occlusion", "distortion")
BUILTIN_ALIGNED = ("canonical", "matched_shuffled_barrier", "matched_static_obstacle")


@contextlib.contextmanager
def toy_entries(tmp_path):
    """Import the toy module from a temporary folder (which registers its entries); undo on exit."""
    (tmp_path / f"{TOY_MODULE}.py").write_text(TOY_SOURCE)
    sys.path.insert(0, str(tmp_path))
    try:
        yield importlib.import_module(TOY_MODULE)
    finally:
        for name in ("toy_pillar", "toy_dim"):
            with contextlib.suppress(KeyError):
                registry.unregister(name)
        sys.modules.pop(TOY_MODULE, None)
        sys.path.remove(str(tmp_path))


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    with toy_entries(tmp_path_factory.mktemp("toy")) as module:
        yield module


def test_builtin_orderings_are_the_papers():
    assert C.aligned_variants() == BUILTIN_ALIGNED
    assert C.geometries() == BUILTIN_GEOMETRIES
    assert C.noises() == BUILTIN_NOISES
    assert [n.stream for n in registry.noise_entries()] == [0, 1, 2]  # they seed the parameter draws
    assert registry.source_families() == (
        "aligned",
        "shuffled_barrier",
        "static_obstacle",
        "dynamic_obstacle",
    )
    conds = C.all_conditions()
    assert len(C.inconsistent_conditions()) == 47 and len(conds) == 50
    assert [c.name for c in conds[:5]] == [
        "aligned-canonical",
        "aligned-matched_shuffled_barrier",
        "aligned-matched_static_obstacle",
        "deformable",
        "distortion",
    ]


def test_every_entry_module_is_a_task_card():
    for entry in (*registry.scene_variants(), *registry.noise_entries()):
        doc = sys.modules[type(entry).__module__].__doc__
        assert "Task card" in doc, entry.name
        assert len(doc.strip().splitlines()) <= 18, entry.name  # a card, not an essay


def test_registration_refuses_clashes():
    from goinav_sim.inconsistencies.base import SceneVariant, register
    from goinav_sim.noises.base import Noise
    from goinav_sim.noises.base import register as register_noise

    with pytest.raises(ValueError, match="already registered"):
        register_noise(type("Dup", (Noise,), {"name": "gaussian", "stream": 50}))
    with pytest.raises(ValueError, match="stream 1 is taken"):
        register_noise(type("Clash", (Noise,), {"name": "blur_x", "stream": 1}))
    with pytest.raises(ValueError, match="set its family"):
        register(
            type(
                "Moves",
                (SceneVariant,),
                {"name": "moves", "axis": "geometry", "physical": lambda self, layout, boxes: boxes},
            )
        )
    with pytest.raises(ValueError, match="'\\+'"):
        register(type("Bad", (SceneVariant,), {"name": "a+b", "axis": "geometry"}))
    assert "moves" not in C.geometries() and "blur_x" not in C.noises()


def test_toy_entries_are_gone_after_removal(tmp_path):
    # Runs before the module-scoped ``toy`` fixture first registers them (tests run in file order).
    with toy_entries(tmp_path):
        assert "toy_pillar" in C.geometries()
    assert C.geometries() == BUILTIN_GEOMETRIES and C.noises() == BUILTIN_NOISES
    with pytest.raises(ValueError):
        C.Condition.parse("toy_pillar")


def test_toy_entries_join_every_vocabulary(toy):
    assert C.geometries() == (*BUILTIN_GEOMETRIES, "toy_pillar")  # after the built-ins: default order
    assert C.noises() == (*BUILTIN_NOISES, "toy_dim")
    cond = C.Condition.parse("toy_pillar+deformable+toy_dim")
    assert (cond.geometry, cond.deformable, cond.noise) == ("toy_pillar", True, "toy_dim")
    assert cond.name == "toy_pillar+deformable+toy_dim"
    names = [c.name for c in C.inconsistent_conditions()]
    assert len(names) == 7 * 2 * 5 - 1 and "toy_dim" in names and "toy_pillar+deformable" in names
    from eval import score as sc

    assert sc.condition_order() == [c.name for c in C.all_conditions()]
    from goinav_data.recipe import geometry_kinds, physical_kind

    assert geometry_kinds()[-1] == "toy_pillar"
    assert physical_kind(cond) == ("toy_pillar", True)


def test_toy_job_validates_and_simulates(toy):
    from goinav_sim.corruptions import apply_corruption, sample_corruption
    from goinav_sim.env import GoinavEnv
    from goinav_sim.jobs import check_job_feasible, make_job, validate_job

    job = make_job(3, "toy_pillar+toy_dim")
    assert validate_job(json.loads(json.dumps(job))) == job
    check_job_feasible(job)
    assert len(job["physical_boxes"]) == 2 and len(job["map_boxes"]) == 1  # the map misses the pillar
    clean_job = make_job(3, "toy_pillar")
    env = GoinavEnv()
    try:
        clean, _ = env.reset(seed=5, options={"job": clean_job})
        assert len(env.sim.rigid_entities) == 2  # the barrier and the toy pillar were built
        obs, info = env.reset(seed=5, options={"job": job})
        params = sample_corruption("toy_dim", 5, 3)
        assert params.kind == "toy_dim" and 0.2 <= params.strength <= 0.4
        assert np.array_equal(obs["rgb"], apply_corruption(clean["rgb"], params, 0))
        assert obs["rgb"].mean() < clean["rgb"].mean()
        positions = [info["position"]]
        for _ in range(3):
            obs, _, _, _, info = env.step(np.array([0.0, 0.3]))
            positions.append(info["position"])
    finally:
        env.close()
    assert np.hypot(*np.subtract(positions[-1], positions[0])) > 0.1  # it moved


def _toy_recipe():
    from data_factories import tiny_recipe_dict

    d = tiny_recipe_dict()
    d["source"].append(
        {
            "geometry": "toy_pillar",
            "deformable": False,
            "job": "toy_pillar",
            "splits": ["train"],
            "policies": ["shortest"],
        }
    )
    d["suite"]["conditions"] = ["toy_dim", "toy_pillar+toy_dim", "shuffled_map_barrier"]
    return d


def test_recipe_parser_and_suite_accept_toy_conditions(toy):
    from goinav_data.episodes import episode_specs
    from goinav_data.recipe import RecipeError, parse_recipe
    from goinav_data.suite import build_suite

    recipe = parse_recipe(_toy_recipe())
    assert recipe.source("toy_pillar-rigid").condition.geometry == "toy_pillar"
    assert [c.name for c in recipe.suite.inconsistent()] == [
        "shuffled_map_barrier",
        "toy_dim",
        "toy_pillar+toy_dim",
    ]
    assert "toy_pillar-rigid" in {e.family for e in episode_specs(recipe)}
    suite = build_suite(recipe)
    assert {"toy_dim", "toy_pillar+toy_dim"} <= set(suite["condition"].to_list())
    bad = _toy_recipe()
    bad["source"][-1]["job"] = "aligned-canonical"
    with pytest.raises(RecipeError, match="not a toy_pillar-rigid physical scene"):
        parse_recipe(bad)


def test_scorer_scores_a_simulated_toy_rollout(toy, tmp_path):
    from score_factories import make_run

    from eval import score as sc
    from goinav_data.recipe import parse_recipe
    from goinav_data.suite import write_suite
    from goinav_sim.env import GoinavEnv

    recipe = parse_recipe(_toy_recipe())
    suite_df = write_suite(recipe, tmp_path / "suite.parquet")
    toy_job = suite_df.filter(suite_df["condition"] == "toy_pillar+toy_dim").row(0, named=True)
    from goinav_sim.jobs import make_job

    job = make_job(toy_job["layout_id"], "toy_pillar+toy_dim")
    env = GoinavEnv()
    try:
        _, info = env.reset(seed=42, options={"job": job})
        positions = [info["position"]]
        for _ in range(4):
            _, _, _, _, info = env.step(np.array([0.0, 0.3]))
            positions.append(info["position"])
    finally:
        env.close()
    make_run(
        tmp_path / "res" / "toy",
        "toy",
        tmp_path / "suite.parquet",
        [(job["job_id"], 42, positions, False)],
        [42],
    )
    report = sc.score_directory(tmp_path / "res", partial=True)
    (run,) = report.runs
    assert "toy_pillar+toy_dim" in run.conditions
    row = run.per_rollout.filter(run.per_rollout["job_id"] == job["job_id"]).row(0, named=True)
    assert 0.0 < row["softspl"] <= 1.0 and not row["success"]
