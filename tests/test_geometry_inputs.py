"""Geometry-input ablations end to end (paper A.5.3 full map, A.5.4 odometry drift).

Checked on the simulated tiny dataset and the toy closed-loop environment: the loader's own query of
a view's map reproduces the stored local queries byte for byte when the drift is zero; the drift walk
stays inside its radius and is a pure function of its seed; ``full_agent`` puts the agent at the
origin and ``full_world`` does not move with the agent; the fewer-point presets still read
``select_points``' fixed subset; ``goinav train --ablation geometry_full_agent`` and
``noisy_train_inference_0.1`` write checkpoints whose cached Z_g is the encoder of those inputs; the
closed-loop adapter of an ``infer_radius > 0`` model feeds the map queried at the drifted position
(identical bytes for a (job, seed), other bytes for another seed) and the undrifted goal query.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from geomamba.config import apply_overrides, preset, tiny
from geomamba.data import TrainData, prior_inputs
from geomamba.drift import drift_offsets, episode_drift, rollout_drift
from geomamba.pointenc import full_map_input, full_map_sample, select_points
from goinav_cli import app
from goinav_sim import constants as C
from goinav_sim.prior import PriorQuery, build_prior
from tests.data_factories import TINY_ENCODER, tiny_dataset, tiny_feature_cache  # noqa: F401  (session fixtures)

torch.set_num_threads(1)
ENCODER = TINY_ENCODER


def _data(root, cache_root, *sets: str, run_dir=None) -> TrainData:
    cfg = preset("tiny", ["train.batch_size=2", *sets])
    return TrainData(root, cfg, features=ENCODER, cache_root=cache_root, epoch_clips=4, run_dir=run_dir)


def _pairs(data: TrainData):
    ds = data.datasets["train"]
    pairs = sorted({(r["episode_id"], r["map_variant"]) for r in ds.view_rows})
    return ds.tables, [(e, v, ds.tables.episode(e).n_frames) for e, v in pairs]


def test_zero_drift_query_reproduces_the_stored_bytes(tiny_dataset, tiny_feature_cache):  # noqa: F811
    """The drift path with sigma = 0 (offsets exactly zero) queries each view's map itself; its
    queries and batches equal the stored ones bit for bit (same voxel, radius and 1024-point rule)."""
    data = _data(tiny_dataset, tiny_feature_cache, "odometry.train_radius=0.1", "odometry.sigma=0")
    assert not data.stored_queries
    tables, pairs = _pairs(data)
    assert len(pairs) >= 3
    for e, v, n in pairs:
        assert not data.drift(e, n).any()
        got = data.queries(tables, e, v, np.arange(n))
        assert got.dtype == np.float32 and got.shape == (n, C.PRIOR_QUERY_POINTS, 5)
        assert got.tobytes() == tables.read_prior(e, v, 0, n).tobytes(), (e, v)
    stored = _data(tiny_dataset, tiny_feature_cache)
    assert stored.stored_queries
    phase = stored.cfg.stages()[0]
    a = next(iter(data.train_batches(phase, 0)))["prior"]
    b = next(iter(stored.train_batches(phase, 0)))["prior"]
    assert a.shape[-2] == 64 and torch.equal(a, b)  # tiny: select_points' 64 of 1024 in both


def test_drift_stays_in_its_radius_and_is_deterministic(tiny_dataset, tiny_feature_cache):  # noqa: F811
    walk = episode_drift(0, "ep-a", 400, 0.1, 0.05)
    assert np.hypot(walk[:, 0], walk[:, 1]).max() <= 0.1 + 1e-12
    assert np.isclose(np.hypot(walk[:, 0], walk[:, 1]).max(), 0.1)  # the clip binds over 400 steps
    assert walk.tobytes() == episode_drift(0, "ep-a", 400, 0.1, 0.05).tobytes()
    assert walk.tobytes() != episode_drift(1, "ep-a", 400, 0.1, 0.05).tobytes()
    assert walk.tobytes() != episode_drift(0, "ep-b", 400, 0.1, 0.05).tobytes()
    big = episode_drift(0, "ep-a", 400, 0.4, 0.05)
    assert 0.1 < np.hypot(big[:, 0], big[:, 1]).max() <= 0.4 + 1e-12
    # delta_t = clip_r(delta_{t-1} + eps_t) (A.5.4): one step of the recurrence by hand
    eps = np.random.default_rng(5).normal(0.0, 0.05, size=(3, 2))
    d = drift_offsets(3, 0.1, 0.05, np.random.default_rng(5))
    step = d[1] + eps[2]
    assert np.allclose(d[2], step * min(1.0, 0.1 / np.hypot(*step)))

    sets = ("odometry.train_radius=0.1",)
    data, again = (
        _data(tiny_dataset, tiny_feature_cache, *sets),
        _data(tiny_dataset, tiny_feature_cache, *sets),
    )
    other = _data(tiny_dataset, tiny_feature_cache, *sets, "train.seed=1")
    tables, pairs = _pairs(data)
    for e, v, n in pairs:
        q = data.queries(tables, e, v, np.arange(n))
        assert q.tobytes() == again.queries(tables, e, v, np.arange(n)).tobytes()
        assert q.tobytes() != other.queries(tables, e, v, np.arange(n)).tobytes()
        assert q.tobytes() != tables.read_prior(e, v, 0, n).tobytes()
        row = tables.episode(e).step0 + np.arange(n)
        pos = np.stack([tables.x[row], tables.z[row]], 1) + episode_drift(0, e, n, 0.1, 0.05)
        expect = PriorQuery.from_boxes(data._maps[(e, v)]).query_many(pos)
        assert q.tobytes() == expect.tobytes()
    # a clip's frames read their own frames of the episode's one walk (same in every epoch)
    e, v, n = pairs[0]
    assert (
        data.queries(tables, e, v, [2, 3]).tobytes()
        == data.queries(tables, e, v, np.arange(n))[2:4].tobytes()
    )


def test_full_agent_centres_the_agent_and_full_world_does_not(tiny_dataset, tiny_feature_cache):  # noqa: F811
    agent = _data(tiny_dataset, tiny_feature_cache, "geometry.input=full_agent")
    world = _data(tiny_dataset, tiny_feature_cache, "geometry.input=full_world")
    tables, pairs = _pairs(agent)
    e, v, n = pairs[0]
    row = tables.episode(e).step0 + np.arange(n)
    pos = np.stack([tables.x[row], tables.z[row]], 1)
    assert np.hypot(*(pos[-1] - pos[0])) > 0.1  # the agent moves in this episode
    qa = agent.queries(tables, e, v, np.arange(n))
    qw = world.queries(tables, e, v, np.arange(n))
    assert qa.shape == qw.shape == (n, C.PRIOR_QUERY_POINTS, 5)
    # world frame: one fixed cloud of the whole map, inside the room, not moving with the agent
    assert all(qw[t].tobytes() == qw[0].tobytes() for t in range(n))
    assert np.abs(qw[0][:, [0, 2]]).max() <= C.ROOM_HALF + 1e-6
    assert qw[0][:, [0, 2]].max() > 3.5 and qw[0][:, [0, 2]].min() < -3.5  # the whole room, not 1 m
    assert set(np.unique(qw[0][:, 3])) == {0.0, 1.0}
    # agent frame: the same points translated by -(x_t, 0, z_t); the agent's position is the origin
    for t in range(n):
        assert np.allclose(qa[t][:, [0, 2]] + pos[t], qw[t][:, [0, 2]], atol=1e-5)
        assert np.array_equal(qa[t][:, [1, 3, 4]], qw[t][:, [1, 3, 4]])
        world_of_agent = qw[t][:, [0, 2]] - pos[t]
        assert np.allclose(qa[t][:, [0, 2]], world_of_agent, atol=1e-5)
    assert qa[0].tobytes() != qa[-1].tobytes()
    # the same points as the map's deterministic voxel subsample
    sample = full_map_sample(build_prior(agent._maps[(e, v)]))
    assert sample.tobytes() == qw[0].tobytes()
    assert full_map_input(sample, pos[1], "full_agent").tobytes() == qa[1].tobytes()
    # batches: the tiny preset's 64 points are select_points' subset of these inputs
    phase = agent.cfg.stages()[0]
    batch = next(iter(agent.train_batches(phase, 0)))
    ds = agent.datasets["train"]
    idx = agent.epoch_indices("train", 0.0, 0)[:2]
    expect = np.stack(
        [
            select_points(agent.queries(ds.tables, it["episode_id"], it["map_variant"], it["frames"]), 64)
            for it in (ds[int(i)] for i in idx)
        ]
    )
    assert batch["prior"].numpy().tobytes() == expect.tobytes()


def _train(*args: str):
    return CliRunner().invoke(app, ["train", *map(str, args)], catch_exceptions=False)


@pytest.mark.parametrize("ablation", ["geometry_full_agent", "noisy_train_inference_0.1"])
def test_train_cli_ablation_writes_a_checkpoint(tiny_dataset, tiny_feature_cache, tmp_path, ablation):  # noqa: F811
    """`goinav train --ablation ...` on the tiny dataset: stage 0 pretrains on the ablation's inputs,
    Z_g of those inputs is cached once, the run writes its checkpoints; the cached Z_g equals the
    trained encoder applied to the loader's inputs."""
    from eval.eval_command import resolve_checkpoint
    from geomamba.train import load_model

    out = tmp_path / ablation
    res = _train("--dataset", tiny_dataset, "--preset", "tiny", "--ablation", ablation, "--out", out,
                 "--features", ENCODER, "--cache-root", tiny_feature_cache, "--threads", "1", "--no-progress",
                 "--epoch-clips", "4", "--set", "train.batch_size=2")  # fmt: skip
    assert res.exit_code == 0, res.output
    kind = "full_agent" if ablation == "geometry_full_agent" else "local, drifted r = 0.1 m"
    assert "query sequences once" in res.output and kind in res.output, res.output
    cfg = json.loads((out / "config.json").read_text())["config"]
    if ablation == "geometry_full_agent":
        assert cfg["geometry"]["input"] == "full_agent"
    else:
        assert cfg["odometry"]["train_radius"] == 0.1 and cfg["odometry"]["infer_radius"] == 0.1
    assert (out / "geometry_encoder.safetensors").is_file()
    ckpt = resolve_checkpoint(out)
    assert ckpt.name == "variational_last.safetensors"
    model = load_model(ckpt)
    assert model.cfg.geometry.input == cfg["geometry"]["input"]

    sets = (
        ["geometry.input=full_agent"] if ablation == "geometry_full_agent" else ["odometry.train_radius=0.1"]
    )
    data = _data(tiny_dataset, tiny_feature_cache, *sets, run_dir=out)
    batch = next(iter(data.train_batches(data.cfg.stages()[0], 0)))
    assert "z_g" in batch and "prior" not in batch
    ds = data.datasets["train"]
    items = [ds[int(i)] for i in data.epoch_indices("train", 0.0, 0)[:2]]
    pts = np.stack(
        [data.queries(ds.tables, it["episode_id"], it["map_variant"], it["frames"]) for it in items]
    )
    with torch.no_grad():
        expect = model.geometry(select_points(torch.from_numpy(pts), model.cfg.geometry.points))
    assert torch.allclose(batch["z_g"], expect, atol=1e-5)


class _Spy:
    """Records the geometry inputs a world model is given in the loop."""

    def __init__(self, wm):
        self.obs, self.goal = [], []
        enc_obs, enc_goal = wm.encode_obs, wm.encode_goal

        def encode_obs(obs, prior=None, **kw):
            self.obs.extend(p.numpy().copy() for p in prior)
            return enc_obs(obs, prior=prior, **kw)

        def encode_goal(goal_obs, goal_prior=None, **kw):
            self.goal.extend(p.numpy().copy() for p in goal_prior)
            return enc_goal(goal_obs, goal_prior=goal_prior, **kw)

        wm.encode_obs, wm.encode_goal = encode_obs, encode_goal


def test_closed_loop_feeds_drifted_queries(tmp_path):
    """infer_radius > 0: each observation's input is the job's map queried at position + delta_b of
    rollout_drift(seed, job); the same bytes for a (job, seed) twice, others for another seed; the
    goal query stays at the true goal. full_agent: the full map centred on the agent."""
    from eval.cem import get_preset
    from eval.closed_loop import evaluate_model
    from eval.wm_adapter import WorldModelPlanning, goal_prior_query
    from geomamba.baselines import build_model
    from tests.test_closed_loop import JOBS, PatchStub, ToyEnv, zero_clock

    cfg = apply_overrides(tiny(), ["odometry.infer_radius=0.1"])
    job = dict(JOBS[0], max_blocks=3)
    plan = get_preset("tiny")

    def play(name, seed):
        torch.manual_seed(0)
        wm = build_model(tiny(), vision=PatchStub())
        wm.cfg = cfg  # noisy inference of a model trained without drift (the adapter's docstring)
        spy = _Spy(wm)
        res = evaluate_model(wm, plan, [job], [seed], tmp_path / name, env_factory=ToyEnv,
                             progress=False, clock=zero_clock)  # fmt: skip
        return spy, res.rows[0]["positions"]

    a, pos = play("a", 42)
    b, _ = play("b", 42)
    c, _ = play("c", 43)
    assert len(a.obs) == 3 and [x.tobytes() for x in a.obs] == [x.tobytes() for x in b.obs]
    assert [x.tobytes() for x in a.obs] != [x.tobytes() for x in c.obs]
    walk = rollout_drift(42, job, 4, 0.1, cfg.odometry.sigma)
    assert 0 < np.hypot(walk[:, 0], walk[:, 1]).max() <= 0.1 + 1e-12
    query = PriorQuery.from_boxes(job["map_boxes"])
    for blk, got in enumerate(a.obs):  # the toy env's own prior is blank: the adapter queried the map
        p = np.asarray(pos[blk])
        assert got.tobytes() == query.query(*(p + walk[blk])).tobytes()
        if blk:
            assert got.tobytes() != query.query(*p).tobytes()
    assert a.goal[0].tobytes() == goal_prior_query(job).tobytes()  # undrifted

    # full_agent at planning time: prior_inputs of the job's map at the agent's position
    wm = build_model(apply_overrides(tiny(), ["geometry.input=full_agent"]), vision=PatchStub())
    adapter = WorldModelPlanning(wm)
    env = ToyEnv()
    obs, info = env.reset(seed=1, options={"job": job})
    key = (job["job_id"], 1)
    adapter.goal_item(key, job, obs, info)
    got = adapter.observation_prior(key, obs, info)
    assert got.tobytes() == prior_inputs(job["map_boxes"], [info["position"]], "full_agent")[0].tobytes()
    world = full_map_sample(build_prior(job["map_boxes"]))
    assert np.allclose(got[:, [0, 2]] + np.asarray(info["position"]), world[:, [0, 2]], atol=1e-5)
    assert adapter.observation_items([key], [obs], [info])[0].shape == (cfg.dim,)
