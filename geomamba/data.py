"""Batch sources of ``geomamba.train`` over a GOI-NAV dataset root (paper A.2.2, A.2.4, A.2.5).

The glue between the file-agnostic trainer and ``goinav_data``: :class:`TrainData` opens one
``ClipDataset`` per split over the views of both mixes, reading a feature cache or raw RGB, and
offers ``train_batches(phase, epoch)`` (the phase's condition mix, sharded by rank),
``val_batches(phase, epoch)`` (always the epoch-0 draw of ``val``) and ``point_batches(epoch)``
(stage 0: every stored local query once per epoch). With a frozen geometry encoder, Z_g of every
(episode, map variant) is computed once, eagerly, in the training thread and batches carry ``z_g``.
Every source is a pure function of (config seed, phase, epoch), so exact resume replays it.
:func:`prior_inputs` builds the full-map and drifted geometry inputs of A.5.3 and A.5.4.

Mix shares, the cached-Z_g rules, point subsets and the drift decision: docs/training.md, section
"Batch sources".
"""

from __future__ import annotations

import functools
import json
import queue
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geomamba.config import GeoMambaConfig
from geomamba.drift import episode_drift
from geomamba.pointenc import full_map_input, full_map_sample, select_points
from geomamba.world_model import get_model_class
from goinav_sim.constants import PRIOR_QUERY_POINTS

SALT_POINTS = 0x50545331  # "PTS1"
SALT_MIXED = 0x4D495831  # "MIX1"
SALT_STAGE0 = 0x53543031  # "ST01"
SALT_REVERSE = 0x52455631  # "REV1"
FREE_MOTION = 0.01
"""Metres: a clip whose every block's displacement is its action to this is free motion, which
played backwards is the same physics (``reverse_clip``)."""
PREFETCH = 2  # batches assembled ahead of the training step


def is_free_motion(item: dict) -> bool:
    """Whether every block of a clip moved the agent by its action, to :data:`FREE_MOTION` (no
    contact, no clipping): then the reversed clip is what the scene would show."""
    moved = np.diff(np.asarray(item["positions"], np.float64), axis=0)
    return bool(np.abs(moved - np.asarray(item["actions"], np.float64)).max() <= FREE_MOTION)


def reverse_clip(item: dict) -> dict:
    """A ``ClipDataset`` item played backwards: its per-frame fields (pixels or features, local
    queries, positions, frame indices) in reverse order, its actions the displacements between
    the reversed positions (a free-motion clip's negated actions, reversed). Geometry read later
    by frame index follows the reversed ``frames``. Only for free-motion clips (:func:`is_free_motion`):
    a contact does not play backwards."""
    out = dict(item)
    for k in ("rgb", "features", "prior", "positions", "frames"):
        if k in item:
            out[k] = np.ascontiguousarray(np.asarray(item[k])[::-1])
    out["actions"] = np.diff(out["positions"], axis=0).astype(np.float32)
    return out


def _boxes_key(map_boxes) -> str:
    """Canonical JSON of a map's boxes (box structs of docs/contracts.md): the cache key of its full-map sample."""
    keys = ("kind", "cx", "cz", "size_x", "size_z", "height")
    return json.dumps([{k: b[k] for k in keys} for b in map_boxes], sort_keys=True)


@functools.lru_cache(maxsize=64)
def _full_map_sample(boxes_key: str) -> np.ndarray:
    from goinav_sim.prior import build_prior

    pts = full_map_sample(build_prior(json.loads(boxes_key)), PRIOR_QUERY_POINTS)
    pts.setflags(write=False)
    return pts


def prior_inputs(map_boxes, positions, geometry_input: str = "local") -> np.ndarray:
    """The geometry encoder's 1024-point input at each (x, z) row of ``positions`` (T, 2) of the map
    ``map_boxes``: float32 (T, 1024, 5). ``local``: the 1 m prior query ``PriorQuery.query`` (A.1.1);
    ``full_world`` / ``full_agent``: ``full_map_input`` of the map's fixed voxel subsample (A.5.3).
    Shared by the training loader and the closed-loop adapter (``eval.wm_adapter``), so both feed the
    encoder the same function of (map, position); fewer ``geometry.points`` are taken later, by
    ``select_points`` (model and loader alike)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
    if geometry_input == "local":
        from goinav_sim.prior import PriorQuery

        return PriorQuery.from_boxes(map_boxes).query_many(pos)
    if geometry_input not in ("full_world", "full_agent"):
        raise ValueError(f"geometry input {geometry_input!r}: expected local, full_world or full_agent")
    sample = _full_map_sample(_boxes_key(map_boxes))
    out = np.empty((len(pos), *sample.shape), dtype=np.float32)
    for t, p in enumerate(pos):  # one cheap translation per frame
        out[t] = full_map_input(sample, p, geometry_input)
    return out


class DataError(ValueError):
    """A dataset, split or setting the training loader cannot use (one-line message)."""


@dataclass
class DataStats:
    """Seconds the consumer spent blocked on the next batch, and how many batches it took."""

    wait_s: float = 0.0
    batches: int = 0

    def reset(self) -> None:
        self.wait_s, self.batches = 0.0, 0


def shard(indices: np.ndarray, rank: int, world_size: int) -> np.ndarray:
    """Rank ``rank``'s share of an epoch's global index list, padded by wrapping to a multiple of
    ``world_size`` (as ``torch.utils.data.DistributedSampler``): disjoint shards of equal length."""
    n = -(-len(indices) // world_size) * world_size
    if n > len(indices):
        indices = np.resize(indices, n)
    return indices[rank::world_size]


class MixedSampler:
    """A condition mix of inconsistent share ``fraction`` other than the stored cycle's (A.10 ladder).

    Of an epoch's ``num_samples`` draws exactly ``round(fraction * num_samples)`` are inconsistent: the
    cycle's inconsistent entries in cycle order, continuing across epochs (start frame uniform over the
    view's clips); the others are the aligned sampler's draws of that epoch; which positions are which
    is a permutation from ``default_rng([seed, SALT_MIXED, epoch])``.
    """

    def __init__(self, aligned, cycle, fraction: float, seed: int, num_samples: int) -> None:
        if not 0.0 < fraction <= 1.0:
            raise DataError(f"variational fraction {fraction} must be in (0, 1]")
        self.aligned, self.fraction, self.seed = aligned, float(fraction), int(seed)
        self.num_samples = int(num_samples)
        groups = cycle.dataset.view_rows
        inc = np.array([groups[v]["group"] != "aligned" for v in cycle._vpos], bool)
        if not inc.any():
            raise DataError("the variational-90-10 mix holds no inconsistent clips in this split")
        self._first = cycle._first[inc]
        self._nclips = cycle._nclips[inc]

    def epoch_indices(self, epoch: int) -> np.ndarray:
        n = self.num_samples
        k = int(round(self.fraction * n))
        rng = np.random.default_rng([self.seed, SALT_MIXED, int(epoch)])
        slot = np.zeros(n, bool)
        slot[rng.permutation(n)[:k]] = True
        out = np.empty(n, np.int64)
        out[~slot] = self.aligned.epoch_indices(epoch)[: n - k]
        e = (int(epoch) * k + np.arange(k, dtype=np.int64)) % len(self._first)
        u = rng.random(k)
        out[slot] = self._first[e] + np.minimum((u * self._nclips[e]).astype(np.int64), self._nclips[e] - 1)
        return out


def _prefetch(
    make: Callable[[Any], Any], jobs: list[Any], stats: DataStats, on_next: Callable[[], None] | None
) -> Iterator[Any]:
    """Yield ``make(job)`` for each job, computed by a background thread up to PREFETCH ahead.
    The time between asking for an item and getting it is added to ``stats.wait_s``; ``on_next`` runs
    each time the consumer asks for the next item (a training step has just finished)."""
    q: queue.Queue = queue.Queue(maxsize=PREFETCH)
    stop = threading.Event()
    done = object()

    def worker() -> None:
        try:
            for job in jobs:
                if stop.is_set():
                    return
                item = make(job)
                while not stop.is_set():
                    try:
                        q.put((True, item), timeout=0.1)
                        break
                    except queue.Full:
                        continue
            q.put((True, done))
        except BaseException as exc:  # re-raised in the consumer's thread
            q.put((False, exc))

    thread = threading.Thread(target=worker, name="goinav-batches", daemon=True)
    thread.start()
    try:
        while True:
            if on_next is not None:
                on_next()
            t0 = time.perf_counter()
            ok, item = q.get()
            stats.wait_s += time.perf_counter() - t0
            if not ok:
                raise item
            if item is done:
                return
            stats.batches += 1
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a worker waiting on a full queue
            try:
                q.get_nowait()
            except queue.Empty:
                pass
            thread.join(timeout=0.05)


class TrainData:
    """The three batch sources of ``geomamba.train.train`` for one dataset root (module docstring).

    ``features``: None (raw RGB for the model's vision encoder) or a ``goinav_data`` frozen encoder
    (name or object) whose feature cache supplies 384-wide tokens. ``epoch_clips``: clips per training
    epoch (default: the mixes' own sizes, A.2.5). ``on_batch``: called whenever the trainer asks for
    the next batch (progress display). ``run_dir``: the training run (where stage 0 leaves the frozen
    geometry encoder, for the cached geometry tokens); ``device``: where to compute them.
    """

    def __init__(
        self,
        root: str | Path,
        cfg: GeoMambaConfig,
        features: Any = None,
        cache_root: str | Path | None = None,
        epoch_clips: int | None = None,
        on_batch: Callable[[], None] | None = None,
        run_dir: str | Path | None = None,
        device: str | torch.device | None = None,
        log: Callable[[str], None] | None = None,
    ) -> None:
        from goinav_data.dataset import DatasetError, IntegrityError, mix_views

        self.root, self.cfg = Path(root), cfg
        self.seed = int(cfg.train.seed)
        self.epoch_clips = epoch_clips
        self.on_batch = on_batch
        self.stats = DataStats()
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.log = log or (lambda msg: None)
        g = cfg.geometry
        self.cache_z_g = get_model_class(cfg.model).uses_cached_geometry(cfg)
        self._geo = None  # the frozen geometry encoder, once stage 0 has written it
        self._zg: dict[tuple[str, str], torch.Tensor] = {}
        self._zg_lock = threading.Lock()
        self.zg_seconds = 0.0
        self.geometry_input = g.input
        self.drift_radius = float(cfg.odometry.train_radius)
        # local input without drift: the stored queries serve (module docstring); else prior_inputs
        self.stored_queries = g.input == "local" and self.drift_radius <= 0.0
        self._maps: dict[tuple[str, str], list] = {}
        self._drift: dict[str, np.ndarray] = {}
        try:
            views = {
                s: sorted(
                    set(mix_views(self.root, "aligned", s))
                    | set(mix_views(self.root, "variational-90-10", s))
                )
                for s in ("train", "val")
            }
        except IntegrityError:
            raise
        except DatasetError as e:
            raise DataError(str(e)) from None
        if not views["train"]:
            raise DataError(f"{self.root}: the mixes list no training views")
        self.datasets = {}
        for split, ids in views.items():
            if ids:
                self.datasets[split] = self._open(split, ids, features, cache_root)
        ds = self.datasets["train"]
        if ds.features is not None and ds.features.token_shape[-1] != 384:
            raise DataError(
                f"feature cache {ds.features.dir.name} holds {ds.features.token_shape[-1]}-wide tokens; "
                "the model reads 384-wide DINOv2 tokens (use dinov2 or pixelpool-384)"
            )
        if ds.features is not None and ds.features.token_shape[0] != 256:
            raise DataError(
                f"feature cache {ds.features.dir.name} holds {ds.features.token_shape[0]} tokens, not 256"
            )
        if not self.stored_queries:
            for d in self.datasets.values():
                maps = d.tables.views.select("episode_id", "map_variant", "map_boxes")
                for r in maps.iter_rows(named=True):
                    self._maps.setdefault((r["episode_id"], r["map_variant"]), r["map_boxes"])
        self._samplers: dict[tuple, Any] = {}

    def _open(self, split, ids, features, cache_root):
        from goinav_data.dataset import ClipDataset, DatasetError, IntegrityError

        try:
            return ClipDataset(
                self.root, split, clip_len=self.cfg.train.clip_frames, views=ids, features=features,
                cache_root=cache_root,
            )  # fmt: skip
        except IntegrityError:
            raise  # keeps its type: the CLI reports a corrupt file as a failed check (exit 1)
        except DatasetError as e:
            raise DataError(str(e)) from None

    @property
    def uses_features(self) -> bool:
        return self.datasets["train"].features is not None

    # ---- samplers

    def cycle_fraction(self, split: str = "train") -> float:
        """The inconsistent share of the stored ``variational-90-10`` cycle of a split."""
        cyc = self._sampler(split, "cycle", 0, 1)
        rows = cyc.dataset.view_rows
        return float(np.mean([rows[v]["group"] != "aligned" for v in cyc._vpos]))

    def _sampler(self, split: str, kind: str, rank: int, world: int):
        from goinav_data.sampler import AlignedSampler, CycleSampler

        key = (split, kind, rank, world)
        if key not in self._samplers:
            ds = self.datasets[split]
            n = self.epoch_clips if split == "train" else None
            cls = AlignedSampler if kind == "aligned" else CycleSampler
            try:
                self._samplers[key] = cls(ds, seed=self.seed, num_samples=n, rank=rank, world_size=world)
            except Exception as e:  # DatasetError or a malformed mix table
                raise DataError(f"{split} split, {cls.mix} mix: {e}") from None
        return self._samplers[key]

    def epoch_indices(self, split: str, fraction: float, epoch: int) -> np.ndarray:
        """Global clip indices of one epoch of the mix with inconsistent share ``fraction``."""
        aligned = self._sampler(split, "aligned", 0, 1)
        if fraction <= 0.0:
            return aligned.epoch_indices(epoch)
        cycle = self._sampler(split, "cycle", 0, 1)
        if abs(fraction - self.cycle_fraction(split)) < 0.5 / cycle.cycle_length + 1e-9:
            return cycle.epoch_indices(epoch)  # the paper's fixed 90/10 cycle (A.2.4)
        key = (split, "mixed", fraction)
        if key not in self._samplers:
            self._samplers[key] = MixedSampler(aligned, cycle, fraction, self.seed, cycle.num_samples)
        return self._samplers[key].epoch_indices(epoch)

    def batches_per_epoch(self, split: str, fraction: float, world_size: int = 1) -> int:
        n = len(shard(self.epoch_indices(split, fraction, 0), 0, world_size))
        b = self.rank_batch(world_size)
        return -(-n // b)

    def rank_batch(self, world_size: int) -> int:
        return max(1, self.cfg.train.batch_size // world_size)

    # ---- batches

    def _collate(self, split: str, job: tuple[int, np.ndarray]) -> dict[str, torch.Tensor]:
        epoch, idx = job
        ds = self.datasets[split]
        items = [ds[int(i)] for i in idx]
        share = self.cfg.train.reverse_fraction
        if split == "train" and share > 0:
            draw = [
                np.random.default_rng([self.seed, SALT_REVERSE, int(epoch), int(i)]).random() for i in idx
            ]
            items = [
                reverse_clip(it) if u < share and is_free_motion(it) else it
                for it, u in zip(items, draw, strict=True)
            ]
        batch: dict[str, torch.Tensor] = {}
        if ds.features is not None:
            batch["tokens"] = torch.from_numpy(np.stack([it["features"] for it in items]))
        else:
            batch["rgb"] = torch.from_numpy(np.stack([it["rgb"] for it in items]))
        if self._geo is not None:
            batch["z_g"] = torch.stack(
                [self.z_g(ds.tables, it["episode_id"], it["map_variant"])[it["frames"]] for it in items]
            )
        else:
            if self.stored_queries:
                prior = np.stack([it["prior"] for it in items])
            else:
                prior = np.stack(
                    [
                        self.queries(ds.tables, it["episode_id"], it["map_variant"], it["frames"])
                        for it in items
                    ]
                )
            if self.cfg.geometry.frozen:
                prior = np.ascontiguousarray(select_points(prior, self.cfg.geometry.points))
            else:
                prior = self._subsample(prior, epoch, idx)
            batch["prior"] = torch.from_numpy(prior)
        batch["actions"] = torch.from_numpy(np.stack([it["actions"] for it in items]).astype(np.float32))
        batch["aligned"] = torch.tensor([bool(it["aligned"]) for it in items], dtype=torch.bool)
        return batch

    def queries(self, tables, episode_id: str, map_variant: str, frames) -> np.ndarray:
        """The geometry inputs (len(frames), 1024, 5) float32 of (episode, map variant) at ``frames``:
        the stored local queries, or :func:`prior_inputs` of the pair's map at the (drifted) frame
        positions (module docstring)."""
        frames = np.asarray(frames, dtype=np.int64).reshape(-1)
        e = tables.episode(episode_id)
        if len(frames) and (frames.min() < 0 or frames.max() >= e.n_frames):
            raise DataError(f"{episode_id}: frames outside 0..{e.n_frames - 1}")
        if self.stored_queries:
            out = np.empty((len(frames), PRIOR_QUERY_POINTS, 5), np.float32)
            for i, f in enumerate(frames):
                out[i] = tables.read_prior(episode_id, map_variant, int(f), 1)[0]
            return out
        try:
            boxes = self._maps[(episode_id, map_variant)]
        except KeyError:
            raise DataError(f"{episode_id}: no map boxes for map variant {map_variant!r}") from None
        rows = e.step0 + frames
        pos = np.stack([tables.x[rows], tables.z[rows]], axis=1)
        if self.drift_radius > 0.0:
            pos = pos + self.drift(episode_id, e.n_frames)[frames]
        return prior_inputs(boxes, pos, self.geometry_input)

    def drift(self, episode_id: str, n_frames: int) -> np.ndarray:
        """The episode's fixed training drift walk (n_frames, 2) (``geomamba.drift.episode_drift``)."""
        hit = self._drift.get(episode_id)
        if hit is None or len(hit) != n_frames:
            o = self.cfg.odometry
            hit = episode_drift(self.seed, episode_id, n_frames, self.drift_radius, o.sigma)
            self._drift[episode_id] = hit  # a pure function of its key: a racing thread writes the same
        return hit

    def _subsample(self, prior: np.ndarray, epoch: int, keys: np.ndarray) -> np.ndarray:
        """(B, T, 1024, 5) -> (B, T, geometry.points, 5) (module docstring); unchanged at 1024."""
        p = self.cfg.geometry.points
        b, t, n, _ = prior.shape
        if p >= n:
            return prior
        sel = np.empty((b, t, p), np.int64)
        for i, key in enumerate(keys):  # one generator per clip: a pure function of (epoch, clip)
            rng = np.random.default_rng([self.seed, SALT_POINTS, int(epoch), int(key)])
            sel[i] = np.argsort(rng.random((t, n)), axis=1)[:, :p]
        return np.take_along_axis(prior, sel[..., None], axis=2)

    def geometry_weights(self) -> Path | None:
        if self.cfg.geometry.weights:
            return Path(self.cfg.geometry.weights)
        return None if self.run_dir is None else self.run_dir / "geometry_encoder.safetensors"

    def prepare_geometry(self) -> bool:
        """Load the frozen stage-0 geometry encoder for the cached geometry tokens (module docstring)
        if the config allows and its weights exist; True when batches carry ``z_g``. Idempotent."""
        if self._geo is not None:
            return True
        path = self.geometry_weights()
        if not self.cache_z_g or path is None or not path.is_file():
            return False
        from safetensors import safe_open

        from geomamba.pointenc import GeometryEncoder, encoder_state

        cfg = self.cfg
        with torch.random.fork_rng(devices=[]):  # its throw-away init must not shift the training RNG
            enc = GeometryEncoder.from_config(cfg)
        with safe_open(str(path), framework="pt") as f:
            state = encoder_state({k: f.get_tensor(k) for k in f.keys()})
        enc.load_state_dict(state, strict=True)
        self._geo = enc.to(self.device).eval().requires_grad_(False)
        pairs = sorted(
            {
                (r["episode_id"], r["map_variant"]): ds.tables
                for ds in self.datasets.values()
                for r in ds.view_rows
            }.items()
        )
        what = "stored"
        if not self.stored_queries:
            drift = f", drifted r = {self.drift_radius} m" if self.drift_radius > 0 else ""
            what = f"{self.geometry_input}{drift}"
        self.log(f"geometry tokens: encoding the {len(pairs)} {what} query sequences once")
        for (episode_id, map_variant), tables in pairs:
            self.z_g(tables, episode_id, map_variant)
        return True

    def z_g(self, tables, episode_id: str, map_variant: str) -> torch.Tensor:
        """Z_g (n_frames, K, d) float32 of every stored local query (or configured geometry input,
        module docstring) of (episode, map variant), computed once, from that pair's frames alone (so
        the bytes never depend on which batch asked first)."""
        key = (episode_id, map_variant)
        with self._zg_lock:
            hit = self._zg.get(key)
        if hit is not None:
            return hit
        t0 = time.perf_counter()
        n = tables.episode(episode_id).n_frames
        pts = select_points(
            self.queries(tables, episode_id, map_variant, np.arange(n)), self.cfg.geometry.points
        )
        pts = torch.from_numpy(np.ascontiguousarray(pts)).to(self.device)
        with torch.no_grad():
            zg = self._geo(pts).float().cpu()
        with self._zg_lock:
            self._zg[key] = zg
            self.zg_seconds += time.perf_counter() - t0
        return zg

    def _batches(self, split: str, phase: dict, epoch: int, draw_epoch: int) -> Iterator[dict]:
        self.prepare_geometry()
        rank, world = int(phase.get("rank", 0)), int(phase.get("world_size", 1))
        idx = shard(self.epoch_indices(split, float(phase["variational_fraction"]), draw_epoch), rank, world)
        b = self.rank_batch(world)
        jobs = [(epoch, idx[i : i + b]) for i in range(0, len(idx), b)]
        return _prefetch(lambda job: self._collate(split, job), jobs, self.stats, self.on_batch)

    def train_batches(self, phase: dict, epoch: int) -> Iterator[dict]:
        return self._batches("train", phase, epoch, epoch)

    def val_batches(self, phase: dict, epoch: int) -> Iterator[dict]:
        # The epoch-0 draw every time: each validation scores the same clips.
        return self._batches("val", phase, 0, 0)

    @property
    def has_val(self) -> bool:
        return "val" in self.datasets

    # ---- stage 0

    def prior_frames(self) -> np.ndarray:
        """(n, 2) int64 (train view position, frame) of every distinct stored local query of the
        training views (one representative view per (episode, map variant)), or of
        ``geometry.pretrain_clouds`` of them."""
        ds = self.datasets["train"]
        seen: dict[tuple[str, str], int] = {}
        for vi, r in enumerate(ds.view_rows):
            seen.setdefault((r["episode_id"], r["map_variant"]), vi)
        vis = np.array(sorted(seen.values()), np.int64)
        counts = ds.view_frames[vis]
        frames = np.stack([np.repeat(vis, counts), np.concatenate([np.arange(c) for c in counts])], 1)
        k = int(self.cfg.geometry.pretrain_clouds)
        if 0 < k < len(frames):  # one draw for all epochs, in stored order
            frames = frames[
                np.sort(np.random.default_rng([self.seed, SALT_STAGE0]).permutation(len(frames))[:k])
            ]
        return frames

    def point_batches_per_epoch(self, world_size: int = 1) -> int:
        n = len(shard(np.arange(len(self.prior_frames())), 0, world_size))
        return -(-n // max(1, self.cfg.geometry.pretrain_batch // world_size))

    def point_source(self, rank: int = 0, world_size: int = 1) -> Callable[[int], Iterator[torch.Tensor]]:
        """``point_batches(epoch)`` for stage 0 on rank ``rank`` of ``world_size``."""
        frames = self.prior_frames()
        ds = self.datasets["train"]
        b = max(1, self.cfg.geometry.pretrain_batch // world_size)

        def load(job):
            epoch, sel = job
            rows = frames[sel]
            pts = np.stack(
                [
                    self.queries(
                        ds.tables, ds.view_rows[v]["episode_id"], ds.view_rows[v]["map_variant"], [f]
                    )[0]
                    for v, f in rows
                ]
            )
            return torch.from_numpy(self._subsample(pts[:, None], epoch, sel)[:, 0])

        def batches(epoch: int) -> Iterator[torch.Tensor]:
            order = np.random.default_rng([self.seed, SALT_STAGE0, int(epoch)]).permutation(len(frames))
            mine = shard(order, rank, world_size)
            jobs = [(epoch, mine[i : i + b]) for i in range(0, len(mine), b)]
            return _prefetch(load, jobs, self.stats, self.on_batch)

        # the cosine schedule's length: rank 0's count, so that every rank follows the same schedule
        batches.per_epoch = self.point_batches_per_epoch(world_size)  # type: ignore[attr-defined]
        return batches

    def close(self) -> None:
        for ds in self.datasets.values():
            ds.close()
