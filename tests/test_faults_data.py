"""Fault injection on the data side (issue 17): damaged bytes never reach a loader, failed writes are
one line and leave no temporaries, ``validate`` requires every key ``info`` prints.

Each test is one fault; the categories (and their counts, tried = caught when the module passes):
reader (flipped RGB bytes, flipped prior floats, truncated files, bad CRCs, derived files), the CLIs on
a corrupt dataset, missing manifest keys, ENOSPC / EACCES injected into the writes of generate,
encode and train (and a real full tmpfs where mount works), and the faults ``validate`` already
caught (flips, truncations, index faults, symlinks, 2^40 record lengths), kept so they stay caught.
"""
# ruff: noqa: F811  (pytest fixtures imported from tests.data_factories are named as parameters)

from __future__ import annotations

import errno
import json
import os
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from goinav_data import integrity
from goinav_data.dataset import ClipDataset, DatasetError, DatasetTables, IntegrityError
from goinav_data.validate import INFO_COUNTS, INFO_FIELDS, INFO_TALLIES, info, validate
from goinav_sim.files import WriteError
from tests.data_factories import rehash_manifest as _rehash
from tests.data_factories import synthetic_dataset, synthetic_episode, tiny_recipe  # noqa: F401

ENCODER = "pixelpool-384"
DEAD_PID = 2**22 + 17  # above Linux's largest pid_max (2^22): the writer of a killed run, long gone


@pytest.fixture(autouse=True)
def _fresh_checks():
    integrity.forget()  # each fault is judged by a process that has not checked the file yet
    yield
    integrity.forget()


@pytest.fixture
def root(synthetic_dataset, tmp_path) -> Path:
    dst = tmp_path / "ds"
    shutil.copytree(synthetic_dataset, dst)
    return dst


def _episode(root: Path) -> dict:
    return pl.read_parquet(root / "episodes.parquet").sort("episode_id").row(0, named=True)


def _flip(path: Path, offset: int, mask: int = 0x01) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))


def _one_line(e: BaseException | str, name: str) -> None:
    text = str(e)
    assert "\n" not in text and "Traceback" not in text, text
    assert name in text, text


# ------------------------------------------------------------------------------------- the reader

FRAMES = ("first", "middle", "last")


def _frame(n: int, which: str) -> int:
    return {"first": 0, "middle": n // 2, "last": n - 1}[which]


@pytest.mark.parametrize("forged", [False, True], ids=["manifest", "forged-manifest"])
@pytest.mark.parametrize("which", FRAMES)
def test_flipped_rgb_byte_is_refused(root, which, forged):
    ep = _episode(root)
    k = _frame(ep["n_frames"], which)
    step = (
        pl.read_parquet(root / "steps.parquet")
        .filter((pl.col("episode_id") == ep["episode_id"]) & (pl.col("step") == k))
        .row(0, named=True)
    )
    clean = DatasetTables(root).read_rgb(ep["episode_id"], k, 1)
    integrity.forget()
    _flip(root / ep["file"], step["rgb_offset"] + 1234)
    if forged:
        _rehash(root, ep["file"])
    silent = DatasetTables(root, verify=False).read_rgb(ep["episode_id"], k, 1)
    assert not np.array_equal(silent, clean)  # the fault is real: unchecked, it would be read
    with pytest.raises(IntegrityError) as e:
        DatasetTables(root).read_rgb(ep["episode_id"], k, 1)
    _one_line(e.value, ep["file"])
    assert ("CRC" if forged else "sha256") in str(e.value)


@pytest.mark.parametrize("forged", [False, True], ids=["manifest", "forged-manifest"])
@pytest.mark.parametrize("which", FRAMES)
def test_flipped_prior_float_is_refused(root, which, forged):
    ep = _episode(root)
    k = _frame(ep["n_frames"], which)
    pr = (
        pl.read_parquet(root / "priors.parquet")
        .filter((pl.col("episode_id") == ep["episode_id"]) & (pl.col("step") == k))
        .sort("map_variant")
        .row(0, named=True)
    )
    clean = DatasetTables(root, verify=False).read_prior(ep["episode_id"], pr["map_variant"], k, 1)
    _flip(root / ep["file"], pr["offset"] + 4 * 7 + 3, 0x40)  # an exponent byte: 0.0 -> 2.0, x -> x * 2^128
    if forged:
        _rehash(root, ep["file"])
    silent = DatasetTables(root, verify=False).read_prior(ep["episode_id"], pr["map_variant"], k, 1)
    assert not np.array_equal(silent, clean)  # the fault is real: unchecked, it would be read
    with pytest.raises(IntegrityError) as e:
        DatasetTables(root).read_prior(ep["episode_id"], pr["map_variant"], k, 1)
    _one_line(e.value, ep["file"])
    with pytest.raises(IntegrityError) as e:  # a clip dataset checks its views' files when built
        ClipDataset(root, "train", mix=None)
    _one_line(e.value, ep["file"])


@pytest.mark.parametrize("cut", ["half", "last-byte", "empty", "index"])
def test_truncated_file_is_refused(root, cut):
    ep = _episode(root)
    rel = "steps.parquet" if cut == "index" else ep["file"]
    f = root / rel
    size = f.stat().st_size
    os.truncate(f, {"half": size // 2, "last-byte": size - 1, "empty": 0, "index": size - 10}[cut])
    with pytest.raises(IntegrityError) as e:
        DatasetTables(root).read_rgb(ep["episode_id"], 0, 1)
    _one_line(e.value, rel)
    assert "truncated" in str(e.value)


def _chunk_crc_offset(data: bytes) -> int:
    pos = 8
    while True:
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            return pos + 9 + 24
        pos += 9 + length


@pytest.mark.parametrize("where", ["chunk-crc-field", "message-header", "data-end-crc"])
def test_bad_crc_is_refused_even_with_a_forged_manifest(root, where):
    ep = _episode(root)
    f = root / ep["file"]
    data = f.read_bytes()
    at = {
        "chunk-crc-field": _chunk_crc_offset(data),
        "message-header": _chunk_crc_offset(data) + 4 + 4 + 11 + 10,  # inside the first chunk's records
        "data-end-crc": len(data) - 8 - 29 - 1 - 4,  # inside the summary / DataEnd region
    }[where]
    _flip(f, at)
    _rehash(root, ep["file"])
    with pytest.raises(IntegrityError) as e:
        DatasetTables(root).read_rgb(ep["episode_id"], 0, 1)
    _one_line(e.value, ep["file"])
    assert "CRC" in str(e.value) or "record" in str(e.value) or "footer" in str(e.value)


@pytest.mark.parametrize("rel", ["mixes.parquet", "views.parquet", "feature-shard"])
def test_flipped_byte_in_a_derived_file_is_refused(root, rel):
    if rel == "feature-shard":
        from goinav_data.cache import build_feature_cache

        cache = build_feature_cache(root, ENCODER)
        shard = cache / "shard-00000.npy"
        _flip(shard, shard.stat().st_size - 100)
        integrity.forget()
        ds = ClipDataset(root, "train", mix="aligned", features=ENCODER)
        with pytest.raises(IntegrityError) as e:
            ds[0]
        _one_line(e.value, "shard-00000.npy")
        return
    _flip(root / rel, (root / rel).stat().st_size // 2)
    with pytest.raises(IntegrityError) as e:
        ClipDataset(root, "train", mix="aligned")
    _one_line(e.value, rel)


def test_a_sound_root_reads_and_each_file_is_checked_once(root, monkeypatch):
    calls = []
    real = integrity._read_all
    monkeypatch.setattr(integrity, "_read_all", lambda *a: calls.append(a[2]) or real(*a))
    real_sha = integrity._sha256_fd
    monkeypatch.setattr(integrity, "_sha256_fd", lambda *a: calls.append(a) or real_sha(*a))
    ds = ClipDataset(root, "train", mix=None)
    for i in range(len(ds)):
        ds[i]
    again = ClipDataset(root, "train", mix=None)  # a second reader in the same process: no rehash
    again[0]
    n_episodes = pl.read_parquet(root / "episodes.parquet").height
    assert len(calls) == n_episodes + 4  # every episode file once and the 4 indexes (mix=None: no mixes)


def test_parallel_file_checks_report_the_first_bad_file_in_file_order(root):
    """check_files checks files on one thread per core; the error is the first bad file by path."""
    files = sorted(pl.read_parquet(root / "episodes.parquet")["file"].to_list())
    assert len(files) >= 3
    for rel in (files[1], files[-1]):
        _flip(root / rel, 100)
    tables = DatasetTables(root)
    for _ in range(3):  # whichever thread finishes first
        integrity.forget()
        with pytest.raises(IntegrityError) as e:
            tables.check_files()
        assert str(e.value).startswith(files[1])


# ------------------------------------------------------------------------------------- the CLIs


def _encode(root: Path, *extra: str):
    from goinav_cli import app

    return CliRunner().invoke(app, ["encode", "-d", str(root), "--encoder", ENCODER, *extra])


def _cli_one_line(res, needle: str, code: int = 1) -> None:
    assert res.exit_code == code, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0], res.stderr
    assert "Traceback" not in res.output


def _temporaries(d: Path) -> list[Path]:
    return [p for p in d.rglob("*") if ".tmp" in p.name or ".old-" in p.name]


def test_encode_stops_on_a_corrupt_episode_and_caches_nothing(root):
    ep = _episode(root)
    _flip(root / ep["file"], root.joinpath(ep["file"]).stat().st_size // 2)
    res = _encode(root)
    _cli_one_line(res, ep["file"])
    assert res.stderr.startswith("goinav encode: ")
    assert not any((root / ".features").glob("*/cache.json")) and _temporaries(root) == []


def _train_args(root: Path, out: Path) -> list[str]:
    return ["train", "--dataset", str(root), "--preset", "tiny", "--out", str(out), "--features", ENCODER,
            "--threads", "1", "--no-progress", "--epoch-clips", "4", "--set", "train.batch_size=2",
            "--set", "train.stage1_epochs=1", "--set", "train.stage2_epochs=1"]  # fmt: skip


def _train(root: Path, out: Path):
    from goinav_cli import app

    return CliRunner().invoke(app, _train_args(root, out))


def test_train_stops_on_a_corrupt_prior_with_one_line(root, tmp_path):
    from goinav_data.cache import build_feature_cache

    build_feature_cache(root, ENCODER)
    ep = _episode(root)
    pr = (
        pl.read_parquet(root / "priors.parquet")
        .filter(pl.col("episode_id") == ep["episode_id"])
        .row(0, named=True)
    )
    _flip(root / ep["file"], pr["offset"] + 3, 0x40)
    integrity.forget()
    res = _train(root, tmp_path / "run")
    _cli_one_line(res, ep["file"])
    assert res.stderr.startswith("goinav train: ")


# ------------------------------------------------------------------------------ manifest keys

MISSING = [*INFO_FIELDS, "generator", "counts", *(f"counts.{k}" for k in (*INFO_COUNTS, *INFO_TALLIES))]


@pytest.mark.parametrize("key", MISSING)
def test_validate_requires_every_key_info_prints(root, key):
    m = json.loads((root / "dataset.json").read_text())
    if key.startswith("counts."):
        del m["counts"][key.split(".", 1)[1]]
    else:
        del m[key]
    (root / "dataset.json").write_text(json.dumps(m))
    problems = validate(root)
    leaf = key.split(".")[-1]
    assert any("dataset.json" in p and leaf in p for p in problems), problems
    with pytest.raises(ValueError, match=leaf):
        info(root)
    from goinav_cli import app

    res = CliRunner().invoke(app, ["info", "-d", str(root)])
    assert res.exit_code != 0 and "None" not in res.output and "Traceback" not in res.output
    assert len(res.stderr.strip().splitlines()) == 1 and leaf in res.stderr


# ------------------------------------------------------------------------- failed writes: helpers

ERRNOS = {"ENOSPC": (errno.ENOSPC, "no space left on device"), "EACCES": (errno.EACCES, "permission denied")}


class _FailingFile:
    """A file object that writes half of the first payload and then fails like a full disk."""

    def __init__(self, f, code: int):
        self.f, self.code = f, code

    def write(self, data):
        self.f.write(data[: len(data) // 2])
        raise OSError(self.code, os.strerror(self.code))

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


def _fail_open(monkeypatch, module, code: int, match) -> None:
    """``open`` in ``module`` fails for the files ``match(path)`` selects."""
    import builtins

    real = builtins.open

    def fake(path, mode="r", *a, **kw):
        f = real(path, mode, *a, **kw)
        if ("w" in mode or "a" in mode) and match(str(path)):
            return _FailingFile(f, code)
        return f

    monkeypatch.setattr(module, "open", fake, raising=False)


def _fail_parquet(monkeypatch, code: int, name: str) -> None:
    real = pl.DataFrame.write_parquet

    def fake(self, file, *a, **kw):
        if name in str(file):
            Path(file).write_bytes(b"PAR1")  # a partial file, as polars leaves it
            raise pl.exceptions.ComputeError(
                f"parquet: underlying IO error: {os.strerror(code)} (os error {code})"
            )
        return real(self, file, *a, **kw)

    monkeypatch.setattr(pl.DataFrame, "write_parquet", fake)


# ---------------------------------------------------------------------------- generate

GENERATE_SITES = ["episode", "state-file", "index-parquet", "manifest"]


def _generate(out: Path, *extra: str):
    from goinav_cli import app

    return CliRunner().invoke(
        app, ["generate", "--recipe", "tiny.toml", "--out", str(out), "--no-progress", *extra]
    )


@pytest.fixture
def synthetic_generate(monkeypatch):
    """``goinav generate`` of the tiny recipe with synthetic episodes (no simulator)."""
    import goinav_data.generate as G
    import goinav_data.recipe as R

    monkeypatch.setattr(G, "simulate_episode", lambda spec: synthetic_episode(spec))
    monkeypatch.setattr(R, "load_recipe", lambda path: tiny_recipe())
    return _generate


@pytest.mark.parametrize("err", list(ERRNOS))
@pytest.mark.parametrize("site", GENERATE_SITES)
def test_generate_failed_write_is_one_line_and_leaves_no_temporaries(
    synthetic_generate, monkeypatch, tmp_path, site, err
):
    import goinav_sim.files as F

    code, reason = ERRNOS[err]
    clean = synthetic_generate(tmp_path / "clean")
    assert clean.exit_code == 0, clean.output
    want = clean.output.split("dataset_sha256 ")[1].split()[0]
    with monkeypatch.context() as mp:
        if site == "index-parquet":
            _fail_parquet(mp, code, "steps.parquet")
        else:
            pick = {"episode": lambda p: p.endswith(f".mcap.{os.getpid()}.tmp") and "static" in p,
                    "state-file": lambda p: ".goinav-generate.json" in p,
                    "manifest": lambda p: "dataset.json" in p}[site]  # fmt: skip
            _fail_open(mp, F, code, pick)
        res = synthetic_generate(tmp_path / "out")
    _cli_one_line(res, f"{reason} writing ")
    assert res.stderr.startswith("goinav generate: ")
    assert _temporaries(tmp_path / "out") == []
    if site == "state-file":
        return  # nothing was started: there is nothing to resume
    again = synthetic_generate(tmp_path / "out", "--resume")
    assert again.exit_code == 0, again.output
    assert want in again.output  # the resumed dataset is the clean one, byte for byte


# ------------------------------------------------------------------------------ encode

ENCODE_SITES = ["shard", "cache-manifest", "swap"]


@pytest.mark.parametrize("err", list(ERRNOS))
@pytest.mark.parametrize("site", ENCODE_SITES)
def test_encode_failed_write_is_one_line_and_leaves_no_temporaries(root, monkeypatch, site, err):
    import goinav_data.cache as C

    code, reason = ERRNOS[err]
    with monkeypatch.context() as mp:
        if site == "shard":

            def fallocate(fd, off, n):
                raise OSError(code, os.strerror(code))

            mp.setattr(C.os, "posix_fallocate", fallocate)
        elif site == "cache-manifest":
            real = Path.write_text

            def write_text(self, *a, **kw):
                if self.name == "cache.json":
                    real(self, "{")
                    raise OSError(code, os.strerror(code))
                return real(self, *a, **kw)

            mp.setattr(Path, "write_text", write_text)
        else:
            real_replace = os.replace

            def replace(src, dst):
                if ".tmp-" in str(src):
                    raise OSError(code, os.strerror(code))
                return real_replace(src, dst)

            mp.setattr(C.os, "replace", replace)
        res = _encode(root)
    _cli_one_line(res, f"{reason} writing ")
    assert res.stderr.startswith("goinav encode: ")
    assert _temporaries(root) == [] and not any((root / ".features").glob("*/cache.json"))
    ok = _encode(root)
    assert ok.exit_code == 0, ok.output


def test_encode_removes_what_a_killed_build_left(root):
    from goinav_data.cache import cache_key
    from goinav_data.encoders import load_encoder

    key = cache_key(load_encoder(ENCODER))
    dead = DEAD_PID
    for kind in ("tmp", "old"):
        d = root / ".features" / f".{key}.{kind}-{dead}"
        d.mkdir(parents=True)
        (d / "shard-00000.npy").write_bytes(b"half")
    assert _encode(root).exit_code == 0
    assert _temporaries(root) == []


# ------------------------------------------------------------------------------- train

TRAIN_SITES = ["config", "metrics", "checkpoint"]


@pytest.fixture
def cached_root(root):
    from goinav_data.cache import build_feature_cache

    build_feature_cache(root, ENCODER)
    return root


@pytest.mark.parametrize("err", list(ERRNOS))
@pytest.mark.parametrize("site", TRAIN_SITES)
def test_train_failed_write_is_one_line_and_leaves_no_temporaries(
    cached_root, monkeypatch, tmp_path, site, err
):
    import geomamba.train as T
    import goinav_sim.files as F

    code, reason = ERRNOS[err]
    out = tmp_path / "run"
    with monkeypatch.context() as mp:
        if site == "config":
            _fail_open(mp, F, code, lambda p: "config.json" in p)
        elif site == "metrics":
            _fail_open(mp, T, code, lambda p: p.endswith("metrics.jsonl"))
        else:  # the checkpoint's bytes (geomamba.tensor_files) hit the disk in the one atomic writer
            _fail_open(mp, F, code, lambda p: "checkpoints" in p)
        res = _train(cached_root, out)
    _cli_one_line(res, f"{reason} writing ")
    assert res.stderr.startswith("goinav train: ")
    assert _temporaries(out) == []


def test_train_resume_removes_what_a_killed_run_left(cached_root, tmp_path):
    out = tmp_path / "run"
    assert _train(cached_root, out).exit_code == 0
    stale = out / "checkpoints" / f".aligned_last.safetensors.{DEAD_PID}.tmp"
    stale.write_bytes(b"half a checkpoint")
    with open(out / "metrics.jsonl", "a") as f:
        f.write('{"stage": "aligned", "st')  # the torn last line of an append that hit a full disk
    from goinav_cli import app

    res = CliRunner().invoke(app, [*_train_args(cached_root, out), "--resume"])
    assert res.exit_code == 0, res.output
    assert _temporaries(out) == []
    rows = [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]  # all readable
    assert rows and all(isinstance(r, dict) for r in rows)


# ------------------------------------------------------------------------ a real full disk


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 3 MiB tmpfs (needs root and mount; skipped elsewhere, so CI never depends on it)."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    if not shutil.which("mount") or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.parametrize("verb", ["generate", "encode", "train"])
def test_full_tmpfs_is_one_line_and_leaves_no_temporaries(synthetic_generate, root, small_tmpfs, verb):
    from goinav_cli import app

    if verb == "generate":
        (small_tmpfs / "filler").write_bytes(b"\0" * (1 << 20))  # the tiny dataset needs ~2.5 MiB
        res = synthetic_generate(small_tmpfs / "out")
    elif verb == "encode":
        res = _encode(root, "--cache-root", str(small_tmpfs), "--dtype", "float32")
    else:
        from goinav_data.cache import build_feature_cache

        build_feature_cache(root, ENCODER)
        (small_tmpfs / "filler").write_bytes(b"\0" * (3 * (1 << 20) - 300_000))
        res = CliRunner().invoke(app, _train_args(root, small_tmpfs / "run"))
    _cli_one_line(res, "no space left on device writing ")
    assert _temporaries(small_tmpfs) == []


# ------------------------------------------------------------- what validate already caught

N_FLIPS, N_CUTS = 30, 8


def _validate_catches(root: Path, name: str) -> None:
    problems = validate(root)
    assert problems, "the damage went unnoticed"
    assert all("\n" not in p and "Traceback" not in p for p in problems)
    assert any(name in p for p in problems), problems


@pytest.mark.parametrize("i", range(N_FLIPS))
def test_validate_catches_flips(root, i):
    ep = _episode(root)
    f = root / ep["file"]
    _flip(f, 8 + (f.stat().st_size - 16) * i // N_FLIPS)
    _rehash(root, ep["file"])  # forged: only the MCAP structure and CRCs can tell
    _validate_catches(root, ep["file"])


@pytest.mark.parametrize("i", range(N_CUTS))
def test_validate_catches_truncations(root, i):
    ep = _episode(root)
    f = root / ep["file"]
    os.truncate(f, f.stat().st_size * i // N_CUTS)
    _rehash(root, ep["file"])
    _validate_catches(root, ep["file"])


INDEX_FAULTS = {
    "rgb_offset+1": ("steps.parquet", lambda d: d.with_columns(pl.col("rgb_offset") + 1)),
    "rgb_length-1": ("steps.parquet", lambda d: d.with_columns(pl.col("rgb_length") - 1)),
    "x+1mm": ("steps.parquet", lambda d: d.with_columns(pl.col("x") + 1e-3)),
    "missing-step": ("steps.parquet", lambda d: d.filter(pl.col("step") > 0)),
    "prior-offset+4": ("priors.parquet", lambda d: d.with_columns(pl.col("offset") + 4)),
    "n_frames+1": ("episodes.parquet", lambda d: d.with_columns(pl.col("n_frames") + 1)),
    "unknown-episode-view": ("views.parquet", lambda d: d.with_columns(pl.lit("nope").alias("episode_id"))),
}


@pytest.mark.parametrize("fault", list(INDEX_FAULTS))
def test_validate_catches_index_faults(root, fault):
    rel, edit = INDEX_FAULTS[fault]
    edit(pl.read_parquet(root / rel)).write_parquet(root / rel)
    _rehash(root, rel)
    problems = validate(root)
    assert problems and all("\n" not in p for p in problems), fault


SYMLINKS = ["episode-outside", "index-outside", "suite-outside", "episodes-dir-outside", "unlisted-link",
            "episode-to-another"]  # fmt: skip


@pytest.mark.parametrize("kind", SYMLINKS)
def test_validate_catches_symlinks(root, tmp_path, kind):
    ep = _episode(root)
    outside = tmp_path / "outside"
    outside.mkdir()

    def relink(rel: str) -> None:
        src = root / rel
        dst = outside / src.name
        shutil.copy(src, dst)
        src.unlink()
        src.symlink_to(dst)

    if kind == "episode-outside":
        relink(ep["file"])
    elif kind == "index-outside":
        relink("steps.parquet")
    elif kind == "suite-outside":
        relink("suite.parquet")
    elif kind == "episodes-dir-outside":
        shutil.move(root / "episodes", outside / "episodes")
        (root / "episodes").symlink_to(outside / "episodes")
    elif kind == "unlisted-link":
        (root / "episodes" / "extra.mcap").symlink_to(root / ep["file"])
    else:
        other = sorted((root / "episodes").rglob("*.mcap"))[-1]
        (root / ep["file"]).unlink()
        (root / ep["file"]).symlink_to(other)
    problems = validate(root)
    assert problems and all("\n" not in p for p in problems), kind


def _record_starts(data: bytes) -> list[int]:
    out, pos = [], 8
    while pos < len(data) - 8:
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append(pos)
        if op == 0x02:
            break
        pos += 9 + length
    return out


@pytest.mark.parametrize("i", range(7))
def test_huge_record_lengths_are_caught_by_validate_and_the_reader(root, i):
    ep = _episode(root)
    f = root / ep["file"]
    data = bytearray(f.read_bytes())
    starts = _record_starts(bytes(data))
    at = starts[i * (len(starts) - 1) // 6]
    struct.pack_into("<Q", data, at + 1, 2**40)
    f.write_bytes(bytes(data))
    _rehash(root, ep["file"])
    _validate_catches(root, ep["file"])
    with pytest.raises(IntegrityError) as e:
        DatasetTables(root).read_rgb(ep["episode_id"], 0, 1)
    _one_line(e.value, ep["file"])


def test_write_error_is_an_os_error_and_pickles():
    import pickle

    e = WriteError(errno.ENOSPC, "no space left on device writing /x", "/x")
    back = pickle.loads(pickle.dumps(e))
    assert isinstance(back, OSError) and str(back) == str(e) and back.errno == errno.ENOSPC
    assert isinstance(IntegrityError("x"), DatasetError) and IntegrityError.exit_code == 1
