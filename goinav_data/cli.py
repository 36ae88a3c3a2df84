"""Command-line verbs of `goinav_data` (a typer sub-app composed by `goinav_cli`).

Each verb parses options and calls one library function. A user's mistake (a bad recipe, a missing
directory) is one line on stderr and exit code 2; heavy imports stay inside the command functions.
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(no_args_is_help=True)


def _fail(msg: str, code: int = 2) -> typer.Exit:
    typer.echo(f"error: {msg}", err=True)
    return typer.Exit(code)


def _failed(verb: str, e: Exception) -> typer.Exit:
    """A command that failed on the machine, not on the user's input (a full disk, no permission, a
    corrupt file): one line ``goinav <verb>: ...`` and the error's ``exit_code`` (1)."""
    from goinav_sim.files import failure_line

    line, code = failure_line(e)
    typer.echo(f"goinav {verb}: {line}", err=True)
    return typer.Exit(code)


def _recipe(path: Path):
    from goinav_data.recipe import RecipeError, load_recipe

    try:
        return load_recipe(path)
    except RecipeError as e:
        raise _fail(str(e)) from None


@app.command("suite")
def suite_cmd(
    recipe: Path = typer.Argument(..., help="Recipe TOML file, e.g. datasets/goinav-v1.toml."),
    out: Path = typer.Option(..., "-o", "--out", help="Where to write the suite (Parquet)."),
) -> None:
    """Write the recipe's evaluation suite (suite.parquet) without simulating anything."""
    from goinav_data.suite import write_suite

    r = _recipe(recipe)
    df = write_suite(r, out)
    typer.echo(
        f"{out}: {df.height} jobs ({(df['group'] == 'aligned').sum()} aligned, "
        f"{(df['group'] == 'inconsistent').sum()} inconsistent)"
    )


@app.command("generate")
def generate_cmd(
    recipe: Path = typer.Option(
        ..., "--recipe", "-r", help="Recipe TOML file, e.g. datasets/goinav-mini.toml."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Dataset root to write (created; must be empty unless --resume)."
    ),
    workers: int = typer.Option(
        1, "--workers", "-w", help="Parallel simulation processes (one episode each)."
    ),
    resume: bool = typer.Option(
        False, "--resume", help="Continue an interrupted generation: do exactly the missing episodes."
    ),
    executor: str = typer.Option(
        "local", "--executor", help="local (process pool) or ray (needs goinav[ray])."
    ),
    progress: bool = typer.Option(
        True, "--progress/--no-progress", help="Show the progress bar (episodes/s, ETA)."
    ),
) -> None:
    """Simulate a recipe's episodes and write MCAP files, Parquet indexes, suite, manifest and card."""
    from goinav_data.generate import GenerateError, generate

    r = _recipe(recipe)
    try:
        res = generate(r, out, workers=workers, resume=resume, executor=executor, progress=progress)
    except GenerateError as e:
        raise _fail(str(e)) from None
    except OSError as e:  # a full disk or a permission error: WriteError names the file
        raise _failed("generate", e) from None
    typer.echo(
        f"{out}: {res.episodes_total} episodes ({res.episodes_run} simulated now) in {res.seconds:.1f} s; "
        f"dataset_sha256 {res.dataset_sha256}"
    )


@app.command("validate")
def validate_cmd(
    root: Path = typer.Argument(..., help="Dataset root (the directory holding dataset.json)."),
) -> None:
    """Check manifest hashes, every MCAP's structure and CRCs, index/file agreement and paths. Exit 1 on problems."""
    from goinav_data.validate import validate

    problems = validate(root)
    for p in problems:
        typer.echo(p)
    if problems:
        raise typer.Exit(1)
    typer.echo(f"{root}: OK")


@app.command("info")
def info_cmd(
    root: Path = typer.Argument(..., help="Dataset root (the directory holding dataset.json)."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Counts by split, family and condition, sizes and hashes of a dataset root."""
    import json

    from goinav_data.validate import info

    try:
        d = info(root)
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise _fail(f"{root}: not a readable dataset root ({e})") from None
    if as_json:
        typer.echo(json.dumps(d, indent=1, sort_keys=True))
        return
    from rich.console import Console
    from rich.table import Table

    c = d["counts"]
    con = Console()
    con.print(
        f"[bold]{d['name']}[/] format {d['format_version']}, {d['generator']['version']}, "
        f"scene version {d['scene_version']}"
    )
    con.print(f"dataset_sha256 {d['dataset_sha256']}")
    con.print(
        f"{c.get('episodes')} episodes, {c.get('unique_transitions')} unique transitions "
        f"(paper {c.get('paper_unique_transitions')}), {c.get('frames')} frames, {c.get('views')} views, "
        f"{c.get('suite_jobs')} suite jobs, {d['bytes_total']:,} bytes in {d['files']} files"
    )
    for title, key in (
        ("split", "episodes_by_split"),
        ("family", "episodes_by_family"),
        ("views by split", "views_by_split"),
        ("views by condition", "views_by_condition"),
        ("mixes", "mixes"),
    ):
        t = Table(title=title)
        t.add_column(title)
        t.add_column("count", justify="right")
        for k, v in c.get(key, {}).items():
            t.add_row(str(k), str(v))
        con.print(t)
    t = Table(title="sizes and hashes")
    t.add_column("file")
    t.add_column("bytes", justify="right")
    t.add_column("sha256")
    for k, v in d["bytes_by_file"].items():
        t.add_row(k, f"{v:,}", d["index_sha256"].get(k, "")[:16])
    con.print(t)


# `goinav encode` lives beside the feature cache's builder (goinav_data/encode_command.py).
from goinav_data.encode_command import encode_command  # noqa: E402

app.command("encode")(encode_command)
