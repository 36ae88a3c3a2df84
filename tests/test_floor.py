"""The latent floor (geomamba.floor, VICReg's variance and covariance terms; docs/model.md, "Latent
floor"): hand-computed values, its place in GeoMamba-WM's loss, and that it lifts a collapsed batch."""

import pytest
import torch

from eval.diagnose.metrics import effective_rank
from geomamba.config import preset
from geomamba.floor import covariance_penalty, variance_floor
from geomamba.model import GeoMambaWM
from tests.test_model import make_batch

torch.set_num_threads(1)


def test_variance_floor_by_hand():
    # columns: std 2 (above the floor), std 0.5, constant
    z = torch.tensor([[1.0, 0.5, 3.0], [-1.0, -0.5, 3.0], [1.0, 0.5, 3.0], [-1.0, -0.5, 3.0]])
    std = torch.sqrt(z.var(0) + 1e-4)  # unbiased, as the code: 4/3 -> 1.1547, 1/3 -> 0.5774, 0
    want = (0.0 + (1.0 - std[1]) + (1.0 - std[2])) / 3
    torch.testing.assert_close(variance_floor(z), want)
    assert float(variance_floor(z, std=0.1)) == pytest.approx((0.1 - 0.01) / 3, rel=1e-5)
    assert float(variance_floor(3.0 * torch.eye(4))) == 0.0  # every column's std 1.5 > 1


def test_covariance_penalty_by_hand():
    # two perfectly correlated columns (cov 1), one uncorrelated with both
    z = torch.tensor([[1.0, 1.0, 1.0], [-1.0, -1.0, 1.0], [1.0, 1.0, -1.0], [-1.0, -1.0, -1.0]])
    cov = 4.0 / 3.0  # every column has variance 4/3, columns 0 and 1 covary by 4/3, column 2 by 0
    assert float(covariance_penalty(z)) == pytest.approx(2 * cov**2 / 3, rel=1e-6)
    assert float(covariance_penalty(torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]]))) == 0.0
    with pytest.raises(ValueError, match="at least 2"):
        covariance_penalty(torch.zeros(1, 3))
    with pytest.raises(ValueError, match="at least 2"):
        variance_floor(torch.zeros(1, 3))


def test_floor_lifts_a_collapsed_batch():
    # a batch spread along one direction: gradient descent on the floor spreads it over all of them
    g = torch.Generator().manual_seed(0)
    z = torch.randn(64, 1, generator=g) * torch.ones(1, 8) + 1e-3 * torch.randn(64, 8, generator=g)
    z.requires_grad_(True)
    before = effective_rank(z.detach().numpy())  # the erank goinav diagnose reports (A.2.9)
    opt = torch.optim.Adam([z], lr=0.05)
    for _ in range(200):
        opt.zero_grad()
        (variance_floor(z) + covariance_penalty(z)).backward()
        opt.step()
    assert before < 1.1 and effective_rank(z.detach().numpy()) > 6.0
    assert float(variance_floor(z.detach())) < 0.05


def test_floor_in_the_loss_and_off_by_default():
    torch.manual_seed(0)
    cfg = preset("tiny")
    batch = make_batch(cfg, b=3, t=4)
    base = GeoMambaWM(cfg).eval()
    off = base.compute_losses(batch)
    assert "floor" not in off
    on_cfg = preset("tiny", ["floor.variance=1", "floor.covariance=0.04", "floor.std=0.5"])
    on = GeoMambaWM(on_cfg).eval()
    on.load_state_dict(base.state_dict())
    losses = on.compute_losses(batch)
    z = on(batch)["z_f"].flatten(0, 1)
    want = variance_floor(z, 0.5) + 0.04 * covariance_penalty(z)
    torch.testing.assert_close(losses["floor"], want)
    torch.testing.assert_close(losses["wm"], off["wm"])  # the world-model loss is unchanged
    torch.testing.assert_close(losses["loss"], off["loss"] + want)
    on.train()
    on.compute_losses(batch)["floor"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in on.fusion.parameters())  # the fusion
    assert all(p.grad is None for p in on.predictor.parameters())  # and not the predictor


def test_floor_config_errors():
    with pytest.raises(ValueError, match="floor.variance"):
        preset("tiny", ["floor.variance=-1"])
    with pytest.raises(ValueError, match="floor.std"):
        preset("tiny", ["floor.std=0"])
    with pytest.raises(ValueError, match="model=dino_wm"):
        preset("tiny", ["model=dino_wm", "floor.variance=1"])
    assert preset("cpu").floor.variance == 0.0 and preset("paper").floor.covariance == 0.0
