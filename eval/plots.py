"""Overhead path plots in the style of the paper's Figure 3: one PNG per job, every run's paths on it.

Figure 3 (section 6) draws the x-z plane from above with the barrier, the start, the goal and the
paths of several models. Here, per job: physical boxes solid (rigid grey, the deformable curtain
hatched orange, the dynamic obstacle hatched purple at its block-0 position with its sweep
x = x0 + 0.85 sin(2 pi b / 16) (A.1.2) as a dotted band), the static map's boxes dashed outlines, the
start, the goal with its success-radius circle, and each run's path in its own colour (one line per
seed, the end marked with a dot, or a star where the recomputed score says success). ``index.html``
and ``index.md`` list every plot with thumbnails, grouped by condition.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from eval.score import ScoreReport
from goinav_sim.files import atomic_path, write_atomic

DYNAMIC_OBSTACLE_AMPLITUDE = 0.85  # A.1.2, mirrors goinav_sim.constants (tests check it)
ROOM_HALF = 4.0

_BOX_STYLE = {
    "rigid": {"facecolor": "#6b6b6b", "edgecolor": "#303030", "hatch": None, "label": "rigid (physical)"},
    "deformable": {
        "facecolor": "#f2a65a",
        "edgecolor": "#b5651d",
        "hatch": "////",
        "label": "curtain (deformable)",
    },
    "dynamic": {
        "facecolor": "#b39ddb",
        "edgecolor": "#5e35b1",
        "hatch": "xx",
        "label": "dynamic obstacle (block 0)",
    },
}


def _safe_name(job_id: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in job_id)


def _bounds(job: dict, paths: Sequence[np.ndarray]) -> tuple[float, float, float, float]:
    xs = [job["start_x"], job["goal_x"]]
    zs = [job["start_z"], job["goal_z"]]
    for b in job["physical_boxes"] + job["map_boxes"]:
        sweep = DYNAMIC_OBSTACLE_AMPLITUDE if b["kind"] == "dynamic" else 0.0
        xs += [b["cx"] - b["size_x"] / 2 - sweep, b["cx"] + b["size_x"] / 2 + sweep]
        zs += [b["cz"] - b["size_z"] / 2, b["cz"] + b["size_z"] / 2]
    for p in paths:
        xs += [float(p[:, 0].min()), float(p[:, 0].max())]
        zs += [float(p[:, 1].min()), float(p[:, 1].max())]
    x0, x1, z0, z1 = min(xs) - 0.5, max(xs) + 0.5, min(zs) - 0.5, max(zs) + 0.5
    # Square view so distances read the same along both axes.
    half = max(x1 - x0, z1 - z0) / 2
    cx, cz = (x0 + x1) / 2, (z0 + z1) / 2
    x0, x1 = max(-ROOM_HALF, cx - half), min(ROOM_HALF, cx + half)
    z0, z1 = max(-ROOM_HALF, cz - half), min(ROOM_HALF, cz + half)
    return x0, x1, z0, z1


def panel_grid(n: int, width: float, height: float, cols: int = 3):
    """A figure of ``n`` panels in rows of at most ``cols`` (each ``width`` x ``height`` inches) and
    its ``n`` axes; the grid's spare cells are switched off."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(cols, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(
        rows, cols, figsize=(width * cols, height * rows), squeeze=False, constrained_layout=True
    )
    for ax in axes.flat[n:]:
        ax.axis("off")
    return fig, list(axes.flat[:n])


def draw_boxes(ax, job: dict) -> None:
    """The physical boxes (with the dynamic obstacle's sweep), the map's boxes and the room."""
    from matplotlib.patches import Rectangle

    used = set()
    for b in job["physical_boxes"]:
        st = _BOX_STYLE[b["kind"]]
        label = st["label"] if b["kind"] not in used else None
        used.add(b["kind"])
        x0, z0 = b["cx"] - b["size_x"] / 2, b["cz"] - b["size_z"] / 2
        ax.add_patch(
            Rectangle(
                (x0, z0),
                b["size_x"],
                b["size_z"],
                facecolor=st["facecolor"],
                edgecolor=st["edgecolor"],
                hatch=st["hatch"],
                linewidth=1.0,
                label=label,
                zorder=2,
            )
        )
        if b["kind"] == "dynamic":
            a = DYNAMIC_OBSTACLE_AMPLITUDE
            ax.add_patch(
                Rectangle(
                    (x0 - a, z0),
                    b["size_x"] + 2 * a,
                    b["size_z"],
                    fill=False,
                    edgecolor=st["edgecolor"],
                    linestyle=":",
                    linewidth=1.0,
                    label="dynamic sweep",
                    zorder=2,
                )
            )
    for k, b in enumerate(job["map_boxes"]):
        ax.add_patch(
            Rectangle(
                (b["cx"] - b["size_x"] / 2, b["cz"] - b["size_z"] / 2),
                b["size_x"],
                b["size_z"],
                fill=False,
                edgecolor="#1565c0",
                linestyle="--",
                linewidth=1.3,
                label="map (prior)" if k == 0 else None,
                zorder=3,
            )
        )
    ax.add_patch(
        Rectangle(
            (-ROOM_HALF, -ROOM_HALF), 2 * ROOM_HALF, 2 * ROOM_HALF, fill=False, edgecolor="black", linewidth=2
        )
    )


def _draw_paths(ax, runs) -> list[np.ndarray]:
    """Each run's paths (scored part solid, the rest dotted, the end marked); returns the scored parts."""
    paths = []
    for name, colour, seeds in runs:
        for n, (_seed, pos, k, ok) in enumerate(seeds):
            paths.append(pos[: k + 1])
            ax.plot(
                pos[: k + 1, 0],
                pos[: k + 1, 1],
                color=colour,
                linewidth=1.4,
                alpha=0.85,
                label=name if n == 0 else None,
                zorder=4,
            )
            if k + 1 < len(pos):
                ax.plot(
                    pos[k:, 0], pos[k:, 1], color=colour, linewidth=0.7, alpha=0.5, linestyle=":", zorder=4
                )
            ax.plot(
                pos[k, 0],
                pos[k, 1],
                marker="*" if ok else "o",
                color=colour,
                markersize=8 if ok else 4,
                markeredgecolor="black",
                markeredgewidth=0.4,
                zorder=5,
            )
    return paths


def _draw_start_goal(ax, job: dict) -> None:
    """The start, and the goal with its success-radius circle."""
    from matplotlib.patches import Circle

    ax.plot(
        job["start_x"],
        job["start_z"],
        marker="s",
        color="#2e7d32",
        markersize=8,
        linestyle="none",
        label="start",
        zorder=6,
    )
    ax.add_patch(
        Circle(
            (job["goal_x"], job["goal_z"]),
            job["success_radius"],
            facecolor="#c62828",
            alpha=0.15,
            edgecolor="#c62828",
            linestyle="-",
            label=f"goal ({job['success_radius']:.2f} m)",
            zorder=1,
        )
    )
    ax.plot(
        job["goal_x"], job["goal_z"], marker="X", color="#c62828", markersize=9, linestyle="none", zorder=6
    )


def draw_job(
    ax, job: dict, runs: Sequence[tuple[str, str, Sequence[tuple[int, np.ndarray, int, bool]]]]
) -> None:
    """Draw one job on a matplotlib axis.

    ``runs``: (name, colour, [(seed, positions (n, 2), K, success)]). The scored part of a path
    (blocks 0..K) is solid; what the agent did after the first success or past ``max_blocks`` is thin
    and dotted, since the score ignores it.
    """
    draw_boxes(ax, job)
    paths = _draw_paths(ax, runs)
    _draw_start_goal(ax, job)
    x0, x1, z0, z1 = _bounds(job, paths)
    ax.set_xlim(x0, x1)
    ax.set_ylim(z0, z1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(True, linewidth=0.3, alpha=0.5)


def write_plots(report: ScoreReport, out_dir: Path, dpi: int = 90) -> list[Path]:
    """One PNG per job (all runs that share the suite overlaid) plus ``index.html`` and ``index.md``.

    Runs scored against different suites get one subfolder per suite (named by its sha256 prefix),
    since a job id names a scene only within its suite.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    colours = plt.get_cmap("tab10").colors
    by_suite: dict[str, list] = {}
    for k, run in enumerate(report.runs):
        by_suite.setdefault(run.suite.sha256, []).append((run, colours[k % len(colours)]))
    multi = len(by_suite) > 1
    written: list[Path] = []
    entries = []  # (condition, job_id, relative png path)
    fig, ax = plt.subplots(figsize=(6.0, 6.2))
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.09, top=0.9)
    for sha, runs in by_suite.items():
        suite = runs[0][0].suite
        sub = out_dir / sha[:12] if multi else out_dir
        sub.mkdir(parents=True, exist_ok=True)
        per_run = []
        for run, colour in runs:
            per = run.per_rollout
            # per_rollout rows are in rollout order (score_rollouts keeps it).
            ks, oks = per["K"].to_list(), per["success"].to_list()
            by_job: dict[str, list] = {}
            ro = run.rollouts
            for r in range(len(ro)):
                by_job.setdefault(ro.job_id[r], []).append((int(ro.seed[r]), ro.positions(r), ks[r], oks[r]))
            per_run.append((run.name, colour, by_job))
        for row in range(suite.jobs.height):
            job = suite.job(row)
            runs_here = [
                (n, c, sorted(bj[job["job_id"]], key=lambda t: t[0]))
                for n, c, bj in per_run
                if job["job_id"] in bj
            ]
            if not runs_here:
                continue
            ax.clear()
            draw_job(ax, job, runs_here)
            cond = suite.jobs["condition"][row]
            ax.set_title(f"{job['job_id']}\n{cond}", fontsize=9)
            ax.legend(loc="upper left", fontsize=6, framealpha=0.8)
            path = sub / f"{_safe_name(job['job_id'])}.png"
            with atomic_path(path, suffix=".png") as tmp:  # matplotlib picks the format by extension
                fig.savefig(tmp, dpi=dpi)  # a fixed layout: bbox_inches="tight" would draw every figure twice
            written.append(path)
            entries.append((cond, job["job_id"], path.relative_to(out_dir).as_posix()))
    plt.close(fig)
    written += _write_index(out_dir, entries, [r.name for r in report.runs])
    return written


def _write_index(out_dir: Path, entries: list[tuple[str, str, str]], run_names: list[str]) -> list[Path]:
    groups: dict[str, list[tuple[str, str]]] = {}
    for cond, job_id, rel in entries:
        groups.setdefault(cond, []).append((job_id, rel))
    runs = ", ".join(html.escape(n) for n in run_names)
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>GOI-NAV paths</title>",
        "<style>body{font-family:sans-serif;margin:1em}figure{display:inline-block;margin:4px;text-align:center;"
        "font-size:11px}img{width:220px;border:1px solid #ccc}</style></head><body>",
        f"<h1>GOI-NAV overhead paths</h1><p>Runs: {runs}. Physical boxes solid, map boxes dashed, goal circle = "
        "success radius; star = success.</p>",
    ]
    md = ["# GOI-NAV overhead paths", "", f"Runs: {', '.join(run_names)}.", ""]
    for cond, items in groups.items():
        parts.append(f"<h2>{html.escape(cond)}</h2>")
        md += [f"## {cond}", ""]
        for job_id, rel in items:
            parts.append(
                f"<figure><a href='{html.escape(rel)}'><img src='{html.escape(rel)}' alt='{html.escape(job_id)}'></a>"
                f"<figcaption>{html.escape(job_id)}</figcaption></figure>"
            )
            md.append(f'[<img src="{rel}" width="220" alt="{job_id}">]({rel})')
        md.append("")
    parts.append("</body></html>")
    out = []
    for name, text in (("index.html", "\n".join(parts) + "\n"), ("index.md", "\n".join(md) + "\n")):
        p = out_dir / name
        write_atomic(p, text.encode())
        out.append(p)
    return out
