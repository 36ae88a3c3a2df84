"""Training clips from a dataset root (paper A.2.3 clips, A.2.4 sampling, A.1.4 noise).

A clip is ``clip_len`` consecutive frames k..k+T-1 of a *view* (a physical episode under one
condition, ``views.parquet``). :class:`ClipDataset` is a map-style dataset over every clip of the
selected views; :mod:`goinav_data.sampler` chooses which indices an epoch visits. An item holds
``rgb`` (or ``features``), ``actions``, ``prior``, ``positions``, ``frames`` and the view's
descriptors. Pixels and priors are read with one ``os.preadv`` per frame at the byte ranges of the
indexes; the view's corruption is applied with the simulator's own calls, so the bytes equal what
the simulator renders for that noisy job. Items are pure functions of the index, whatever the
DataLoader worker count.

The item's fields and shapes, and the worker rules: docs/data.md, section "Training clips".
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from goinav_data.cache import open_feature_cache
from goinav_data.index import INDEX_FILES
from goinav_data.integrity import FileChecker, IntegrityError, check_root
from goinav_data.manifest import MANIFEST
from goinav_data.tables import DatasetError, DatasetTables, corruption_of, read_dataset_sha256

# The reader's names stay importable from here (goinav_data.dataset.DatasetError is public API).
__all__ = ["CLIP_LEN", "MIXES", "ClipDataset", "DatasetError", "DatasetTables", "IntegrityError",
           "corruption_of", "mix_views", "read_dataset_sha256"]  # fmt: skip

CLIP_LEN = 4
"""Frames per training clip: "four-frame clips, corresponding to three consecutive action transitions" (A.2.3)."""
MIXES = ("aligned", "variational-90-10")
# -------------------------------------------------------------------------------------- datasets


def mix_views(root: str | Path, mix: str, split: str, verify: bool = True) -> list[str]:
    """Distinct view ids of a named mix in a split (``mixes.parquet``, checked against the manifest
    first unless ``verify`` is off), sorted."""
    import polars as pl

    if mix not in MIXES:
        raise DatasetError(f"unknown mix {mix!r}; choose from {', '.join(MIXES)}")
    if verify and (Path(root) / MANIFEST).is_file():
        FileChecker(root).check(INDEX_FILES["mixes"])
    try:
        m = pl.read_parquet(Path(root) / INDEX_FILES["mixes"]).filter(
            (pl.col("mix") == mix) & (pl.col("split") == split)
        )
    except (OSError, pl.exceptions.PolarsError) as e:
        raise DatasetError(
            f"{root}: cannot read {INDEX_FILES['mixes']} ({' '.join(str(e).split())[:160]})"
        ) from None
    return sorted(set(m["view_id"].to_list()))


class ClipDataset:
    """Clips of ``clip_len`` frames of the views of ``split`` (see the module docstring for items).

    ``mix``: ``"aligned"`` or ``"variational-90-10"`` restricts the views to those the named mix of
    ``mixes.parquet`` uses (pair it with :func:`goinav_data.sampler.mix_sampler`); ``None`` takes
    every view of the split. ``features``: an encoder name or object (``goinav_data.encoders``) whose
    feature cache (``goinav encode``) supplies ``features`` instead of ``rgb``; a stale cache is refused.
    ``cache_root``: where caches live (default ``<root>/.features``). ``with_rgb``: also read pixels
    when features are used. ``views``: an explicit list of view ids (overrides ``mix``). ``verify``:
    check every file before reading it (``goinav_data.integrity``; off only for benchmarks).
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        clip_len: int = CLIP_LEN,
        mix: str | None = "aligned",
        features: Any = None,
        cache_root: str | Path | None = None,
        with_rgb: bool | None = None,
        views: list[str] | None = None,
        verify: bool = True,
    ) -> None:
        import polars as pl

        if isinstance(clip_len, bool) or not isinstance(clip_len, int) or clip_len < 1:
            raise DatasetError(f"clip_len must be a positive int, got {clip_len!r}")
        self.root = check_root(root)
        self.split, self.clip_len, self.mix = split, clip_len, mix
        if views is not None:
            wanted = sorted(set(views))
        elif mix is not None:
            wanted = mix_views(self.root, mix, split, verify=verify)
        else:
            wanted = None
        filt = pl.col("split") == split
        if wanted is not None:
            filt = filt & pl.col("view_id").is_in(wanted)
        self.tables = DatasetTables(self.root, filt, verify=verify)
        v = self.tables.views
        if wanted is not None and v.height != len(wanted):
            missing = sorted(set(wanted) - set(v["view_id"].to_list()))
            raise DatasetError(
                f"{len(missing)} views not in split {split!r} of {self.root}, e.g. {missing[0]}"
            )
        if v.height == 0:
            raise DatasetError(
                f"{self.root}: no views in split {split!r}" + (f" for mix {mix!r}" if mix else "")
            )
        self.view_rows: list[dict[str, Any]] = [
            {k: r[k] for k in ("view_id", "episode_id", "condition", "group", "noise", "map_variant",
                               "policy", "layout_id", "corruption_seed")}
            for r in v.iter_rows(named=True)
        ]  # fmt: skip
        self.view_index = {r["view_id"]: i for i, r in enumerate(self.view_rows)}
        n_frames = np.array([self.tables.episode(r["episode_id"]).n_frames for r in self.view_rows], np.int64)
        for r in self.view_rows:
            if (r["episode_id"], r["map_variant"]) not in self.tables.prior_start:
                raise DatasetError(f"view {r['view_id']}: no local prior {r['map_variant']!r} stored")
        # every file checked once here, in the parent: workers inherit it (goinav_data.integrity)
        self.tables.check_files(sorted({r["episode_id"] for r in self.view_rows}))
        self.view_frames = n_frames
        self.view_clips = np.maximum(n_frames - clip_len + 1, 0)
        self.clip_offsets = np.concatenate([[0], np.cumsum(self.view_clips)]).astype(np.int64)
        self._params: dict[int, Any] = {}
        self.features = None
        if features is not None:
            self.features = open_feature_cache(self.root, features, cache_root=cache_root)
            self.features.check_views(self.view_rows)
        self.with_rgb = (self.features is None) if with_rgb is None else bool(with_rgb)
        if self.features is None and not self.with_rgb:
            raise DatasetError("with_rgb=False needs features")

    # ---- indexing

    def __len__(self) -> int:
        return int(self.clip_offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(view position, start frame) of clip ``index``."""
        n = len(self)
        if isinstance(index, bool) or not isinstance(index, int | np.integer) or not -n <= index < n:
            raise IndexError(f"clip index {index!r} out of range for {n} clips")
        index = int(index) % n
        v = int(np.searchsorted(self.clip_offsets, index, side="right") - 1)
        return v, index - int(self.clip_offsets[v])

    def clip_index(self, view: int | str, start: int) -> int:
        """Inverse of :meth:`locate`."""
        vi = self.view_index[view] if isinstance(view, str) else int(view)
        if not 0 <= start < self.view_clips[vi]:
            raise IndexError(f"view {self.view_rows[vi]['view_id']} has no clip starting at {start}")
        return int(self.clip_offsets[vi]) + int(start)

    def params(self, vi: int):
        """The corruption parameters of view position ``vi`` (cached)."""
        if vi not in self._params:
            r = self.view_rows[vi]
            self._params[vi] = corruption_of(r["noise"], r["corruption_seed"], r["layout_id"])
        return self._params[vi]

    def __getitem__(self, index: int) -> dict[str, Any]:
        vi, k = self.locate(index)
        r = self.view_rows[vi]
        t = self.tables
        T = self.clip_len
        e = t.episode(r["episode_id"])
        s = e.step0 + k
        item: dict[str, Any] = {}
        if self.with_rgb:
            rgb = t.read_rgb(r["episode_id"], k, T)
            params = self.params(vi)
            if params is not None:
                from goinav_sim.corruptions import apply_corruption_batch

                rgb = apply_corruption_batch(rgb, params, first_frame_index=k)
            item["rgb"] = rgb
        if self.features is not None:
            item["features"] = self.features.read(r["view_id"], k, T)
        item["actions"] = np.stack([t.ax[s : s + T - 1], t.az[s : s + T - 1]], axis=1)
        item["prior"] = t.read_prior(r["episode_id"], r["map_variant"], k, T)
        item["positions"] = np.stack([t.x[s : s + T], t.z[s : s + T]], axis=1)
        item["frames"] = np.arange(k, k + T, dtype=np.int64)
        item.update(
            view_id=r["view_id"],
            episode_id=r["episode_id"],
            condition=r["condition"],
            group=r["group"],
            aligned=r["group"] == "aligned",
            noise=r["noise"] or "",
            map_variant=r["map_variant"],
            policy=r["policy"],
            layout_id=int(r["layout_id"]),
            start=int(k),
            index=int(self.clip_offsets[vi]) + int(k),
        )
        return item

    def close(self) -> None:
        self.tables.close()
        if self.features is not None:
            self.features.close()
