"""Command-line verbs of `goinav_sim` (a typer sub-app composed by `goinav_cli`).

Heavy imports (sapien, matplotlib) stay inside the commands so ``goinav --help`` is fast.
"""

from pathlib import Path

import typer

from goinav_sim.cli_grammar import FAILED, fail, make_app, say
from goinav_sim.identifiability import DEFAULT_LAYOUTS

app = make_app()


@app.command("show")
def show(
    out: Path = typer.Option(
        ...,
        "-o",
        "--out",
        help="PNG file to write (with --all: the directory for one PNG per condition family).",
    ),
    layout: int = typer.Option(
        3, "--layout", help="Layout id (any integer >= 0; layouts are a pure function of it)."
    ),
    condition: str = typer.Option(
        "aligned-canonical",
        "--condition",
        help="Condition name, e.g. 'aligned-canonical', 'deformable' or "
        "'shuffled_map_barrier+deformable+gaussian' (see goinav_sim.condition).",
    ),
    seed: int = typer.Option(0, "--seed", help="Episode seed (draws the visual corruption's parameters)."),
    all_families: bool = typer.Option(
        False,
        "--all",
        help="Write one sheet per condition family (aligned variants, geometries, curtain, noises).",
    ),
    quality: bool = typer.Option(
        False, "--quality", help="Render with SAPIEN's deferred shader and shadows (slower, nicer)."
    ),
    scene: int = typer.Option(2, "--scene", help="Scene version: 2 (goinav-v2's room) or 1 (goinav-v1's)."),
) -> None:
    """Write a condition sheet: egocentric view, goal image, overhead view, the prior map and its local query."""
    from goinav_sim.condition import Condition

    if layout < 0:
        fail(f"--layout must be >= 0, got {layout}")
    if seed < 0:
        fail(f"--seed must be >= 0, got {seed}")
    setting = "quality" if quality else "default"
    _check_scene(scene)
    if all_families:
        if out.exists() and not out.is_dir():
            fail(f"with --all, -o must be a directory; {out} is a file")
        from goinav_sim.sheet import make_family_sheets

        for path in make_family_sheets(
            out, layout_id=layout, seed=seed, render_config=setting, scene_version=scene
        ):
            typer.echo(str(path))
        return
    try:
        cond = Condition.parse(condition)
    except ValueError as e:
        fail(f"{e}; names look like 'aligned-canonical' or 'shuffled_map_barrier+deformable+gaussian'")
    if out.suffix.lower() != ".png":
        fail(f"-o must name a .png file, got {out}")
    if out.is_dir():
        fail(f"-o names a directory ({out}); give a .png file or use --all")
    from goinav_sim.jobs import make_job
    from goinav_sim.sheet import make_sheet

    path = make_sheet(make_job(layout, cond), out, seed=seed, render_config=setting, scene_version=scene)
    typer.echo(str(path))


def _check_scene(scene: int) -> None:
    from goinav_sim.scene import SCENE_VERSIONS

    if scene not in SCENE_VERSIONS:
        fail(f"--scene must be one of {', '.join(map(str, SCENE_VERSIONS))}, got {scene}")


@app.command("identify")
def identify(
    scenes: list[int] = typer.Option(
        [2], "--scene", help="Scene version to check (repeat for several: --scene 1 --scene 2)."
    ),
    layouts: list[int] = typer.Option(
        list(DEFAULT_LAYOUTS),
        "--layout",
        help="Layout to check (repeat for several; default: validation layouts, never the suite's).",
    ),
    spacing: float = typer.Option(
        0.35, "--spacing", help="Grid spacing of the goal views in metres (>= 0.35)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the rows as JSON instead of a table."),
) -> None:
    """Check that clean views tell positions apart: no two places 0.35 m or more apart look more alike
    than the median pair of views 0.05 m apart (goal views on a grid, views along the oracle's routes).
    Exits 1 when a scene fails the check (docs/scene.md)."""
    import json

    from goinav_sim.identifiability import as_rows, check

    for s in scenes:
        _check_scene(s)
    if any(x < 0 for x in layouts):
        fail("--layout must be >= 0")
    if not spacing >= 0.35 - 1e-9:
        fail(f"--spacing must be at least 0.35 m, got {spacing}")
    results = []
    for s in scenes:
        results += check(s, layouts, spacing, progress=lambda m: typer.echo(m, err=True))
    rows = as_rows(results)
    if as_json:
        typer.echo(json.dumps(rows, indent=1))
    else:
        typer.echo(_identify_table(rows))
    failed = sorted({r["scene"] for r in rows if not r["ok"]})
    if failed:
        fail(f"the check fails in scene {', '.join(map(str, failed))}", FAILED)
    say("every scene passes")


def _identify_table(rows: list[dict]) -> str:
    head = f"{'scene':>5} {'layout':>6} {'views':<6}{'positions':>10}{'far pairs':>10}{'near median':>12}"
    head += f"{'far min':>9}{'ratio':>7}{'violations':>11}  closest far pair (x, z)"
    lines = [head]
    for r in rows:
        (ax, az), (bx, bz) = r["closest_pair"]
        lines.append(
            f"{r['scene']:>5} {r['layout_id']:>6} {r['views']:<6}{r['positions']:>10}{r['far_pairs']:>10}"
            f"{r['near_median_mse']:>12.1f}{r['far_min_mse']:>9.1f}{r['far_min_mse'] / r['near_median_mse']:>7.2f}"
            f"{r['violations']:>11}  ({ax:.2f}, {az:.2f}) / ({bx:.2f}, {bz:.2f})"
        )
    return "\n".join(lines)
