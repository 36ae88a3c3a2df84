"""From collected latents to the diagnostics sections (A.2.9, A.7, A.8; Tables 4, 13, 15, 21, 22, 26).

Each function returns plain dicts of numbers where a metric that cannot be computed is a
:class:`Missing` carrying its reason; :func:`eval.diagnose.report.contract` turns those into the
JSON contract's ``null`` + ``<name>_reason`` pairs. :func:`warnings` states the conditions a user
must not miss.
"""

from __future__ import annotations

import numpy as np

from eval.diagnose import metrics as M
from eval.diagnose.collect import HORIZON, TABLE22_TARGETS, ClipLatents, WindowLatents
from eval.diagnose.metrics import Missing

LATENTS = ("zg", "zo", "zg_hat", "fused", "pred_h1", "pred_h8", "hidden")
"""The representations of ``stats`` and ``cka``."""
ERANK_FLOOR = 0.05
"""Warn when the effective rank of Z_o or the fused latent is below this share of its width (issue 15)."""
DELTA_FUSED_FLOOR = 0.01
"""Warn when permuting the geometry moves the fused latent by less than this (Table 13's Delta_fused)."""
CONTEXT_USE_FLOOR = 0.1
"""Warn when the h = 8 prediction's ``context_use`` is below this: a tenth of the spread two unrelated
starts would give, so the rollout is nearly a function of the actions alone."""
ZG_SPREAD_FLOOR = 1e-3
"""Warn when Z_g's mean feature std is below this share of its RMS value: a constant geometry latent."""
LATENT_USE_FLOOR = 0.01
"""Warn when Chamfer from a shuffled Z_g exceeds Chamfer from its own by less than this share
(``geomamba.pointenc.LATENT_USE_FLOOR``, the trainer's stage-0 warning)."""


def _missing_block(names, reason: str) -> dict:
    return {k: Missing(reason) for k in names}


def _or_missing(value, reason: str):
    return Missing(reason) if value is None else value


def _stat(z: np.ndarray | None, reason: str) -> dict:
    if z is None:
        return _missing_block(("erank", "feature_std", "width", "n"), reason)
    z = z.reshape(-1, z.shape[-1])
    return {
        "erank": _or_missing(M.effective_rank(z), "fewer than 2 observations"),
        "feature_std": _or_missing(M.feature_std(z), "fewer than 2 observations"),
        "width": int(z.shape[-1]),
        "n": int(z.shape[0]),
    }


NO_GEOMETRY = "the model has no geometry branch"
NO_SSM = "the model has no SSM corrector (no hidden state)"


def representation_stats(c: ClipLatents, w: WindowLatents | None, w_reason: str, latent_use) -> dict:
    """Table 15 and 21's statistics of every latent; ``latent_use`` from :func:`stage0_latent_use`."""
    return {
        "zg": _stat(c.zg_tokens, NO_GEOMETRY),
        "zo": _stat(c.zo, "no visual tokens"),
        "zg_hat": _stat(c.zg_hat_tokens, NO_GEOMETRY),
        "fused": _stat(c.fused, "no fused latent"),
        "pred_h1": _stat(c.pred_h1, "no predictions"),
        "pred_h8": _stat(None if w is None else w.pred[:, HORIZON - 1], w_reason),
        "hidden": _stat(c.hidden, NO_SSM),
        "open_loop_h8": _open_loop(w, w_reason),
        "context_use": _context_use(w, w_reason),
        "geometry_latent_use": latent_use,
    }


def _context_use(w: WindowLatents | None, reason: str) -> dict:
    """Per horizon h: E||p - p'||^2 / (2 tr Cov(p)), p the prediction from a window's own first frame, p'
    from another window's with the same actions. About 1: two starts give predictions as far apart as
    two unrelated ones; 0: the rollout is a function of the actions alone, so the CEM ranks action
    sequences the same way wherever the agent is (docs/diagnostics.md)."""
    keys = [f"h{h + 1}" for h in range(HORIZON)]
    if w is None or w.pred_swapped is None:
        return _missing_block((*keys, "n"), reason or "no swapped-context rollouts")
    keep = ~np.isnan(w.pred_swapped).any(axis=(1, 2))
    p, q = w.pred[keep].astype(np.float64), w.pred_swapped[keep].astype(np.float64)  # (n, H, d)
    if len(p) < 2:
        return _missing_block((*keys, "n"), "fewer than 2 windows with a swapped context")
    out: dict = {}
    for h, key in enumerate(keys):
        var = float(np.var(p[:, h], axis=0).sum())
        gap = float(np.mean(np.sum(np.square(p[:, h] - q[:, h]), axis=-1)))
        out[key] = gap / (2 * var) if var > 0 else Missing("the predictions do not vary")
    out["n"] = int(len(p))
    return out


def _open_loop(w: WindowLatents | None, reason: str) -> dict:
    """The h = 8 prediction's mean squared error against the encoded frame 8, over the error of
    predicting every window the mean frame-8 latent: below 1 the rollout carries information about
    where the actions lead, 1 or more means it is no better than the mean (a collapsed predictor)."""
    if w is None:
        return _missing_block(("relative_mse", "mse", "n"), reason)
    pred, target = _flat(w.pred[:, HORIZON - 1]), _flat(w.fused[:, 1])
    err = float(np.mean(np.square(pred - target)))
    base = float(np.mean(np.square(target - target.mean(0))))
    rel = err / base if base > 0 else Missing("the encoded frame-8 latents do not vary")
    return {"relative_mse": rel, "mse": err, "n": int(len(target))}


def _flat(z: np.ndarray) -> np.ndarray:
    return z.reshape(-1, z.shape[-1])


def probes(c: ClipLatents, w: WindowLatents | None, w_reason: str) -> dict:
    """Table 4 (five-fold CV grouped by layout), Table 22 (held-out layouts, horizons 0..8), and
    the Z_o / Z_g probes (held-out layouts)."""
    tg = {k: v.reshape(-1) for k, v in c.targets.items()}
    groups = c.layout.reshape(-1)
    t4 = ("wall_x", "wall_z", "mismatch_x", "mismatch_z")
    out: dict = {"fused": {k: M.cv_probe(_flat(c.fused), tg[k], groups) for k in t4}}
    out["hidden"] = (
        {k: M.cv_probe(_flat(c.hidden), tg[k], groups) for k in t4}
        if c.hidden is not None
        else {k: _missing_block(("r", "r2"), NO_SSM) for k in t4}
    )
    out["zo"] = {k: M.holdout_probe(_flat(c.zo), tg[k], groups) for k in ("agent_x", "agent_z")}
    if c.zg is None:
        out["zg"] = {k: _missing_block(("r", "r2"), NO_GEOMETRY) for k in
                     ("agent_x", "agent_z", "nearest_obstacle", "nonwalkable_fraction")}  # fmt: skip
    else:
        zg = _flat(c.zg)
        out["zg"] = {
            k: M.holdout_probe(zg, tg[k], groups) for k in ("agent_x", "agent_z", "nonwalkable_fraction")
        }
        has = np.isfinite(tg["nearest_dx"])
        if has.sum() < 4:
            out["zg"]["nearest_obstacle"] = _missing_block(
                ("r", "r2"), "fewer than 4 queries hold a non-walkable point"
            )
        else:
            px = M.holdout_probe(zg[has], tg["nearest_dx"][has], groups[has])
            pz = M.holdout_probe(zg[has], tg["nearest_dz"][has], groups[has])
            out["zg"]["nearest_obstacle"] = {
                "r": _mean_or_missing([px["r"], pz["r"]], px.get("reason") or pz.get("reason")),
                "r2": _mean_or_missing([px["r2"], pz["r2"]], px.get("reason") or pz.get("reason")),
                "n": int(px["n"]),
            }
    out["horizon"] = _horizon_probes(w, w_reason)
    return out


def _mean_or_missing(values, reason):
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if len(vals) == len(values) else Missing(reason or "a component is undefined")


def _horizon_probes(w: WindowLatents | None, reason: str) -> dict:
    """Table 22: a probe per horizon h on the fused latent predicted h steps from frame 0 (h = 0:
    the encoded one), each target at the frame predicted; ``mean_r2`` over the nine targets."""
    out = {}
    for h in range(HORIZON + 1):
        if w is None:
            out[f"h{h}"] = {"mean_r2": Missing(reason)}
            continue
        z = w.fused[:, 0] if h == 0 else w.pred[:, h - 1]
        res = {k: M.holdout_probe(z, w.targets[k][:, h], w.layout) for k in TABLE22_TARGETS}
        r2 = [v["r2"] for v in res.values() if v["r2"] is not None]
        res["mean_r2"] = (
            float(np.mean(r2)) if r2 else Missing("every target is constant on the held-out layouts")
        )
        out[f"h{h}"] = res
    return out


NO_CORRECTION = "the model has no SSM corrector on a geometry latent"


def perturbation(c: ClipLatents, groups: dict[str, np.ndarray] | None = None) -> dict:
    """Table 13's Delta_fused and Delta_pred, means over (clip, frame); and the SSM corrector's own
    effect, ``correction_fused`` and ``correction_pred``: the same relative changes when the
    corrected tokens are replaced by the raw Z_g (:func:`eval.diagnose.collect._uncorrected`).
    ``correction_fused_by_group``: correction_fused over the clips of each of ``groups`` (per-clip
    masks, :func:`eval.diagnose.collect.clip_groups`), to see whether the corrector moves more
    where the map and the scene disagree (3.3)."""
    if c.correction_fused is None:
        out = _missing_block(
            ("correction_fused", "correction_pred", "correction_fused_by_group"), NO_CORRECTION
        )
    else:
        out = {"correction_fused": float(c.correction_fused.mean()),
               "correction_pred": float(c.correction_pred.mean()),
               "correction_fused_by_group": _by_group(c.correction_fused, groups)}  # fmt: skip
    if c.delta_fused is None:
        why = NO_GEOMETRY if c.zg_hat is None else "fewer than 2 clips in a batch to permute across"
        return {**_missing_block(("delta_fused", "delta_pred"), why), **out}
    return {"delta_fused": float(c.delta_fused.mean()), "delta_pred": float(c.delta_pred.mean()),
            "n": int(c.delta_fused.size), **out}  # fmt: skip


def _by_group(per_clip: np.ndarray, groups: dict[str, np.ndarray] | None) -> dict | Missing:
    """Mean of ``per_clip`` (n, T) over the clips of each group, with the group's clip count."""
    if not groups:
        return Missing("no condition groups given")
    out: dict = {}
    for g, mask in groups.items():
        out[g] = float(per_clip[mask].mean()) if mask.any() else Missing("no clip of this group")
        out[f"{g}_clips"] = int(mask.sum())
    return out


def cka(c: ClipLatents, w: WindowLatents | None, w_reason: str) -> dict:
    """Centered linear CKA of each pair of representations (upper triangle, ``cka[a][b]``): frames
    1..T-1 of the clips (where the one-step prediction exists); pred_h8 against the latents of the
    window's frame 8 encoded from a fresh state."""
    frames = {"zo": c.zo, "zg": c.zg, "zg_hat": c.zg_hat, "fused": c.fused, "hidden": c.hidden}
    here = {k: (None if v is None else _flat(v[:, 1:])) for k, v in frames.items()}
    here["pred_h1"] = _flat(c.pred_h1)
    why = {"zg": NO_GEOMETRY, "zg_hat": NO_GEOMETRY, "hidden": NO_SSM}
    out: dict = {}
    for i, a in enumerate(LATENTS):
        row = {}
        for b in LATENTS[i + 1 :]:
            if "pred_h8" in (a, b):
                other = b if a == "pred_h8" else a
                if w is None:
                    row[b] = Missing(w_reason)
                    continue
                enc = {"zo": w.zo, "zg": w.zg, "zg_hat": w.zg_hat, "fused": w.fused, "hidden": w.hidden}.get(
                    other
                )
                if other == "pred_h1":
                    row[b] = Missing("pred_h1 and pred_h8 come from different samples")
                elif enc is None:
                    row[b] = Missing(why.get(other, "not collected"))
                else:
                    row[b] = _or_missing(
                        M.linear_cka(enc[:, -1], w.pred[:, HORIZON - 1]), "a constant latent"
                    )
                continue
            x, y = here.get(a), here.get(b)
            if x is None or y is None:
                row[b] = Missing(why.get(a if x is None else b, "not collected"))
            else:
                row[b] = _or_missing(M.linear_cka(x, y), "a constant latent")
        if row:
            out[a] = row
    return out


def history(c: ClipLatents) -> dict:
    """Table 26: persistent against per-step reset SSM states at each frame of the clips."""
    t = c.zo.shape[1]
    if c.hidden is None:
        return {
            f"t{k}": _missing_block(("cka", "mse", "erank_persistent", "erank_reset"), NO_SSM)
            for k in range(t)
        }
    out = {}
    for k in range(t):
        p, r = c.hidden[:, k], c.hidden_reset[:, k]
        out[f"t{k}"] = {
            "cka": _or_missing(M.linear_cka(p, r), "a constant hidden state"),
            "mse": M.mse(p, r),
            "erank_persistent": _or_missing(M.effective_rank(p), "fewer than 2 clips"),
            "erank_reset": _or_missing(M.effective_rank(r), "fewer than 2 clips"),
        }
    return out


def warnings(stats: dict, pert: dict, rank: dict, zg_rms: float | None) -> list[str]:
    """Plain sentences for the states a user must not miss (issue 15, 'What to build' 7)."""
    out = []
    use = stats.get("geometry_latent_use")
    if isinstance(use, float) and use < 1.0 + LATENT_USE_FLOOR:
        out.append(f"The geometry decoder ignores Z_g: Chamfer from a shuffled Z_g is {use:.3f} x the cloud's own "
                   "(1.0 = ignored); the frozen encoder hands the world model no geometry.")  # fmt: skip
    zg_std = stats["zg"]["feature_std"]
    if isinstance(zg_std, float) and zg_rms is not None and zg_std <= ZG_SPREAD_FLOOR * max(zg_rms, 1e-12):
        out.append(f"Z_g is constant across observations (mean feature std {zg_std:.2e}, RMS {zg_rms:.2e}): "
                   "the geometry branch carries nothing.")  # fmt: skip
    for key, label in (("zo", "Z_o"), ("fused", "The fused latent")):
        s = stats[key]
        if isinstance(s["erank"], float) and s["erank"] < ERANK_FLOOR * s["width"]:
            out.append(f"{label} has effective rank {s['erank']:.2f}, below {ERANK_FLOOR:.0%} of its width "
                       f"{s['width']}: a collapsed representation.")  # fmt: skip
    h8 = stats.get("context_use", {}).get(f"h{HORIZON}")
    if isinstance(h8, float) and h8 < CONTEXT_USE_FLOOR:
        out.append(f"The h = {HORIZON} rollout hardly depends on where it starts (context_use.h{HORIZON} {h8:.3f} < "
                   f"{CONTEXT_USE_FLOOR}): the CEM's terminal cost ranks action sequences by the actions alone, "
                   "the same at every state.")  # fmt: skip
    df = pert.get("delta_fused")
    if isinstance(df, float) and df < DELTA_FUSED_FLOOR:
        out.append(f"The geometry does not move the fused latent: Delta_fused {df:.2%} < {DELTA_FUSED_FLOOR:.0%} "
                   "when the corrected geometry is permuted across clips.")  # fmt: skip
    fused = rank.get("fused", {})
    if isinstance(fused.get("spearman"), float) or isinstance(fused.get("spearman"), int):
        if not M.better_than_chance(fused["spearman"], fused.get("spearman_se")):
            se = fused.get("spearman_se")
            out.append(f"The CEM objective does not rank candidates better than chance: Spearman with the physical "
                       f"oracle {fused['spearman']:+.3f}" + (f" (standard error {se:.3f})" if se else "") + ".")  # fmt: skip
    return out
