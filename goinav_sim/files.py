"""Files: the one atomic writer and the one file hash of every goinav package.

:func:`write_atomic` (bytes) and :func:`atomic_path` (for writers that want a path: Parquet,
safetensors, matplotlib) write a temporary file beside the target and rename it over the target with
``os.replace``, so a reader or a killed process never sees a half-written file; the temporary is named
``.<name>.<pid>.tmp`` (hidden, so a dataset's manifest never lists it, and removed by ``goinav
generate --resume`` and :func:`remove_stale_temporaries`). A failed write (full disk, no
permission) removes its temporary and raises :class:`WriteError`, one line naming the target, which
every CLI prints as ``goinav <verb>: no space left on device writing <path>``. :func:`sha256_file` is
the file hash of the dataset manifest, the feature cache, the suite hash the scorer checks and the
weights' provenance; :func:`sha256_bytes` the same over bytes.

Standard library only and at the bottom of the import order, so every package, ``eval.score``
included (numpy, pyarrow and polars only), can use it (docs/architecture.md, "The one-way imports").
"""

from __future__ import annotations

import errno as _errno
import hashlib
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

_CHUNK = 1 << 20
# Rust-backed writers (polars' Parquet, safetensors) report an I/O failure as their own exception
# type whose message carries the OS error: "... No space left on device (os error 28)".
_RUST_OS_ERROR = re.compile(r"\(os error (\d+)\)")
_REASONS = {
    _errno.ENOSPC: "no space left on device",
    _errno.EDQUOT: "disk quota exceeded",
    _errno.EACCES: "permission denied",
    _errno.EPERM: "permission denied",
    _errno.EROFS: "read-only file system",
}


class WriteError(OSError):
    """A write that failed (full disk, no permission, ...): ``str()`` is one line, ``<reason> writing
    <path>``; ``errno`` and ``filename`` are the OS error's. ``exit_code`` is what a CLI exits with
    (1: the command failed, not the user's input)."""

    exit_code = 1

    def __str__(self) -> str:
        return str(self.strerror)


def write_error(exc: BaseException, path: str | os.PathLike) -> WriteError | None:
    """``exc`` as a :class:`WriteError` about ``path`` if it is an I/O failure (an OSError, or a
    Rust writer's error naming an OS error), else None."""
    if isinstance(exc, WriteError):
        return exc
    if isinstance(exc, OSError) and exc.errno is not None:
        code = exc.errno
    else:
        m = _RUST_OS_ERROR.search(str(exc))
        if m is None:
            return None
        code = int(m.group(1))
    reason = _REASONS.get(code) or os.strerror(code).lower()
    return WriteError(code, f"{reason} writing {os.fspath(path)}", os.fspath(path))


def temporary_name(path: Path, suffix: str = "") -> Path:
    """The temporary beside ``path``: ``.<name>.<pid>.tmp<suffix>`` (a suffix keeps an extension a
    writer needs, e.g. ``.png`` for matplotlib)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp{suffix}")


def failure_line(exc: BaseException) -> tuple[str, int]:
    """What a CLI prints after ``goinav <verb>: `` for a command that failed on the machine (a full
    disk, no permission, a corrupt file) and the exit code: one line, and the error's ``exit_code``
    (1 when it has none). An OSError reads as a :class:`WriteError` when it names its file."""
    if isinstance(exc, OSError) and not isinstance(exc, WriteError) and exc.filename:
        exc = write_error(exc, exc.filename) or exc
    return " ".join(str(exc).split()), int(getattr(exc, "exit_code", 1))


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path to write; on a clean exit it replaces ``path``, on an error it is removed.

    The parent directory is created first. An I/O failure of the writer, the rename or the directory
    becomes a :class:`WriteError` naming ``path``; other exceptions pass through unchanged.
    """
    path = Path(path)
    tmp = temporary_name(path, suffix)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        os.replace(tmp, path)
    except Exception as exc:
        err = write_error(exc, path)
        if err is None or err is exc:
            raise
        raise err from exc
    finally:
        with suppress(OSError):  # only after an error: a successful replace consumed it
            tmp.unlink()


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically, flushed to disk (fsync) before the rename."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def remove_stale_temporaries(directory: str | os.PathLike, recursive: bool = False) -> list[Path]:
    """Remove the temporaries (:func:`temporary_name`) under ``directory`` that no running process
    owns: what a killed writer left behind. Returns the removed paths."""
    removed = []
    d = Path(directory)
    if not d.is_dir():
        return removed
    for p in d.rglob(".*.tmp*") if recursive else d.glob(".*.tmp*"):
        m = re.fullmatch(r"\..+\.(\d+)\.tmp(\.[A-Za-z0-9]+)?", p.name)
        if m is None or not p.is_file() or p.is_symlink() or _alive(int(m.group(1))):
            continue
        with suppress(OSError):
            p.unlink()
            removed.append(p)
    return removed


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, owned by someone else
        return True
    return True


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(_CHUNK), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of ``data`` (equal to :func:`sha256_file` of a file holding these bytes)."""
    return hashlib.sha256(data).hexdigest()
