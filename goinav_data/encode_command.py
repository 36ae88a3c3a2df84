"""``goinav encode -d D --encoder NAME``: build the frozen-encoder feature cache of a dataset root.

A typer command function (registered in ``goinav_data/cli.py`` with
``app.command("encode")(encode_command)``); the work is :func:`goinav_data.cache.build_feature_cache`.
``goinav encode --list`` alone lists the encoders. A user's mistake (no such root, unknown encoder, bad
option) is one line ``goinav encode: ...`` on stderr and exit code 2; a corrupt dataset file or a failed
write (full disk) is one line and exit code 1 (goinav_sim.cli_grammar).
"""

from __future__ import annotations

from pathlib import Path

import typer

from goinav_sim.cli_grammar import dataset_option, dataset_root, fail, failed, old_positional, user_errors


def encode_command(
    dataset: Path | None = dataset_option(),
    encoder: str | None = typer.Option(
        None,
        "--encoder",
        "-e",
        help="Registered frozen encoder, e.g. pixelpool, pixelpool-384 or dinov2 (model packages add "
        "theirs through the goinav.encoders entry points); `--list` shows them.",
    ),
    batch_size: int = typer.Option(32, "--batch-size", "-b", help="Frames per encoder call."),
    dtype: str = typer.Option(
        "float16", "--dtype", help="Token storage dtype: float16 (default) or float32."
    ),
    cache_root: Path | None = typer.Option(
        None, "--cache-root", help="Where caches live (default: DATASET/.features)."
    ),
    force: bool = typer.Option(False, "--force", help="Rebuild even if an up-to-date cache exists."),
    list_encoders: bool = typer.Option(
        False, "--list", help="List the available encoders and exit (needs nothing else)."
    ),
    old_dataset: Path | None = old_positional("DATASET"),
) -> None:
    """Encode every frame (clean and corrupted) that the dataset's mixes need and store the tokens."""
    from goinav_data.encoders import EncoderError, available_encoders

    if list_encoders:
        for name in available_encoders():
            typer.echo(name)
        return
    from goinav_data.cache import build_feature_cache
    from goinav_data.dataset import DatasetError, IntegrityError
    from goinav_data.integrity import check_root

    dataset = dataset_root(dataset, old_dataset)
    if encoder is None:
        fail("missing option --encoder/-e NAME (`goinav encode --list` shows them)")
    with user_errors(DatasetError):
        check_root(dataset)
    bar = None
    try:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn("[bold]frames"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                       transient=True)  # fmt: skip
        task = bar.add_task("encode", total=None)
        bar.start()

        def tick(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        out = build_feature_cache(
            dataset,
            encoder,
            batch_size=batch_size,
            dtype=dtype,
            cache_root=cache_root,
            force=force,
            progress=tick,
        )
    except (EncoderError, DatasetError, OSError) as e:
        if bar is not None:
            bar.stop()
        if isinstance(e, IntegrityError | OSError):  # a corrupt file, a full disk: exit 1
            failed(e)
        fail(str(e))
    bar.stop()
    import json

    m = json.loads((out / "cache.json").read_text())
    typer.echo(
        f"{out}: {m['created_with']['frames']} frames of {len(m['streams'])} streams for {len(m['views'])} views, "
        f"tokens {tuple(m['token_shape'])} {m['dtype']}, content_sha256 {m['content_sha256'][:16]}"
    )
