"""Dataset recipes: the TOML files under ``datasets/`` as typed, validated dataclasses.

A recipe says everything a dataset is made of (paper A.1.5 training data, A.1.6 evaluation composition,
A.2.4 sampling): which layouts form each split, which physical source families are simulated with which
behaviour policies, which prior-altered and noised views are derived from them, the evaluation suite and
the named condition mixes. Generation is a pure function of the recipe (and the simulator's version), so
the recipe is copied verbatim into every dataset's manifest.

``load_recipe(path)`` parses with :mod:`tomllib`, rejects unknown keys and wrong types with one clear line
(:class:`RecipeError`, a ``ValueError``) naming the file and the key.
"""

from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from goinav_sim import registry
from goinav_sim.condition import Condition, aligned_variants, inconsistent_conditions
from goinav_sim.scene import SCENE_VERSIONS

RECIPE_SCHEMA = 1
"""Version of the recipe file layout itself (the ``schema`` key)."""

SPLITS = ("train", "val", "test")
IMAGE_ENCODINGS = ("png", "raw")
CHUNK_COMPRESSIONS = ("none", "lz4", "zstd")


def geometry_kinds() -> tuple[str, ...]:
    """The physical source families a source's ``geometry`` may name, from the condition registry:
    ``aligned``, ``shuffled_barrier``, ``static_obstacle``, ``dynamic_obstacle`` for the built-ins."""
    return registry.source_families()


class RecipeError(ValueError):
    """A recipe that cannot be used; the message is one line naming the file and the key."""


def physical_kind(condition: Condition) -> tuple[str, bool]:
    """The physical source family a condition's physical scene belongs to: (geometry kind, deformable).

    Conditions that alter only the map (shuffled map barrier, phantom obstacle) or only the pixels
    (noise) share the physical scene of the aligned source (A.1.5 "trajectories are reused"); the
    matched aligned variants share the physical scene of the shuffled-barrier and static-obstacle sources.
    The family is the scene variant's (:meth:`~goinav_sim.inconsistencies.base.SceneVariant.physical_family`).
    """
    if condition.aligned_variant is not None:
        return registry.scene_variant(condition.aligned_variant).physical_family(), False
    if condition.geometry is None:
        return registry.ALIGNED_FAMILY, condition.deformable
    return registry.scene_variant(condition.geometry).physical_family(), condition.deformable


def family_name(kind: str, deformable: bool) -> str:
    """Stable family id, e.g. ``aligned-rigid``, ``static_obstacle-deformable``."""
    return f"{kind}-{'deformable' if deformable else 'rigid'}"


def map_variant(condition: Condition) -> str:
    """Name of the prior a condition sees: its name without the noise factor (noise changes pixels only)."""
    if condition.aligned_variant is not None:
        return condition.name
    if condition.geometry is None and not condition.deformable:
        return "aligned-canonical"
    return Condition(geometry=condition.geometry, deformable=condition.deformable).name


@dataclass(frozen=True)
class SplitSpec:
    """A split is a half-open range of layout ids [start, stop)."""

    name: str
    start: int
    stop: int

    @property
    def layouts(self) -> range:
        return range(self.start, self.stop)


@dataclass(frozen=True)
class SourceSpec:
    """One physical source family: a physical job simulated with behaviour policies on every layout.

    ``policies`` is a tuple of slots; each slot is a rotation of policy names and layout number k (its
    position within the source's layouts) runs ``slot[k % len(slot)]``, one episode per slot.
    """

    family: str
    geometry: str
    deformable: bool
    job: str
    splits: tuple[str, ...]
    policies: tuple[tuple[str, ...], ...]

    @property
    def condition(self) -> Condition:
        return Condition.parse(self.job)


@dataclass(frozen=True)
class AlignedSetSpec:
    """The matched aligned pretraining set (A.1.5): ``slots_per_layout`` views per train/val layout.

    Slot j of layout position k uses aligned variant ``(k + j) % 3`` and the episode of that variant's
    source whose policy corresponds to slot j (see ``goinav_data.episodes.aligned_set``).
    """

    slots_per_layout: int = 5


@dataclass(frozen=True)
class SuiteSpec:
    """The evaluation suite (A.1.6) over the layouts of ``split``."""

    split: str = "test"
    aligned_layouts_per_variant: int = 10
    layouts_per_condition: int = 4
    conditions: tuple[str, ...] = ()  # empty: all 47 inconsistent conditions
    max_blocks: int = 60
    success_radius: float = 0.35

    def inconsistent(self) -> list[Condition]:
        if not self.conditions:
            return inconsistent_conditions()
        order = {c.name: i for i, c in enumerate(inconsistent_conditions())}
        return sorted((Condition.parse(n) for n in self.conditions), key=lambda c: order[c.name])


@dataclass(frozen=True)
class MixSpec:
    """The variational fine-tuning cycle (A.2.4)."""

    aligned_fraction: float = 0.9
    inconsistent_per_condition: int = 10  # cycle entries per inconsistent condition
    shuffle_seed: int = 0


@dataclass(frozen=True)
class FormatSpec:
    """How episodes are stored (docs/facts.md: image chunks uncompressed or small keep clip reads fast)."""

    image_encoding: str = "raw"
    png_compress_level: int = 1
    chunk_size: int = 262144
    chunk_compression: str = "none"


@dataclass(frozen=True)
class Recipe:
    """A whole dataset description. ``raw`` keeps the parsed TOML for the manifest."""

    name: str
    description: str
    license: str
    seed: int
    max_blocks_per_episode: int
    splits: dict[str, SplitSpec]
    sources: tuple[SourceSpec, ...]
    aligned_set: AlignedSetSpec
    suite: SuiteSpec
    mix: MixSpec
    format: FormatSpec
    scene_version: int = 1
    """The look of the room its episodes are rendered in (``goinav_sim.scene.SCENE_VERSIONS``; the
    ``scene`` key, 1 when absent so goinav-v1's recipes keep their meaning; docs/scene.md)."""
    raw: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    def split_of(self, layout_id: int) -> str:
        for s in self.splits.values():
            if s.start <= layout_id < s.stop:
                return s.name
        raise KeyError(f"layout {layout_id} is in no split of recipe {self.name!r}")

    def to_dict(self) -> dict[str, Any]:
        """Canonical plain-data form (what the manifest stores)."""
        d = asdict(self)
        d.pop("raw")
        return json.loads(json.dumps(d))

    def sha256(self) -> str:
        return recipe_dict_sha256(self.to_dict())

    def source(self, family: str) -> SourceSpec:
        for s in self.sources:
            if s.family == family:
                return s
        raise KeyError(family)


# ----------------------------------------------------------------------------------------------- parsing


class _Reader:
    """Typed access to a TOML table with errors that name the file and the dotted key."""

    def __init__(self, origin: str, table: dict[str, Any], prefix: str = "") -> None:
        self.origin, self.table, self.prefix = origin, table, prefix
        self.used: set[str] = set()

    def fail(self, key: str, msg: str) -> RecipeError:
        return RecipeError(f"{self.origin}: {self.prefix}{key}: {msg}")

    def get(self, key: str, typ: type | tuple[type, ...], default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        value = self.table[key]
        ok = isinstance(value, typ) and not (isinstance(value, bool) and typ in (int, float, (int, float)))
        if not ok:
            name = typ.__name__ if isinstance(typ, type) else "/".join(t.__name__ for t in typ)
            raise self.fail(key, f"expected {name}, got {type(value).__name__} {value!r}")
        return value

    def sub(self, key: str, default_empty: bool = True) -> _Reader:
        table = self.get(key, dict, {} if default_empty else ...)
        return _Reader(self.origin, table, f"{self.prefix}{key}.")

    def done(self) -> None:
        extra = sorted(set(self.table) - self.used)
        if extra:
            raise self.fail(extra[0], "unknown key")


def _str_list(r: _Reader, key: str, default: Any = ...) -> tuple[str, ...]:
    value = r.get(key, list, default)
    if not all(isinstance(v, str) for v in value):
        raise r.fail(key, "expected a list of strings")
    return tuple(value)


def _positive(r: _Reader, key: str, value: int) -> int:
    if value < 1:
        raise r.fail(key, f"must be >= 1, got {value}")
    return value


def _parse_splits(r: _Reader) -> dict[str, SplitSpec]:
    sr = r.sub("splits", default_empty=False)
    splits: dict[str, SplitSpec] = {}
    for s in SPLITS:
        t = sr.sub(s, default_empty=False)
        start, stop = t.get("start", int), t.get("stop", int)
        t.done()
        if not 0 <= start < stop:
            raise sr.fail(s, f"needs 0 <= start < stop, got [{start}, {stop})")
        splits[s] = SplitSpec(s, start, stop)
    sr.done()
    spans = sorted((s.start, s.stop, s.name) for s in splits.values())
    for (_, a_stop, a), (b_start, _, b) in zip(spans, spans[1:], strict=False):
        if b_start < a_stop:
            raise sr.fail(b, f"layouts overlap split {a!r} (splits are by layout, A.1.5)")
    return splits


def _parse_policies(t: _Reader) -> tuple[tuple[str, ...], ...]:
    slots = t.get("policies", list)
    if not slots:
        raise t.fail("policies", "needs at least one slot")
    policies = []
    for j, slot in enumerate(slots):
        slot = [slot] if isinstance(slot, str) else slot
        if not isinstance(slot, list) or not slot or not all(isinstance(p, str) and p for p in slot):
            raise t.fail(f"policies[{j}]", "expected a policy name or a non-empty list of names")
        policies.append(tuple(slot))
    return tuple(policies)


def _parse_source(t: _Reader) -> SourceSpec:
    geometry = t.get("geometry", str)
    kinds = geometry_kinds()
    if geometry not in kinds:
        raise t.fail("geometry", f"must be one of {kinds}, got {geometry!r}")
    deformable = t.get("deformable", bool)
    family = t.get("family", str, family_name(geometry, deformable))
    if family != family_name(geometry, deformable):
        raise t.fail("family", f"must be {family_name(geometry, deformable)!r} for this geometry")
    job = t.get("job", str)
    try:
        cond = Condition.parse(job)
    except ValueError as e:
        raise t.fail("job", str(e)) from None
    if cond.noise is not None:
        raise t.fail("job", "a physical job carries no noise (corruptions are applied at load time)")
    if physical_kind(cond) != (geometry, deformable):
        raise t.fail("job", f"{job!r} is not a {family} physical scene")
    src_splits = _str_list(t, "splits", ("train", "val"))
    for s in src_splits:
        if s not in SPLITS:
            raise t.fail("splits", f"unknown split {s!r}")
    policies = _parse_policies(t)
    t.done()
    return SourceSpec(family, geometry, deformable, job, src_splits, policies)


def _parse_sources(r: _Reader) -> tuple[SourceSpec, ...]:
    sources: list[SourceSpec] = []
    for i, table in enumerate(r.get("source", list, [])):
        if not isinstance(table, dict):
            raise r.fail(f"source[{i}]", "expected a table")
        t = _Reader(r.origin, table, f"source[{i}].")
        source = _parse_source(t)
        if any(s.family == source.family for s in sources):
            raise t.fail("family", f"duplicate source family {source.family!r}")
        sources.append(source)
    return tuple(sources)


def _parse_suite(r: _Reader, splits: dict[str, SplitSpec]) -> SuiteSpec:
    su = r.sub("suite")
    suite_split = su.get("split", str, "test")
    if suite_split not in SPLITS:
        raise su.fail("split", f"unknown split {suite_split!r}")
    names = _str_list(su, "conditions", ())
    known = {c.name for c in inconsistent_conditions()}
    for n in names:
        if n not in known:
            raise su.fail("conditions", f"{n!r} is not one of the {len(known)} inconsistent conditions")
    if len(set(names)) != len(names):
        raise su.fail("conditions", "lists a condition twice")
    suite = SuiteSpec(
        split=suite_split,
        aligned_layouts_per_variant=su.get("aligned_layouts_per_variant", int, 10),
        layouts_per_condition=_positive(su, "layouts_per_condition", su.get("layouts_per_condition", int, 4)),
        conditions=names,
        max_blocks=_positive(su, "max_blocks", su.get("max_blocks", int, 60)),
        success_radius=float(su.get("success_radius", (int, float), 0.35)),
    )
    su.done()
    if suite.aligned_layouts_per_variant < 0:
        raise su.fail("aligned_layouts_per_variant", "must be >= 0")
    n_suite_layouts = len(splits[suite.split].layouts)
    if suite.layouts_per_condition > n_suite_layouts:
        raise su.fail(
            "layouts_per_condition", f"exceeds the {n_suite_layouts} layouts of split {suite.split!r}"
        )
    n_aligned = len(aligned_variants())
    if suite.aligned_layouts_per_variant * n_aligned > n_suite_layouts:
        raise su.fail(
            "aligned_layouts_per_variant",
            f"{n_aligned} x it exceeds the {n_suite_layouts} layouts of {suite.split!r}",
        )
    return suite


def _parse_mix(r: _Reader) -> MixSpec:
    mr = r.sub("mix")
    mix = MixSpec(
        aligned_fraction=float(mr.get("aligned_fraction", (int, float), 0.9)),
        inconsistent_per_condition=_positive(
            mr, "inconsistent_per_condition", mr.get("inconsistent_per_condition", int, 10)
        ),
        shuffle_seed=mr.get("shuffle_seed", int, 0),
    )
    mr.done()
    if not 0.0 < mix.aligned_fraction < 1.0:
        raise mr.fail("aligned_fraction", "must be strictly between 0 and 1")
    return mix


def _parse_format(r: _Reader) -> FormatSpec:
    fr = r.sub("format")
    fmt = FormatSpec(
        image_encoding=fr.get("image_encoding", str, "raw"),
        png_compress_level=fr.get("png_compress_level", int, 1),
        chunk_size=_positive(fr, "chunk_size", fr.get("chunk_size", int, 262144)),
        chunk_compression=fr.get("chunk_compression", str, "none"),
    )
    fr.done()
    if fmt.image_encoding not in IMAGE_ENCODINGS:
        raise fr.fail("image_encoding", f"must be one of {IMAGE_ENCODINGS}")
    if fmt.chunk_compression not in CHUNK_COMPRESSIONS:
        raise fr.fail("chunk_compression", f"must be one of {CHUNK_COMPRESSIONS}")
    if not 0 <= fmt.png_compress_level <= 9:
        raise fr.fail("png_compress_level", "must be in 0..9")
    return fmt


def parse_recipe(data: dict[str, Any], origin: str = "<recipe>") -> Recipe:
    """Build and validate a :class:`Recipe` from parsed TOML data (tables in file order: the header,
    ``splits``, ``source``, ``aligned_set``, ``suite``, ``mix``, ``format``)."""
    r = _Reader(origin, data)
    schema = r.get("schema", int)
    if schema != RECIPE_SCHEMA:
        raise r.fail("schema", f"unsupported recipe schema {schema} (this goinav reads {RECIPE_SCHEMA})")
    name = r.get("name", str)
    if not name or any(c in name for c in "/\\ ") or name.startswith("."):
        raise r.fail("name", f"must be a plain file-name-like id, got {name!r}")
    description = r.get("description", str, "")
    license_ = r.get("license", str, "CC-BY-4.0")
    seed = r.get("seed", int)
    if not 0 <= seed < 2**32:
        raise r.fail("seed", "must be in [0, 2**32)")
    max_blocks = _positive(r, "max_blocks_per_episode", r.get("max_blocks_per_episode", int, 60))
    scene_version = r.get("scene", int, 1)
    if scene_version not in SCENE_VERSIONS:
        raise r.fail("scene", f"must be one of {SCENE_VERSIONS}, got {scene_version}")
    splits = _parse_splits(r)
    sources = _parse_sources(r)
    ar = r.sub("aligned_set")
    aligned_set = AlignedSetSpec(_positive(ar, "slots_per_layout", ar.get("slots_per_layout", int, 5)))
    ar.done()
    suite = _parse_suite(r, splits)
    mix = _parse_mix(r)
    fmt = _parse_format(r)
    r.done()
    return Recipe(
        name=name,
        description=description,
        license=license_,
        seed=seed,
        max_blocks_per_episode=max_blocks,
        splits=splits,
        sources=sources,
        aligned_set=aligned_set,
        suite=suite,
        mix=mix,
        format=fmt,
        scene_version=scene_version,
        raw=data,
    )


def recipe_dict_sha256(data: Any) -> str:
    """The recipe hash a manifest records (``recipe_sha256``) of a recipe's canonical form
    (:meth:`Recipe.to_dict`, what the manifest's ``recipe`` holds)."""
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()


def manifest_suite(data: Any, origin: str) -> tuple[SuiteSpec, dict[str, SplitSpec]]:
    """The suite table and the splits of a manifest's ``recipe`` (the :meth:`Recipe.to_dict` form),
    checked as a recipe file's are (RecipeError naming ``origin`` and the key): what a dataset root
    says about its suite without the recipe file (``goinav_data.tables.validation_layout_suite``)."""
    if not isinstance(data, dict) or not isinstance(data.get("splits"), dict):
        raise RecipeError(f"{origin}: splits: missing")
    splits = {
        k: {kk: vv for kk, vv in v.items() if kk != "name"} if isinstance(v, dict) else v
        for k, v in data["splits"].items()
    }  # to_dict repeats each split's name inside it; the recipe file does not
    r = _Reader(origin, {"splits": splits, "suite": data.get("suite", {})})
    parsed = _parse_splits(r)
    suite = _parse_suite(r, parsed)
    r.done()
    return suite, parsed


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate a recipe TOML file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecipeError(f"{path}: no such recipe file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise RecipeError(f"{path}: cannot read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise RecipeError(f"{path}: invalid TOML: {e}") from None
    return parse_recipe(data, origin=str(path))
