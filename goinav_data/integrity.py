"""Integrity on every read: no byte of a dataset reaches a loader before its file has been checked.

:class:`FileChecker` holds a root's manifest (``dataset.json``: every file's sha256 and size) and checks
a file the first time this process opens it: its size and sha256 against the manifest and, for an
MCAP episode, its record bounds and chunk and summary CRCs (:func:`mcap_io.check_mcap_crcs`). A
file passes once per process: the result is cached by (real path, size, mtime, expected sha256), and
the cache travels with a pickled reader to DataLoader workers (forked ones inherit it), so a
``goinav encode`` or ``train`` run checks each file once. A mismatch raises :class:`IntegrityError`,
one line naming the file, which the CLIs print as ``goinav <verb>: ...`` with exit code 1.

Readers that go through it: ``DatasetTables`` (the Parquet indexes at open, every episode file at
its first ``pread``: clips, the feature cache's builder, the training batch sources; ``ClipDataset``
checks its views' files when built, so workers inherit the checks) and the feature cache's shards. The cost, measured by ``bench/loader.py``: docs/data.md,
section "Integrity on every read".
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from goinav_data.manifest import MANIFEST
from goinav_data.mcap_io import EpisodeFormatError, check_mcap_crcs

_CHUNK = 1 << 22
_VERIFIED: set[tuple[str, int, int, str]] = set()
"""(real path, size, mtime_ns, expected sha256) of the files this process has checked."""


class DatasetError(ValueError):
    """A dataset root, split, mix or view the loader cannot use (one-line message). Defined here, at
    the bottom of the reader, and public as ``goinav_data.dataset.DatasetError``."""


class IntegrityError(DatasetError):
    """A dataset file whose bytes are not what its manifest or its own CRCs say (one line, naming the
    file and how to see every problem). ``exit_code`` 1: a failed check, not a user's mistake."""

    exit_code = 1


def verified_keys() -> frozenset:
    """What this process has checked (shipped to DataLoader workers with the reader)."""
    return frozenset(_VERIFIED)


def trust(keys: Any) -> None:
    """Adopt the checks a parent process made (keys of :func:`verified_keys`)."""
    _VERIFIED.update(keys)


def forget() -> None:
    """Drop every cached check (tests, and the benchmark's cold passes)."""
    _VERIFIED.clear()


def check_root(root: str | Path) -> Path:
    """``root`` as a Path if it is a dataset root (it holds the manifest), else DatasetError, one line.
    The one wording of the check, for the readers and every verb that takes ``--dataset``."""
    root = Path(root)
    if not (root / MANIFEST).is_file():
        raise DatasetError(f"{root}: not a dataset root (no {MANIFEST})")
    return root


def read_manifest(root: str | Path) -> dict[str, Any]:
    """The parsed manifest of a root (DatasetError, one line, if it cannot be read)."""
    path = Path(root) / MANIFEST
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{path}: not a readable dataset manifest ({e})") from None
    if not isinstance(m, dict):
        raise DatasetError(f"{path}: not a JSON object")
    return m


def _read_all(fd: int, size: int, rel: str) -> memoryview:
    """The first ``size`` bytes of an open file, read into memory once (hash and CRC walk share them)."""
    data = bytearray(size)
    mv = memoryview(data)
    got = 0
    while got < size:
        n = os.preadv(fd, [mv[got:]], got)
        if n <= 0:
            break
        got += n
    if got != size:
        raise IntegrityError(f"{rel}: short read ({got} of {size} bytes)")
    return mv


def _sha256_fd(fd: int, size: int) -> str:
    """sha256 of an open file's first ``size`` bytes, streamed (shards can be a GiB)."""
    h = hashlib.sha256()
    mv = memoryview(bytearray(_CHUNK))
    off = 0
    while off < size:
        n = os.preadv(fd, [mv], off)
        if n <= 0:
            break
        h.update(mv[:n])
        off += n
    return h.hexdigest()


def check_open_file(
    fd: int,
    path: Path,
    rel: str,
    expected: tuple[str, int | None] | None,
    source: str,
    mcap: bool,
    hint: str,
) -> None:
    """Check the file open at ``fd`` (``rel`` in messages) against ``expected`` = (sha256, bytes) of
    ``source`` (the manifest's name; bytes None: not recorded); ``mcap`` adds the CRC walk. Cached
    per (path, size, mtime)."""
    if expected is None:
        raise IntegrityError(f"{rel}: not listed in {source}; {hint}")
    sha, nbytes = expected
    st = os.fstat(fd)
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns, sha)
    if key in _VERIFIED:
        return
    if nbytes is not None and st.st_size != nbytes:
        raise IntegrityError(
            f"{rel}: {st.st_size} bytes, {source} says {nbytes} (truncated or replaced); {hint}"
        )
    data = _read_all(fd, st.st_size, rel) if mcap else None
    got = hashlib.sha256(data).hexdigest() if data is not None else _sha256_fd(fd, st.st_size)
    if got != sha:
        raise IntegrityError(
            f"{rel}: sha256 {got[:12]}... differs from {source}'s (the content changed); {hint}"
        )
    if data is not None:  # the manifest may have been rewritten over damaged bytes: the CRCs still tell
        try:
            check_mcap_crcs(data, rel)
        except EpisodeFormatError as e:
            raise IntegrityError(f"{e}; {hint}") from None
    _VERIFIED.add(key)


def check_path(
    path: Path, rel: str, expected: tuple[str, int | None] | None, source: str, mcap: bool, hint: str
) -> None:
    """:func:`check_open_file` for a path (opened and closed here)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise DatasetError(f"{rel}: cannot be opened ({e.strerror})") from None
    try:
        check_open_file(fd, path, rel, expected, source, mcap, hint)
    finally:
        os.close(fd)


class FileChecker:
    """The manifest's (sha256, bytes) of every file of a root, and the checks against it."""

    def __init__(self, root: str | Path, manifest: dict[str, Any] | None = None) -> None:
        self.root = Path(root)
        m = read_manifest(self.root) if manifest is None else manifest
        files = m.get("files")
        if not isinstance(files, list):
            raise IntegrityError(f"{self.root / MANIFEST}: no 'files' list; {self.hint}")
        self.expected: dict[str, tuple[str, int]] = {}
        for f in files:
            if isinstance(f, dict) and isinstance(f.get("path"), str):
                self.expected[f["path"]] = (str(f.get("sha256")), f.get("bytes"))

    @property
    def hint(self) -> str:
        return f"`goinav validate {self.root}` lists every problem"

    def check_fd(self, fd: int, rel: str, mcap: bool = True) -> None:
        check_open_file(fd, self.root / rel, rel, self.expected.get(rel), MANIFEST, mcap, self.hint)

    def check(self, rel: str, mcap: bool = False) -> None:
        check_path(self.root / rel, rel, self.expected.get(rel), MANIFEST, mcap, self.hint)
