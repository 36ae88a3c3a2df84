"""Command-line verbs of `geomamba` (a typer sub-app composed by `goinav_cli`)."""

import typer

app = typer.Typer(no_args_is_help=True)
