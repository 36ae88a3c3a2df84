"""`goinav validate` / `goinav info`: every kind of damage is one line naming the file; never a traceback."""
# ruff: noqa: F811  (pytest fixtures imported from tests.data_factories are named as parameters)

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import polars as pl
import pytest

from goinav_data.validate import info, safe_path, validate
from tests.data_factories import rehash_manifest as _rehash
from tests.data_factories import synthetic_dataset  # noqa: F401  (fixture)

ROOT = Path(__file__).resolve().parents[1]
GOINAV = [sys.executable, "-c", "from goinav_cli import app; app()"]


@pytest.fixture
def root(synthetic_dataset, tmp_path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(synthetic_dataset, dst)
    return dst


def _episode(root: Path) -> Path:
    return sorted((root / "episodes").rglob("*.mcap"))[0]


def _one_line_each(problems: list[str], name: str) -> None:
    assert problems, "the damage went unnoticed"
    assert all("\n" not in p and "Traceback" not in p for p in problems)
    assert any(name in p for p in problems), problems


def test_a_sound_root_has_no_problems(root):
    assert validate(root) == []


def test_flipped_byte(root):
    ep = _episode(root)
    data = bytearray(ep.read_bytes())
    data[len(data) // 3] ^= 0x01
    ep.write_bytes(bytes(data))
    problems = validate(root)
    rel = ep.relative_to(root).as_posix()
    _one_line_each(problems, rel)
    assert any("sha256" in p for p in problems)
    # even with the manifest forged to match, the MCAP CRCs catch it
    _rehash(root, rel)
    problems = validate(root)
    _one_line_each(problems, rel)
    assert any("CRC" in p or "bytes" in p for p in problems)


def test_truncated_file(root):
    ep = _episode(root)
    ep.write_bytes(ep.read_bytes()[:-1000])
    problems = validate(root)
    _one_line_each(problems, ep.relative_to(root).as_posix())
    assert any("truncated" in p for p in problems)


def test_missing_file(root):
    ep = _episode(root)
    ep.unlink()
    problems = validate(root)
    rel = ep.relative_to(root).as_posix()
    _one_line_each(problems, rel)
    assert any(p.startswith(rel) and "missing" in p for p in problems)


@pytest.mark.parametrize("bad", ["../outside.mcap", "/etc/passwd", "episodes/../../x.mcap"])
def test_index_path_leaving_the_root(root, bad):
    ep = pl.read_parquet(root / "episodes.parquet")
    ep = ep.with_columns(
        pl.when(pl.int_range(pl.len()) == 0).then(pl.lit(bad)).otherwise(pl.col("file")).alias("file")
    )
    ep.write_parquet(root / "episodes.parquet")
    _rehash(root, "episodes.parquet")
    problems = validate(root)
    assert len(problems) == 1, problems
    assert "episodes.parquet" in problems[0] and (
        "leaves the dataset root" in problems[0] or "absolute" in problems[0]
    )


def test_symlink_escaping_the_root(root, tmp_path):
    ep = _episode(root)
    outside = tmp_path / "elsewhere.mcap"
    shutil.copy(ep, outside)
    ep.unlink()
    ep.symlink_to(outside)
    problems = validate(root)
    _one_line_each(problems, ep.relative_to(root).as_posix())
    assert any("leaves the dataset root" in p for p in problems)


def test_unknown_format_and_broken_manifest(root):
    m = json.loads((root / "dataset.json").read_text())
    m["format_version"] = "9.0.0"
    (root / "dataset.json").write_text(json.dumps(m))
    problems = validate(root)
    assert len(problems) == 1 and "format_version" in problems[0] and "dataset.json" in problems[0]
    (root / "dataset.json").write_text("{not json")
    problems = validate(root)
    assert len(problems) == 1 and "not valid JSON" in problems[0]


def test_index_disagreeing_with_a_file(root):
    steps = pl.read_parquet(root / "steps.parquet")
    steps = steps.with_columns(pl.col("rgb_offset") + 1)
    steps.write_parquet(root / "steps.parquet")
    _rehash(root, "steps.parquet")
    problems = validate(root)
    _one_line_each(problems, "image offsets")
    steps.filter(pl.col("step") > 0).write_parquet(root / "steps.parquet")
    _rehash(root, "steps.parquet")
    assert any("rows in steps.parquet" in p for p in validate(root))


def test_unlisted_file(root):
    (root / "episodes" / "stowaway.mcap").write_bytes(b"x")
    assert validate(root) == ["episodes/stowaway.mcap: not listed in dataset.json"]


def test_safe_path_rules(tmp_path):
    assert safe_path(tmp_path, "episodes/a.mcap")[1] is None
    for bad in ["", "/abs", "../x", "a/../../x", "a\\b", "a//b", 3]:
        assert safe_path(tmp_path, bad)[0] is None, bad


def test_cli_exit_codes_and_info(root, tmp_path):
    ok = subprocess.run(
        [*GOINAV, "validate", "-d", str(root)], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    assert ok.returncode == 0 and "OK" in ok.stdout
    _episode(root).unlink()
    bad = subprocess.run(
        [*GOINAV, "validate", "--dataset", str(root)], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    # a failed check: the problems on stdout, one summary line on stderr, exit 1
    assert bad.returncode == 1 and "missing" in bad.stdout and "Traceback" not in bad.stdout + bad.stderr
    n = len(bad.stdout.strip().splitlines())
    assert bad.stderr.strip().splitlines() == [f"goinav validate: {root}: {n} problems"] and n > 1
    none = subprocess.run(
        [*GOINAV, "validate", "-d", str(tmp_path / "nope")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    # no such directory is the user's mistake: exit 2, one line
    assert none.returncode == 2 and none.stdout == ""
    assert none.stderr.strip().splitlines() == [f"goinav validate: {tmp_path / 'nope'}: not a directory"]
    d = info(root)
    assert d["counts"]["episodes"] == 3 and d["dataset_sha256"] and d["bytes_total"] > 0
    out = subprocess.run(
        [*GOINAV, "info", "-d", str(root), "--json"], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    assert out.returncode == 0 and json.loads(out.stdout)["name"] == "goinav-tiny"
    err = subprocess.run(
        [*GOINAV, "info", "-d", str(tmp_path / "nope")], capture_output=True, text=True, cwd=ROOT, timeout=300
    )
    assert err.returncode == 2 and "Traceback" not in err.stderr
    assert err.stderr.startswith("goinav info: ") and len(err.stderr.strip().splitlines()) == 1
