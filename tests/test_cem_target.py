"""The CEM ranking target switch ``planning.target`` (A.7, Table 23): "fused" is 3.6's cost, unchanged;
"hidden" is ||A(zhat_H) - H_goal||^2 with H_goal the goal's SSM summary; "fused_hidden" their sum.
Checked against the formula written out from the model's parts; ``goinav diagnose`` ranks its hidden
targets through the same adapter."""

from __future__ import annotations

import pytest
import torch

from eval.cem import get_preset, seed_generator, solve, terminal_cost
from eval.eval_command import planning_overrides
from eval.wm_adapter import WorldModelPlanning
from geomamba.aux import hidden_target
from geomamba.config import apply_overrides, preset
from tests.data_factories import planning_observation, tiny_planning_model

torch.set_num_threads(1)


def _goal_parts(wm, obs, job):
    """(z_goal, H_goal) written out from the model's parts: the goal image and map query, fresh state."""
    from eval.wm_adapter import goal_prior_query

    rgb = torch.as_tensor(obs["goal_rgb"][None])
    prior = torch.as_tensor(goal_prior_query(job)[None])
    with torch.no_grad():
        z_goal = wm.encode_goal(rgb, goal_prior=prior)
        h = hidden_target(wm.diagnostic_parts(rgb, prior)["h"])
    return z_goal[0], h[0]


def test_each_target_is_its_formula():
    wm = tiny_planning_model()
    obs, job = planning_observation()
    z_goal, h_goal = _goal_parts(wm, obs, job)
    z_h = torch.randn(2, 5, wm.cfg.dim, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        readout = wm.aux_head(z_h.flatten(0, 1)).view(2, 5, -1).double()
    fused = (z_h.double() - z_goal.double()).pow(2).sum(-1)
    hidden = (readout - h_goal.double()).pow(2).sum(-1)
    want = {"fused": fused, "hidden": hidden, "fused_hidden": fused + hidden}
    for target, expected in want.items():
        ad = WorldModelPlanning(wm, target=target)
        goal = ad.goal_item(("j", 0), job, obs, {})
        width = wm.cfg.dim + (0 if target == "fused" else h_goal.shape[-1])
        assert goal.shape == (width,)
        got = ad.cost(z_h, goal[None].expand(2, -1))
        assert got.dtype == torch.float64
        torch.testing.assert_close(got, expected, rtol=1e-6, atol=1e-9)
    # fused is 3.6's cost exactly, the one eval.cem ranks by
    ad = WorldModelPlanning(wm)
    assert ad.target == "fused"
    goal = ad.goal_item(("j", 0), job, obs, {})
    assert torch.equal(ad.cost(z_h, goal[None].expand(2, -1)), terminal_cost(z_h, goal[None].expand(2, -1)))


def test_the_config_key_picks_the_target_and_changes_the_plan():
    wm = tiny_planning_model()
    obs, job = planning_observation()
    actions = {}
    for target in ("fused", "fused_hidden", "hidden"):
        wm.cfg = apply_overrides(preset("tiny"), planning_overrides([f"planning.target={target}"]))
        ad = WorldModelPlanning(wm)
        assert ad.target == target
        g = ad.goal_item(("j", 0), job, obs, {})
        z = ad.observation_item(("j", 0), obs, {"block": 0})
        res = solve(ad, get_preset("tiny"), [z], None, [seed_generator(0, "j")], z_goal=g[None])
        actions[target] = res.action
    assert not torch.equal(actions["fused"], actions["hidden"])
    assert not torch.equal(actions["fused"], actions["fused_hidden"])


def test_a_target_without_its_parts_is_refused():
    with pytest.raises(ValueError, match="planning.target='x'"):
        preset("tiny", ["planning.target=x"])
    with pytest.raises(ValueError, match="needs aux.enabled"):
        preset("tiny", ["aux.enabled=false", "planning.target=fused_hidden"])
    with pytest.raises(ValueError, match="planning target 'x'"):
        WorldModelPlanning(tiny_planning_model(), target="x")
    obs, job = planning_observation()
    for ablation in ("no_ssm", "dino_wm"):  # no SSM hidden state, no aux head
        ad = WorldModelPlanning(tiny_planning_model(ablation=ablation), target="hidden")
        with pytest.raises(ValueError, match="no SSM hidden state or aux head"):
            ad.goal_item(("j", 0), job, obs, {})
    assert "planning.target=fused_hidden" in planning_overrides(["planning.target=fused_hidden"])


def test_the_planner_ranks_by_a_model_s_own_planning_cost():
    """A model that overrides planning_cost (here L1) is ranked by it in the CEM, not by 3.6's L2."""
    wm = tiny_planning_model()
    obs, job = planning_observation()
    l1 = lambda z, g: (z - g).abs().flatten(1).sum(1)  # noqa: E731
    seen = {}
    for name, fn in (("l2", None), ("l1", l1)):
        if fn is not None:
            wm.planning_cost = fn  # an instance attribute shadows the class's (a model overriding it)
        ad = WorldModelPlanning(wm)
        g = ad.goal_item(("j", 0), job, obs, {})
        z = ad.observation_item(("j", 0), obs, {"block": 0})
        trace = {}
        solve(ad, get_preset("tiny"), [z], None, [seed_generator(0, "j")], z_goal=g[None],
              trace=lambda it, _e, d, trace=trace: trace.setdefault(it, d))  # fmt: skip
        seen[name] = (trace[0]["costs"][0], trace[0]["finals"][0], g)
        assert torch.equal(trace[0]["finals"], ad.rollout(z[None], trace[0]["candidates"]))
    costs, z_h, g = seen["l1"]
    torch.testing.assert_close(costs, l1(z_h.double(), g.double()[None]), rtol=1e-9, atol=1e-9)
    assert not torch.allclose(seen["l1"][0], seen["l2"][0])


class _CountingVision(torch.nn.Module):
    """A stand-in frozen encoder: uint8 (B, 256, 256, 3) -> (B, 256, 384) tokens, counting its calls."""

    def __init__(self):
        super().__init__()
        self.calls = 0
        self.proj = torch.randn(3 * 16 * 16, 384, generator=torch.Generator().manual_seed(3)) / 28

    def forward(self, rgb):
        self.calls += 1
        patches = rgb.float().div(255).unfold(1, 16, 16).unfold(2, 16, 16)  # (B, 16, 16, 3, 16, 16)
        return patches.flatten(3).flatten(1, 2) @ self.proj


def test_a_hidden_target_encodes_the_goal_image_once():
    wm = tiny_planning_model()
    obs, job = planning_observation()
    obs["goal_rgb"] = torch.randint(0, 256, (256, 256, 3), generator=torch.Generator().manual_seed(4),
                                    dtype=torch.uint8).numpy()  # fmt: skip
    wm.vision = _CountingVision()
    goal = WorldModelPlanning(wm, target="fused_hidden").goal_item(("j", 0), job, obs, {})
    assert wm.vision.calls == 1
    tokens = wm.vision(torch.as_tensor(obs["goal_rgb"][None]))
    want = WorldModelPlanning(wm, target="fused_hidden").goal_item(("j", 0), job, {"goal_rgb": tokens[0]}, {})
    assert torch.equal(goal, want)
