"""SSM geometry corrector (paper A.2.1): the API, identity at init, the gamma bound, retention in (0, 1)."""

import pytest
import torch

from geomamba.corrector import GAMMA, GeometryCorrector

torch.set_num_threads(1)


def _inputs(b=3, k=16, n=20, d=384, seed=0):
    g = torch.Generator().manual_seed(seed)
    z_g = torch.randn(b, k, d, generator=g)
    z_o = torch.randn(b, n, d, generator=g)
    a = (torch.rand(b, 2, generator=g) - 0.5) * 0.8
    return z_g, z_o, a


def _randomise(module, seed, scale=1.0):
    """Overwrite every parameter with Gaussian noise, std ``scale / sqrt(fan_in)`` for matrices."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            fan_in = p.shape[1] if p.ndim == 2 else 1
            p.copy_(torch.randn(p.shape, generator=g) * scale / fan_in**0.5)


def test_public_api_and_shapes():
    c = GeometryCorrector(dim=384, tokens=16).eval()
    z_g, z_o, a = _inputs()
    h0 = c.init_state(z_g)
    assert h0.shape == (3, 16, 384)
    h, z_hat = c(h0, z_g, z_o, a)
    assert h.shape == z_hat.shape == (3, 16, 384)
    assert torch.isfinite(h).all() and torch.isfinite(z_hat).all()


def test_rejects_wrong_token_count():
    c = GeometryCorrector(dim=32, tokens=4, heads=4)
    z_g, z_o, a = _inputs(d=32, k=5)
    with pytest.raises(ValueError, match="4, 32"):
        c(z_g, z_g, z_o, a)


def test_paper_constants():
    c = GeometryCorrector()
    assert c.alpha.item() == pytest.approx(0.1)  # learned scalar, init 0.1
    assert c.gamma == GAMMA == 0.05
    names = {n for n, _ in c.named_parameters()}
    assert "gamma" not in names and not any("gamma" in n for n in names)  # fixed, not learned
    assert c.alpha.requires_grad and c.alpha.numel() == 1
    assert torch.count_nonzero(c.lin_r.weight) == 0 and torch.count_nonzero(c.lin_r.bias) == 0


def test_identity_at_init_train_and_eval():
    c = GeometryCorrector(dim=64, tokens=4, heads=4)
    z_g, z_o, a = _inputs(d=64, k=4)
    for mode in (True, False):
        c.train(mode)
        h, z_hat = c(c.init_state(z_g), z_g, z_o, a)
        assert torch.equal(z_hat, z_g)


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("scale", [0.3, 3.0, 30.0])
def test_correction_bounded_by_gamma_for_any_weights(seed, scale):
    c = GeometryCorrector(dim=64, tokens=4, heads=4).eval()
    _randomise(c, seed, scale)  # every weight, including the zero-initialised residual head
    z_g, z_o, a = _inputs(d=64, k=4, seed=seed)
    h = c.init_state(z_g) * 10
    for _ in range(3):
        h, z_hat = c(h, z_g, z_o, a)
        assert (z_hat - z_g).abs().max() <= 0.05 + 1e-6
    assert (z_hat - z_g).abs().max() > 0  # randomised head: a real, non-trivial correction


def _perturb(module, seed, scale=1.0):
    """Trained-like random weights: matrices redrawn at ``scale / sqrt(fan_in)``, vectors jittered."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            if p.ndim == 2:
                p.copy_(torch.randn(p.shape, generator=g) * scale / p.shape[1] ** 0.5)
            else:
                p.add_(torch.randn(p.shape, generator=g) * 0.3 * scale)


@pytest.mark.parametrize("seed", range(3))
def test_retention_in_open_unit_interval(seed):
    # Mathematically A_t is in (0, 1) for any weights; in float32 softplus underflows for pre-activations
    # below about -88, so the check uses trained-scale random weights rather than arbitrary ones.
    c = GeometryCorrector(dim=64, tokens=4, heads=4).eval()
    z_g, z_o, a = _inputs(d=64, k=4, seed=seed)
    for randomise in (False, True):
        if randomise:
            _perturb(c, seed, 2.0)
        _, _, gates = c(c.init_state(z_g), z_g, z_o, a, return_gates=True)
        r = gates["retention"]
        assert r.shape == z_g.shape
        assert (r > 0).all() and (r < 1).all()
        assert (gates["delta"] <= 1).all() and (gates["delta"] > 0).all()  # Delta = min(1, softplus(.))


def test_hidden_update_is_convex_combination():
    c = GeometryCorrector(dim=32, tokens=4, heads=4).eval()
    _randomise(c, 7, 0.5)
    z_g, z_o, a = _inputs(d=32, k=4)
    h_prev = torch.randn_like(z_g)
    h, _, gates = c(h_prev, z_g, z_o, a, return_gates=True)
    r, b = gates["retention"], gates["candidate"]
    torch.testing.assert_close(h, r * h_prev + (1 - r) * b)


def test_alpha_gates_observation():
    # tanh(alpha) = 0 removes the observation's influence on the state update entirely.
    c = GeometryCorrector(dim=32, tokens=4, heads=4).eval()
    _randomise(c, 3, 0.5)
    with torch.no_grad():
        c.alpha.zero_()
    z_g, z_o, a = _inputs(d=32, k=4)
    h0 = c.init_state(z_g)
    h1, z1 = c(h0, z_g, z_o, a)
    h2, z2 = c(h0, z_g, torch.randn_like(z_o), a)
    torch.testing.assert_close(h1, h2)
    torch.testing.assert_close(z1, z2)


def test_scan_matches_manual_steps_and_is_deterministic():
    c = GeometryCorrector(dim=32, tokens=4, heads=4).eval()
    _randomise(c, 1, 0.5)
    g = torch.Generator().manual_seed(5)
    z_g = torch.randn(2, 4, 4, 32, generator=g)
    z_o = torch.randn(2, 4, 6, 32, generator=g)
    acts = torch.randn(2, 3, 2, generator=g) * 0.2
    hs, zs = c.scan(z_g, z_o, acts)
    h = c.init_state(z_g[:, 0])
    for t in range(4):
        a = torch.zeros(2, 2) if t == 0 else acts[:, t - 1]
        h, z = c(h, z_g[:, t], z_o[:, t], a)
        torch.testing.assert_close(hs[:, t], h)
        torch.testing.assert_close(zs[:, t], z)
    hs2, zs2 = c.scan(z_g, z_o, acts)
    assert torch.equal(hs, hs2) and torch.equal(zs, zs2)


def test_gradients_reach_every_parameter_once_head_is_nonzero():
    c = GeometryCorrector(dim=32, tokens=4, heads=4)
    with torch.no_grad():
        c.lin_r.weight.normal_(0, 0.1)
    z_g, z_o, a = _inputs(d=32, k=4)
    h, z_hat = c(c.init_state(z_g), z_g, z_o, a)
    (z_hat.sum() + h.sum()).backward()
    for name, p in c.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
