"""``goinav validate`` and ``goinav info``: trust a dataset root before using it (issue 3 "Commands").

:func:`validate` returns a list of problems, each one line naming the file: the manifest (parses, a known
format major version, every key :func:`info` prints, with its counts agreeing with the indexes, every
listed file present with its size and sha256, ``dataset_sha256`` recomputed),
every path read from an index or the manifest (relative, no ``..``, no symlink leading out of the root),
every episode file (MCAP structure, record bounds, chunk / data / summary CRCs, the ``episode`` record,
message counts against the ``steps`` and ``priors`` indexes and the MCAP statistics, payload offsets,
timestamps monotonic and on the 0.4 s block clock), and the cross references between the indexes.
Nothing raises: any unexpected failure becomes a problem line too.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from goinav_data.index import INDEX_FILES
from goinav_data.manifest import CARD, MANIFEST, SUITE, dataset_sha256, scene_version_of
from goinav_data.mcap_io import (
    BLOCK_NS,
    FORMAT_VERSION,
    LOCAL_PREFIX,
    TOPIC_ACTION,
    TOPIC_POSE,
    TOPIC_RGB,
    EpisodeFormatError,
    scan_episode,
)
from goinav_sim.files import sha256_file

PER_FRAME_TOPICS = (TOPIC_RGB, TOPIC_POSE)
INFO_FIELDS = ("name", "format_version", "dataset_sha256", "recipe_sha256")
"""Top-level manifest strings ``goinav info`` prints (``generator.version`` and ``counts`` too)."""
INFO_COUNTS = ("episodes", "unique_transitions", "paper_unique_transitions", "frames", "views", "suite_jobs")
INFO_TALLIES = ("episodes_by_split", "episodes_by_family", "views_by_split", "views_by_condition", "mixes")


def manifest_key_problems(m: dict) -> list[str]:
    """Every key ``goinav info`` prints that the manifest lacks or holds in the wrong type, one line
    each (``scene_version`` may be absent: scene 1, as in datasets made before scene versions)."""
    out = []
    for key in INFO_FIELDS:
        if not isinstance(m.get(key), str) or not m[key]:
            out.append(f"{MANIFEST}: no {key!r} string (goinav info prints it)")
    gen = m.get("generator")
    if not isinstance(gen, dict) or not isinstance(gen.get("version"), str):
        out.append(f"{MANIFEST}: no 'generator' object with a 'version' string (goinav info prints it)")
    c = m.get("counts")
    if not isinstance(c, dict):
        return [*out, f"{MANIFEST}: no 'counts' object (goinav info prints its counts)"]
    for key in INFO_COUNTS:
        v = c.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            what = "missing" if key not in c else f"{v!r}, not a count"
            out.append(f"{MANIFEST}: counts.{key} is {what} (goinav info prints it)")
    for key in INFO_TALLIES:
        v = c.get(key)
        if not isinstance(v, dict) or any(isinstance(n, bool) or not isinstance(n, int) for n in v.values()):
            out.append(f"{MANIFEST}: counts.{key} is not a table of counts (goinav info prints it)")
    return out


def safe_path(root: Path, rel: Any) -> tuple[Path | None, str | None]:
    """Resolve a path read from a file of the root; (path, None) if it stays inside, else (None, why)."""
    if not isinstance(rel, str) or not rel:
        return None, f"path {rel!r} is not a non-empty string"
    if "\\" in rel or "\x00" in rel:
        return None, f"path {rel!r} has a backslash or NUL"
    p = PurePosixPath(rel)
    if p.is_absolute():
        return None, f"path {rel!r} is absolute"
    if any(part in ("..", "") for part in rel.split("/")) or ".." in p.parts:
        return None, f"path {rel!r} leaves the dataset root ('..')"
    full = root / p
    try:
        resolved = full.resolve(strict=False)
        if not resolved.is_relative_to(root.resolve()):
            return None, f"path {rel!r} leaves the dataset root (symlink to {resolved})"
    except (OSError, RuntimeError) as e:
        return None, f"path {rel!r} cannot be resolved: {e}"
    return full, None


def _major(v: Any) -> str | None:
    return v.split(".")[0] if isinstance(v, str) and v.count(".") == 2 else None


def _read_table(root: Path, name: str, problems: list[str]):
    import polars as pl

    path = root / INDEX_FILES[name]
    if path.is_symlink() or not path.is_file():
        problems.append(f"{INDEX_FILES[name]}: missing")
        return None
    try:
        return pl.read_parquet(path)
    except Exception as e:  # polars raises several types for corrupt Parquet
        problems.append(
            f"{INDEX_FILES[name]}: not a readable Parquet file ({type(e).__name__}: {_one_line(e)})"
        )
        return None


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())[:200]


def check_manifest(root: Path, problems: list[str]) -> dict | None:
    mpath = root / MANIFEST
    if not mpath.is_file():
        problems.append(f"{MANIFEST}: missing (not a goinav dataset root?)")
        return None
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        problems.append(f"{MANIFEST}: not valid JSON ({_one_line(e)})")
        return None
    if not isinstance(manifest, dict):
        problems.append(f"{MANIFEST}: not a JSON object")
        return None
    if _major(manifest.get("format_version")) != _major(FORMAT_VERSION):
        problems.append(
            f"{MANIFEST}: format_version {manifest.get('format_version')!r} is not a known version "
            f"(this goinav reads {_major(FORMAT_VERSION)}.x)"
        )
        return None
    problems.extend(manifest_key_problems(manifest))
    files = manifest.get("files")
    if not isinstance(files, list):
        problems.append(f"{MANIFEST}: no 'files' list")
        return None
    pairs = []
    listed = set()
    for entry in files:
        if not isinstance(entry, dict):
            problems.append(f"{MANIFEST}: a 'files' entry is not an object")
            continue
        rel = entry.get("path")
        full, why = safe_path(root, rel)
        if full is None:
            problems.append(f"{MANIFEST}: {why}")
            continue
        listed.add(rel)
        if not full.is_file():
            problems.append(f"{rel}: missing (listed in {MANIFEST})")
            continue
        size = full.stat().st_size
        if size != entry.get("bytes"):
            problems.append(
                f"{rel}: {size} bytes, the manifest says {entry.get('bytes')} (truncated or replaced)"
            )
            continue
        sha = sha256_file(full)
        if sha != entry.get("sha256"):
            problems.append(f"{rel}: sha256 {sha[:12]}... differs from the manifest's (the content changed)")
        pairs.append((rel, entry.get("sha256")))
    if len(pairs) == len(files) and dataset_sha256(pairs) != manifest.get("dataset_sha256"):
        problems.append(f"{MANIFEST}: dataset_sha256 does not match its file list")
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel in (MANIFEST, CARD) or any(part.startswith(".") for part in PurePosixPath(rel).parts):
            continue
        if (p.is_file() or p.is_symlink()) and rel not in listed:
            problems.append(f"{rel}: not listed in {MANIFEST}")
    return manifest


def check_episode(
    root: Path, row: dict, steps, priors, problems: list[str], scene: int | None = None
) -> None:
    """One episode file against its index rows (and the manifest's scene version, when known)."""
    rel = row["file"]
    full, why = safe_path(root, rel)
    if full is None:
        problems.append(f"{INDEX_FILES['episodes']}: episode {row['episode_id']}: {why}")
        return
    if not full.is_file():
        problems.append(f"{rel}: missing (listed in {INDEX_FILES['episodes']})")
        return
    data = full.read_bytes()
    if len(data) != row["bytes"]:
        problems.append(f"{rel}: {len(data)} bytes, {INDEX_FILES['episodes']} says {row['bytes']}")
    try:
        s = scan_episode(data, rel)
    except EpisodeFormatError as e:
        problems.append(_one_line(e))
        return
    if s.meta.get("episode_id") != row["episode_id"]:
        problems.append(
            f"{rel}: holds episode {s.meta.get('episode_id')!r}, the index says {row['episode_id']!r}"
        )
    if scene is not None and s.meta.get("scene_version", 1) != scene:
        problems.append(
            f"{rel}: rendered in scene {s.meta.get('scene_version', 1)!r}, {MANIFEST} says scene {scene}"
        )
    n = s.n_frames
    if row["n_frames"] != n or row["n_steps"] != n - 1:
        problems.append(f"{rel}: {n} frames in the file, the episodes index says {row['n_frames']}")
    # timestamps: every per-frame topic on the block clock, all topics non-decreasing
    for topic, times in s.log_times.items():
        t = np.asarray(times, dtype=np.int64)
        if len(t) > 1 and (np.diff(t) < 0).any():
            problems.append(f"{rel}: {topic} timestamps are not monotonic")
        if (topic in PER_FRAME_TOPICS or topic.startswith(LOCAL_PREFIX)) and not np.array_equal(
            t, np.arange(len(t), dtype=np.int64) * BLOCK_NS
        ):
            problems.append(f"{rel}: {topic} is not on the 0.4 s block clock")
    if s.summary_counts != s.topic_counts:
        problems.append(f"{rel}: the MCAP statistics record disagrees with the messages in the file")
    if s.topic_counts.get(TOPIC_ACTION, 0) != n - 1:
        problems.append(f"{rel}: {s.topic_counts.get(TOPIC_ACTION, 0)} actions for {n} frames")
    if steps is not None:
        st = steps.get(row["episode_id"])
        if st is None or len(st["step"]) != n:
            problems.append(
                f"{rel}: {n} frames in the file, {0 if st is None else len(st['step'])} rows in steps.parquet"
            )
        else:
            if not (
                np.array_equal(st["rgb_offset"], s.rgb_offsets)
                and np.array_equal(st["rgb_length"], s.rgb_lengths)
            ):
                problems.append(f"{rel}: image offsets in steps.parquet do not match the file")
            if not np.array_equal(np.column_stack([st["x"], st["z"]]), s.positions):
                problems.append(f"{rel}: positions in steps.parquet do not match the file")
    if priors is not None:
        for v in set(s.prior_offsets) | {k[1] for k in priors if k[0] == row["episode_id"]}:
            pr = priors.get((row["episode_id"], v))
            if v not in s.prior_offsets or pr is None or not np.array_equal(pr, s.prior_offsets[v]):
                problems.append(f"{rel}: local prior {v!r} offsets in priors.parquet do not match the file")


def _group(df, keys: list[str], cols: list[str]) -> dict:
    out: dict = {}
    for key, part in df.sort([*keys, "step"]).group_by(keys, maintain_order=True):
        k = key[0] if len(keys) == 1 else tuple(key)
        out[k] = {c: part[c].to_numpy() for c in cols} if len(cols) > 1 else part[cols[0]].to_numpy()
    return out


def validate(root: str | Path) -> list[str]:
    """Every problem of the dataset root, one line each (empty: the root is sound)."""
    root = Path(root)
    problems: list[str] = []
    try:
        if not root.is_dir():
            return [f"{root}: not a directory"]
        manifest = check_manifest(root, problems)
        if manifest is None:
            return problems
        try:
            scene = scene_version_of(manifest)
        except ValueError as e:
            problems.append(f"{MANIFEST}: {e}")
            scene = None
        tables = {name: _read_table(root, name, problems) for name in INDEX_FILES}
        if not (root / SUITE).is_file():
            problems.append(f"{SUITE}: missing")
        ep = tables["episodes"]
        if ep is None:
            return problems
        steps = (
            _group(tables["steps"], ["episode_id"], ["step", "x", "z", "rgb_offset", "rgb_length"])
            if tables["steps"] is not None
            else None
        )
        priors = (
            _group(tables["priors"], ["episode_id", "map_variant"], ["offset"])
            if tables["priors"] is not None
            else None
        )
        counts = manifest.get("counts", {})
        for key, name, table in (("episodes", "episodes", ep), ("frames", "steps", tables["steps"]),
                                 ("views", "views", tables["views"])):  # fmt: skip
            said = counts.get(key) if isinstance(counts, dict) else None
            if table is not None and isinstance(said, int) and said != table.height:
                problems.append(f"{INDEX_FILES[name]}: {table.height} rows, {MANIFEST} says {said} {key}")
        dup = [k for k, c in Counter(ep["episode_id"].to_list()).items() if c > 1]
        if dup:
            problems.append(f"{INDEX_FILES['episodes']}: duplicate episode ids {dup[:3]}")
        for row in ep.iter_rows(named=True):
            try:
                check_episode(root, row, steps, priors, problems, scene)
            except Exception as e:  # never a traceback: an unexpected failure is a problem of that file
                problems.append(f"{row.get('file')}: cannot be checked ({type(e).__name__}: {_one_line(e)})")
        views, mixes = tables["views"], tables["mixes"]
        ids = set(ep["episode_id"].to_list())
        if views is not None:
            for rel in sorted(set(views["file"].to_list())):
                _, why = safe_path(root, rel)
                if why:
                    problems.append(f"{INDEX_FILES['views']}: {why}")
            orphans = sorted(set(views["episode_id"].to_list()) - ids)
            if orphans:
                problems.append(f"{INDEX_FILES['views']}: views of unknown episodes {orphans[:3]}")
            if mixes is not None:
                missing = sorted(set(mixes["view_id"].to_list()) - set(views["view_id"].to_list()))
                if missing:
                    problems.append(f"{INDEX_FILES['mixes']}: entries for unknown views {missing[:3]}")
    except Exception as e:  # last line of defence: validate reports, it does not crash
        problems.append(f"{root}: validation stopped ({type(e).__name__}: {_one_line(e)})")
    return problems


def info(root: str | Path) -> dict[str, Any]:
    """Counts by split, family and condition, sizes and hashes, from the manifest (no file is hashed).
    ValueError, one line, when the manifest lacks a key it prints (``goinav validate`` lists them all)."""
    root = Path(root)
    m = json.loads((root / MANIFEST).read_text(encoding="utf-8"))
    if not isinstance(m, dict):
        raise ValueError(f"{MANIFEST} is not a JSON object")
    missing = manifest_key_problems(m)
    if missing:
        raise ValueError(f"{missing[0]}; `goinav validate {root}` lists every problem")
    files = m.get("files", [])
    by_kind: Counter = Counter()
    for f in files:
        kind = "episodes" if f["path"].startswith("episodes/") else f["path"]
        by_kind[kind] += f["bytes"]
    return {
        "name": m.get("name"),
        "format_version": m.get("format_version"),
        "generator": m.get("generator"),
        "scene_version": m.get("scene_version", 1),
        "dataset_sha256": m.get("dataset_sha256"),
        "recipe_sha256": m.get("recipe_sha256"),
        "counts": m.get("counts", {}),
        "bytes_total": sum(f["bytes"] for f in files),
        "bytes_by_file": dict(sorted(by_kind.items())),
        "files": len(files),
        "index_sha256": {f["path"]: f["sha256"] for f in files if not f["path"].startswith("episodes/")},
    }
