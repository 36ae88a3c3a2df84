"""Recipes: the shipped TOML files parse, say what the paper says (A.1.5, A.1.6), and bad ones fail clearly."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from goinav_data.recipe import (
    RecipeError,
    load_recipe,
    map_variant,
    parse_recipe,
    physical_kind,
)
from goinav_sim.condition import Condition, all_conditions

ROOT = Path(__file__).resolve().parents[1]
V1 = ROOT / "datasets" / "goinav-v1.toml"
MINI = ROOT / "datasets" / "goinav-mini.toml"


def _raw(path: Path) -> dict:
    return tomllib.loads(path.read_text())


def test_v1_splits_are_the_papers():
    r = load_recipe(V1)
    assert [len(r.splits[s].layouts) for s in ("train", "val", "test")] == [80, 10, 30]
    layouts = [set(r.splits[s].layouts) for s in ("train", "val", "test")]
    assert not (layouts[0] & layouts[1] or layouts[0] & layouts[2] or layouts[1] & layouts[2])
    assert r.split_of(0) == "train" and r.split_of(85) == "val" and r.split_of(119) == "test"


def test_v1_has_the_eight_physical_families():
    r = load_recipe(V1)
    kinds = {(s.geometry, s.deformable) for s in r.sources}
    assert len(r.sources) == 8 and len(kinds) == 8
    aligned = r.source("aligned-rigid")
    assert len(aligned.policies) == 5  # five policies on 90 layouts: 450 episodes
    for s in r.sources:
        assert s.splits == ("train", "val")
        assert s.condition.noise is None
        assert physical_kind(s.condition) == (s.geometry, s.deformable)
        if s.family != "aligned-rigid":
            assert len(s.policies) == 3  # one detour, one noisy detour, one probe: 270 episodes
        if s.deformable:
            assert set(s.policies[2]) == {"probe", "probe_left", "probe_right"}


def test_every_condition_has_exactly_one_physical_family():
    r = load_recipe(V1)
    families = {(s.geometry, s.deformable) for s in r.sources}
    for c in all_conditions():
        assert physical_kind(c) in families, c.name
    assert physical_kind(Condition.parse("phantom_static_obstacle+deformable+gaussian")) == ("aligned", True)
    assert map_variant(Condition.parse("gaussian")) == "aligned-canonical"
    assert (
        map_variant(Condition.parse("shuffled_map_barrier+deformable+occlusion"))
        == "shuffled_map_barrier+deformable"
    )


def test_mini_keeps_the_structure():
    v1, mini = load_recipe(V1), load_recipe(MINI)
    assert [s.family for s in mini.sources] == [s.family for s in v1.sources]
    assert [s.policies for s in mini.sources] == [s.policies for s in v1.sources]
    assert [len(mini.splits[s].layouts) for s in ("train", "val", "test")] == [8, 2, 4]


def test_recipe_hash_is_stable_and_sensitive():
    a = load_recipe(V1)
    assert a.sha256() == load_recipe(V1).sha256()
    raw = _raw(V1)
    raw["seed"] += 1
    assert parse_recipe(raw).sha256() != a.sha256()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("seed"), "seed: missing"),
        (lambda d: d.update(seed="x"), "seed: expected int"),
        (lambda d: d.update(colour="red"), "colour: unknown key"),
        (lambda d: d.update(schema=99), "unsupported recipe schema"),
        (lambda d: d["splits"]["val"].update(start=70), "overlap"),
        (
            lambda d: d["source"][0].update(job="aligned-matched_static_obstacle"),
            "is not a aligned-rigid physical scene",
        ),
        (lambda d: d["source"][1].update(job="deformable+gaussian"), "carries no noise"),
        (lambda d: d["source"][0].update(policies=[]), "at least one slot"),
        (lambda d: d["suite"].update(conditions=["nonsense"]), "not one of the 47"),
        (lambda d: d["suite"].update(layouts_per_condition=31), "exceeds the 30 layouts"),
        (lambda d: d["format"].update(image_encoding="jpeg"), "image_encoding"),
        (lambda d: d["suite"].update(aligned_layouts_per_variant=-1), "must be >= 0"),
        (lambda d: d.update(name="../escape"), "name"),
    ],
)
def test_bad_recipes_fail_with_one_clear_line(edit, message):
    raw = _raw(V1)
    edit(raw)
    with pytest.raises(RecipeError) as e:
        parse_recipe(raw, origin="v1.toml")
    text = str(e.value)
    assert message in text and text.startswith("v1.toml: ") and "\n" not in text


def test_missing_and_invalid_files(tmp_path):
    with pytest.raises(RecipeError, match="no such recipe"):
        load_recipe(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = [")
    with pytest.raises(RecipeError, match="invalid TOML"):
        load_recipe(bad)


def test_views_reuse_only_identical_physical_scenes():
    """A view reuses a physical trajectory (A.1.5) only if its condition's physical job is the source's."""
    jobs = pytest.importorskip("goinav_sim.jobs")
    r = load_recipe(V1)
    base = {(s.geometry, s.deformable): s.job for s in r.sources}
    for layout_id in (0, 41, 85, 119):
        for c in all_conditions():
            mine = jobs.make_job(layout_id, c)
            src = jobs.make_job(layout_id, base[physical_kind(c)])
            for key in ("physical_boxes", "start_x", "start_z", "goal_x", "goal_z"):
                assert mine[key] == src[key], (layout_id, c.name, key)


@pytest.mark.parametrize("name", sorted(p.name for p in (ROOT / "datasets").glob("*.toml")))
def test_manifest_suite_reads_back_what_to_dict_wrote(name):
    """A root's manifest keeps its recipe as ``Recipe.to_dict`` (JSON), and ``manifest_suite`` reads the
    suite and splits back from that form (``goinav eval --jobs val-suite``): for every shipped recipe it
    gives what the file gave, so a change of ``to_dict``'s shape fails here, not in a user's run."""
    import json

    from goinav_data.recipe import manifest_suite

    recipe = load_recipe(ROOT / "datasets" / name)
    suite, splits = manifest_suite(json.loads(json.dumps(recipe.to_dict())), origin=name)
    assert suite == recipe.suite and splits == recipe.splits
