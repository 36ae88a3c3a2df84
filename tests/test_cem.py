"""CEM planner (paper 3.6, A.2.6): the fast batched planner against the naive reference, the action
disk, the configured elites and iterations, and goal reaching with an analytic world model."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from eval.cem import (
    PRESETS,
    CEMConfig,
    PlanningModel,
    PointMassModel,
    RecedingHorizonCEM,
    get_preset,
    project_to_disk,
    seed_generator,
    shift_plan,
    solve,
    solve_naive,
)
from eval.wm_adapter import PredictorPlanningModel, StandInPredictor

torch.set_num_threads(1)


def _paper_predictor() -> tuple[torch.nn.Module, str]:
    """The paper-shape predictor: geomamba's when it is importable, else the stand-in."""
    try:
        from eval.wm_adapter import geomamba_predictor

        return geomamba_predictor(seed=0), "geomamba"
    except ImportError:
        torch.manual_seed(0)
        return StandInPredictor(), "stand-in"


def _latents(n: int, dim: int, seed: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return list(torch.randn(n, dim, generator=g))


def test_paper_preset_is_a26():
    cfg = PRESETS["paper"]
    assert (cfg.num_candidates, cfg.num_elites, cfg.iterations, cfg.horizon) == (256, 25, 5, 8)
    assert (cfg.init_std, cfg.min_std, cfg.max_action) == (0.15, 0.01, 0.40)
    assert cfg.model_evals_per_action == 10240  # A.2.7
    assert PRESETS["cpu"].model_evals_per_action < cfg.model_evals_per_action
    # cpu-h4 is cpu with half the horizon and nothing else
    assert PRESETS["cpu-h4"] == replace(PRESETS["cpu"], horizon=4)
    with pytest.raises(ValueError):
        get_preset("nope")
    with pytest.raises(ValueError):
        CEMConfig(num_elites=300)


def test_fast_equals_naive_paper_preset():
    """Paper preset, random-init paper-shape predictor, fp32: the same actions, bit for bit."""
    pred, _ = _paper_predictor()
    model = PredictorPlanningModel(pred)
    assert isinstance(model, PlanningModel)
    cfg = get_preset("paper")
    obs, goals = _latents(1, 384, 1), _latents(1, 384, 2)
    fast = solve(model, cfg, obs, goals, [seed_generator(42, "job-a")])
    naive = solve_naive(model, cfg, obs, goals, [seed_generator(42, "job-a")])
    assert torch.equal(fast.plan, naive.plan)
    assert torch.allclose(fast.cost, naive.cost, rtol=1e-5)


def test_fast_equals_naive_batched_receding_horizon():
    """Several environments in one batch, warm-started over blocks: identical to one at a time."""
    torch.manual_seed(1)
    pred = StandInPredictor(latent_dim=48, dim=32, layers=2, window=3)
    model = PredictorPlanningModel(pred)
    cfg = get_preset("paper", num_candidates=64, num_elites=8, iterations=3)
    goals = _latents(3, 48, 3)
    fast, naive = RecedingHorizonCEM(model, cfg), RecedingHorizonCEM(model, cfg, naive=True)
    keys = ["a", "b", "c"]
    for ctl in (fast, naive):
        for k, g in zip(keys, goals, strict=True):
            ctl.begin(k, (42, k), g)
    for block in range(3):
        obs = _latents(3, 48, 10 + block)
        assert torch.equal(fast.act(keys, obs), naive.act(keys, obs))


def test_samples_in_disk_and_configured_rounds():
    model = PointMassModel()
    cfg = get_preset("paper", num_candidates=40, num_elites=6, iterations=4)
    seen = []

    def trace(it, env, t):
        seen.append((it, env, {k: v.clone() for k, v in t.items()}))

    # A far-out initial mean so that many raw samples leave the disk and must be projected.
    init = torch.full((2, cfg.horizon, 2), 0.5)
    obs, goals = [(0.0, -1.0), (1.0, 0.0)], [(0.0, 1.0), (-1.0, 0.5)]
    res = solve(model, cfg, obs, goals, [seed_generator(0, i) for i in range(2)], init_mean=init, trace=trace)
    assert [s[0] for s in seen] == list(range(cfg.iterations))
    for _, env, t in seen:
        assert env is None
        assert t["candidates"].shape == (2, cfg.num_candidates, cfg.horizon, 2)
        assert t["elite_idx"].shape == (2, cfg.num_elites)
        assert t["finals"].shape[:2] == (2, cfg.num_candidates)
        assert (torch.linalg.vector_norm(t["candidates"], dim=-1) <= cfg.max_action + 1e-6).all()
        # Elites are exactly the K cheapest; the refit mean is their mean; sd is floored.
        for e in range(2):
            order = torch.sort(t["costs"][e], stable=True).indices[: cfg.num_elites]
            assert torch.equal(order, t["elite_idx"][e])
            assert torch.allclose(t["mean"][e], t["candidates"][e, order].mean(0))
        assert (t["std"] >= cfg.min_std).all()
    assert torch.equal(res.plan, seen[-1][2]["mean"])  # the plan is the mean of the final elites
    assert torch.equal(res.action, res.plan[:, 0])
    assert (torch.linalg.vector_norm(res.plan, dim=-1) <= cfg.max_action + 1e-6).all()
    # Encoded once per solve in the fast path, once per round and env in the naive one.
    model.n_encode = 0
    solve(model, cfg, obs, goals, [seed_generator(0, i) for i in range(2)])
    assert model.n_encode == 2
    model.n_encode = 0
    solve_naive(model, cfg, obs, goals, [seed_generator(0, i) for i in range(2)])
    assert model.n_encode == 2 * cfg.iterations


def test_include_mean_and_warm_start():
    model = PointMassModel()
    cfg = get_preset("cpu")
    seen = []
    init = project_to_disk(torch.randn(1, cfg.horizon, 2, generator=torch.Generator().manual_seed(0)), 0.4)
    solve(
        model,
        cfg,
        [(0, 0)],
        [(1, 1)],
        [seed_generator(1)],
        init_mean=init,
        trace=lambda i, e, t: seen.append(t),
    )
    assert torch.allclose(
        seen[0]["candidates"][0, 0], init[0], atol=1e-7
    )  # round 1, candidate 0 = the warm mean
    plan = torch.arange(16, dtype=torch.float32).view(1, 8, 2)
    assert torch.equal(shift_plan(plan)[0, :7], plan[0, 1:]) and shift_plan(plan)[0, 7].abs().sum() == 0
    # With warm_start off the initial mean is ignored.
    seen.clear()
    cold = get_preset("cpu", warm_start=False)
    solve(
        model,
        cold,
        [(0, 0)],
        [(1, 1)],
        [seed_generator(1)],
        init_mean=init,
        trace=lambda i, e, t: seen.append(t),
    )
    assert seen[0]["candidates"][0, 0].abs().sum() == 0


def test_projection():
    a = torch.tensor([[3.0, 4.0], [0.1, 0.0], [0.0, 0.0]])
    p = project_to_disk(a, 0.4)
    assert torch.allclose(p[0], torch.tensor([0.24, 0.32]))
    assert torch.equal(p[1:], a[1:])


def test_seeded_determinism():
    model = PointMassModel()
    cfg = get_preset("cpu")
    a = solve(model, cfg, [(0, 0)], [(1, 2)], [seed_generator(42, "j")]).plan
    b = solve(model, cfg, [(0, 0)], [(1, 2)], [seed_generator(42, "j")]).plan
    c = solve(model, cfg, [(0, 0)], [(1, 2)], [seed_generator(43, "j")]).plan
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def _closed_loop(model: PointMassModel, start, goal, cfg, max_blocks=30):
    ctl = RecedingHorizonCEM(model, cfg)
    ctl.begin("ep", (42, "toy"), goal)
    pos = torch.tensor(start, dtype=torch.float32)
    path = [pos]
    for _ in range(max_blocks):
        a = ctl.act(["ep"], [tuple(pos.tolist())])[0]
        assert float(torch.linalg.vector_norm(a)) <= cfg.max_action + 1e-6
        pos = model._step(pos[None, None], a[None, None])[0, 0]
        path.append(pos)
        if math.dist(pos.tolist(), goal) <= 0.35:
            return True, path
    return False, path


@pytest.mark.parametrize("preset", ["cpu", "cpu-h4", "tiny"])
def test_reaches_goal_open_room(preset):
    ok, path = _closed_loop(PointMassModel(), (0.1, -1.1), (-0.1, 1.1), get_preset(preset))
    assert ok
    assert len(path) - 1 <= 10  # 2.2 m at <= 0.4 m per block: 6 blocks is optimal


def test_reaches_goal_around_barrier():
    """A 1.2 m barrier between start and goal (A.1.1): the terminal-latent cost alone, over an 8-step
    horizon, finds the way around it. The toy wall is 0.5 m thick so no 0.4 m step can jump it."""
    wall = (-0.6, -0.25, 0.6, 0.25)
    model = PointMassModel(walls=[wall])
    ok, path = _closed_loop(model, (0.0, -1.1), (0.0, 1.1), get_preset("cpu"))
    assert ok
    for p in path:
        x, z = p.tolist()
        assert not (wall[0] <= x <= wall[2] and wall[1] <= z <= wall[3])
    assert max(abs(p[0].item()) for p in path) > wall[2]  # it went around the end of the barrier


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_device_agnostic_same_plan_on_cuda():
    torch.manual_seed(0)
    pred = StandInPredictor(latent_dim=48, dim=32, layers=2)
    cfg = get_preset("cpu")
    obs, goals = _latents(2, 48, 1), _latents(2, 48, 2)
    cpu = solve(PredictorPlanningModel(pred), cfg, obs, goals, [seed_generator(0, i) for i in range(2)])
    gpu = solve(
        PredictorPlanningModel(pred.cuda()), cfg, obs, goals, [seed_generator(0, i) for i in range(2)]
    )
    assert torch.allclose(cpu.plan, gpu.plan.cpu(), atol=1e-4)
