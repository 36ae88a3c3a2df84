"""Files: the one atomic writer and the one file hash of every goinav package.

:func:`write_atomic` (bytes) and :func:`atomic_path` (for writers that want a path: Parquet,
safetensors, matplotlib) write a temporary file beside the target and rename it over the target with
``os.replace``, so a reader or a killed process never sees a half-written file; the temporary is named
``.<name>.<pid>.tmp`` (hidden, so a dataset's manifest never lists it, and removed by ``goinav
generate --resume``). :func:`sha256_file` is the file hash of the dataset manifest, the feature cache,
the suite hash the scorer checks and the weights' provenance; :func:`sha256_bytes` the same over bytes.

Standard library only and at the bottom of the import order, so every package, ``eval.score``
included (numpy, pyarrow and polars only), can use it (docs/architecture.md, "The one-way imports").
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

_CHUNK = 1 << 20


def temporary_name(path: Path, suffix: str = "") -> Path:
    """The temporary beside ``path``: ``.<name>.<pid>.tmp<suffix>`` (a suffix keeps an extension a
    writer needs, e.g. ``.png`` for matplotlib)."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp{suffix}")


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path to write; on a clean exit it replaces ``path``, on an error it is removed.

    The parent directory is created first.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path, suffix)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():  # only after an error: a successful replace consumed it
            tmp.unlink()


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically, flushed to disk (fsync) before the rename."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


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
