"""One grammar for every `goinav` verb (docs/architecture.md, "The CLI grammar").

- An error is one line on stderr, ``goinav <verb>: message`` (:func:`fail`), with exit code
  :data:`USAGE` (2) for a user's mistake and :data:`FAILED` (1) for a failed check or a failing disk;
  ``with user_errors(SomeError): ...`` makes a library's error of bad input that line.
- :class:`GoinavGroup`, the class of the root app and of every package's sub-app, gives click's own
  usage errors (unknown option, bad value, missing option) that same line instead of typer's panel,
  and an ``OSError`` escaping a command (a full disk, a permission) one line instead of a traceback.
- A renamed spelling keeps working for one release and says so in one line (:func:`renamed`).
Standard library, click and typer only: every package's ``cli.py`` imports it (it sits at the bottom
of the package order, like ``goinav_sim.files``) without loading sapien or torch.
"""

from __future__ import annotations

import errno
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

import typer
from typer.core import TyperGroup

try:  # newer typers carry their own copy of click (typer._click); older ones run on click itself
    from typer._click.core import Context, ParameterSource
    from typer._click.exceptions import ClickException
    from typer._click.globals import get_current_context
except ImportError:  # pragma: no cover - depends on the installed typer
    from click import ClickException, Context, get_current_context
    from click.core import ParameterSource

USAGE = 2
"""Exit code of a user's mistake: a bad option, a path that is not what it should be."""
FAILED = 1
"""Exit code of a failed check (``goinav validate`` found problems) or a failing environment."""

# A missing or misnamed path is what the user typed; any other OSError is the machine (disk, rights).
_USER_ERRNOS = {errno.ENOENT, errno.ENOTDIR, errno.EISDIR, errno.EEXIST}


def command_path(ctx: Context | None) -> str:
    """``goinav <verb> [<sub-verb>]`` of a context, whatever program name the process was started as."""
    names = []
    while ctx is not None:
        names.append(ctx.info_name or "")
        ctx = ctx.parent
    return " ".join(["goinav", *reversed(names[:-1])]) if names else "goinav"


def verb() -> str:
    """The running command's ``goinav <verb>``."""
    return command_path(get_current_context(silent=True))


def say(message: str) -> None:
    """One line ``goinav <verb>: message`` on stderr that is not an error (a notice, a summary)."""
    typer.echo(f"{verb()}: {message}", err=True)


def fail(message: str, code: int = USAGE) -> NoReturn:
    """Stop the command with one line ``goinav <verb>: message`` on stderr and exit ``code``."""
    say(message)
    raise typer.Exit(code)


@contextmanager
def user_errors(*errors: type[Exception]) -> Iterator[None]:
    """Inside it, a library error of the given types (the user's mistake or bad input: not a dataset
    root, an unknown name, a bad recipe) stops the command with its message as :func:`fail`'s one
    line and exit :data:`USAGE`."""
    try:
        yield
    except errors as exc:
        fail(str(exc))


def failed(exc: BaseException) -> NoReturn:
    """Stop a command that failed on the machine, not on the user's input (a corrupt dataset file, a
    full disk, no permission): one line and the error's exit code (goinav_sim.files.failure_line)."""
    from goinav_sim.files import failure_line

    line, code = failure_line(exc)
    fail(line, code)


def renamed(value: Any, old_value: Any, *, name: str, new: str, old: str, required: bool = False) -> Any:
    """The value of option ``new`` (parameter ``name``) when the user may still write its old spelling
    ``old`` (kept for one release): the old one is taken with a one-line deprecation notice; both with
    different values is a mistake; neither, when ``required``, is the missing option."""
    if old_value is None:
        if value is None and required:
            fail(f"missing option {new}")
        return value
    ctx = get_current_context()
    given = ctx.get_parameter_source(name) not in (None, ParameterSource.DEFAULT)
    if given and value != old_value:
        fail(f"{old} and {new} disagree ({old_value} and {value}); give {new} only")
    say(f"{old} is deprecated and goes in the next release; use {new}")
    return old_value


def dataset_option(help: str = "Dataset root (the directory holding dataset.json); required.") -> Any:
    """``--dataset/-d DIR``: how every verb (validate, info, encode, train, eval) names its dataset.
    Not required in click's sense where the old positional spelling may stand in (:func:`dataset_root`)."""
    return typer.Option(None, "--dataset", "-d", help=help, show_default=False)


def old_positional(metavar: str) -> Any:
    """The deprecated positional spelling of a path option (``goinav validate DIR``), hidden from
    ``--help`` and kept for one release."""
    return typer.Argument(None, hidden=True, metavar=metavar, show_default=False)


def dataset_root(dataset: Any, old_dataset: Any) -> Any:
    """The dataset of a verb that also accepts the old positional spelling (:func:`renamed`)."""
    return renamed(dataset, old_dataset, name="dataset", new="--dataset/-d DIR", old="a positional DATASET",
                   required=True)  # fmt: skip


def os_error_line(exc: OSError) -> str:
    """One line for an OSError: its own message when its type words one, else the system's reason and
    the file (``no space left on device: datasets/x/episodes/7.mcap``)."""
    if type(exc).__str__ is not OSError.__str__ or not exc.strerror:
        return str(exc)
    reason = exc.strerror[:1].lower() + exc.strerror[1:]
    return f"{reason}: {exc.filename}" if exc.filename else reason


def _sentence(message: str) -> str:
    # click words its errors as sentences ("Missing option ..."); after "goinav train:" a lower-case
    # start reads like the other messages (an upper-case name such as "JSON" keeps its case)
    return message[:1].lower() + message[1:] if message[1:2].islower() else message


class GoinavGroup(TyperGroup):
    """A typer group whose errors follow the grammar above. Only the outermost group's ``main`` runs,
    so the root app decides; each package's sub-app uses it too, so it behaves the same on its own."""

    def invoke(self, ctx: Context) -> Any:
        try:
            return super().invoke(ctx)
        except OSError as exc:
            if exc.errno == errno.EPIPE:  # stdout closed by `| head`: typer's main handles it
                raise
            sub = f" {ctx.invoked_subcommand}" if ctx.invoked_subcommand else ""
            typer.echo(f"{command_path(ctx)}{sub}: {os_error_line(exc)}", err=True)
            raise typer.Exit(USAGE if exc.errno in _USER_ERRNOS else FAILED) from None

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            code = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except ClickException as exc:
            if type(exc).__name__ == "NoArgsIsHelpError":  # the help is already on screen
                sys.exit(exc.exit_code)
            typer.echo(
                f"{command_path(getattr(exc, 'ctx', None))}: {_sentence(exc.format_message())}", err=True
            )
            sys.exit(exc.exit_code)
        except typer.Abort:
            typer.echo("goinav: aborted", err=True)
            sys.exit(FAILED)
        # without standalone_mode click returns an Exit's code, or the command's return value
        sys.exit(code if isinstance(code, int) else 0)


def make_app(**kwargs: Any) -> typer.Typer:
    """A typer app (the root or a package's sub-app) with :class:`GoinavGroup` as its group class."""
    kwargs.setdefault("no_args_is_help", True)
    return typer.Typer(cls=GoinavGroup, **kwargs)
