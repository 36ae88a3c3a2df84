"""The world-model registry (issue 13): built-ins resolve by name, nothing branches on ``cfg.model``
outside it, and a model from another distribution (a ``goinav.models`` entry point) trains, plans
in the closed loop and scores without a line of goinav changed."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from geomamba.config import preset
from geomamba.world_model import (
    WorldModel,
    available_models,
    build_model,
    get_model_class,
    register_model,
)
from tests.data_factories import TINY_ENCODER, tiny_dataset, tiny_feature_cache  # noqa: F401  (session fixtures)

REPO = Path(__file__).resolve().parents[1]
torch.set_num_threads(1)


def test_built_in_models_resolve_by_their_config_names():
    from geomamba.baselines import DinoWM
    from geomamba.model import GeoMambaWM

    assert {"geomamba", "dino_wm"} <= set(available_models())
    assert get_model_class("geomamba") is GeoMambaWM and get_model_class("dino_wm") is DinoWM
    assert type(build_model(preset("tiny", ablation="no_ssm"))) is GeoMambaWM  # DINO-WM + Geometry
    assert type(build_model(preset("tiny", ablation="dino_wm"))) is DinoWM
    with pytest.raises(ValueError, match="unknown world model 'nope'.*dino_wm"):
        get_model_class("nope")
    with pytest.raises(ValueError, match="model='nope'"):
        preset("tiny", ["model=nope"])
    with pytest.raises(ValueError, match="builds model='dino_wm'"):
        DinoWM(preset("tiny"))  # a class refuses a config that names another model


def test_register_model_refuses_a_second_class_under_a_taken_name():
    with pytest.raises(ValueError, match="already registered"):

        @register_model("geomamba")
        class Impostor(WorldModel):  # noqa: F841  (never used: the decorator raises)
            pass

    with pytest.raises(TypeError):
        register_model("plain")(object)


def test_no_model_name_branches_outside_the_registry():
    """Callers ask the model class (reads_geometry, frozen_geometry, uses_cached_geometry)."""
    pattern = re.compile(r"""model\s*[!=]=\s*["']|["'](geomamba|dino_wm)["']\s*[!=]=""")
    hits = []
    for pkg in ("geomamba", "eval", "goinav_data", "goinav_sim"):
        for path in (REPO / pkg).rglob("*.py"):
            for i, line in enumerate(path.read_text().splitlines(), 1):
                if pattern.search(line):
                    hits.append(f"{path.relative_to(REPO)}:{i}: {line.strip()}")
    assert not hits, "\n".join(hits)


def test_the_adapter_cost_is_the_planner_cost():
    """``WorldModelPlanning.cost`` (the model's planning_cost) ranks candidates exactly as eval.cem."""
    from eval.cem import terminal_cost
    from eval.wm_adapter import WorldModelPlanning

    g = torch.Generator().manual_seed(0)
    for cfg in (preset("tiny"), preset("tiny", ablation="dino_wm")):
        adapter = WorldModelPlanning(build_model(cfg))
        shape = (16, cfg.visual_tokens, cfg.dim) if cfg.model == "dino_wm" else (16, cfg.dim)
        z_h = torch.randn(3, *shape, generator=g)
        z_goal = torch.randn(3, *shape[1:], generator=g)
        got = adapter.cost(z_h, z_goal)
        # the adapter's broadcast shortcut for the default cost is the model's planning_cost, bit for bit
        flat_goal = z_goal.double()[:, None].expand(3, 16, *shape[1:]).flatten(0, 1)
        own = adapter.wm.planning_cost(z_h.double().flatten(0, 1), flat_goal).view(3, 16)
        assert got.dtype == torch.float64 and torch.equal(got, terminal_cost(z_h, z_goal))
        assert torch.equal(own, got)


TOY_MODULE = '''
"""A lab's own world model, outside goinav: the mean visual token, moved by a learned linear
action response (z_{t+1} = z_t + W a_t)."""
import torch
from torch import nn

from geomamba.world_model import WorldModel, register_model


@register_model("toy_linear")
class ToyLinearWM(WorldModel):
    def __init__(self, cfg, vision=None):
        super().__init__(cfg, vision)
        self.act = nn.Linear(2, cfg.dim)

    def _latent(self, obs):
        return self.encode_visual(obs).mean(-2)

    def compute_losses(self, batch, teacher=None):
        z = self._latent(batch["tokens"] if "tokens" in batch else batch["rgb"])
        pred = z[:, :-1] + self.act(batch["actions"].float())
        wm = (pred - z[:, 1:].detach()).pow(2).mean()
        return {"wm": wm, "loss": wm}

    def encode_obs(self, obs, prior=None, z_g=None, state=None, a_prev=None):
        return self._latent(obs), {}

    def encode_goal(self, goal_obs, goal_prior=None, goal_z_g=None):
        return self._latent(goal_obs)

    def rollout(self, z_context, actions, context_actions=None, use_cache=True):
        z = z_context if z_context.ndim == 2 else z_context[:, -1]
        return z[:, None] + torch.cumsum(self.act(actions), 1)
'''

DRIVER = """
import json, sys
from typer.testing import CliRunner
from goinav_cli import app

dataset, cache, run, results = sys.argv[1:5]
runner = CliRunner()
def goinav(*args):
    res = runner.invoke(app, [str(a) for a in args], catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.stdout
goinav("train", "--dataset", dataset, "--preset", "tiny", "--out", run, "--features", {encoder!r},
       "--cache-root", cache, "--threads", "1", "--no-progress", "--epoch-clips", "2", "--set", "model=toy_linear",
       "--set", "train.batch_size=2", "--set", "train.stage1_epochs=1", "--set", "train.stage2_epochs=1")
goinav("eval", "--checkpoint", run, "--dataset", dataset, "--limit", "1", "--seeds", "42",
       "--planner-preset", "tiny", "--threads", "1", "--no-progress", "--out", results + "/toy")
print("SCORES=" + goinav("score", results, "--json", "--partial").strip())
"""


def _install_toy(site: Path) -> None:
    """A distribution as pip would leave it: the module and its dist-info with the entry point."""
    (site / "toy_lab_wm.py").write_text(TOY_MODULE)
    info = site / "toy_lab_wm-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: toy-lab-wm\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[goinav.models]\ntoy_linear = toy_lab_wm:ToyLinearWM\n")


def test_a_third_party_model_trains_plans_and_scores(tiny_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    site = tmp_path / "site"
    site.mkdir()
    _install_toy(site)
    run, results = tmp_path / "run", tmp_path / "results"
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER.format(encoder=TINY_ENCODER))
    # a fresh interpreter: the toy distribution must not leak into this process's entry points
    env = {**os.environ, "PYTHONPATH": f"{site}{os.pathsep}{REPO}", "OMP_NUM_THREADS": "1"}
    res = subprocess.run([sys.executable, str(driver), str(tiny_dataset), str(tiny_feature_cache), str(run),
                          str(results)], capture_output=True, text=True, timeout=600, env=env)  # fmt: skip
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"]["model"] == "toy_linear"
    run_json = json.loads((results / "toy" / "run.json").read_text())
    assert run_json["model"] == "toy_linear" and run_json["model_config"]["model"] == "toy_linear"
    aligned = json.loads(res.stdout.split("SCORES=", 1)[1])["runs"]["toy"]["groups"]["aligned"]
    assert aligned["jobs"] == 1 and aligned["sr"] in (0.0, 100.0)
    assert "toy_linear" not in available_models()  # nothing leaked into this process


def test_a_checkpoint_round_trips_through_the_registry(tmp_path):
    """save_checkpoint -> load_model rebuilds the class its config names, with the same tensors."""
    from geomamba.train import load_model, save_checkpoint

    for cfg in (preset("tiny"), preset("tiny", ablation="dino_wm")):
        torch.manual_seed(1)
        model = build_model(cfg)
        path = tmp_path / f"{cfg.model}.safetensors"
        save_checkpoint(path, model, None, {"step": 0, "phase": 0, "epoch": 0, "batch": 0}, cfg)
        back = load_model(path)
        assert type(back) is type(model) and not back.training
        a, b = model.checkpoint_state_dict(), back.checkpoint_state_dict()
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_a_file_dropped_into_the_models_package_registers_itself(tmp_path, monkeypatch):
    """The in-tree route: every module of the drop-in package is imported on the first lookup."""
    import geomamba.world_model as wmod

    pkg = tmp_path / "dropin_models"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "mini.py").write_text(TOY_MODULE.replace('"toy_linear"', '"dropped_in"'))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(wmod, "DROP_IN_PACKAGE", "dropin_models")
    monkeypatch.setattr(wmod, "_discovered", False)
    monkeypatch.setattr(wmod, "_REGISTRY", dict(wmod._REGISTRY))  # the registration must not outlive the test
    try:
        assert "dropped_in" in available_models()
        model = build_model(preset("tiny", ["model=dropped_in"]))
        assert type(model).__name__ == "ToyLinearWM" and model.parameter_counts()["trainable"] == 2 * 32 + 32
    finally:
        sys.modules.pop("dropin_models.mini", None)
        sys.modules.pop("dropin_models", None)
