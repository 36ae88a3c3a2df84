"""Latents of a world model on validation clips, through the WorldModel interface only (A.2.9).

Task: balanced clips of the validation split (:func:`balanced_indices`), batched as
:class:`ClipBatch` (:func:`dataset_batches`; tests build them by hand), encoded step by step with
``diagnostic_parts`` (persistent SSM state, and per-step reset for Table 26), one-step predictions
with ``rollout``, the geometry perturbation with ``fuse`` (Table 13), and for windows of 1 + 8 frames
the autoregressive predictions h = 1..8 (Table 22) from the first frame. Tokens are mean-pooled (A.2.9) except Z_g and the
corrected geometry, whose K tokens are each an observation (Table 15): Z_g at a clip's first frame,
the corrected geometry at its last, where the SSM has seen the clip. Probe targets come from the
positions, the episode's goal and physical barrier and the view's map barrier (``physical_boxes[0]``,
``map_boxes[0]``, docs/contracts.md) and the local prior query itself.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

HORIZON = 8
"""Longest prediction horizon probed (Table 22) and the CEM horizon (A.2.6)."""


class NoParts(ValueError):
    """The model's ``diagnostic_parts`` returns None: it exposes no latents."""


@dataclass
class ClipBatch:
    """B clips of T frames: model inputs and what the probes regress on."""

    obs: np.ndarray
    """(B, T, 256, 384) float tokens or (B, T, 256, 256, 3) uint8 RGB."""
    prior: np.ndarray
    """(B, T, P, 5) local prior queries (agent-centred x, y, z, walkable, deformable)."""
    actions: np.ndarray
    """(B, T - 1, 2) displacements executed between the frames, metres."""
    positions: np.ndarray
    """(B, T, 2) agent (x, z), metres."""
    layout: np.ndarray
    """(B,) layout ids (the probes' cross-validation groups)."""
    goal: np.ndarray
    """(B, 2) goal (x, z)."""
    wall_physical: np.ndarray
    """(B, 4) primary barrier as built: cx, cz, size_x, size_z."""
    wall_map: np.ndarray
    """(B, 4) primary barrier as the map has it."""
    condition: list[str] = field(default_factory=list)


def _pool(z: torch.Tensor | None) -> np.ndarray | None:
    """(B, d) or (B, N, d) -> (B, d) float64: the A.2.9 mean pool over tokens."""
    if z is None:
        return None
    z = z.double()
    return (z.mean(1) if z.ndim == 3 else z).cpu().numpy()


def _tensor(a: np.ndarray, device) -> torch.Tensor:
    t = torch.as_tensor(np.ascontiguousarray(a))
    return t.to(device) if t.dtype == torch.uint8 else t.float().to(device)


def _stack_frames(frames: list[np.ndarray | None]) -> np.ndarray | None:
    return None if frames[0] is None else np.stack(frames, 1)


def prior_targets(prior: np.ndarray) -> dict[str, np.ndarray]:
    """Per query (..., P, 5): ``nonwalkable_fraction`` and the offset (``nearest_dx``, ``nearest_dz``)
    to its nearest non-walkable point in the x-z plane (NaN where the query holds none)."""
    nonwalk = prior[..., 3] < 0.5
    d2 = np.where(nonwalk, prior[..., 0] ** 2 + prior[..., 2] ** 2, np.inf)
    k = np.argmin(d2, axis=-1)
    has = np.isfinite(np.take_along_axis(d2, k[..., None], -1)[..., 0])
    dx = np.take_along_axis(prior[..., 0], k[..., None], -1)[..., 0].astype(np.float64)
    dz = np.take_along_axis(prior[..., 2], k[..., None], -1)[..., 0].astype(np.float64)
    return {
        "nonwalkable_fraction": nonwalk.mean(-1).astype(np.float64),
        "nearest_dx": np.where(has, dx, np.nan),
        "nearest_dz": np.where(has, dz, np.nan),
    }


def frame_targets(b: ClipBatch) -> dict[str, np.ndarray]:
    """Probe targets (B, T) of every frame: Table 4's wall and mismatch, Table 22's nine, the query's."""
    pos = b.positions.astype(np.float64)
    t = pos.shape[1]
    x, z = pos[..., 0], pos[..., 1]

    def per_frame(v):
        return np.repeat(np.asarray(v, np.float64)[:, None], t, 1)

    gx, gz = per_frame(b.goal[:, 0]), per_frame(b.goal[:, 1])
    wx, wz = per_frame(b.wall_physical[:, 0]), per_frame(b.wall_physical[:, 1])
    half = per_frame(b.wall_physical[:, 2] / 2.0)
    out = {
        # Table 4 (A.2.9): physical wall centre relative to the agent, physical minus map barrier
        "wall_x": wx - x,
        "wall_z": wz - z,
        "mismatch_x": per_frame(b.wall_physical[:, 0] - b.wall_map[:, 0]),
        "mismatch_z": per_frame(b.wall_physical[:, 1] - b.wall_map[:, 1]),
        # Table 22's nine, world frame
        "agent_x": x,
        "agent_z": z,
        "goal_x": gx,
        "goal_z": gz,
        "goal_distance": np.hypot(gx - x, gz - z),
        "wall_center_x": wx,
        "wall_center_z": wz,
        "wall_left_x": wx - half,
        "wall_right_x": wx + half,
    }
    out.update(prior_targets(b.prior))
    return out


TABLE22_TARGETS = ("agent_x", "agent_z", "goal_x", "goal_z", "goal_distance", "wall_center_x",
                   "wall_center_z", "wall_left_x", "wall_right_x")  # fmt: skip


@dataclass
class ClipLatents:
    """What :func:`collect_clips` gathers over n clips of T frames (pooled latents (n, T, d))."""

    zo: np.ndarray
    fused: np.ndarray
    pred_h1: np.ndarray
    """(n, T - 1, d): frame t + 1 predicted from frame t and a_t."""
    zg: np.ndarray | None
    zg_tokens: np.ndarray | None
    """(n K, d): the K tokens of Z_g at each clip's first frame."""
    zg_hat: np.ndarray | None
    zg_hat_tokens: np.ndarray | None
    """(n K, d): the corrected geometry tokens at each clip's last frame."""
    hidden: np.ndarray | None
    hidden_reset: np.ndarray | None
    """(n, T, d): the SSM state when it is reset before every step (A.8)."""
    delta_fused: np.ndarray | None
    delta_pred: np.ndarray | None
    targets: dict[str, np.ndarray]
    layout: np.ndarray
    """(n, T): the layout of each frame."""
    conditions: list[str]
    prior0: np.ndarray | None = None
    """(n, P, 5) float32: each clip's first local prior query (the stage-0 latent-use probe's input)."""
    correction_fused: np.ndarray | None = None
    """(n, T): the relative change of the fused latent when the SSM's corrected tokens Zhat_g are
    replaced by the raw Z_g (the corrector's whole effect on z_f); None without an SSM on Z_g."""
    correction_pred: np.ndarray | None = None
    """(n, T - 1): the same for the one-step prediction."""


@torch.no_grad()
def _encode(wm, b: ClipBatch, device, reset: bool, frames: tuple[int, ...] | None = None) -> dict[str, list]:
    """Step through the frames with the state carried over (``frames`` None) and, with ``reset``,
    A.8's reset-state step beside it; or encode only ``frames``, each from a fresh state."""
    obs, prior = _tensor(b.obs, device), _tensor(b.prior, device)
    actions = _tensor(b.actions, device)
    steps: dict[str, list] = {k: [] for k in ("z_o", "z_g", "z_g_hat", "h", "z_f", "h_reset")}
    # a frozen encoder's Z_g may be handed back in (uses_cached_geometry): the reset step reuses it
    reuse_zg = type(wm).uses_cached_geometry(wm.cfg)
    state = None
    for t in range(obs.shape[1]) if frames is None else frames:
        a_prev = actions[:, t - 1] if t > 0 else None
        parts = wm.diagnostic_parts(obs[:, t], prior[:, t], state=state, a_prev=a_prev)
        if parts is None:
            raise NoParts(
                f"{type(wm).__name__} exposes no latents to diagnose (implement WorldModel.diagnostic_parts)"
            )
        state = (parts.get("state") or None) if frames is None else None
        for k in ("z_o", "z_g", "z_g_hat", "h", "z_f"):
            steps[k].append(parts.get(k))
        if reset and parts.get("h") is not None:
            # A.8's reset-state step: the same observation and action from the initial state
            geo = (
                dict(z_g=parts["z_g"])
                if reuse_zg and parts.get("z_g") is not None
                else dict(prior=prior[:, t])
            )
            fresh = parts if t == 0 else wm.diagnostic_parts(obs[:, t], state=None, a_prev=a_prev, **geo)
            steps["h_reset"].append(fresh["h"])
    return steps


@torch.no_grad()
def collect_clips(wm, batches: Iterable[ClipBatch], device="cpu") -> ClipLatents:
    """Encode every clip frame by frame, predict one step ahead, perturb the geometry (module doc)."""
    acc: dict[str, list] = {}
    targets: dict[str, list] = {}
    layouts, conds = [], []

    def add(k, v):
        if v is not None:
            acc.setdefault(k, []).append(v)

    for b in batches:
        s = _encode(wm, b, device, reset=True)
        n, t = b.actions.shape[0], b.actions.shape[1] + 1
        actions = _tensor(b.actions, device)
        add("zo", _stack_frames([_pool(z) for z in s["z_o"]]))
        add("fused", _stack_frames([_pool(z) for z in s["z_f"]]))
        preds = [wm.rollout(s["z_f"][k], actions[:, k : k + 1])[:, 0] for k in range(t - 1)]
        add("pred_h1", _stack_frames([_pool(p) for p in preds]))
        if s["z_g"][0] is not None:
            add("zg", _stack_frames([_pool(z) for z in s["z_g"]]))
            add("zg_tokens", s["z_g"][0].double().flatten(0, 1).cpu().numpy())
        if s["z_g_hat"][0] is not None:
            add("zg_hat", _stack_frames([_pool(z) for z in s["z_g_hat"]]))
            add("zg_hat_tokens", s["z_g_hat"][-1].double().flatten(0, 1).cpu().numpy())
        if s["h"][0] is not None:
            add("hidden", _stack_frames([_pool(z) for z in s["h"]]))
            add("hidden_reset", _stack_frames([_pool(z) for z in s["h_reset"]]))
        df, dp = _perturb(wm, s, actions, preds)
        add("delta_fused", df)
        add("delta_pred", dp)
        cf, cp = _uncorrected(wm, s, actions, preds)
        add("correction_fused", cf)
        add("correction_pred", cp)
        for k, v in frame_targets(b).items():
            targets.setdefault(k, []).append(v)
        layouts.append(np.repeat(np.asarray(b.layout)[:, None], t, 1))
        conds.extend(b.condition or [""] * n)
        add("prior0", np.asarray(b.prior[:, 0], np.float32))
    if not layouts:
        raise ValueError("no clips to collect")

    def cat(k):
        return np.concatenate(acc[k]) if k in acc else None

    return ClipLatents(
        zo=cat("zo"), fused=cat("fused"), pred_h1=cat("pred_h1"), zg=cat("zg"), zg_tokens=cat("zg_tokens"),
        zg_hat=cat("zg_hat"), zg_hat_tokens=cat("zg_hat_tokens"), hidden=cat("hidden"),
        hidden_reset=cat("hidden_reset"), delta_fused=cat("delta_fused"), delta_pred=cat("delta_pred"),
        targets={k: np.concatenate(v) for k, v in targets.items()}, layout=np.concatenate(layouts),
        conditions=conds, prior0=cat("prior0"), correction_fused=cat("correction_fused"),
        correction_pred=cat("correction_pred"),
    )  # fmt: skip


def _perturb(wm, s: dict, actions: torch.Tensor, preds: list) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Table 13: the corrected geometry tokens of clip i fused with clip (i - 1)'s (a cyclic shift
    over the batch: a permutation with no fixed point), visual tokens and actions fixed; the
    relative change of the fused latent and of its one-step prediction, per (clip, frame)."""
    if s["z_g_hat"][0] is None or s["z_g_hat"][0].shape[0] < 2:
        return None, None
    return _fusion_change(wm, s, [z_hat.roll(1, 0) for z_hat in s["z_g_hat"]], actions, preds)


def _uncorrected(
    wm, s: dict, actions: torch.Tensor, preds: list
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The SSM corrector's effect (3.3, A.2.1): each frame fused with its raw geometry tokens Z_g in
    place of the corrected Zhat_g = Z_g + gamma C_t, visual tokens and actions fixed; the relative
    change of the fused latent and of its one-step prediction, per (clip, frame). None for a model
    without an SSM on a geometry latent (no hidden state, or the observation-only SSM's no Z_g)."""
    if s["h"][0] is None or s["z_g"][0] is None:
        return None, None
    return _fusion_change(wm, s, s["z_g"], actions, preds)


def _fusion_change(
    wm, s: dict, geometry: list, actions: torch.Tensor, preds: list
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Each frame's visual tokens fused with ``geometry`` (per frame) in place of the tokens the
    model fused: the relative change of the fused latent (n, T) and of its one-step prediction
    (n, T - 1); None, None for a model whose ``fuse`` has no geometry branch."""
    df, dp = [], []
    for k, (z_o, z_geo, z_f) in enumerate(zip(s["z_o"], geometry, s["z_f"], strict=True)):
        z_tilde = wm.fuse(z_o, z_geo)
        if z_tilde is None:
            return None, None
        df.append(_rel(z_tilde, z_f))
        if k < actions.shape[1]:
            dp.append(_rel(wm.rollout(z_tilde, actions[:, k : k + 1])[:, 0], preds[k]))
    return np.stack(df, 1), np.stack(dp, 1)


def _rel(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
    a, b = a.double().flatten(1), b.double().flatten(1)
    return ((a - b).norm(dim=1) / b.norm(dim=1).clamp_min(1e-12)).cpu().numpy()


@dataclass
class WindowLatents:
    """Windows of 1 + H frames: predictions (n, H, d) from frame 0, and the encoded latents (n, 2, d)
    of frames 0 and H."""

    fused: np.ndarray
    pred: np.ndarray
    zo: np.ndarray
    zg: np.ndarray | None
    zg_hat: np.ndarray | None
    hidden: np.ndarray | None
    targets: dict[str, np.ndarray]
    """(n, 1 + H) per target."""
    layout: np.ndarray
    pred_swapped: np.ndarray | None = None
    """(n, H, d): each window's actions rolled out from the previous window's first frame of its batch
    (NaN for a batch of one): what ``context_use`` compares ``pred`` with."""


@torch.no_grad()
def collect_windows(wm, batches: Iterable[ClipBatch], device="cpu") -> WindowLatents:
    """Encode each window's first and last frame, each from a fresh state (as a CEM solve starts from
    an observation and is compared with an encoded goal), and roll the predictor out from the first
    with the recorded actions: the prediction at h is compared with frame h (Table 22); and with the
    same actions from the batch's previous window's first frame (``pred_swapped``). Encoding only
    two of the nine frames keeps the default run's geometry-encoder passes to 2 per window."""
    acc: dict[str, list] = {}
    targets: dict[str, list] = {}
    layouts = []
    for b in batches:
        s = _encode(wm, b, device, reset=False, frames=(0, b.actions.shape[1]))
        actions = _tensor(b.actions, device)
        pred = wm.rollout(s["z_f"][0], actions)
        acc.setdefault("pred", []).append(_pool(pred.flatten(0, 1)).reshape(pred.shape[0], pred.shape[1], -1))
        # the same actions from another window's start: how much the rollout depends on where it starts
        if len(pred) > 1:
            swapped = _pool(wm.rollout(s["z_f"][0].roll(1, 0), actions).flatten(0, 1)).reshape(
                acc["pred"][-1].shape
            )
        else:  # a window alone in its batch has no other start
            swapped = np.full_like(acc["pred"][-1], np.nan)
        acc.setdefault("pred_swapped", []).append(swapped)
        for k, name in (
            ("z_f", "fused"),
            ("z_o", "zo"),
            ("z_g", "zg"),
            ("z_g_hat", "zg_hat"),
            ("h", "hidden"),
        ):
            if s[k][0] is not None:
                acc.setdefault(name, []).append(_stack_frames([_pool(z) for z in s[k]]))
        for k, v in frame_targets(b).items():
            targets.setdefault(k, []).append(v)
        layouts.append(np.asarray(b.layout))
    if not layouts:
        raise ValueError("no windows to collect")

    def cat(k):
        return np.concatenate(acc[k]) if k in acc else None

    return WindowLatents(
        fused=cat("fused"), pred=cat("pred"), zo=cat("zo"), zg=cat("zg"), zg_hat=cat("zg_hat"),
        hidden=cat("hidden"), targets={k: np.concatenate(v) for k, v in targets.items()},
        layout=np.concatenate(layouts), pred_swapped=cat("pred_swapped"),
    )  # fmt: skip


# ------------------------------------------------------------------------------ the dataset side


def balanced_indices(conditions: list[str], n: int, seed: int = 0) -> np.ndarray:
    """``n`` clip indices balanced across conditions (A.2.9): each condition's clips in a seeded
    random order, dealt round-robin over the sorted conditions until n are taken (or all are)."""
    rng = np.random.default_rng(seed)
    by: dict[str, list[int]] = {}
    for i, c in enumerate(conditions):
        by.setdefault(c, []).append(i)
    queues = [list(rng.permutation(by[c])) for c in sorted(by)]
    out: list[int] = []
    while len(out) < n and any(queues):
        for q in queues:
            if q and len(out) < n:
                out.append(int(q.pop(0)))
    return np.asarray(sorted(out), dtype=np.int64)


def clip_conditions(ds) -> list[str]:
    """The condition of every clip index of a ``goinav_data.ClipDataset``."""
    return [c for vi, r in enumerate(ds.view_rows) for c in [r["condition"]] * int(ds.view_clips[vi])]


def clip_groups(ds, conditions: list[str]) -> dict[str, np.ndarray]:
    """Per group of the scorer (``eval.score.group_masks``: aligned, inconsistent and A.1.6's
    marginals), which of the clips with these ``conditions`` belong to it, as (n,) booleans. A
    condition the dataset's views do not name belongs to none."""
    import polars as pl

    from eval.score import group_masks

    views = ds.tables.views.select(
        pl.col("condition").alias("job_id"), "group", "geometry", "deformable", "noise"
    )
    masks = group_masks(views.unique("job_id", keep="first", maintain_order=True))
    member = {r.pop("job_id"): r for r in masks.iter_rows(named=True)}
    names = [c for c in masks.columns if c != "job_id"]
    return {g: np.array([bool(member.get(c, {}).get(g, False)) for c in conditions]) for g in names}


def episode_meta(root: str | Path) -> dict[str, dict[str, Any]]:
    """Per episode: goal and primary physical barrier, from ``episodes.parquet``."""
    import polars as pl

    cols = ["episode_id", "goal_x", "goal_z", "physical_boxes"]
    df = pl.read_parquet(Path(root) / "episodes.parquet", columns=cols)
    return {r["episode_id"]: r for r in df.iter_rows(named=True)}


def _box(b: dict) -> list[float]:
    return [float(b["cx"]), float(b["cz"]), float(b["size_x"]), float(b["size_z"])]


def dataset_batches(ds, indices: np.ndarray, batch_size: int = 64) -> Iterator[ClipBatch]:
    """:class:`ClipBatch` es of a ``ClipDataset`` (features when it reads a cache, else RGB)."""
    meta = episode_meta(ds.root)
    maps = {
        r["view_id"]: r["map_boxes"]
        for r in ds.tables.views.select("view_id", "map_boxes").iter_rows(named=True)
    }
    for start in range(0, len(indices), batch_size):
        items = [ds[int(i)] for i in indices[start : start + batch_size]]
        key = "features" if "features" in items[0] else "rgb"
        eps = [meta[it["episode_id"]] for it in items]
        yield ClipBatch(
            obs=np.stack([it[key] for it in items]),
            prior=np.stack([it["prior"] for it in items]).astype(np.float32),
            actions=np.stack([it["actions"] for it in items]).astype(np.float32),
            positions=np.stack([it["positions"] for it in items]),
            layout=np.array([it["layout_id"] for it in items]),
            goal=np.array([[e["goal_x"], e["goal_z"]] for e in eps], dtype=np.float64),
            wall_physical=np.array([_box(e["physical_boxes"][0]) for e in eps]),
            wall_map=np.array([_box(maps[it["view_id"]][0]) for it in items]),
            condition=[it["condition"] for it in items],
        )
