"""Random access to a dataset root's indexes and payloads: the reader under clips and the feature cache.

:class:`DatasetTables` opens ``episodes``/``steps``/``priors``/``views`` once and reads frames and local
prior queries with ``pread`` at the byte ranges the indexes store (no MCAP parsing); file descriptors
live in a small per-process LRU and are dropped when pickled, so DataLoader workers open their own;
each file is checked (manifest sha256, MCAP CRCs: ``goinav_data.integrity``) when first opened.
:func:`read_dataset_sha256` reads a root's identity from its manifest (format major checked) and
:func:`corruption_of` gives a view's corruption exactly as the simulator draws it. Used by
``goinav_data.dataset`` (clips) and ``goinav_data.cache`` (the feature cache), which import this
module and not each other. The byte layout: docs/data.md, sections "Parquet indexes", "Training clips".
"""

from __future__ import annotations

import os
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from goinav_data.index import INDEX_FILES
from goinav_data.integrity import DatasetError, FileChecker, check_root, read_manifest, trust, verified_keys
from goinav_data.manifest import MANIFEST
from goinav_data.mcap_io import FORMAT_VERSION, POINT_FIELDS, decode_image
from goinav_sim import constants as C

RAW_FRAME_BYTES = C.IMAGE_SIZE * C.IMAGE_SIZE * 3
PRIOR_BYTES = C.PRIOR_QUERY_POINTS * len(POINT_FIELDS) * 4
MAX_OPEN_FILES = 64  # per process: enough for locality, far below the usual 1024 descriptor limit


def _safe_file(root: Path, rel: str) -> Path:
    from goinav_data.validate import safe_path

    full, why = safe_path(root, rel)
    if full is None:
        raise DatasetError(f"{root}: {why}")
    return full


def read_dataset_sha256(root: str | Path) -> str:
    """The ``dataset_sha256`` of a root's manifest (checked format major version)."""
    return _manifest_sha256(Path(root), read_manifest(root))


def _manifest_sha256(root: Path, m: dict) -> str:
    path = root / MANIFEST
    fv = str(m.get("format_version", ""))
    if fv.split(".")[0] != FORMAT_VERSION.split(".")[0]:
        raise DatasetError(f"{path}: format version {fv!r} is not {FORMAT_VERSION.split('.')[0]}.x")
    sha = m.get("dataset_sha256")
    if not isinstance(sha, str) or len(sha) != 64:
        raise DatasetError(f"{path}: no dataset_sha256")
    return sha


# ------------------------------------------------------------------------------------- the tables


@dataclass
class EpisodeRows:
    """Where one episode's rows sit in the flat ``steps`` arrays, and its file."""

    file: str
    encoding: str
    step0: int
    n_frames: int
    layout_id: int


class DatasetTables:
    """The index tables of a root as flat numpy arrays, plus per-process ``pread`` access to frames.

    Built once in the parent process (a few hundred ms for goinav-v1); pickles without file state.
    ``verify`` (default): every file is checked against the manifest and its CRCs before its first
    byte is used (``goinav_data.integrity``); off only to measure what the check costs.
    """

    def __init__(self, root: str | Path, view_filter: Any = None, verify: bool = True) -> None:
        import polars as pl

        self.root = check_root(root)
        manifest = read_manifest(self.root)
        self.dataset_sha256 = _manifest_sha256(self.root, manifest)
        self.checker = FileChecker(self.root, manifest) if verify else None
        if self.checker is not None:  # the indexes' bytes are checked before polars parses them
            for name in ("views", "episodes", "steps", "priors"):
                self.checker.check(INDEX_FILES[name])
        try:
            views = pl.read_parquet(self.root / INDEX_FILES["views"])
            episodes = pl.read_parquet(
                self.root / INDEX_FILES["episodes"],
                columns=["episode_id", "file", "n_frames", "image_encoding", "layout_id"],
            )
            steps = pl.read_parquet(
                self.root / INDEX_FILES["steps"],
                columns=["episode_id", "step", "x", "z", "action_x", "action_z", "rgb_offset", "rgb_length"],
            )
            priors = pl.read_parquet(self.root / INDEX_FILES["priors"])
        except (OSError, pl.exceptions.PolarsError) as e:
            raise DatasetError(
                f"{self.root}: cannot read the indexes ({' '.join(str(e).split())[:160]})"
            ) from None
        if view_filter is not None:
            views = views.filter(view_filter)
        self.views = views.sort("view_id")
        steps = steps.sort("episode_id", "step")
        self.x = steps["x"].to_numpy().astype(np.float64)
        self.z = steps["z"].to_numpy().astype(np.float64)
        self.ax = steps["action_x"].fill_null(0.0).to_numpy().astype(np.float32)
        self.az = steps["action_z"].fill_null(0.0).to_numpy().astype(np.float32)
        self.rgb_offset = steps["rgb_offset"].to_numpy().astype(np.int64)
        self.rgb_length = steps["rgb_length"].to_numpy().astype(np.int64)
        ep_ids = steps["episode_id"].to_numpy()
        bounds = np.flatnonzero(np.r_[True, ep_ids[1:] != ep_ids[:-1]]) if len(ep_ids) else np.zeros(0, int)
        starts = {str(ep_ids[b]): int(b) for b in bounds}
        self.episodes: dict[str, EpisodeRows] = {}
        for r in episodes.iter_rows(named=True):
            eid = r["episode_id"]
            if eid not in starts:
                raise DatasetError(f"{INDEX_FILES['steps']}: no rows for episode {eid}")
            s0, n = starts[eid], int(r["n_frames"])
            if not np.array_equal(steps["step"][s0 : s0 + n].to_numpy(), np.arange(n)):
                raise DatasetError(f"{INDEX_FILES['steps']}: episode {eid} frames are not 0..{n - 1}")
            enc = r["image_encoding"]
            if enc not in ("raw", "png"):
                raise DatasetError(
                    f"{INDEX_FILES['episodes']}: episode {eid}: unknown image encoding {enc!r}"
                )
            _safe_file(self.root, r["file"])
            self.episodes[eid] = EpisodeRows(r["file"], enc, s0, n, int(r["layout_id"]))
        raw = np.zeros(len(self.rgb_length), bool)
        for e in self.episodes.values():
            if e.encoding == "raw":
                raw[e.step0 : e.step0 + e.n_frames] = True
        if np.any(self.rgb_length[raw] != RAW_FRAME_BYTES) or np.any(self.rgb_offset < 0):
            raise DatasetError(
                f"{INDEX_FILES['steps']}: frame byte ranges are not {RAW_FRAME_BYTES}-byte raw frames"
            )

        priors = priors.sort("episode_id", "map_variant", "step")
        self.prior_offset = priors["offset"].to_numpy().astype(np.int64)
        if np.any(priors["length"].to_numpy() != PRIOR_BYTES) or np.any(self.prior_offset < 0):
            raise DatasetError(f"{INDEX_FILES['priors']}: local queries are not {PRIOR_BYTES}-byte ranges")
        keys = priors.select("episode_id", "map_variant", "step").to_numpy()
        self.prior_start: dict[tuple[str, str], int] = {}
        for i in np.flatnonzero(keys[:, 2] == 0):
            self.prior_start[(str(keys[i, 0]), str(keys[i, 1]))] = int(i)
        self._fds: OrderedDict[str, int] = OrderedDict()
        self._pid = os.getpid()

    # ---- per-process file access

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_fds"] = OrderedDict()
        state["_pid"] = -1  # the receiving process opens its own descriptors
        state["_trusted"] = verified_keys()  # files checked here need no second check there
        return state

    def __setstate__(self, state: dict) -> None:
        trust(state.pop("_trusted", ()))
        self.__dict__.update(state)

    def _fd(self, rel: str) -> int:
        if self._pid != os.getpid():  # a forked worker must not share the parent's offsets/LRU
            self._fds = OrderedDict()
            self._pid = os.getpid()
        fd = self._fds.get(rel)
        if fd is None:
            fd = os.open(self.root / rel, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
            if self.checker is not None:  # before any byte of the file is returned
                try:
                    self.checker.check_fd(fd, rel, mcap=True)
                except BaseException:
                    os.close(fd)
                    raise
            self._fds[rel] = fd
            if len(self._fds) > MAX_OPEN_FILES:
                _, old = self._fds.popitem(last=False)
                os.close(old)
        else:
            self._fds.move_to_end(rel)
        return fd

    def close(self) -> None:
        if self._pid == os.getpid():
            for fd in self._fds.values():
                os.close(fd)
        self._fds = OrderedDict()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

    def _pread_into(self, rel: str, buf: np.ndarray, offset: int) -> None:
        fd = self._fd(rel)
        mv = memoryview(buf).cast("B")
        n = os.preadv(fd, [mv], int(offset))
        if n != mv.nbytes:
            raise DatasetError(f"{rel}: short read at byte {offset} ({n} of {mv.nbytes}): truncated file?")

    def check_files(self, episode_ids: list[str] | None = None) -> None:
        """Check the episode files of ``episode_ids`` (default: all) now, in this process, so the
        DataLoader workers it forks (or pickles to) inherit the checks instead of each making its own
        every epoch; files already checked cost a ``stat``. No-op when ``verify`` is off."""
        if self.checker is None:
            return
        ids = sorted(self.episodes) if episode_ids is None else episode_ids
        files = sorted({self.episode(e).file for e in ids})
        # sha256, crc32 and zstd release the GIL: one thread per core checks files side by side. The
        # results are taken in file order, so the error raised is the same whatever the thread count.
        with ThreadPoolExecutor(max_workers=max(1, min(len(files), os.cpu_count() or 1))) as pool:
            for _ in pool.map(lambda rel: self.checker.check(rel, mcap=True), files):
                pass

    # ---- reads

    def episode(self, episode_id: str) -> EpisodeRows:
        try:
            return self.episodes[episode_id]
        except KeyError:
            raise DatasetError(f"episode {episode_id!r} is not in {INDEX_FILES['episodes']}") from None

    def read_rgb(self, episode_id: str, start: int, n: int) -> np.ndarray:
        """Clean frames start..start+n-1 of an episode, uint8 (n, 256, 256, 3)."""
        e = self.episode(episode_id)
        rows = range(e.step0 + start, e.step0 + start + n)
        if start < 0 or start + n > e.n_frames:
            raise DatasetError(f"{episode_id}: frames {start}..{start + n - 1} outside 0..{e.n_frames - 1}")
        out = np.empty((n, C.IMAGE_SIZE, C.IMAGE_SIZE, 3), np.uint8)
        if e.encoding == "raw":
            for t, r in enumerate(rows):
                self._pread_into(e.file, out[t], self.rgb_offset[r])
        else:
            fd = self._fd(e.file)
            for t, r in enumerate(rows):
                payload = os.pread(fd, int(self.rgb_length[r]), int(self.rgb_offset[r]))
                img = decode_image(payload, "png")
                if img.shape != out.shape[1:]:
                    raise DatasetError(
                        f"{e.file}: frame {start + t} is {img.shape}, expected {out.shape[1:]}"
                    )
                out[t] = img
        return out

    def read_prior(self, episode_id: str, map_variant: str, start: int, n: int) -> np.ndarray:
        """Local queries of a map variant at frames start..start+n-1, float32 (n, 1024, 5)."""
        e = self.episode(episode_id)
        p0 = self.prior_start.get((episode_id, map_variant))
        if p0 is None:
            raise DatasetError(f"{episode_id}: no stored local prior for map variant {map_variant!r}")
        out = np.empty((n, C.PRIOR_QUERY_POINTS, len(POINT_FIELDS)), "<f4")
        for t in range(n):
            self._pread_into(e.file, out[t], self.prior_offset[p0 + start + t])
        return out


def corruption_of(noise: str | None, corruption_seed: int, layout_id: int):
    """The view's corruption parameters (None for a clean view), as the simulator draws them (A.1.4)."""
    if noise is None:
        return None
    from goinav_sim.corruptions import sample_corruption

    return sample_corruption(noise, int(corruption_seed), int(layout_id))


def validation_jobs(root: str | Path) -> list[dict]:
    """The jobs a dataset's validation episodes were generated from (``episodes.parquet`` ``job_json``,
    one per job id, sorted by it), each checked by ``goinav_sim.jobs.validate_job``: start states and
    goals on the validation layouts, which the suite never uses, so model and planner choices can be
    judged without touching the test set (``goinav diagnose --ranking-jobs val``). The index's bytes
    are checked against the manifest first; a bad row raises ``DatasetError`` naming the episode."""
    import json

    import polars as pl

    from goinav_sim.condition import Condition
    from goinav_sim.jobs import validate_job

    root = check_root(root)
    FileChecker(root, read_manifest(root)).check(INDEX_FILES["episodes"])
    try:
        eps = pl.read_parquet(root / INDEX_FILES["episodes"], columns=["episode_id", "split", "job_json"])
    except (OSError, pl.exceptions.PolarsError) as e:
        raise DatasetError(
            f"{root}: cannot read the episode index ({' '.join(str(e).split())[:160]})"
        ) from None
    jobs: dict[str, dict] = {}
    for r in eps.filter(pl.col("split") == "val").sort("episode_id").iter_rows(named=True):
        try:
            job = validate_job(json.loads(r["job_json"]))
        except (TypeError, ValueError) as e:
            raise DatasetError(
                f"{root / INDEX_FILES['episodes']}: episode {r['episode_id']}: bad job_json ({e})"
            ) from None
        cond = Condition(job["aligned_variant"], job["geometry"], job["deformable"], job["noise"])
        jobs.setdefault(job["job_id"], {**job, "condition": cond.name})
    return [jobs[k] for k in sorted(jobs)]


def validation_suite(root: str | Path):
    """The jobs of a dataset's validation episodes as a suite (``goinav_data.suite.SUITE_SCHEMA``, by job id):
    the same start/goal rule and conditions as the suite's, on the validation layouts the suite never
    uses, so closed-loop choices (a checkpoint, a training seed, a planner setting) are made without
    touching the test set (``goinav eval --jobs val``; docs/evaluation.md, "Validation jobs").
    validation_jobs reads and checks them; a bad dataset raises ``DatasetError``."""
    import polars as pl

    from goinav_data.suite import SUITE_SCHEMA, job_row
    from goinav_sim.condition import Condition
    from goinav_sim.jobs import validate_job

    rows = []
    for job in validation_jobs(root):
        cond = Condition(job["aligned_variant"], job["geometry"], job["deformable"], job["noise"])
        row = job_row(job, cond, str(job["job_id"]), int(job["max_blocks"]), float(job["success_radius"]))
        validate_job({**job, **row})
        rows.append(row)
    return pl.DataFrame(rows, schema=SUITE_SCHEMA, orient="row")


def validation_layout_suite(root: str | Path):
    """The suite's composition on the validation layouts (``goinav eval --jobs val-suite``): the
    recipe's ``[suite]`` rule (A.1.6: every aligned variant and every inconsistent condition, each on
    ``layouts_per_condition`` layouts; ``goinav_data.suite.jobs_on_layouts``) applied to the
    validation split instead of the test split, so a choice is judged on the suite's mix of
    conditions without its layouts. The validation episodes' jobs (:func:`validation_suite`) hold only
    the five physical inconsistent conditions, four of them with a curtain (docs/evaluation.md,
    "Validation jobs"). The suite table and the splits come from the manifest's recipe, checked
    against its ``recipe_sha256`` and as a recipe file is; a bad one raises ``DatasetError``."""
    from goinav_data.recipe import RecipeError, manifest_suite, recipe_dict_sha256
    from goinav_data.suite import jobs_on_layouts

    root = check_root(root)
    m = read_manifest(root)
    recipe = m.get("recipe")
    if recipe_dict_sha256(recipe) != m.get("recipe_sha256"):
        raise DatasetError(f"{root / MANIFEST}: its recipe does not match its recipe_sha256")
    try:
        spec, splits = manifest_suite(recipe, origin=f"{root / MANIFEST} recipe")
    except RecipeError as e:
        raise DatasetError(str(e)) from None
    return jobs_on_layouts(spec, splits["val"].layouts)
