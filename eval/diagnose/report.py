"""The diagnostics files: ``diagnostics.json`` (the contract, docs/diagnostics.md), ``diagnostics.md``
and the plots, plus the table ``goinav diagnose`` prints.

:func:`contract` turns :class:`~eval.diagnose.analyze.Missing` values (and metric dicts' ``reason``)
into ``null`` with a sibling ``<name>_reason`` string, so every metric is a number or null with a reason.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from eval.diagnose.analyze import Missing

TOP_LEVEL = ("model", "checkpoint_sha256", "dataset_sha256", "clips", "stats", "probes", "perturbation",
             "cka", "ranking", "history", "warnings")  # fmt: skip
"""The contract's top-level keys, in order (issue 15)."""
HEADLINES = (
    "stats.zg.erank", "stats.zg.feature_std", "stats.zo.erank", "stats.fused.erank", "stats.pred_h8.erank",
    "stats.context_use.h8", "stats.geometry_latent_use", "probes.zg.nearest_obstacle.r2", "probes.zg.nonwalkable_fraction.r2",
    "probes.zo.agent_x.r2", "probes.zo.agent_z.r2", "probes.fused.wall_x.r", "probes.fused.wall_z.r",
    "perturbation.delta_fused", "ranking.fused.spearman",
)  # fmt: skip
"""Paths whose meaning never changes across versions (scripts read them)."""
FORMAT_VERSION = 1


def contract(obj: Any) -> Any:
    """JSON-ready copy: Missing -> None plus ``<key>_reason``; a dict's ``reason`` explains its Nones;
    NaN and inf become None too (with a reason)."""
    if isinstance(obj, dict):
        default = obj.get("reason")
        out: dict = {}
        for k, v in obj.items():
            if k == "reason":
                continue
            if isinstance(v, Missing):
                out[k], out[f"{k}_reason"] = None, v.reason
            elif isinstance(v, float) and not math.isfinite(v):
                out[k], out[f"{k}_reason"] = None, f"not finite ({v})"
            elif v is None:
                out[k] = None
                out[f"{k}_reason"] = default or "not computed"
            else:
                out[k] = contract(v)
        return out
    if isinstance(obj, list | tuple):
        return [contract(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, str):
        return obj.item()
    return obj


def headline(doc: dict, path: str):
    """The value at a dotted path of a diagnostics JSON (None when null)."""
    cur: Any = doc
    for part in path.split("."):
        cur = cur[part]
    return cur


def _fmt(v) -> str:
    if v is None:
        return "null"
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def table(doc: dict) -> str:
    """The headline values as a plain two-column table (what the command prints)."""
    rows = [(p, _fmt(headline(doc, p))) for p in HEADLINES]
    w = max(len(p) for p, _ in rows)
    lines = [f"{doc['model']['name']} ({doc['model']['class']}), {doc['clips']['n']} clips"]
    lines += [f"  {p:<{w}}  {v}" for p, v in rows]
    lines += [f"  warning: {s}" for s in doc["warnings"]] or ["  no warnings"]
    return "\n".join(lines)


def _md_rows(d: dict, prefix: str = "") -> list[str]:
    rows = []
    for k, v in d.items():
        if k.endswith("_reason"):
            continue
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            rows += _md_rows(v, name + ".")
        elif isinstance(v, list) and len(v) > 8:  # per-start rows, grids: only in the JSON
            rows.append(f"| {name} | ({len(v)} values: diagnostics.json) |")
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for i, item in enumerate(v):
                rows += _md_rows(item, f"{name}.{i}.")
        elif v is None:
            rows.append(f"| {name} | null ({d.get(k + '_reason', '')}) |")
        else:
            rows.append(f"| {name} | {_fmt(v)} |")
    return rows


def markdown(doc: dict) -> str:
    m = doc["model"]
    lines = [f"# Diagnostics of {m['name']}", "",
             f"Checkpoint `{m['checkpoint']}` (sha256 {doc['checkpoint_sha256'][:12]}), dataset sha256 "
             f"{doc['dataset_sha256'][:12]}, {doc['clips']['n']} validation clips. Definitions: docs/diagnostics.md.", "",
             "## Warnings", ""]  # fmt: skip
    lines += [f"- {s}" for s in doc["warnings"]] or ["None."]
    lines += ["", "## Headline values", "", "| path | value |", "|---|---|"]
    lines += [f"| {p} | {_fmt(headline(doc, p))} |" for p in HEADLINES]
    for section in ("stats", "probes", "perturbation", "cka", "ranking", "history"):
        lines += ["", f"## {section}", "", "| metric | value |", "|---|---|"] + _md_rows(doc[section])
    return "\n".join(lines) + "\n"


def plots(doc: dict, out: Path) -> list[Path]:
    """Effective ranks, Table 22's R^2 against the horizon, the CKA matrix: PNGs in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    files = []
    stats = {k: v for k, v in doc["stats"].items() if isinstance(v, dict)}
    names = [k for k, v in stats.items() if v.get("erank") is not None]
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.bar(names, [stats[k]["erank"] for k in names])
    ax.set_ylabel("effective rank (A.2.9)")
    ax.set_title(doc["model"]["name"])
    fig.tight_layout()
    files.append(out / "erank.png")
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)

    hz = doc["probes"]["horizon"]
    xs = [int(k[1:]) for k in hz if hz[k].get("mean_r2") is not None]
    fig, ax = plt.subplots(figsize=(5, 3))
    ax.plot(xs, [hz[f"h{h}"]["mean_r2"] for h in xs], marker="o")
    ax.set_xlabel("prediction horizon h")
    ax.set_ylabel("mean probe R² (Table 22)")
    fig.tight_layout()
    files.append(out / "probe_horizon.png")
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)

    keys = list(doc["cka"]) + [k for row in doc["cka"].values() for k in row if not k.endswith("_reason")]
    keys = list(dict.fromkeys(keys))
    mat = np.full((len(keys), len(keys)), np.nan)
    for a, row in doc["cka"].items():
        for b, v in row.items():
            if not b.endswith("_reason") and v is not None:
                i, j = keys.index(a), keys.index(b)
                mat[i, j] = mat[j, i] = v
    np.fill_diagonal(mat, 1.0)
    fig, ax = plt.subplots(figsize=(4.5, 4))
    im = ax.imshow(mat, vmin=0, vmax=1, cmap="viridis")
    ax.set_xticks(range(len(keys)), keys, rotation=45, ha="right")
    ax.set_yticks(range(len(keys)), keys)
    fig.colorbar(im, ax=ax, label="linear CKA")
    fig.tight_layout()
    files.append(out / "cka.png")
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)

    land = doc["ranking"].get("landscape") if isinstance(doc.get("ranking"), dict) else None
    if isinstance(land, dict) and isinstance(land.get("jobs"), list):
        from eval.diagnose.landscape import plot

        files.append(out / "landscape.png")
        plot(land, doc["model"]["name"], files[-1])
    plans = doc["ranking"].get("plans") if isinstance(doc.get("ranking"), dict) else None
    if isinstance(plans, dict) and isinstance(plans.get("jobs"), list):
        from eval.diagnose.plans import plot as plot_plans

        if plot_plans(plans, doc["model"]["name"], out / "plans.png"):
            files.append(out / "plans.png")
    homing = doc["ranking"].get("homing") if isinstance(doc.get("ranking"), dict) else None
    if isinstance(homing, dict) and isinstance(homing.get("jobs"), list):
        from eval.diagnose.homing import plot as plot_homing

        if plot_homing(homing, doc["model"]["name"], out / "homing.png"):
            files.append(out / "homing.png")
    return files


def write_outputs(doc: dict, out: Path) -> list[Path]:
    """diagnostics.json, diagnostics.md and the plots into ``out`` (created)."""
    from goinav_sim.files import write_atomic

    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "diagnostics.json", (json.dumps(doc, indent=2) + "\n").encode())
    write_atomic(out / "diagnostics.md", markdown(doc).encode())
    return [out / "diagnostics.json", out / "diagnostics.md", *plots(doc, out)]
