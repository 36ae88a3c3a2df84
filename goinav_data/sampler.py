"""Deterministic, DDP-aware clip samplers for the A.2.4 condition mixes (``mixes.parquet``).

:class:`AlignedSampler` (mix ``aligned``): each draw picks an aligned condition by the mix's
weights (a third each) and a clip uniformly among its clips, with repeats.
:class:`CycleSampler` (mix ``variational-90-10``): walks the stored 90/10 cycle in ``position``
order, continuing across epochs, with a uniform start frame per entry.
An epoch's index list is a function of (mix table, views, ``seed``, epoch), computed in the main
process; with ``world_size`` > 1 rank r takes every ``world_size``-th entry, like
``torch.utils.data.DistributedSampler``. Call ``set_epoch(e)`` at the start of each epoch.

Epoch lengths, the paper's text and the padding rule: docs/data.md, section "Samplers".
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from goinav_data.dataset import ClipDataset, DatasetError
from goinav_data.index import INDEX_FILES

SALT_ALIGNED = 0x414C4731  # "ALG1"
SALT_CYCLE = 0x43594331  # "CYC1"


def _mix_table(root: Path, mix: str, split: str):
    import polars as pl

    m = pl.read_parquet(root / INDEX_FILES["mixes"]).filter(
        (pl.col("mix") == mix) & (pl.col("split") == split)
    )
    if m.height == 0:
        raise DatasetError(f"{root}: mix {mix!r} has no entries in split {split!r}")
    return m.sort("position")


def _mix_clip_count(root: Path, mix: str, split: str, clip_len: int) -> int:
    """Clips of the distinct views of a mix (from ``views.n_steps``; the dataset need not hold them)."""
    import polars as pl

    ids = set(_mix_table(root, mix, split)["view_id"].to_list())
    v = pl.read_parquet(root / INDEX_FILES["views"], columns=["view_id", "n_steps"]).filter(
        pl.col("view_id").is_in(sorted(ids))
    )
    return int(np.maximum(v["n_steps"].to_numpy() + 1 - clip_len + 1, 0).sum())


class _MixSampler:
    """Shared epoch/rank logic; subclasses build the epoch's global index list."""

    def __init__(
        self,
        dataset: ClipDataset,
        seed: int = 0,
        num_samples: int | None = None,
        rank: int = 0,
        world_size: int = 1,
        drop_last: bool = False,
    ) -> None:
        if world_size < 1 or not 0 <= rank < world_size:
            raise DatasetError(f"rank {rank} / world_size {world_size} is not a valid DDP placement")
        self.dataset, self.seed = dataset, int(seed)
        self.rank, self.world_size, self.drop_last = int(rank), int(world_size), bool(drop_last)
        self.root = Path(dataset.root)
        self.epoch = 0
        self.num_samples = self._default_samples() if num_samples is None else int(num_samples)
        if self.num_samples < 1:
            raise DatasetError("num_samples must be >= 1")

    def _default_samples(self) -> int:
        raise NotImplementedError

    def epoch_indices(self, epoch: int) -> np.ndarray:
        """The global (all ranks) clip indices of an epoch, int64 (num_samples,)."""
        raise NotImplementedError

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def _rank_count(self) -> int:
        n, w = self.num_samples, self.world_size
        return n // w if self.drop_last else -(-n // w)

    def rank_indices(self, epoch: int | None = None) -> np.ndarray:
        idx = self.epoch_indices(self.epoch if epoch is None else epoch)
        total = self._rank_count() * self.world_size
        if total > len(idx):
            idx = np.resize(idx, total)  # wrap around, as DistributedSampler pads
        return idx[:total][self.rank :: self.world_size]

    def __iter__(self):
        return iter(int(i) for i in self.rank_indices())

    def __len__(self) -> int:
        return self._rank_count()

    def _positions(self, view_ids: list[str]) -> np.ndarray:
        missing = [v for v in view_ids if v not in self.dataset.view_index]
        if missing:
            raise DatasetError(
                f"the dataset does not hold view {missing[0]} of the mix (build it with the same mix)"
            )
        return np.array([self.dataset.view_index[v] for v in view_ids], np.int64)


class AlignedSampler(_MixSampler):
    """``aligned``: conditions by the mix's weights, clips uniform within a condition, with repeats."""

    mix = "aligned"

    def __init__(self, dataset: ClipDataset, **kw) -> None:
        m = _mix_table(Path(dataset.root), self.mix, dataset.split)
        self._views = m["view_id"].to_list()
        self._conds = m["condition"].to_list()
        self._weights = m["weight"].to_numpy().astype(np.float64)
        super().__init__(dataset, **kw)  # sizes the epoch from self._views (_default_samples)
        self._vpos = self._positions(self._views)
        cond_w: dict[str, float] = {}
        for c, w in zip(self._conds, self._weights, strict=True):
            cond_w[c] = cond_w.get(c, 0.0) + float(w)
        clips: dict[str, list[np.ndarray]] = {}
        for c, vp in sorted(set(zip(self._conds, self._vpos.tolist(), strict=True))):
            n = int(dataset.view_clips[vp])
            if n:
                clips.setdefault(c, []).append(dataset.clip_offsets[vp] + np.arange(n, dtype=np.int64))
        conds = sorted(clips)
        if not conds:
            raise DatasetError(f"mix {self.mix!r}: no view has a clip of {dataset.clip_len} frames")
        self.conditions = conds
        self.condition_clips = [np.concatenate(clips[c]) for c in conds]
        w = np.array([cond_w[c] for c in conds], np.float64)
        self.condition_probs = w / w.sum()

    def _default_samples(self) -> int:
        return int(
            sum(self.dataset.view_clips[v] for v in sorted(set(self._positions(self._views).tolist())))
        )

    def epoch_indices(self, epoch: int) -> np.ndarray:
        rng = np.random.default_rng([self.seed, SALT_ALIGNED, int(epoch)])
        c = rng.choice(len(self.conditions), size=self.num_samples, p=self.condition_probs)
        u = rng.random(self.num_samples)
        out = np.empty(self.num_samples, np.int64)
        for i, pool in enumerate(self.condition_clips):
            sel = c == i
            out[sel] = pool[np.minimum((u[sel] * len(pool)).astype(np.int64), len(pool) - 1)]
        return out


class CycleSampler(_MixSampler):
    """``variational-90-10``: the stored deterministic cycle, walked in order across epochs."""

    mix = "variational-90-10"

    def __init__(self, dataset: ClipDataset, **kw) -> None:
        m = _mix_table(Path(dataset.root), self.mix, dataset.split)
        if not np.array_equal(m["position"].to_numpy(), np.arange(m.height)):
            raise DatasetError(f"{INDEX_FILES['mixes']}: {self.mix} positions are not 0..{m.height - 1}")
        self.cycle_views = m["view_id"].to_list()
        self.cycle_conditions = m["condition"].to_list()
        super().__init__(dataset, **kw)
        vpos = self._positions(self.cycle_views)
        keep = dataset.view_clips[vpos] > 0  # a view shorter than a clip cannot be sampled
        if not keep.any():
            raise DatasetError(f"mix {self.mix!r}: no view has a clip of {dataset.clip_len} frames")
        self._vpos = vpos[keep]
        self._nclips = dataset.view_clips[self._vpos].astype(np.int64)
        self._first = dataset.clip_offsets[self._vpos].astype(np.int64)

    @property
    def cycle_length(self) -> int:
        return len(self._vpos)

    def _default_samples(self) -> int:
        return _mix_clip_count(self.root, "aligned", self.dataset.split, self.dataset.clip_len)

    def epoch_indices(self, epoch: int) -> np.ndarray:
        n = self.num_samples
        g = int(epoch) * n + np.arange(n, dtype=np.int64)
        e = g % self.cycle_length
        u = np.random.default_rng([self.seed, SALT_CYCLE, int(epoch)]).random(n)
        return self._first[e] + np.minimum((u * self._nclips[e]).astype(np.int64), self._nclips[e] - 1)


SAMPLERS = {"aligned": AlignedSampler, "variational-90-10": CycleSampler}


def mix_sampler(dataset: ClipDataset, mix: str | None = None, **kw) -> _MixSampler:
    """The sampler of ``mix`` (default: the dataset's own mix) over ``dataset``'s clips."""
    mix = mix or dataset.mix
    if mix not in SAMPLERS:
        raise DatasetError(f"no sampler for mix {mix!r}; choose from {', '.join(SAMPLERS)}")
    return SAMPLERS[mix](dataset, **kw)
