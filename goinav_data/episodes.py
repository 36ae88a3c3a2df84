"""The work list of a recipe: physical episodes, the views derived from them, and the condition mixes.

Paper A.1.5: eight physical source families are simulated; "the trajectories are reused for
corresponding noised and geometry prior altered conditions, as the physical environment and thus optimal
trajectories remain the same", and "all derived versions retain the same split assignment". So:

- :func:`episode_specs`: one :class:`EpisodeSpec` per (source, layout, policy slot), the unit of work of
  ``goinav generate``. Ids, file paths and seeds are pure functions of the recipe.
- :func:`view_specs`: a view = a physical episode + a map variant + a noise (+ its corruption seed).
  Every inconsistent condition gets a view of every episode whose physical scene it shares; the aligned
  conditions get the matched aligned pretraining set (:func:`aligned_set`, 450 views in goinav-v1).
- :func:`mix_rows`: the named mixes of A.2.4 (``aligned``, ``variational-90-10``).

Nothing here simulates; everything is deterministic and sorted.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from goinav_data.recipe import Recipe, SourceSpec, family_name, map_variant, physical_kind
from goinav_sim.condition import Condition, aligned_variants, all_conditions

# The kind of behaviour a policy name realises (A.1.5's five behaviours, the probe's three approaches).
POLICY_KIND = {
    "shortest": "detour",
    "alternate": "detour",
    "shortest_noisy": "noisy_detour",
    "alternate_noisy": "noisy_detour",
    "probe": "probe",
    "probe_left": "probe",
    "probe_right": "probe",
}


def aligned_family(variant: str) -> str:
    """Source family of an aligned variant's physical scene (A.1.5 matched aligned pretraining set),
    e.g. ``matched_shuffled_barrier`` -> ``shuffled_barrier-rigid``."""
    return family_name(*physical_kind(Condition(aligned_variant=variant)))


def derive_seed(base: int, kind: str, ident: str) -> int:
    """A 31-bit seed from the recipe seed and an id (stable across Python versions and processes)."""
    h = hashlib.sha256(f"goinav:{base}:{kind}:{ident}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class EpisodeSpec:
    """One physical episode to simulate: the unit of work of ``goinav generate``."""

    episode_id: str
    family: str
    layout_id: int
    split: str
    slot: int
    policy: str
    job_condition: str  # the physical job simulated (noise-free)
    seed: int
    max_blocks: int
    map_variants: tuple[str, ...]  # local-prior topics stored, the base (the job's own map) first
    scene_version: int = 1  # the recipe's look of the room (goinav_sim.scene.SCENE_VERSIONS)

    @property
    def file(self) -> str:
        """Path of the episode file relative to the dataset root."""
        return f"episodes/{self.family}/{self.episode_id}.mcap"

    @property
    def base_variant(self) -> str:
        return self.map_variants[0]


@dataclass(frozen=True)
class ViewSpec:
    """A training sample (issue 3): a physical episode seen under a condition."""

    view_id: str
    episode_id: str
    condition: str
    map_variant: str
    corruption_seed: int
    layout_id: int
    split: str
    family: str
    policy: str
    aligned_set: bool


def family_conditions(family: str) -> list[Condition]:
    """Every benchmark condition whose physical scene is this family's (aligned ones included)."""
    return [c for c in all_conditions() if _family_of(c) == family]


def _family_of(c: Condition) -> str:
    kind, deformable = physical_kind(c)
    return f"{kind}-{'deformable' if deformable else 'rigid'}"


def family_map_variants(source: SourceSpec) -> tuple[str, ...]:
    """The map variants a family's views need, its own job's map first, then sorted."""
    base = map_variant(source.condition)
    others = sorted({map_variant(c) for c in family_conditions(source.family)} - {base})
    return (base, *others)


def episode_specs(recipe: Recipe) -> list[EpisodeSpec]:
    """The recipe's physical episodes in a fixed order (source order, layout, slot)."""
    out: list[EpisodeSpec] = []
    for src in recipe.sources:
        variants = family_map_variants(src)
        layouts = [lay for s in src.splits for lay in recipe.splits[s].layouts]
        for k, layout_id in enumerate(sorted(layouts)):
            used: set[str] = set()
            for j, slot in enumerate(src.policies):
                policy = slot[k % len(slot)]
                if policy in used:
                    raise ValueError(f"source {src.family}: policy {policy!r} twice on layout {layout_id}")
                used.add(policy)
                eid = f"{src.family}-L{layout_id:04d}-{policy}"
                out.append(
                    EpisodeSpec(
                        episode_id=eid,
                        family=src.family,
                        layout_id=layout_id,
                        split=recipe.split_of(layout_id),
                        slot=j,
                        policy=policy,
                        job_condition=src.job,
                        seed=derive_seed(recipe.seed, "episode", eid),
                        max_blocks=recipe.max_blocks_per_episode,
                        map_variants=variants,
                        scene_version=recipe.scene_version,
                    )
                )
    return out


def aligned_set(recipe: Recipe, episodes: list[EpisodeSpec]) -> list[tuple[EpisodeSpec, Condition]]:
    """The matched aligned pretraining set (A.1.5; decision in the recipe's ``[aligned_set]`` comment).

    For layout position k and slot j < slots_per_layout, the aligned variant is ``(k + j) % 3``; the
    episode is the canonical source's slot-j episode, or the matched source's episode of the same policy
    kind (detour, noisy detour, probe) on that layout.
    """
    by_family_layout: dict[tuple[str, int], list[EpisodeSpec]] = defaultdict(list)
    for e in episodes:
        by_family_layout[(e.family, e.layout_id)].append(e)
    canonical = aligned_family("canonical")
    variants = aligned_variants()
    layouts = sorted({e.layout_id for e in episodes if e.family == canonical})
    out = []
    for k, layout_id in enumerate(layouts):
        slots = sorted(by_family_layout[(canonical, layout_id)], key=lambda e: e.slot)
        for j, slot_ep in enumerate(slots[: recipe.aligned_set.slots_per_layout]):
            variant = variants[(k + j) % len(variants)]
            family = aligned_family(variant)
            if family == canonical:
                ep = slot_ep
            else:
                kind = POLICY_KIND[slot_ep.policy]
                matches = [e for e in by_family_layout[(family, layout_id)] if POLICY_KIND[e.policy] == kind]
                if not matches:
                    raise ValueError(f"aligned set: no {kind} episode of {family} on layout {layout_id}")
                ep = matches[0]
            out.append((ep, Condition(aligned_variant=variant)))
    return out


def view_specs(recipe: Recipe, episodes: list[EpisodeSpec]) -> list[ViewSpec]:
    """Every view of the dataset, sorted by view id."""
    views: list[ViewSpec] = []

    def add(ep: EpisodeSpec, cond: Condition, in_set: bool) -> None:
        vid = f"{ep.episode_id}:{cond.name}"
        views.append(
            ViewSpec(
                view_id=vid,
                episode_id=ep.episode_id,
                condition=cond.name,
                map_variant=map_variant(cond),
                corruption_seed=derive_seed(recipe.seed, "corruption", vid),
                layout_id=ep.layout_id,
                split=ep.split,
                family=ep.family,
                policy=ep.policy,
                aligned_set=in_set,
            )
        )

    for ep, cond in aligned_set(recipe, episodes):
        add(ep, cond, True)
    for ep in episodes:
        for cond in family_conditions(ep.family):
            if cond.group == "inconsistent":
                if map_variant(cond) not in ep.map_variants:
                    raise ValueError(f"{ep.episode_id}: map variant {map_variant(cond)} not stored")
                add(ep, cond, False)
    views.sort(key=lambda v: v.view_id)
    ids = [v.view_id for v in views]
    if len(set(ids)) != len(ids):
        raise ValueError("duplicate view ids")
    return views


def _round_robin(views: list[ViewSpec], n: int) -> list[ViewSpec]:
    """``n`` views taken with the controllers (policies) in turn, cycling within each policy."""
    by_policy: dict[str, list[ViewSpec]] = defaultdict(list)
    for v in sorted(views, key=lambda v: v.view_id):
        by_policy[v.policy].append(v)
    policies = sorted(by_policy)
    out = []
    for i in range(n):
        group = by_policy[policies[i % len(policies)]]
        out.append(group[(i // len(policies)) % len(group)])
    return out


def mix_rows(recipe: Recipe, views: list[ViewSpec]) -> list[dict]:
    """Rows of ``mixes.parquet``: (mix, split, position, view_id, condition, weight), per train/val split.

    - ``aligned`` (A.2.4 "sampled uniformly with repeats"): every aligned-set view of the split, with
      weight 1 / (3 n_c) so a weighted sampler draws each aligned condition a third of the time.
    - ``variational-90-10``: a fixed cycle of ``aligned_fraction`` aligned entries and the rest from the
      inconsistent conditions in the suite's proportions; controllers round-robin within each
      condition; then one seeded shuffle. Weights are 1 (the cycle is walked in order).
    """
    rows: list[dict] = []
    suite_counts: dict[str, int] = defaultdict(int)
    for c in recipe.suite.inconsistent():
        suite_counts[c.name] += recipe.suite.layouts_per_condition
    unit = min(suite_counts.values())
    for split_index, split in enumerate(("train", "val")):
        sv = [v for v in views if v.split == split]
        aligned = [v for v in sv if v.aligned_set]
        if not aligned:
            continue
        by_cond: dict[str, list[ViewSpec]] = defaultdict(list)
        for v in aligned:
            by_cond[v.condition].append(v)
        for pos, v in enumerate(sorted(aligned, key=lambda v: (v.condition, v.view_id))):
            w = 1.0 / (len(by_cond) * len(by_cond[v.condition]))
            rows.append(
                dict(
                    mix="aligned",
                    split=split,
                    position=pos,
                    view_id=v.view_id,
                    condition=v.condition,
                    weight=w,
                )
            )

        inc_by_cond: dict[str, list[ViewSpec]] = defaultdict(list)
        for v in sv:
            if not v.aligned_set:
                inc_by_cond[v.condition].append(v)
        inconsistent: list[ViewSpec] = []
        for name, count in suite_counts.items():
            if inc_by_cond.get(name):
                n = recipe.mix.inconsistent_per_condition * count // unit
                inconsistent += _round_robin(inc_by_cond[name], n)
        n_aligned = int(
            round(len(inconsistent) * recipe.mix.aligned_fraction / (1.0 - recipe.mix.aligned_fraction))
        )
        conds = sorted(by_cond)
        per_cond = {c: _round_robin(by_cond[c], -(-n_aligned // len(conds))) for c in conds}
        aligned_part = [per_cond[conds[i % len(conds)]][i // len(conds)] for i in range(n_aligned)]
        cycle = aligned_part + inconsistent
        order = np.random.default_rng([recipe.mix.shuffle_seed, split_index]).permutation(len(cycle))
        for pos, i in enumerate(order):
            v = cycle[int(i)]
            rows.append(
                dict(
                    mix="variational-90-10",
                    split=split,
                    position=pos,
                    view_id=v.view_id,
                    condition=v.condition,
                    weight=1.0,
                )
            )
    return rows
