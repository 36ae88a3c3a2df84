"""Command-line verbs of `goinav_sim` (a typer sub-app composed by `goinav_cli`).

Heavy imports (sapien, matplotlib) stay inside the commands so ``goinav --help`` is fast.
"""

from pathlib import Path

import typer

app = typer.Typer(no_args_is_help=True)


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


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
        "'surprise_static_obstacle+deformable+occlusion' (see goinav_sim.condition).",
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
) -> None:
    """Write a condition sheet: egocentric view, goal image, overhead view, the prior map and its local query."""
    from goinav_sim.condition import Condition

    if layout < 0:
        _fail(f"--layout must be >= 0, got {layout}")
    if seed < 0:
        _fail(f"--seed must be >= 0, got {seed}")
    setting = "quality" if quality else "default"
    if all_families:
        if out.exists() and not out.is_dir():
            _fail(f"with --all, -o must be a directory; {out} is a file")
        from goinav_sim.sheet import make_family_sheets

        for path in make_family_sheets(out, layout_id=layout, seed=seed, render_config=setting):
            typer.echo(str(path))
        return
    try:
        cond = Condition.parse(condition)
    except ValueError as e:
        _fail(f"{e}; names look like 'aligned-canonical' or 'shuffled_map_barrier+deformable+gaussian'")
    if out.suffix.lower() != ".png":
        _fail(f"-o must name a .png file, got {out}")
    if out.is_dir():
        _fail(f"-o names a directory ({out}); give a .png file or use --all")
    from goinav_sim.jobs import make_job
    from goinav_sim.sheet import make_sheet

    path = make_sheet(make_job(layout, cond), out, seed=seed, render_config=setting)
    typer.echo(str(path))
