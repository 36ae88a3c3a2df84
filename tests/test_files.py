"""goinav_sim.files: the one atomic writer and file hash (docs/architecture.md, "The one-way imports")."""

import hashlib
import subprocess
import sys

import pytest

from goinav_sim.files import atomic_path, sha256_bytes, sha256_file, write_atomic


def test_write_atomic_replaces_whole_and_leaves_no_temporary(tmp_path):
    target = tmp_path / "sub" / "a.bin"  # the parent is created
    write_atomic(target, b"first")
    write_atomic(target, b"second")
    assert target.read_bytes() == b"second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.bin"]


def test_atomic_path_keeps_the_old_file_on_error(tmp_path):
    target = tmp_path / "a.png"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_path(target, suffix=".png") as tmp:
        assert tmp.name.startswith(".a.png.") and tmp.name.endswith(".tmp.png")  # hidden, extension kept
        tmp.write_bytes(b"half")
        raise RuntimeError("killed mid-write")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"]


def test_temporary_matches_the_resume_cleanup_pattern(tmp_path):
    # goinav generate --resume removes stray ".*.tmp" files of a killed run (goinav_data.generate).
    with atomic_path(tmp_path / "ep.mcap") as tmp:
        assert tmp.match(".*.tmp")
        tmp.write_bytes(b"x")


def test_hashes_agree_with_hashlib(tmp_path):
    data = bytes(range(256)) * 5000  # more than one 1 MiB read chunk
    f = tmp_path / "f"
    f.write_bytes(data)
    assert sha256_file(f) == hashlib.sha256(data).hexdigest() == sha256_bytes(data)


def test_stdlib_only():
    code = (
        "import sys; before = set(sys.modules)\n"
        "import goinav_sim.files\n"
        "new = {m.split('.')[0] for m in set(sys.modules) - before}\n"
        "print(','.join(sorted(m for m in new if m not in sys.stdlib_module_names and m != 'goinav_sim')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
