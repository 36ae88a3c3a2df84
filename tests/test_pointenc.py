"""The geometry encoder E_G and its autoencoder (A.2.2; docs/model.md "Geometry encoder"): the two
readings (groups + FPS-seeded queries, the default; points + learned queries, the earlier reading kept
as a switch), farthest point sampling, determinism, old checkpoints, the stage-0 schedule, and a small
overfit case in which the decoder must read Z_g."""

from __future__ import annotations

import json
import math

import pytest
import torch

from geomamba.config import GeoMambaConfig, preset
from geomamba.pointenc import (
    GeometryEncoder,
    PointAutoencoder,
    farthest_point_sample,
    fourier_features,
    latent_probe,
)

torch.set_num_threads(1)


def _clouds(n: int, p: int, seed: int = 0) -> torch.Tensor:
    """n synthetic local queries (p, 5): a walkable floor disc and one box of obstacle points whose
    place differs per cloud (what the geometry latent must carry)."""
    g = torch.Generator().manual_seed(seed)
    out = torch.zeros(n, p, 5)
    for i in range(n):
        r, a = torch.rand(p, generator=g).sqrt(), torch.rand(p, generator=g) * 2 * math.pi
        out[i, :, 0], out[i, :, 2], out[i, :, 3] = r * a.cos(), r * a.sin(), 1.0
        k = p // 3
        c = torch.rand(2, generator=g) * 1.2 - 0.6
        box = c + (torch.rand(k, 2, generator=g) - 0.5) * 0.3
        out[i, :k, 0], out[i, :k, 2] = box[:, 0], box[:, 1]
        out[i, :k, 1], out[i, :k, 3] = torch.rand(k, generator=g) * 0.5, 0.0
    return out


@pytest.mark.parametrize("reading", [("groups", "fps"), ("points", "learned"), ("points", "fps")])
def test_shapes_and_permutation_invariance(reading):
    emb, q = reading
    cfg = preset("tiny", [f"geometry.embedding={emb}", f"geometry.queries={q}"])
    enc = GeometryEncoder.from_config(cfg).eval()
    x = _clouds(3, cfg.geometry.points)
    z = enc(x)
    assert z.shape == (3, cfg.geometry.tokens, cfg.dim)
    assert enc(x[None]).shape == (1, 3, cfg.geometry.tokens, cfg.dim)  # leading dims restored
    perm = torch.randperm(x.shape[1], generator=torch.Generator().manual_seed(1))
    # a set encoder: the order of the stored points does not matter
    torch.testing.assert_close(enc(x[:, perm]), z, atol=1e-5, rtol=1e-4)
    assert not torch.allclose(z[0], z[1], atol=1e-3)  # different clouds, different latents


def test_deterministic_init_and_forward():
    cfg = preset("tiny")
    torch.manual_seed(0)
    a = GeometryEncoder.from_config(cfg)
    torch.manual_seed(0)
    b = GeometryEncoder.from_config(cfg)
    x = _clouds(2, cfg.geometry.points)
    assert torch.equal(a(x), b(x)) and torch.equal(a(x), a(x))


def test_farthest_point_sample():
    xyz = _clouds(2, 200)[..., :3]
    idx = farthest_point_sample(xyz, 12)
    assert torch.equal(idx, farthest_point_sample(xyz, 12))
    assert torch.equal(idx[:, :5], farthest_point_sample(xyz, 5))  # prefixes are FPS samples
    start = (xyz[..., 0] ** 2 + xyz[..., 2] ** 2).argmin(1)
    assert torch.equal(idx[:, 0], start) and all(len(set(r.tolist())) == 12 for r in idx)
    # spread: the sampled points lie farther apart than a random subset of the same size
    pick = torch.gather(xyz, 1, idx[..., None].expand(-1, -1, 3))
    rand = xyz[:, :12]

    def mind(p):
        return (torch.cdist(p, p) + torch.eye(12) * 9).min(-1).values.mean()

    assert mind(pick) > mind(rand)


def test_fourier_features():
    x = torch.tensor([[0.25, 0.0, -0.5]])
    f = fourier_features(x, 2)
    assert f.shape == (1, 12)
    torch.testing.assert_close(f[0, :2], torch.tensor([math.sin(math.pi / 4), math.sin(math.pi / 2)]))


def test_points_reading_keeps_the_earlier_checkpoints():
    """The switch: embedding=points + queries=learned is the module the earlier runs saved (same
    keys and shapes), and a config.json written before the keys existed loads as that reading."""
    cfg = preset("cpu", ["geometry.embedding=points", "geometry.queries=learned"])
    keys = set(GeometryEncoder.from_config(cfg).state_dict())
    assert {k.split(".")[0] for k in keys} == {"embed", "layers", "queries", "pool", "norm"}
    old = preset("cpu").to_dict()
    for k in (
        "embedding",
        "queries",
        "groups",
        "group_size",
        "frequencies",
        "decoder_width",
        "pretrain_schedule",
    ):
        old["geometry"].pop(k)
    loaded = GeoMambaConfig.from_dict(json.loads(json.dumps(old)))
    assert (loaded.geometry.embedding, loaded.geometry.queries) == ("points", "learned")
    assert preset("cpu").geometry.embedding == "groups" and preset("paper").geometry.queries == "fps"


def test_config_validation():
    with pytest.raises(ValueError, match="geometry.embedding"):
        preset("tiny", ["geometry.embedding=voxels"])
    with pytest.raises(ValueError, match="geometry.groups"):
        preset("tiny", ["geometry.groups=999"])
    with pytest.raises(ValueError, match="FPS-seeded"):
        preset("tiny", ["geometry.groups=2"])


def test_narrow_decoder():
    cfg = preset("tiny", ["geometry.decoder_width=16"])
    ae = PointAutoencoder(cfg)
    out = ae(_clouds(2, cfg.geometry.points))
    assert out["pred"].shape == (2, cfg.geometry.decoder_queries, 5) and ae.decoder.queries.shape[-1] == 16


def test_cosine_schedule():
    from geomamba.train import _pretrain_schedule

    g = preset("tiny", ["geometry.pretrain_schedule=cosine", "geometry.pretrain_epochs=2"]).geometry
    source = lambda epoch: iter(range(50))  # noqa: E731
    lr = _pretrain_schedule(g, source)
    assert lr(0) == pytest.approx(g.pretrain_lr / 5)  # warm-up over 5 % of 100 updates
    assert lr(4) == pytest.approx(g.pretrain_lr * 0.5 * (1 + math.cos(math.pi * 4 / 100)))
    assert lr(99) < 0.01 * g.pretrain_lr
    assert _pretrain_schedule(preset("tiny").geometry, source)(7) == preset("tiny").geometry.pretrain_lr


def test_overfit_uses_the_latent():
    """Four clouds that differ only in where their box stands: a trained autoencoder must decode
    each from its own Z_g clearly better than from another cloud's (latent_probe). The decoder is
    narrower than Z_g, as in the cpu preset (at full width and lr 3e-3 this tiny case had not left
    the mean cloud after 400 updates: 0.0373 own vs 0.0376 shuffled)."""
    cfg = preset("tiny", ["geometry.points=64", "geometry.decoder_queries=32", "geometry.decoder_width=16"])
    torch.manual_seed(0)
    ae = PointAutoencoder(cfg)
    x = _clouds(4, 64, seed=3)
    opt = torch.optim.AdamW(ae.parameters(), lr=1e-3)
    before = latent_probe(ae, x)
    for _ in range(400):
        loss = ae(x)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = latent_probe(ae, x)
    assert after["chamfer"] < 0.8 * before["chamfer"]
    assert after["chamfer_shuffled"] > 1.5 * after["chamfer"], after  # measured: 0.0533 vs 0.0314


def test_obstacle_weighted_chamfer_golden():
    """One predicted point at the origin; inputs: a walkable point 1 m away in x, an obstacle 2 m away
    in z. Plain Chamfer: pred->input 1, input->pred (1 + 4) / 2; weight 3 on the obstacle: (1 + 3 * 4) / 4."""
    from geomamba.pointenc import reconstruction_loss

    pred = torch.zeros(1, 1, 5)
    target = torch.tensor([[[1.0, 0, 0, 1, 0], [0, 0, 2.0, 0, 0]]])
    plain = reconstruction_loss(pred, target, 0.0, 0.0)
    heavy = reconstruction_loss(pred, target, 0.0, 0.0, obstacle_weight=3.0)
    assert float(plain["chamfer"]) == pytest.approx(1.0 + 2.5) == float(plain["loss"])
    assert float(heavy["chamfer"]) == pytest.approx(3.5)  # the reported Chamfer stays the plain one
    assert float(heavy["loss"]) == pytest.approx(1.0 + 13.0 / 4.0)


def test_occupancy_grid_golden():
    from geomamba.pointenc import OCCUPANCY_CELLS, PointAutoencoder, occupancy_grid

    pts = torch.tensor(
        [[[-0.9, 0.0, -0.9, 0, 0], [0.9, 0.5, 0.1, 0, 0], [0.0, 0.0, 0.0, 1, 0], [0.99, 0, 0.99, 1, 0]]]
    )
    g = occupancy_grid(pts)
    assert g.shape == (1, OCCUPANCY_CELLS, OCCUPANCY_CELLS) and float(g.sum()) == 2.0
    assert g[0, 0, 0] == 1.0 and g[0, 7, 4] == 1.0  # x -> row, z -> column, 0.25 m cells; walkable ignored
    cfg = preset("tiny", ["geometry.occupancy_weight=0.5"])
    ae = PointAutoencoder(cfg)
    out = ae(_clouds(2, cfg.geometry.points))
    assert "occupancy" in out and float(out["loss"].detach()) > float(out["chamfer"].detach())
    off = preset("tiny", ["geometry.occupancy_weight=0"])
    assert "occupancy" not in PointAutoencoder(off)(_clouds(2, cfg.geometry.points))
