"""The planner registry (eval.planners): CEM is found by discovery, unknown names are refused with
the choices, and a planner registered only through ``@register_planner`` plans in ``goinav eval``."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from eval.cem import PRESETS, PointMassModel, RecedingHorizonCEM
from eval.planners import (
    ENTRY_POINT_GROUP,
    PlannerError,
    get_planner,
    make_planner,
    planner_names,
    register_planner,
    unregister_planner,
)
from goinav_cli import app
from tests.data_factories import tiny_dataset, tiny_feature_cache  # noqa: F401  (session fixtures)
from tests.test_eval_checkpoint import trained_run  # noqa: F401  (module fixture)

torch.set_num_threads(1)


@register_planner("toy", presets={"compass": 8, "fine": 16}, default_preset="compass")
class GreedyPlanner:
    """One step of lookahead through the model: of ``directions`` actions on the 0.4 m circle, the
    one whose predicted latent lands nearest the goal latent."""

    def __init__(self, model, directions: int) -> None:
        self.model = model
        self.directions = directions
        th = 2 * math.pi * torch.arange(directions, dtype=torch.float64) / directions
        self.candidates = 0.4 * torch.stack([torch.cos(th), torch.sin(th)], dim=1)
        self._goal: dict = {}

    def begin(self, key, seed_key, goal) -> None:
        self._goal[key] = self.model.encode_goal([goal])[0]

    def act(self, keys, obs):
        state = self.model.encode(obs)
        dtype = getattr(self.model, "action_dtype", None) or torch.float32
        cand = self.candidates.to(self.model.device, dtype)[None, :, None, :].expand(len(keys), -1, -1, -1)
        z = self.model.rollout(state, cand.contiguous())
        zg = torch.stack([self._goal[k] for k in keys])
        cost = (z.double() - zg.double()[:, None]).pow(2).flatten(2).sum(-1)
        return self.candidates[cost.argmin(dim=1).cpu()]

    def end(self, key) -> None:
        self._goal.pop(key, None)

    def describe(self) -> dict:
        return {"directions": self.directions}

    @property
    def model_evals_per_action(self) -> int:
        return self.directions


def test_cem_is_discovered_without_importing_it():
    """The registry imports eval/planners/*.py itself: a planner file needs no other edit, and
    importing the package pulls in no planner (nor torch)."""
    code = (
        "import sys, eval.planners as p\n"
        "before = [m for m in ('eval.planners.cem', 'torch') if m in sys.modules]\n"
        "print(before, 'cem' in p.planner_names())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[] True"


def test_cem_behind_the_registry():
    spec = get_planner("cem")
    assert spec.factory is RecedingHorizonCEM and dict(spec.presets) == PRESETS
    assert spec.config() == PRESETS["cpu"]  # `goinav eval`'s default preset, as before
    ctl = make_planner("cem", PointMassModel(), "tiny", naive=True)
    assert isinstance(ctl, RecedingHorizonCEM) and ctl.naive and ctl.cfg == PRESETS["tiny"]
    assert ctl.describe() == PRESETS["tiny"].to_dict()
    assert ctl.model_evals_per_action == PRESETS["tiny"].model_evals_per_action


def test_unknown_names_list_the_choices():
    with pytest.raises(PlannerError, match=r"unknown planner 'nope' \(choose from .*cem.*toy"):
        get_planner("nope")
    with pytest.raises(
        PlannerError, match=r"unknown preset 'huge' of planner 'cem' \(choose from paper, cpu, cpu-h4, tiny\)"
    ):
        get_planner("cem").config("huge")
    with pytest.raises(PlannerError, match="already registered"):
        register_planner("cem")(GreedyPlanner)
    assert get_planner("cem").factory is RecedingHorizonCEM  # the refused registration left cem alone


def test_entry_point_planner(monkeypatch):
    """A third-party package's planner arrives through the goinav.planners entry point."""
    from importlib.metadata import EntryPoint

    import eval.planners as reg

    ep = EntryPoint(name="ep-greedy", value=f"{__name__}:GreedyPlanner", group=ENTRY_POINT_GROUP)
    monkeypatch.setattr(reg, "_entry_points", lambda: {ep.name: ep})
    try:
        assert "ep-greedy" in planner_names()
        ctl = make_planner("ep-greedy", PointMassModel(), 4)
        assert isinstance(ctl, GreedyPlanner) and ctl.directions == 4
    finally:
        unregister_planner("ep-greedy")


def test_planner_policy_checks_action_shapes():
    from eval.policies import PlannerPolicy

    @register_planner("bad-shape")
    class BadShape(GreedyPlanner):
        def __init__(self, model, cfg) -> None:
            super().__init__(model, 4)

        def act(self, keys, obs):
            return np.zeros((len(keys), 3))

    try:
        pol = PlannerPolicy(PointMassPlanningItems(), planner="bad-shape")
        pol.begin(("j", 1), {}, {}, {"goal": (1.0, 0.0)})
        with pytest.raises(ValueError, match="'bad-shape' returned actions of shape"):
            pol.act([("j", 1)], [{}], [{"position": (0.0, 0.0)}])
    finally:
        unregister_planner("bad-shape")


class PointMassPlanningItems(PointMassModel):
    def observation_item(self, key, obs, info):
        return tuple(info["position"])

    def goal_item(self, key, job, obs, info):
        return tuple(info["goal"])


def test_greedy_planner_in_the_runner(tmp_path):
    """Through PlannerPolicy and the runner on the point mass (latent = position): one-step greedy
    heads straight for the goal, and run.json records the planner by name."""
    from eval.closed_loop import evaluate
    from eval.policies import PlannerPolicy
    from goinav_sim.jobs import make_job
    from tests.test_closed_loop import ToyEnv, zero_clock

    job = dict(make_job(3, "aligned-canonical"), max_blocks=2)
    res = evaluate([job], [42], policy=PlannerPolicy(PointMassPlanningItems(), planner="toy"),
                   out_dir=tmp_path / "toy", env_factory=ToyEnv, progress=False, clock=zero_clock)  # fmt: skip
    assert (res.run["planner_name"], res.run["planner"]) == ("toy", {"directions": 8})
    assert res.run["costs"]["model_evals_per_action"] == 8
    pos = np.asarray(res.rows[0]["positions"])
    step = pos[1] - pos[0]
    to_goal = np.array([job["goal_x"] - job["start_x"], job["goal_z"] - job["start_z"]])
    best = GreedyPlanner(None, 8).candidates.numpy()
    best = best[np.argmax(best @ to_goal / np.linalg.norm(to_goal))]
    assert np.allclose(step, best) or res.rows[0]["collided"][0]


def test_eval_cli_plans_with_a_registered_planner(trained_run, tiny_dataset, tmp_path):  # noqa: F811
    """`goinav eval --planner toy` end to end (trained tiny checkpoint, SAPIEN): every executed
    action is one of the toy's candidates, and run.json names it."""
    from goinav_data.mcap_io import read_episode

    out = tmp_path / "results" / "toy"

    def goinav_eval(planner: str, preset: str, *extra: str):
        args = ["eval", "--checkpoint", trained_run, "--dataset", tiny_dataset, "--limit", "1", "--seeds", "42",
                "--planner", planner, "--planner-preset", preset, "--threads", "1", "--no-progress", "--out", out,
                *extra]  # fmt: skip
        return CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)

    res = goinav_eval("toy", "fine", "--record")
    assert res.exit_code == 0, res.output
    run = json.loads((out / "run.json").read_text())
    assert run["planner_name"] == "toy" and run["planner"] == {"directions": 16}
    assert run["costs"]["model_evals_per_action"] == 16
    (row,) = pq.read_table(out / "rollouts.parquet").to_pylist()
    ep = read_episode(out / "episodes" / f"{row['job_id']}__seed42.mcap")
    cands = GreedyPlanner(None, 16).candidates.numpy()
    assert len(ep.actions) == row["blocks"] >= 1
    for a in ep.actions:
        assert np.abs(cands - a).max(axis=1).min() < 1e-6
    # a resume may not change the planner
    res = goinav_eval("cem", "tiny", "--resume")
    assert res.exit_code == 2 and "cannot resume" in res.output and "planner differs" in res.output


def test_eval_cli_refuses_an_unknown_planner(tmp_path):
    runner = CliRunner()
    base = ["eval", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"), "--policy", "oracle"]
    r = runner.invoke(app, [*base, "--planner", "nope"])
    assert r.exit_code == 2 and "Traceback" not in r.output
    (line,) = r.output.strip().splitlines()
    assert "unknown planner 'nope' (choose from " in line and "cem" in line
    r = runner.invoke(app, [*base, "--planner-preset", "huge"])
    assert r.exit_code == 2 and "unknown preset 'huge' of planner 'cem'" in r.output
