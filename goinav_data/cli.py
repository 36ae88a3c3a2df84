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


def _recipe(path: Path):
    from goinav_data.recipe import RecipeError, load_recipe

    try:
        return load_recipe(path)
    except RecipeError as e:
        raise _fail(str(e)) from None


@app.command("suite")
def suite_cmd(
    recipe: Path = typer.Argument(..., help="Recipe TOML file, e.g. datasets/goinav-v1.toml."),
    out: Path = typer.Option(..., "-o", "--out", help="Where to write the suite (Parquet, CONTRACTS.md)."),
) -> None:
    """Write the recipe's evaluation suite (suite.parquet) without simulating anything."""
    from goinav_data.suite import write_suite

    r = _recipe(recipe)
    df = write_suite(r, out)
    typer.echo(
        f"{out}: {df.height} jobs ({(df['group'] == 'aligned').sum()} aligned, "
        f"{(df['group'] == 'inconsistent').sum()} inconsistent)"
    )
