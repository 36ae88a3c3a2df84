"""GeoMamba-WM assembly (paper 3, 5.1, A.2.3-A.2.6): shapes, gradient rules, EMA rule, teacher mask,
predictor KV cache, training on synthetic data, every ablation switch, the DINO-WM baseline."""

import copy

import numpy as np
import pytest
import torch

from geomamba.aux import AuxHead, hidden_target
from geomamba.baselines import DinoWM, build_model, dino_wm_config, dino_wm_geometry_config
from geomamba.config import ABLATIONS, apply_overrides, preset
from geomamba.drift import drift_offsets
from geomamba.ema import EMA
from geomamba.fusion import build_fusion
from geomamba.model import GeoMambaWM, teacher_loss
from geomamba.pointenc import PointAutoencoder, latent_probe, reconstruction_loss
from geomamba.predictor import Predictor, open_loop_loss

torch.set_num_threads(1)


def make_batch(cfg, b=4, t=4, seed=0, rgb=False):
    g = torch.Generator().manual_seed(seed)
    batch = {
        "tokens": torch.randn(b, t, 256, 384, generator=g),
        "prior": torch.cat(
            [
                torch.randn(b, t, cfg.geometry.points, 3, generator=g),
                (torch.rand(b, t, cfg.geometry.points, 2, generator=g) > 0.5).float(),
            ],
            -1,
        ),
        "actions": (torch.rand(b, t - 1, 2, generator=g) - 0.5) * 0.8,
        "aligned": torch.arange(b) % 2 == 0,
    }
    return batch


def tiny_model(*overrides, seed=0):
    torch.manual_seed(seed)
    return GeoMambaWM(preset("tiny", list(overrides)))


def test_shapes_paper_sized_latents():
    cfg = preset("tiny", ["dim=384", "geometry.tokens=16"])
    m = GeoMambaWM(cfg).eval()
    out = m(make_batch(cfg, b=2))
    assert out["z_o"].shape == (2, 4, 16, 384)
    assert out["z_g"].shape == out["h"].shape == out["z_g_hat"].shape == (2, 4, 16, 384)
    assert out["z_f"].shape == (2, 4, 384)
    assert out["z_hat"].shape == (2, 3, 384)
    tgt = m.targets(out)
    assert tgt["z_target"].shape == (2, 4, 384) and tgt["h_ema"].shape == (2, 4, 16, 384)


def test_paper_preset_modules_and_counts():
    m = GeoMambaWM(preset("paper"))
    assert m.cfg.visual_tokens == 256 and m.cfg.dim == 384
    assert m.predictor.in_proj.out_features == 256 and m.predictor.out_proj.out_features == 384
    assert len(m.predictor.blocks) == 4 and m.predictor.blocks[0].heads == 4
    assert len(m.geometry.layers) == 2 and m.geometry.queries.shape == (16, 384)
    assert m.aux_head.net[1].out_features == 256
    counts = m.parameter_counts()
    vit_params = 22_056_576  # DINOv2 ViT-S/14 incl. its 37 x 37 position table
    assert counts["loaded"] + vit_params > 40e6  # A.3.4: "above 40 million" loaded
    assert 9e6 < counts["trainable"] < 13e6  # Table 7: 10.99M trainable


def _grads(module):
    return {
        n: p.grad.clone()
        for n, p in module.named_parameters()
        if p.grad is not None and p.grad.abs().sum() > 0
    }


def test_aux_encoded_loss_reaches_only_the_head():
    m = tiny_model()
    losses = m.compute_losses(make_batch(m.cfg))
    m.zero_grad()
    losses["aux_enc"].backward()
    touched = {
        n.split(".")[0] for n, p in m.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0
    }
    assert touched == {"aux_head"}


def test_aux_predicted_loss_never_updates_the_head():
    m = tiny_model()
    losses = m.compute_losses(make_batch(m.cfg))
    m.zero_grad()
    losses["aux_pred"].backward()
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in m.aux_head.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.predictor.parameters())


def test_total_loss_head_gradient_equals_encoded_loss_gradient():
    m = tiny_model().eval()  # no dropout: both passes see the same latents
    batch = make_batch(m.cfg)
    m.zero_grad()
    m.compute_losses(batch)["loss"].backward()
    full = {n: p.grad.clone() for n, p in m.aux_head.named_parameters()}
    m.zero_grad()
    m.compute_losses(batch)["aux_enc"].backward()
    for n, p in m.aux_head.named_parameters():
        torch.testing.assert_close(full[n], p.grad)


def test_frozen_encoders_never_get_gradients_and_ema_has_none():
    m = tiny_model()
    m.zero_grad()
    m.compute_losses(make_batch(m.cfg))["loss"].backward()
    for name, mod in m.frozen_modules().items():
        assert all(not p.requires_grad and p.grad is None for p in mod.parameters()), name
    for ema in (m.fusion_ema, m.corrector_ema):
        assert all(not p.requires_grad and p.grad is None for p in ema.parameters())


def test_coupled_aux_reaches_fusion_through_encoded_latent():
    m = tiny_model("aux.coupled=true")
    losses = m.compute_losses(make_batch(m.cfg))
    m.zero_grad()
    losses["aux_coupled"].backward()
    touched = {
        n.split(".")[0] for n, p in m.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0
    }
    assert "fusion" in touched and "aux_head" not in touched and "predictor" not in touched


def test_ema_copies_change_only_by_their_rule():
    m = tiny_model()
    opt = torch.optim.AdamW(m.trainable_parameters(), lr=1e-2)
    before_f = [p.clone() for p in m.fusion_ema.parameters()]
    before_c = [p.clone() for p in m.corrector_ema.parameters()]
    frozen_before = {n: [p.clone() for p in mod.parameters()] for n, mod in m.frozen_modules().items()}
    m.compute_losses(make_batch(m.cfg))["loss"].backward()
    opt.step()
    # The optimizer step alone leaves every EMA and frozen weight untouched.
    assert all(torch.equal(a, b) for a, b in zip(before_f, m.fusion_ema.parameters(), strict=True))
    assert all(torch.equal(a, b) for a, b in zip(before_c, m.corrector_ema.parameters(), strict=True))
    for n, mod in m.frozen_modules().items():
        assert all(torch.equal(a, b) for a, b in zip(frozen_before[n], mod.parameters(), strict=True))
    m.update_ema()
    for old, new, online in zip(before_f, m.fusion_ema.parameters(), m.fusion.parameters(), strict=True):
        torch.testing.assert_close(new, 0.999 * old + 0.001 * online)
    for old, new, online in zip(
        before_c, m.corrector_ema.parameters(), m.corrector.parameters(), strict=True
    ):
        torch.testing.assert_close(new, 0.999 * old + 0.001 * online)
    assert any(not torch.equal(a, b) for a, b in zip(before_f, m.fusion_ema.parameters(), strict=True))


def test_ema_module_rule_and_eval_mode():
    lin = torch.nn.Sequential(torch.nn.Linear(3, 3), torch.nn.Dropout(0.5))
    ema = EMA(lin, 0.9)
    ema.train()
    assert not ema.shadow.training
    with torch.no_grad():
        lin[0].weight.add_(1.0)
    old = ema.shadow[0].weight.clone()
    ema.update(lin)
    torch.testing.assert_close(ema.shadow[0].weight, 0.9 * old + 0.1 * lin[0].weight)


def test_teacher_loss_touches_aligned_samples_only():
    m = tiny_model()
    teacher = m.make_teacher()
    assert all(not p.requires_grad for p in teacher.parameters())
    batch = make_batch(m.cfg, b=4)
    m.eval()
    s_out = m(batch)
    t_out = teacher(batch)
    aligned = torch.tensor([True, False, True, False])
    # Perturb the student's outputs on non-aligned samples only: the loss must not move.
    base = teacher_loss(s_out, t_out, aligned)
    moved = {k: (v.clone() if v is not None else None) for k, v in s_out.items()}
    for k in ("z_f", "z_hat", "h"):
        moved[k][~aligned] += 100.0
    torch.testing.assert_close(teacher_loss(moved, t_out, aligned), base)
    # And the gradient reaches aligned rows only.
    z_f = s_out["z_f"].detach().requires_grad_(True)
    out = dict(s_out, z_f=z_f)
    teacher_loss(out, dict(t_out, z_f=t_out["z_f"] + 1.0), aligned).backward()
    assert z_f.grad[~aligned].abs().sum() == 0 and z_f.grad[aligned].abs().sum() > 0
    assert teacher_loss(s_out, t_out, torch.zeros(4, dtype=torch.bool)) == 0
    # Weights of A.2.5: 1, 1 and 0.1 on the hidden state.
    one = torch.ones(1, 2, 3)
    s = {"z_f": one, "z_hat": one, "h": one}
    t = {"z_f": one * 0, "z_hat": one * 0, "h": one * 0}
    assert teacher_loss(s, t, torch.tensor([True])).item() == pytest.approx(2.1)


def test_teacher_loss_inside_compute_losses_uses_the_mask():
    m = tiny_model()
    teacher = m.make_teacher()
    batch = make_batch(m.cfg)
    m.eval()
    with_t = m.compute_losses(batch, teacher=teacher)
    assert with_t["teacher"].item() == pytest.approx(0.0, abs=1e-10)  # identical eval-mode copy
    with torch.no_grad():
        for p in teacher.predictor.parameters():
            p.add_(0.05)
    none_aligned = dict(batch, aligned=torch.zeros(4, dtype=torch.bool))
    assert m.compute_losses(none_aligned, teacher=teacher)["teacher"].item() == 0.0
    assert m.compute_losses(batch, teacher=teacher)["teacher"].item() > 0.0


@pytest.mark.parametrize("tokens", [1, 4])
@pytest.mark.parametrize("t", [3, 6])
def test_predictor_kv_cache_equals_full_forward(tokens, t):
    torch.manual_seed(0)
    p = Predictor(in_dim=24, dim=16, layers=2, heads=4, window=3, tokens_per_frame=tokens).eval()
    with torch.no_grad():  # AdaLN-Zero starts as the identity; make the blocks do something
        for blk in p.blocks:
            blk.ada[-1].weight.normal_(0, 0.2)
            blk.ada[-1].bias.normal_(0, 0.2)
    shape = (2, t, 24) if tokens == 1 else (2, t, tokens, 24)
    z = torch.randn(*shape)
    a = torch.randn(2, t, 2) * 0.2
    with torch.no_grad():
        full = p(z, a)
        cache = p.init_cache(2)
        steps = []
        for k in range(t):
            out, cache = p.step(z[:, k], a[:, k], cache)
            steps.append(out)
    torch.testing.assert_close(torch.stack(steps, 1), full, atol=1e-5, rtol=1e-5)


def test_predictor_is_causal():
    torch.manual_seed(0)
    p = Predictor(in_dim=8, dim=16, layers=2, heads=4, window=3).eval()
    with torch.no_grad():
        for blk in p.blocks:
            blk.ada[-1].weight.normal_(0, 0.2)
    z, a = torch.randn(1, 4, 8), torch.randn(1, 4, 2)
    z2 = z.clone()
    z2[:, 3] += 5
    with torch.no_grad():
        torch.testing.assert_close(p(z, a)[:, :3], p(z2, a)[:, :3])


def test_rollout_cache_equals_recompute_and_broadcasts_candidates():
    m = tiny_model().eval()
    with torch.no_grad():
        for blk in m.predictor.blocks:
            blk.ada[-1].weight.normal_(0, 0.2)
    z0 = torch.randn(1, 2, m.cfg.dim)
    ctx_a = torch.randn(1, 1, 2) * 0.2
    acts = torch.randn(5, 8, 2) * 0.2
    fast = m.rollout(z0, acts, ctx_a, use_cache=True)
    slow = m.rollout(z0, acts, ctx_a, use_cache=False)
    assert fast.shape == (5, 8, m.cfg.dim)
    torch.testing.assert_close(fast, slow, atol=1e-5, rtol=1e-5)
    one = m.rollout(z0.expand(5, -1, -1), acts, ctx_a.expand(5, -1, -1))
    torch.testing.assert_close(fast, one, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("tokens", [1, 4])
def test_open_loop_loss_feeds_back_its_own_predictions(tokens):
    torch.manual_seed(0)
    p = Predictor(in_dim=16, dim=16, layers=2, heads=2, window=3, tokens_per_frame=tokens).eval()
    for prm in p.parameters():  # AdaLN-Zero starts as the identity: give the blocks something to do
        torch.nn.init.normal_(prm, std=0.2)
    shape = (3, 5, 16) if tokens == 1 else (3, 5, tokens, 16)
    z, tgt = torch.randn(shape), torch.randn(shape)
    a = torch.rand(3, 4, 2) * 0.8 - 0.4
    # reference: one frame at a time, each prediction appended to the input sequence
    seq, preds = z[:, :1], []
    for k in range(4):
        nxt = p(seq, a[:, : k + 1])[:, -1]
        preds.append(nxt)
        seq = torch.cat([seq, nxt.unsqueeze(1)], 1)
    want = torch.nn.functional.mse_loss(torch.stack(preds, 1)[:, 1:], tgt[:, 2:])
    got = open_loop_loss(p, z, a, tgt)
    torch.testing.assert_close(got, want)
    # it is not the teacher-forced loss: frames 2.. are predicted from predictions, not from z
    forced = torch.nn.functional.mse_loss(p(z[:, :-1], a)[:, 1:], tgt[:, 2:])
    assert abs(float((forced - got).detach())) > 1e-4
    # only frame 0 of the input matters, and gradients reach it through the whole chain
    z2 = z.clone()
    z2[:, 1:] = 0
    torch.testing.assert_close(open_loop_loss(p, z2, a, tgt), got)
    zg = z.clone().requires_grad_(True)
    open_loop_loss(p, zg, a, tgt).backward()
    assert float(zg.grad[:, 0].abs().sum()) > 0 and float(zg.grad[:, 1:].abs().sum()) == 0
    assert float(open_loop_loss(p, z[:, :2], a[:, :1], tgt[:, :2])) == 0.0


def test_rollout_weight_zero_is_the_paper_loss_and_positive_adds_the_open_loop_term():
    cfg = preset("tiny")
    batch = make_batch(cfg, b=3, t=4)
    base = tiny_model(seed=1).eval().compute_losses(batch)
    assert "rollout" not in base
    m = tiny_model("predictor.rollout_weight=0.5", seed=1).eval()
    with_ol = m.compute_losses(batch)
    torch.testing.assert_close(with_ol["pred"], base["pred"])
    torch.testing.assert_close(with_ol["wm"], base["wm"] + 0.5 * with_ol["rollout"])
    torch.testing.assert_close(with_ol["loss"], base["loss"] + 0.5 * with_ol["rollout"])
    out = m(batch)
    tgt = m.targets(out)
    torch.testing.assert_close(
        with_ol["rollout"], open_loop_loss(m.predictor, out["z_f"], out["actions"], tgt["z_target"])
    )
    with pytest.raises(ValueError, match="rollout_weight"):
        preset("tiny", ["predictor.rollout_weight=-1"])
    d = DinoWM(dino_wm_config(preset("tiny", ["predictor.rollout_weight=1"])))
    dl = d.compute_losses(make_batch(d.cfg, b=2))
    torch.testing.assert_close(dl["wm"], dl["pred"] + dl["rollout"])
    dl["loss"].backward()


def test_planning_interface_consistent_with_clip_encoding():
    m = tiny_model().eval()
    batch = make_batch(m.cfg, b=2)
    out = m(batch)
    state = None
    for t in range(4):
        a_prev = None if t == 0 else batch["actions"][:, t - 1]
        z_f, state = m.encode_obs(
            batch["tokens"][:, t], prior=batch["prior"][:, t], state=state, a_prev=a_prev
        )
        torch.testing.assert_close(z_f, out["z_f"][:, t], atol=1e-5, rtol=1e-5)
    z_goal = m.encode_goal(batch["tokens"][:, 0], goal_prior=batch["prior"][:, 0])
    assert z_goal.shape == (2, m.cfg.dim)
    cost = m.planning_cost(torch.zeros(3, m.cfg.dim), z_goal[:1])
    torch.testing.assert_close(cost, z_goal[:1].pow(2).sum().expand(3))


def test_cached_z_g_equals_raw_prior():
    m = tiny_model().eval()
    batch = make_batch(m.cfg, b=2)
    z_g = m.geometry(batch["prior"])
    a = m(batch)
    b = m({k: v for k, v in batch.items() if k != "prior"} | {"z_g": z_g})
    torch.testing.assert_close(a["z_f"], b["z_f"])


def test_fixed_point_subset_is_what_planning_and_training_feed():
    """A frozen encoder with fewer points than the stored 1024 reads one fixed subset (cpu, tiny presets):
    a planning-time 1024-point query encodes exactly as the loader's pre-selected points."""
    from geomamba.pointenc import select_points, subset_index

    idx = subset_index(1024, 256)
    assert len(np.unique(idx)) == 256 and np.all(np.diff(idx) > 0) and idx.max() < 1024
    assert np.array_equal(idx, subset_index(1024, 256))  # fixed for ever, no seed involved
    pts = np.random.default_rng(3).standard_normal((2, 3, 1024, 5)).astype(np.float32)
    sub = select_points(pts, 256)
    assert sub.shape == (2, 3, 256, 5) and np.array_equal(sub, pts[..., idx, :])
    assert torch.equal(select_points(torch.from_numpy(pts), 256), torch.from_numpy(sub))
    assert select_points(pts, 1024) is pts
    m = tiny_model().eval()  # tiny: 64 points
    full = make_batch(m.cfg, b=2)
    full["prior"] = torch.from_numpy(
        np.random.default_rng(4).standard_normal((2, 4, 1024, 5)).astype(np.float32)
    )
    picked = dict(full, prior=select_points(full["prior"], m.cfg.geometry.points))
    with torch.no_grad():
        torch.testing.assert_close(m(full)["z_g"], m(picked)["z_g"], rtol=0, atol=0)
        z_full, _ = m.encode_obs(full["tokens"][:, 0], prior=full["prior"][:, 0])
        z_pick, _ = m.encode_obs(full["tokens"][:, 0], prior=picked["prior"][:, 0])
    assert torch.equal(z_full, z_pick)


def _train(m, steps=30, lr=3e-3, seed=0):
    batches = [make_batch(m.cfg, b=8, seed=seed + i) for i in range(4)]
    # A learnable signal: the next frame's tokens are the current ones shifted by the action.
    for bt in batches:
        tok = bt["tokens"]
        for t in range(1, tok.shape[1]):
            tok[:, t] = tok[:, t - 1] * 0.9 + bt["actions"][:, t - 1].repeat(1, 192)[:, None, :]
    opt = torch.optim.AdamW(m.trainable_parameters(), lr=lr, weight_decay=1e-4)
    m.train()
    hist = []
    for i in range(steps):
        losses = m.compute_losses(batches[i % 4])
        opt.zero_grad()
        losses["loss"].backward()
        opt.step()
        m.update_ema()
        hist.append(losses["wm"].item())
    return hist


def test_training_lowers_world_model_loss():
    m = tiny_model()
    hist = _train(m, steps=40)
    assert np.mean(hist[-4:]) < 0.5 * np.mean(hist[:4])


def test_training_is_deterministic():
    a = _train(tiny_model(seed=3), steps=3)
    b = _train(tiny_model(seed=3), steps=3)
    assert a == b


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_every_ablation_builds_trains_and_is_deterministic(ablation):
    cfg = preset("tiny", ablation=ablation)
    batch = make_batch(cfg, b=2, t=3)
    results = []
    for _ in range(2):
        torch.manual_seed(1)
        m = build_model(cfg)
        losses = m.compute_losses(batch)
        m.zero_grad()
        losses["loss"].backward()
        assert torch.isfinite(losses["loss"])
        results.append({k: v.detach().clone() for k, v in losses.items()})
    for k in results[0]:
        assert torch.equal(results[0][k], results[1][k]), k


def test_ablation_switches_change_the_model():
    assert tiny_model("corrector.enabled=false", "aux.enabled=false").corrector is None
    assert tiny_model("aux.enabled=false").aux_head is None
    m = tiny_model("corrector.observation_only=true", "aux.enabled=false")
    b = make_batch(m.cfg, b=2)
    out1 = m.eval()(b)
    out2 = m(dict(b, prior=torch.randn_like(b["prior"])))
    torch.testing.assert_close(out1["z_f"], out2["z_f"])  # no map reaches the observation-only SSM
    m = tiny_model("geometry.frozen=false", "corrector.enabled=false", "aux.enabled=false")
    m.compute_losses(make_batch(m.cfg))["loss"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in m.geometry.parameters())
    m = tiny_model("geometry.deformable_label=false").eval()
    b = make_batch(m.cfg, b=2)
    flipped = b["prior"].clone()
    flipped[..., 4] = 1 - flipped[..., 4]
    torch.testing.assert_close(m.geometry(b["prior"]), m.geometry(flipped))


def test_corrected_target_uses_ema_ssm():
    plain = tiny_model(seed=2)
    corr = tiny_model("target.corrected=true", seed=2)
    corr.load_state_dict(plain.state_dict())
    with torch.no_grad():  # a non-identity EMA corrector so the two targets can differ
        plain.corrector_ema.shadow.lin_r.weight.normal_(0, 1.0)
        corr.corrector_ema.shadow.lin_r.weight.copy_(plain.corrector_ema.shadow.lin_r.weight)
    b = make_batch(plain.cfg, b=2)
    t_plain = plain.eval().targets(plain(b))["z_target"]
    t_corr = corr.eval().targets(corr(b))["z_target"]
    assert not torch.allclose(t_plain, t_corr)


@pytest.mark.parametrize("kind", ["cross_attention", "adaln", "concat"])
def test_fusion_variants_shapes_and_init(kind):
    torch.manual_seed(0)
    f = build_fusion(kind, 32).eval()
    z_o, z_g = torch.randn(2, 16, 32), torch.randn(2, 4, 32)
    out = f(z_o, z_g)
    assert out.shape == (2, 16, 32)
    if kind != "cross_attention":  # zero-init / [I 0]: geometry has no effect at init (A.5.1)
        torch.testing.assert_close(out, f(z_o, torch.randn_like(z_g)))


def test_aux_target_is_normalised_mean_pool():
    h = torch.randn(3, 4, 16, 8) * 5 + 2
    hb = hidden_target(h)
    assert hb.shape == (3, 4, 8)
    torch.testing.assert_close(hb.mean(-1), torch.zeros(3, 4), atol=1e-5, rtol=0)
    head = AuxHead(8, 16, 8)
    assert head.net[2].__class__.__name__ == "GELU"


def test_point_autoencoder_loss_and_training():
    cfg = preset("tiny")
    torch.manual_seed(0)
    ae = PointAutoencoder(cfg)
    pts = make_batch(cfg, b=4)["prior"][:, 0]
    opt = torch.optim.AdamW(ae.parameters(), lr=3e-4 * 10, weight_decay=1e-4)
    first = None
    for _ in range(15):
        out = ae(pts)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        first = first if first is not None else out["loss"].item()
    assert out["loss"].item() < first
    assert out["pred"].shape == (4, cfg.geometry.decoder_queries, 5)
    # Chamfer of identical clouds is zero; the BCE weights are 0.1 and 0.01.
    tgt = torch.rand(1, 10, 5)
    perfect = tgt.clone()
    perfect[..., 3:] = (tgt[..., 3:] - 0.5) * 1e4
    loss = reconstruction_loss(perfect, (tgt > 0.5).float().where(torch.arange(5) >= 3, tgt))
    assert loss["chamfer"].item() == pytest.approx(0.0, abs=1e-8)
    m = GeoMambaWM(cfg)
    m.load_geometry_encoder(ae.state_dict())
    torch.testing.assert_close(m.geometry(pts), ae.encoder(pts))


def test_dino_wm_baseline():
    cfg = dino_wm_config(preset("tiny"))
    torch.manual_seed(0)
    m = DinoWM(cfg)
    b = make_batch(cfg, b=2)
    out = m(b)
    assert out["z_hat"].shape == (2, 3, cfg.visual_tokens, cfg.dim)  # patch tokens, not a pooled latent
    losses = m.compute_losses(b, teacher=m.make_teacher())
    losses["loss"].backward()
    z0, _ = m.encode_obs(b["tokens"][:1, 0])
    roll = m.rollout(z0, torch.zeros(3, 5, 2))
    assert roll.shape == (3, 5, cfg.visual_tokens, cfg.dim)
    assert m.planning_cost(roll[:, -1], m.encode_goal(b["tokens"][:1, 1])).shape == (3,)
    geo = dino_wm_geometry_config(preset("tiny"))
    assert geo.model == "geomamba" and not geo.corrector.enabled and not geo.aux.enabled


def test_checkpoint_state_dict_roundtrip():
    a = tiny_model(seed=0)
    b = tiny_model(seed=1)
    b.load_checkpoint_state_dict(a.checkpoint_state_dict())
    batch = make_batch(a.cfg, b=2)
    torch.testing.assert_close(a.eval()(batch)["z_f"], b.eval()(batch)["z_f"])
    with pytest.raises(ValueError):
        tiny_model("aux.enabled=false").load_checkpoint_state_dict(a.checkpoint_state_dict())


def test_config_overrides_and_errors():
    cfg = preset("paper")
    new = apply_overrides(cfg, ["fusion.kind=concat", "train.stage2_lr=1e-5", "vision.weights=none"])
    assert (
        new.fusion.kind == "concat" and new.train.stage2_lr == 1e-5 and cfg.fusion.kind == "cross_attention"
    )
    for bad in (
        ["nope=1"],
        ["fusion.kind=mlp"],
        ["corrector.enabled=maybe"],
        ["fusion=1"],
        ["corrector.enabled=false"],
    ):
        with pytest.raises(ValueError):
            apply_overrides(cfg, bad)
    stages = preset("paper", ablation="from_scratch_curriculum").stages()
    assert [(s["epochs"], s["variational_fraction"]) for s in stages] == [
        (5, 0.0),
        (5, 0.1),
        (5, 0.2),
        (5, 0.3),
    ]
    direct = preset("paper", ablation="direct_variational").stages()
    assert [(s["epochs"], s["variational_fraction"], s["teacher"]) for s in direct] == [(20, 0.1, False)]
    two = preset("paper").stages()
    assert [(s["epochs"], s["lr"], s["teacher"]) for s in two] == [(20, 3e-4, False), (2, 3e-5, True)]
    assert copy.deepcopy(cfg) == preset("paper")
    cpu = preset("cpu")  # reduced schedule and tokens, the paper's widths (checkpoint shapes unchanged)
    assert cpu.visual_tokens == 16 and cpu.dim == 384 and cpu.predictor == preset("paper").predictor
    assert preset("tiny").visual_tokens == 16 and preset("paper").visual_tokens == 256
    # the paper's EMA rates and teacher forcing stay the default (0.99 is an override; config.cpu says why)
    assert cpu.ema == preset("paper").ema and (cpu.ema.fusion_rate, cpu.ema.hidden_rate) == (0.999, 0.999)
    assert cpu.predictor.rollout_weight == 0.0


def test_drift_offsets_bounded_and_deterministic():
    a = drift_offsets(50, 0.1, 0.05, np.random.default_rng([7, 1]))
    b = drift_offsets(50, 0.1, 0.05, np.random.default_rng([7, 1]))
    assert a.tobytes() == b.tobytes()
    assert np.hypot(a[:, 0], a[:, 1]).max() <= 0.1 + 1e-12
    assert np.abs(a).max() > 0
    assert not drift_offsets(5, 0.0, 0.05, np.random.default_rng(0)).any()


def test_latent_probe_sees_a_decoder_that_ignores_its_latent():
    """Stage 0's health check (pointenc.latent_probe): a decoder cut off from Z_g (its cross-attention
    outputs zeroed: the mean-cloud minimum) has latent use exactly 0; a random-init one reads Z_g, and a
    random-init encoder's Z_g varies between clouds."""
    torch.manual_seed(0)
    ae = PointAutoencoder(preset("tiny")).eval()
    g = torch.Generator().manual_seed(1)
    clouds = torch.cat(
        [torch.rand(4, 64, 3, generator=g) * 2 - 1, (torch.rand(4, 64, 2, generator=g) > 0.5).float()], -1
    )
    live = latent_probe(ae, clouds)
    assert live["latent_use"] != 0.0 and live["zg_spread"] > 1e-4
    for layer in ae.decoder.layers:
        torch.nn.init.zeros_(layer.cross.proj.weight)
        torch.nn.init.zeros_(layer.cross.proj.bias)
    dead = latent_probe(ae, clouds)
    assert dead["latent_use"] == 0.0 and dead["chamfer"] == dead["chamfer_shuffled"]
    with pytest.raises(ValueError, match="at least 2"):
        latent_probe(ae, clouds[:1])
