"""Frozen-encoder feature cache (issue 3 "Feature cache"): the registry, the pixelpool test encoder,
round trips, staleness refusals, and the loader reading tokens instead of pixels.

Caches are written under ``tmp_path`` (``cache_root``) so the session dataset stays read-only; tests of
the default location work on a copy.
"""

# ruff: noqa: F811  (pytest fixtures imported from tests.data_factories are named as parameters)

from __future__ import annotations

import hashlib
import json
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from goinav_data import encoders as E
from goinav_data.cache import (
    CACHE_MANIFEST,
    FeatureCacheError,
    _content_sha256,
    build_feature_cache,
    cache_key,
    frame_streams,
    open_feature_cache,
    verify_feature_cache,
)
from goinav_data.dataset import ClipDataset, DatasetTables
from tests.data_factories import synthetic_dataset  # noqa: F401  (session fixture)


@dataclass
class ScaledPool:
    """A test encoder with a 'weight': pixelpool tokens times ``scale`` (its hash is the weight's)."""

    scale: float = 1.0
    encoder_id: str = "scaledpool"

    def weight_sha256(self) -> str:
        return hashlib.sha256(np.float64(self.scale).tobytes()).hexdigest()

    def encode(self, rgb):
        return E.PixelPoolEncoder().encode(rgb) * np.float32(self.scale)


def _all_views(root: Path) -> list[str]:
    return DatasetTables(root).views["view_id"].to_list()


# ------------------------------------------------------------------------------------- encoders


def test_pixelpool_is_average_pooling_of_patch_cells():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(2, 256, 256, 3), dtype=np.uint8)
    enc = E.load_encoder("pixelpool")
    tok = enc.encode(img)
    assert tok.shape == (2, 256, 48) and tok.dtype == np.float32
    # token 17 = patch row 1, col 1 (16 px patches); feature (cell r, cell c, channel) over 4 x 4 px cells
    for b, tidx, r, c, ch in [(0, 17, 2, 3, 1), (1, 255, 0, 0, 2), (0, 0, 3, 1, 0)]:
        py, px = divmod(tidx, 16)
        y0, x0 = py * 16 + r * 4, px * 16 + c * 4
        want = img[b, y0 : y0 + 4, x0 : x0 + 4, ch].astype(np.float64).mean() / 255.0 - 0.5
        assert tok[b, tidx, (r * 4 + c) * 3 + ch] == pytest.approx(want, abs=1e-6)
    np.testing.assert_array_equal(tok, enc.encode(img.copy()))  # deterministic
    flat = np.full((1, 256, 256, 3), 255, np.uint8)
    np.testing.assert_allclose(enc.encode(flat), 0.5, atol=1e-6)
    assert E.load_encoder("pixelpool-384").encode(img).shape == (2, 256, 384)  # DINOv2 ViT-S/14's shape
    assert enc.weight_sha256() != E.load_encoder("pixelpool-384").weight_sha256()


def test_registry_entry_points_and_checks(monkeypatch):
    from importlib.metadata import EntryPoint

    eps = {
        "viaentry": EntryPoint("viaentry", "goinav_data.encoders:PixelPoolEncoder", E.ENTRY_POINT_GROUP),
        "broken": EntryPoint("broken", "goinav_data.no_such_module:factory", E.ENTRY_POINT_GROUP),
    }
    monkeypatch.setattr(E, "_entry_points", lambda: eps)
    assert {"pixelpool", "pixelpool-384", "viaentry", "broken"} <= set(E.available_encoders())
    assert E.load_encoder("viaentry").encoder_id == "pixelpool"
    with pytest.raises(E.EncoderError, match="failed to load"):
        E.load_encoder("broken")
    with pytest.raises(E.EncoderError, match="unknown encoder 'nope'"):
        E.load_encoder("nope")
    with pytest.raises(E.EncoderError, match="already registered"):
        E.register_encoder("pixelpool", E.PixelPoolEncoder)
    E.register_encoder("scaled-test", lambda: ScaledPool(2.0))
    try:
        assert E.load_encoder("scaled-test").scale == 2.0
    finally:
        E.unregister_encoder("scaled-test")
    with pytest.raises(E.EncoderError, match="lacks"):
        E.check_encoder(object())
    with pytest.raises(E.EncoderError, match="plain name"):
        E.check_encoder(ScaledPool(encoder_id="../x"))


# ------------------------------------------------------------------------------------ the cache


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_round_trip_every_view_including_corrupted_frames(synthetic_dataset, tmp_path, dtype):
    enc = E.load_encoder("pixelpool")
    views = _all_views(synthetic_dataset)
    d = build_feature_cache(
        synthetic_dataset, enc, views=views, dtype=dtype, batch_size=5, cache_root=tmp_path
    )
    assert d == tmp_path / cache_key(enc) and verify_feature_cache(d) == []
    ds = ClipDataset(
        synthetic_dataset, "train", mix=None, features="pixelpool", cache_root=tmp_path, with_rgb=True
    )
    by_view = {}
    for i in range(len(ds)):
        it = ds[i]
        assert it["features"].dtype == np.dtype(dtype) and it["features"].shape == (4, 256, 48)
        want = E.encode_batch(enc, it["rgb"]).astype(dtype)  # the rgb item is already corrupted
        np.testing.assert_array_equal(it["features"], want)
        by_view[it["view_id"]] = it
    # the corruption changes the tokens: a noisy view's features are not its episode's clean ones
    clean = by_view["aligned-rigid-L0000-shortest:aligned-canonical"]["features"]
    for noise in ("gaussian", "occlusion", "distortion"):
        assert not np.array_equal(by_view[f"aligned-rigid-L0000-shortest:{noise}"]["features"], clean)
    np.testing.assert_array_equal(
        by_view["aligned-rigid-L0000-shortest:shuffled_map_barrier"]["features"], clean
    )


def test_streams_are_shared_by_views_with_equal_pixels(synthetic_dataset):
    from goinav_data.dataset import corruption_of

    t = DatasetTables(synthetic_dataset)
    views = t.views["view_id"].to_list()
    streams, of_view = frame_streams(t, views)
    rows = {r["view_id"]: r for r in t.views.iter_rows(named=True)}
    keys = {
        (
            rows[v]["episode_id"],
            repr(corruption_of(rows[v]["noise"], rows[v]["corruption_seed"], rows[v]["layout_id"])),
        )
        for v in views
    }
    assert len(streams) == len(keys) < len(views)
    # distortion is per layout: the distortion views of one episode share a stream; clean views too
    ep = "aligned-rigid-L0000-shortest"
    dist = {of_view[v] for v in views if v.startswith(ep + ":") and rows[v]["noise"] == "distortion"}
    clean = {of_view[v] for v in views if v.startswith(ep + ":") and rows[v]["noise"] is None}
    assert len(dist) == 1 and len(clean) == 1 and dist != clean
    assert len([v for v in views if v.startswith(ep + ":") and rows[v]["noise"] == "distortion"]) > 1


def test_default_views_are_the_mixes_and_the_cache_sits_hidden_in_the_root(synthetic_dataset, tmp_path):
    import polars as pl

    from goinav_data.validate import validate

    root = tmp_path / "copy"
    shutil.copytree(synthetic_dataset, root)
    d = build_feature_cache(root, "pixelpool")
    assert d.parent == root / ".features"
    m = json.loads((d / CACHE_MANIFEST).read_text())
    mixes = set(pl.read_parquet(root / "mixes.parquet")["view_id"])
    assert set(m["views"]) == mixes
    assert m["encoder_id"] == "pixelpool" and m["token_shape"] == [256, 48] and m["dtype"] == "float16"
    assert validate(root) == []  # the dataset's identity and validation ignore the cache


def test_stale_caches_are_refused(synthetic_dataset, tmp_path):
    root = tmp_path / "copy"
    shutil.copytree(synthetic_dataset, root)
    build_feature_cache(root, ScaledPool(1.0))
    ClipDataset(root, "train", mix="variational-90-10", features=ScaledPool(1.0))  # fresh: accepted
    # encoder weights changed
    with pytest.raises(FeatureCacheError, match=r"stale feature cache .*weights .*goinav encode") as e:
        ClipDataset(root, "train", features=ScaledPool(1.5))
    assert "\n" not in str(e.value)
    # the dataset changed (regenerated: its manifest names another dataset_sha256)
    man = json.loads((root / "dataset.json").read_text())
    man["dataset_sha256"] = hashlib.sha256(b"another dataset").hexdigest()
    (root / "dataset.json").write_text(json.dumps(man))
    with pytest.raises(FeatureCacheError, match=r"stale feature cache .*built for dataset"):
        ClipDataset(root, "train", features=ScaledPool(1.0))
    # ... and `goinav encode` replaces a stale cache instead of keeping it
    d = build_feature_cache(root, ScaledPool(1.0))
    assert json.loads((d / CACHE_MANIFEST).read_text())["dataset_sha256"] == man["dataset_sha256"]
    ClipDataset(root, "train", features=ScaledPool(1.0))
    assert not [p for p in (root / ".features").iterdir() if p.name.startswith(".")]  # no temporaries left
    with pytest.raises(FeatureCacheError, match="no feature cache for encoder pixelpool"):
        ClipDataset(root, "train", features="pixelpool")


def test_tampered_caches_are_refused(synthetic_dataset, tmp_path):
    d = build_feature_cache(synthetic_dataset, "pixelpool", cache_root=tmp_path)
    m = json.loads((d / CACHE_MANIFEST).read_text())
    # a flipped token byte: only a verify (rehash) sees it
    shard = d / m["shards"][0]["file"]
    data = bytearray(shard.read_bytes())
    data[-3] ^= 0xFF
    shard.write_bytes(bytes(data))
    assert any("sha256 differs" in p for p in verify_feature_cache(d))
    with pytest.raises(FeatureCacheError, match="sha256 differs"):
        open_feature_cache(synthetic_dataset, "pixelpool", cache_root=tmp_path, verify=True)
    # an edited manifest
    m2 = dict(m, token_shape=[128, 96])
    (d / CACHE_MANIFEST).write_text(json.dumps(m2))
    with pytest.raises(FeatureCacheError, match="content_sha256"):
        open_feature_cache(synthetic_dataset, "pixelpool", cache_root=tmp_path)
    # a consistent manifest whose streams point past their shard (a crafted file must not read garbage)
    m4 = json.loads(json.dumps(m))
    m4["streams"][-1]["row"] = m4["shards"][-1]["rows"]
    m4["content_sha256"] = _content_sha256(m4)
    (d / CACHE_MANIFEST).write_text(json.dumps(m4))
    with pytest.raises(FeatureCacheError, match="outside the shards"):
        open_feature_cache(synthetic_dataset, "pixelpool", cache_root=tmp_path)
    # a consistent manifest whose corruption parameters are not what the code draws today
    m3 = json.loads(json.dumps(m))
    noisy = next(s for s in m3["streams"] if s["corruption"] and s["corruption"]["kind"] == "gaussian")
    noisy["corruption"]["sigma"] += 0.01
    m3["content_sha256"] = _content_sha256(m3)
    (d / CACHE_MANIFEST).write_text(json.dumps(m3))
    with pytest.raises(FeatureCacheError, match="another episode or corruption"):
        ClipDataset(
            synthetic_dataset, "train", mix="variational-90-10", features="pixelpool", cache_root=tmp_path
        )


def test_up_to_date_cache_is_kept_and_a_failed_build_leaves_nothing(synthetic_dataset, tmp_path):
    d = build_feature_cache(synthetic_dataset, "pixelpool", cache_root=tmp_path)
    t0 = (d / CACHE_MANIFEST).stat().st_mtime_ns
    assert build_feature_cache(synthetic_dataset, "pixelpool", cache_root=tmp_path) == d
    assert (d / CACHE_MANIFEST).stat().st_mtime_ns == t0
    m0 = json.loads((d / CACHE_MANIFEST).read_text())
    # a rebuild, in other batch sizes, gives the same bytes (the manifest's hashes cover the shards)
    build_feature_cache(synthetic_dataset, "pixelpool", cache_root=tmp_path, force=True, batch_size=3)
    assert (d / CACHE_MANIFEST).stat().st_mtime_ns != t0
    m1 = json.loads((d / CACHE_MANIFEST).read_text())
    assert m1["content_sha256"] == m0["content_sha256"] and m1["shards"] == m0["shards"]

    class Failing(ScaledPool):
        calls = 0

        def encode(self, rgb):
            Failing.calls += 1
            if Failing.calls > 2:
                raise RuntimeError("encoder died")
            return super().encode(rgb)

    with pytest.raises(RuntimeError, match="encoder died"):
        build_feature_cache(synthetic_dataset, Failing(3.0), batch_size=2, cache_root=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [d.name]


def test_feature_loader_in_workers_matches_in_process(synthetic_dataset, tmp_path):
    import torch
    from torch.utils.data import DataLoader

    from goinav_data.sampler import mix_sampler

    torch.set_num_threads(1)
    build_feature_cache(synthetic_dataset, "pixelpool", cache_root=tmp_path)
    ds = ClipDataset(
        synthetic_dataset, "train", mix="variational-90-10", features="pixelpool", cache_root=tmp_path
    )
    assert "rgb" not in ds[0]
    ds[0]
    assert ds.features._maps
    assert not pickle.loads(pickle.dumps(ds)).features._maps  # no memmap travels to a worker
    s = mix_sampler(ds, seed=1, num_samples=9)
    a = list(DataLoader(ds, batch_size=4, sampler=s, num_workers=0))
    b = list(DataLoader(ds, batch_size=4, sampler=s, num_workers=2))
    for x, y in zip(a, b, strict=True):
        assert x["features"].dtype == torch.float16 and torch.equal(x["features"], y["features"])


def test_encode_command(synthetic_dataset, tmp_path):
    import typer
    from typer.testing import CliRunner

    from goinav_data.encode_command import encode_command

    app = typer.Typer()
    app.command("encode")(encode_command)
    app.command("other")(lambda: None)  # keep typer in multi-command mode, as in goinav_data.cli
    r = CliRunner().invoke(
        app, ["encode", "-d", str(synthetic_dataset), "--encoder", "pixelpool", "--cache-root", str(tmp_path)]
    )
    assert r.exit_code == 0, r.output
    assert "tokens (256, 48) float16" in r.output
    assert (tmp_path / cache_key(E.PixelPoolEncoder()) / CACHE_MANIFEST).is_file()
    bad = CliRunner().invoke(
        app, ["encode", "-d", str(synthetic_dataset), "--encoder", "nope", "--cache-root", str(tmp_path)]
    )
    assert bad.exit_code == 2 and "unknown encoder 'nope'" in bad.stderr and "Traceback" not in bad.output
    assert bad.stderr.startswith("goinav encode: ") and len(bad.stderr.splitlines()) == 1
    missing = CliRunner().invoke(
        app, ["encode", "--dataset", str(tmp_path / "none"), "--encoder", "pixelpool"]
    )
    assert missing.exit_code == 2 and "not a dataset root" in missing.stderr
    listed = CliRunner().invoke(app, ["encode", "--list"])  # alone: no dataset, no encoder
    assert listed.exit_code == 0 and "pixelpool" in listed.output.split()
