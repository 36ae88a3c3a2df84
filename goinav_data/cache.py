"""Frozen-encoder feature cache (paper A.2.4 "clips are sampled offline from the cached observation").

``goinav encode -d D --encoder NAME`` (:func:`build_feature_cache`) runs a frozen encoder
(:mod:`goinav_data.encoders`) once over every frame stream the dataset's mixes need (an episode's
frames under one corruption, shared by the views with equal pixels) and the loaders read the tokens
back instead of pixels (``ClipDataset(..., features=NAME)``). Layout:
``<cache_root>/<encoder_id>-<weight_sha256[:8]>/`` with ``cache.json`` and ``shard-*.npy``
(memory-mapped, float16 by default), ``cache_root`` defaulting to the hidden ``<D>/.features``.
:func:`open_feature_cache` refuses a cache of another dataset, other weights, an unknown format or
stale corruption parameters; :func:`verify_feature_cache` also rehashes the shards.

``cache.json``'s fields, the stream rules and the float16 choice: docs/data.md, section "Feature cache".
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
import shutil
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from goinav_data.encoders import check_encoder, encode_batch, load_encoder
from goinav_data.integrity import FileChecker, check_path, trust, verified_keys
from goinav_data.tables import DatasetError, DatasetTables, corruption_of, read_dataset_sha256
from goinav_sim.files import sha256_file, write_error

CACHE_FORMAT_VERSION = "1.0.0"
CACHE_MANIFEST = "cache.json"
DEFAULT_DIRNAME = ".features"
DTYPES = ("float16", "float32")
SHARD_BYTES = 1 << 30  # at most ~1 GiB per shard (whole streams only), so files stay easy to move


class FeatureCacheError(DatasetError):
    """A feature cache that is missing, stale or malformed (one-line message with the fix)."""


def cache_root_of(root: str | Path, cache_root: str | Path | None = None) -> Path:
    return Path(cache_root) if cache_root is not None else Path(root) / DEFAULT_DIRNAME


def cache_key(encoder: Any) -> str:
    """Directory name of an encoder's cache: ``<encoder_id>-<weight_sha256[:8]>``."""
    return f"{encoder.encoder_id}-{encoder.weight_sha256()[:8]}"


def _resolve_encoder(encoder: Any) -> Any:
    return load_encoder(encoder) if isinstance(encoder, str) else check_encoder(encoder)


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()


def _content_sha256(manifest: dict[str, Any]) -> str:
    body = {k: v for k, v in manifest.items() if k not in ("content_sha256", "created_with")}
    return hashlib.sha256(_canonical(body)).hexdigest()


def _params_json(params: Any) -> dict | None:
    return None if params is None else asdict(params)


# ------------------------------------------------------------------------------------------ streams


def default_cache_views(root: str | Path) -> list[str]:
    """Every view id ``mixes.parquet`` lists (both mixes, every split), sorted."""
    import polars as pl

    from goinav_data.index import INDEX_FILES

    FileChecker(root).check(INDEX_FILES["mixes"])  # the bytes are checked before they are used
    return sorted(set(pl.read_parquet(Path(root) / INDEX_FILES["mixes"], columns=["view_id"])["view_id"]))


def frame_streams(tables: DatasetTables, view_ids: list[str]) -> tuple[list[dict], dict[str, int]]:
    """The distinct (episode, corruption) streams the views need, sorted, and each view's stream."""
    rows = {r["view_id"]: r for r in tables.views.iter_rows(named=True)}
    keyed: dict[tuple[str, bytes], dict] = {}
    of_view: dict[str, tuple[str, bytes]] = {}
    for vid in view_ids:
        if vid not in rows:
            raise FeatureCacheError(f"view {vid!r} is not in {tables.root}/views.parquet")
        r = rows[vid]
        params = corruption_of(r["noise"], r["corruption_seed"], r["layout_id"])
        pj = _params_json(params)
        key = (r["episode_id"], _canonical(pj))
        if key not in keyed:
            keyed[key] = {"episode_id": r["episode_id"], "corruption": pj, "_params": params}
        of_view[vid] = key
    order = sorted(keyed)
    streams = [keyed[k] for k in order]
    index = {k: i for i, k in enumerate(order)}
    return streams, {vid: index[k] for vid, k in sorted(of_view.items())}


# ------------------------------------------------------------------------------------------ building


def build_feature_cache(
    root: str | Path,
    encoder: Any,
    views: list[str] | None = None,
    batch_size: int = 32,
    dtype: str = "float16",
    cache_root: str | Path | None = None,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Encode every frame stream of ``views`` (default: the mixes' views) and write the cache.

    Returns the cache directory. An up-to-date cache (same dataset, weights, dtype and views) is kept
    unless ``force``; a stale one is replaced. Written into a temporary sibling directory and renamed,
    so a kill never leaves a half cache under the final name. ``progress(done_frames, total_frames)``.
    """
    if dtype not in DTYPES:
        raise FeatureCacheError(f"dtype must be one of {DTYPES}, got {dtype!r}")
    if batch_size < 1:
        raise FeatureCacheError("batch_size must be >= 1")
    enc = _resolve_encoder(encoder)
    root = Path(root)
    tables = DatasetTables(root)
    view_ids = sorted(set(views)) if views is not None else default_cache_views(root)
    if not view_ids:
        raise FeatureCacheError(f"{root}: no views to encode")
    streams, view_stream = frame_streams(tables, view_ids)
    out_dir = cache_root_of(root, cache_root) / cache_key(enc)
    if out_dir.exists() and not force and _up_to_date(root, enc, cache_root, dtype, view_ids):
        return out_dir
    weight_sha = enc.weight_sha256()
    frames = [tables.episode(s["episode_id"]).n_frames for s in streams]
    total = int(sum(frames))
    # Probe one frame for the token shape before sizing the shards.
    probe = encode_batch(enc, tables.read_rgb(streams[0]["episode_id"], 0, 1))
    token_shape = (int(probe.shape[1]), int(probe.shape[2]))
    shards, placed = _place_streams(streams, frames, token_shape, dtype)

    tmp = out_dir.parent / f".{out_dir.name}.tmp-{os.getpid()}"
    _writing(lambda: out_dir.parent.mkdir(parents=True, exist_ok=True), out_dir.parent)
    remove_stale_builds(out_dir)
    shutil.rmtree(tmp, ignore_errors=True)
    _writing(tmp.mkdir, tmp)
    try:
        arrays = [
            _shard(tmp / f"shard-{i:05d}.npy", dtype, (rows, *token_shape)) for i, rows in enumerate(shards)
        ]
        _encode_streams(enc, tables, streams, frames, placed, arrays, batch_size, token_shape, progress)
        for a in arrays:
            a.flush()
        arrays.clear()  # drop the maps before hashing and renaming
        manifest = _cache_manifest(
            enc, weight_sha, tables, dtype, token_shape, tmp, shards, placed, view_stream
        )
        manifest["created_with"] = {"batch_size": batch_size, "n_views": len(view_ids), "frames": total}
        text = json.dumps(manifest, indent=1, sort_keys=True) + "\n"
        _writing(lambda: (tmp / CACHE_MANIFEST).write_text(text), out_dir / CACHE_MANIFEST)
        tables.close()
        _writing(lambda: _swap_in(tmp, out_dir), out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _writing(step: Callable[[], Any], path: Path) -> Any:
    """Run a write step; an I/O failure becomes a one-line :class:`WriteError` naming ``path``."""
    try:
        return step()
    except Exception as e:
        err = write_error(e, path)
        if err is None or err is e:
            raise
        raise err from e


def _shard(path: Path, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    """A new ``.npy`` shard, memory-mapped for writing, its blocks allocated first: a sparse file
    on a full disk would fail later as SIGBUS inside the map, killing the process without a word."""

    def make() -> np.ndarray:
        a = np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)
        with open(path, "r+b") as f:
            try:
                os.posix_fallocate(f.fileno(), 0, os.fstat(f.fileno()).st_size)
            except OSError as e:
                if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):  # no preallocation there
                    raise
        return a

    return _writing(make, path)


def remove_stale_builds(out_dir: Path) -> list[Path]:
    """Remove the temporary and set-aside directories (``.<key>.tmp-<pid>``, ``.<key>.old-<pid>``)
    that a killed ``goinav encode`` of this cache left, skipping those of running processes."""
    removed = []
    for p in out_dir.parent.glob(f".{out_dir.name}.*-*"):
        m = re.fullmatch(re.escape(f".{out_dir.name}.") + r"(tmp|old)-(\d+)", p.name)
        if m is None or not p.is_dir() or p.is_symlink() or _running(int(m.group(2))):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def _running(pid: int) -> bool:
    if pid == os.getpid():
        return False  # this process's own leftovers are stale by now
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _cache_manifest(enc, weight_sha, tables, dtype, token_shape, tmp, shards, placed, view_stream) -> dict:
    """``cache.json`` of the shards written in ``tmp``, with its ``content_sha256`` (docs/data.md,
    section "Feature cache")."""
    manifest: dict[str, Any] = {
        "cache_format_version": CACHE_FORMAT_VERSION,
        "encoder_id": enc.encoder_id,
        "weight_sha256": weight_sha,
        "dataset_sha256": tables.dataset_sha256,
        "dtype": dtype,
        "token_shape": list(token_shape),
        "shards": [
            {"file": f"shard-{i:05d}.npy", "rows": rows, "sha256": sha256_file(tmp / f"shard-{i:05d}.npy")}
            for i, rows in enumerate(shards)
        ],
        "streams": placed,
        "views": view_stream,
    }
    manifest["content_sha256"] = _content_sha256(manifest)
    return manifest


def _up_to_date(root: Path, enc: Any, cache_root, dtype: str, view_ids: list[str]) -> bool:
    """Whether the existing cache is current (dataset, weights, format) and holds ``view_ids`` in ``dtype``."""
    try:
        fc = open_feature_cache(root, enc, cache_root=cache_root)
    except FeatureCacheError:
        return False  # stale or broken: the caller rebuilds it
    return fc.manifest["dtype"] == dtype and set(view_ids) <= set(fc.manifest["views"])


def _place_streams(
    streams: list[dict], frames: list[int], token_shape: tuple[int, int], dtype: str
) -> tuple[list[int], list[dict]]:
    """Rows per shard, and each stream's placement: its frames are contiguous rows of one shard (so a
    clip is one slice), shards filled in stream order up to :data:`SHARD_BYTES`."""
    row_bytes = token_shape[0] * token_shape[1] * np.dtype(dtype).itemsize
    max_rows = max(1, SHARD_BYTES // row_bytes)
    shards: list[int] = []  # rows per shard
    placed = []
    for s, n in zip(streams, frames, strict=True):
        if not shards or shards[-1] + n > max_rows:
            shards.append(0)
        placed.append({"episode_id": s["episode_id"], "corruption": s["corruption"],
                       "shard": len(shards) - 1, "row": shards[-1], "frames": n})  # fmt: skip
        shards[-1] += n
    return shards, placed


def _encode_streams(
    enc: Any,
    tables: DatasetTables,
    streams: list[dict],
    frames: list[int],
    placed: list[dict],
    arrays: list[np.ndarray],
    batch_size: int,
    token_shape: tuple[int, int],
    progress: Callable[[int, int], None] | None,
) -> None:
    """Encode every stream's (corrupted) frames into its rows of ``arrays``: batches of up to
    ``batch_size`` frames, each slice staying inside one stream, in stream order."""
    from goinav_sim.corruptions import apply_corruption_batch

    total = int(sum(frames))
    done = 0
    pending: list[tuple[int, int, np.ndarray]] = []  # (stream, first frame, frames)
    pending_n = 0

    def flush() -> None:
        nonlocal pending, pending_n, done
        if not pending:
            return
        tok = encode_batch(enc, np.concatenate([p[2] for p in pending]))
        if tok.shape[1:] != token_shape:
            raise FeatureCacheError(f"{enc.encoder_id}: token shape changed to {tok.shape[1:]}")
        at = 0
        for si, k, fr in pending:
            p = placed[si]
            arrays[p["shard"]][p["row"] + k : p["row"] + k + len(fr)] = tok[at : at + len(fr)]
            at += len(fr)
        done += pending_n
        pending, pending_n = [], 0
        if progress is not None:
            progress(done, total)

    for si, s in enumerate(streams):
        n = frames[si]
        k = 0
        while k < n:
            take = min(n - k, batch_size - pending_n)
            rgb = tables.read_rgb(s["episode_id"], k, take)
            rgb = apply_corruption_batch(rgb, s["_params"], first_frame_index=k)
            pending.append((si, k, rgb))
            pending_n += take
            k += take
            if pending_n >= batch_size:
                flush()
    flush()


def _swap_in(tmp: Path, out_dir: Path) -> None:
    """Put the finished directory ``tmp`` at ``out_dir`` by renames, replacing an older cache there.

    A directory, so not :func:`goinav_sim.files.write_atomic`: the old cache is moved aside first
    (``os.replace`` cannot replace a non-empty directory), then removed."""
    if out_dir.exists():
        old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
        os.replace(out_dir, old)
        try:
            os.replace(tmp, out_dir)
        except BaseException:
            os.replace(old, out_dir)  # put the older cache back rather than leave none
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, out_dir)


# ------------------------------------------------------------------------------------------ reading


class FeatureCache:
    """An opened, checked cache: ``read(view_id, start, n)`` gives (n, N, D) tokens in the cache dtype.

    Memory maps are opened lazily in each process and never pickled (DataLoader workers map their own).
    """

    def __init__(self, directory: Path, manifest: dict[str, Any]) -> None:
        self.dir = directory
        self.manifest = manifest
        self.dtype = np.dtype(manifest["dtype"])
        self.token_shape = tuple(manifest["token_shape"])
        st = manifest["streams"]
        self._shard = np.array([s["shard"] for s in st], np.int64)
        self._row = np.array([s["row"] for s in st], np.int64)
        self._frames = np.array([s["frames"] for s in st], np.int64)
        self._views: dict[str, int] = manifest["views"]
        rows = np.array([sh["rows"] for sh in manifest["shards"]], np.int64)
        if (
            len(st) == 0
            or self._shard.min() < 0
            or self._shard.max() >= len(rows)
            or (self._row < 0).any()
            or (self._frames < 1).any()
            or (self._row + self._frames > rows[self._shard]).any()
            or any(not isinstance(i, int) or not 0 <= i < len(st) for i in self._views.values())
        ):
            raise FeatureCacheError(
                f"{directory / CACHE_MANIFEST}: stream or view entries point outside the shards"
            )
        self._maps: dict[int, np.ndarray] = {}
        self._pid = os.getpid()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_maps"] = {}
        state["_pid"] = -1
        state["_trusted"] = verified_keys()  # shards checked here need no second check there
        return state

    def __setstate__(self, state: dict) -> None:
        trust(state.pop("_trusted", ()))
        self.__dict__.update(state)

    def _map(self, shard: int) -> np.ndarray:
        if self._pid != os.getpid():
            self._maps, self._pid = {}, os.getpid()
        m = self._maps.get(shard)
        if m is None:
            info = self.manifest["shards"][shard]
            # the tokens are checked against cache.json once per process before any is returned
            check_path(self.dir / info["file"], str(self.dir / info["file"]), (str(info.get("sha256")), None),
                       CACHE_MANIFEST, mcap=False, hint="rebuild it with `goinav encode ... --force`")  # fmt: skip
            m = np.load(self.dir / info["file"], mmap_mode="r", allow_pickle=False)
            if m.shape != (info["rows"], *self.token_shape) or m.dtype != self.dtype:
                raise FeatureCacheError(
                    f"{self.dir / info['file']}: shape {m.shape} {m.dtype} is not the manifest's"
                )
            self._maps[shard] = m
        return m

    def stream_of(self, view_id: str) -> int:
        try:
            return int(self._views[view_id])
        except KeyError:
            raise FeatureCacheError(
                f"view {view_id} is not in the feature cache {self.dir}; rerun goinav encode with it"
            ) from None

    def read(self, view_id: str, start: int, n: int) -> np.ndarray:
        s = self.stream_of(view_id)
        if start < 0 or start + n > self._frames[s]:
            raise FeatureCacheError(f"{view_id}: frames {start}..{start + n - 1} beyond the cached stream")
        r0 = int(self._row[s]) + start
        return np.array(self._map(int(self._shard[s]))[r0 : r0 + n])  # one contiguous copy

    def check_views(self, view_rows: list[dict[str, Any]]) -> None:
        """Every view is cached, on its episode, under the corruption the code draws today."""
        streams = self.manifest["streams"]
        for r in view_rows:
            st = streams[self.stream_of(r["view_id"])]
            pj = _params_json(corruption_of(r["noise"], r["corruption_seed"], r["layout_id"]))
            if st["episode_id"] != r["episode_id"] or _canonical(st["corruption"]) != _canonical(pj):
                raise FeatureCacheError(
                    f"stale feature cache {self.dir}: view {r['view_id']} was encoded under another "
                    "episode or corruption; rerun goinav encode"
                )

    def close(self) -> None:
        self._maps = {}


def _load_manifest(directory: Path) -> dict[str, Any]:
    path = directory / CACHE_MANIFEST
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise FeatureCacheError(f"{path}: unreadable feature-cache manifest ({e})") from None
    need = ("cache_format_version", "encoder_id", "weight_sha256", "dataset_sha256", "dtype", "token_shape",
            "shards", "streams", "views", "content_sha256")  # fmt: skip
    if not isinstance(m, dict) or any(k not in m for k in need):
        raise FeatureCacheError(f"{path}: not a goinav feature-cache manifest")
    if str(m["cache_format_version"]).split(".")[0] != CACHE_FORMAT_VERSION.split(".")[0]:
        raise FeatureCacheError(
            f"{path}: cache format {m['cache_format_version']!r} is not {CACHE_FORMAT_VERSION}"
        )
    if m["dtype"] not in DTYPES:
        raise FeatureCacheError(f"{path}: unknown dtype {m['dtype']!r}")
    if _content_sha256(m) != m["content_sha256"]:
        raise FeatureCacheError(f"{path}: content_sha256 does not match the manifest (edited or corrupt)")
    for sh in m["shards"]:
        f = sh.get("file") if isinstance(sh, dict) else None
        if not isinstance(f, str) or "/" in f or "\\" in f or f.startswith("."):
            raise FeatureCacheError(f"{path}: bad shard file name {f!r}")
    return m


def open_feature_cache(
    root: str | Path, encoder: Any, cache_root: str | Path | None = None, verify: bool = False
) -> FeatureCache:
    """The cache of ``encoder`` (a name or an encoder object) for dataset ``root``, refusing a stale one."""
    enc = _resolve_encoder(encoder)
    base = cache_root_of(root, cache_root)
    directory = base / cache_key(enc)
    name = encoder if isinstance(encoder, str) else enc.encoder_id  # the registry name the CLI takes
    fix = f"rerun `goinav encode -d {root} --encoder {name}" + (
        f" --cache-root {cache_root}`" if cache_root else "`"
    )
    if not (directory / CACHE_MANIFEST).is_file():
        others = sorted(
            p.name
            for p in base.glob(f"{enc.encoder_id}-*")
            if re.fullmatch(re.escape(enc.encoder_id) + "-[0-9a-f]{8}", p.name)
            and (p / CACHE_MANIFEST).is_file()
        )
        if others:
            old = _load_manifest(base / others[0])
            raise FeatureCacheError(
                f"stale feature cache {base / others[0]}: built with {enc.encoder_id} weights "
                f"{old['weight_sha256'][:12]}, the encoder now has {enc.weight_sha256()[:12]}; {fix}"
            )
        raise FeatureCacheError(f"no feature cache for encoder {enc.encoder_id} under {base}; {fix}")
    m = _load_manifest(directory)
    if m["encoder_id"] != enc.encoder_id or m["weight_sha256"] != enc.weight_sha256():
        raise FeatureCacheError(
            f"stale feature cache {directory}: built with {m['encoder_id']} weights {m['weight_sha256'][:12]}, "
            f"the encoder now has {enc.weight_sha256()[:12]}; {fix}"
        )
    ds = read_dataset_sha256(root)
    if m["dataset_sha256"] != ds:
        raise FeatureCacheError(
            f"stale feature cache {directory}: built for dataset {m['dataset_sha256'][:12]}, "
            f"{root} is now {ds[:12]}; {fix}"
        )
    if verify:
        problems = verify_feature_cache(directory)
        if problems:
            raise FeatureCacheError(problems[0])
    return FeatureCache(directory, m)


def verify_feature_cache(directory: str | Path) -> list[str]:
    """Problems (one line each) of a cache directory: manifest, shard sizes and sha256s."""
    directory = Path(directory)
    try:
        m = _load_manifest(directory)
    except FeatureCacheError as e:
        return [str(e)]
    problems = []
    for sh in m["shards"]:
        p = directory / sh["file"]
        if not p.is_file():
            problems.append(f"{p}: missing")
        elif sha256_file(p) != sh["sha256"]:
            problems.append(f"{p}: sha256 differs from {CACHE_MANIFEST} (the tokens changed)")
    return problems
