"""Command-line verbs of `goinav_data` (a typer sub-app composed by `goinav_cli`).

Each verb parses options and calls one library function. The dataset is ``--dataset/-d DIR`` and the
recipe ``--recipe/-r FILE`` in every verb (the old positional spellings still work for one release);
a user's mistake is one line ``goinav <verb>: ...`` on stderr and exit code 2, a failed check or write
(full disk, no permission) one line and exit code 1 (goinav_sim.cli_grammar).
"""

from __future__ import annotations

from pathlib import Path

import typer

from goinav_sim.cli_grammar import (
    FAILED,
    dataset_option,
    dataset_root,
    fail,
    failed,
    make_app,
    old_positional,
    renamed,
    user_errors,
)

app = make_app()


def _recipe(path: Path):
    from goinav_data.recipe import RecipeError, load_recipe

    with user_errors(RecipeError):
        return load_recipe(path)


@app.command("suite")
def suite_cmd(
    recipe: Path | None = typer.Option(
        None, "--recipe", "-r", help="Recipe TOML file, e.g. datasets/goinav-v2.toml; required."
    ),
    out: Path = typer.Option(..., "-o", "--out", help="Where to write the suite (Parquet)."),
    old_recipe: Path | None = old_positional("RECIPE"),
) -> None:
    """Write the recipe's evaluation suite (suite.parquet) without simulating anything."""
    from goinav_data.suite import write_suite

    recipe = renamed(recipe, old_recipe, name="recipe", new="--recipe/-r FILE", old="a positional RECIPE",
                     required=True)  # fmt: skip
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
        "local", "--executor", help="local (process pool) or ray (needs the ray extra of goinav)."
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
        fail(str(e))
    except OSError as e:  # a full disk or a permission error: WriteError names the file
        failed(e)
    typer.echo(
        f"{out}: {res.episodes_total} episodes ({res.episodes_run} simulated now) in {res.seconds:.1f} s; "
        f"dataset_sha256 {res.dataset_sha256}"
    )


@app.command("validate")
def validate_cmd(
    dataset: Path | None = dataset_option(),
    old_dataset: Path | None = old_positional("DATASET"),
) -> None:
    """Check manifest hashes, every MCAP's structure and CRCs, index/file agreement and paths.

    Prints one line per problem and exits 1 when there are any."""
    from goinav_data.validate import validate

    root = dataset_root(dataset, old_dataset)
    if not root.is_dir():
        fail(f"{root}: not a directory")
    problems = validate(root)
    for p in problems:
        typer.echo(p)
    if problems:
        fail(f"{root}: {len(problems)} problem{'s' if len(problems) > 1 else ''}", FAILED)
    typer.echo(f"{root}: OK")


@app.command("info")
def info_cmd(
    dataset: Path | None = dataset_option(),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
    old_dataset: Path | None = old_positional("DATASET"),
) -> None:
    """Counts by split, family and condition, sizes and hashes of a dataset root."""
    import json

    from goinav_data.integrity import DatasetError, check_root
    from goinav_data.validate import info

    root = dataset_root(dataset, old_dataset)
    with user_errors(DatasetError):
        check_root(root)
    try:
        d = info(root)
    except (OSError, ValueError, KeyError, TypeError) as e:
        fail(f"{root}: not a readable dataset root ({e})")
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
