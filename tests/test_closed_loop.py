"""Closed-loop evaluation runner (docs/contracts.md, "Rollouts and results"; paper A.1.6, A.1.7, A.2.7):
the rollouts file's columns and types, resume (skips done work, identical bytes), the reference
policies, batching over environments, and the oracle end to end in the SAPIEN environment."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from eval.cem import PointMassModel, get_preset
from eval.closed_loop import evaluate
from eval.policies import OraclePolicy, PlannerPolicy, RandomPolicy, ReferencePolicyFactory
from eval.rollouts import SIDE_CAR
from goinav_sim import constants as C
from goinav_sim.jobs import make_job

torch.set_num_threads(1)

JOBS = [
    make_job(1, "aligned-canonical"),
    make_job(2, "aligned-matched_static_obstacle"),
    make_job(3, "aligned-canonical"),
]


class ToyEnv:
    """A point mass with the GoinavEnv API: the action is the displacement (projected onto the disk);
    a move ending within the agent radius of a rigid physical box or beyond the walls is cancelled
    (collided). Observations are blank images and priors."""

    def __init__(self, fail_on_reset: int | None = None):
        self.fail_on_reset = fail_on_reset
        self.resets = 0

    def _obs(self):
        return {
            "rgb": np.zeros((C.IMAGE_SIZE, C.IMAGE_SIZE, 3), np.uint8),
            "prior": np.zeros((C.PRIOR_QUERY_POINTS, 5), np.float32),
            "goal_rgb": np.zeros((C.IMAGE_SIZE, C.IMAGE_SIZE, 3), np.uint8),
        }

    def _info(self, collided=False, clipped=False):
        return {
            "position": tuple(self.pos),
            "goal": tuple(self.goal),
            "block": self.block,
            "collided": collided,
            "clipped": clipped,
        }

    def reset(self, *, seed=None, options=None):
        self.resets += 1
        if self.fail_on_reset is not None and self.resets >= self.fail_on_reset:
            raise KeyboardInterrupt("simulated interruption")
        job = options["job"]
        self.job = job
        self.pos = np.array([job["start_x"], job["start_z"]], dtype=np.float64)
        self.goal = np.array([job["goal_x"], job["goal_z"]], dtype=np.float64)
        self.block = 0
        return self._obs(), self._info()

    def _blocked(self, p):
        if np.abs(p).max() > C.ROOM_HALF - C.AGENT_RADIUS:
            return True
        for b in self.job["physical_boxes"]:
            if b["kind"] != "rigid":
                continue
            dx = max(abs(p[0] - b["cx"]) - b["size_x"] / 2, 0.0)
            dz = max(abs(p[1] - b["cz"]) - b["size_z"] / 2, 0.0)
            if math.hypot(dx, dz) < C.AGENT_RADIUS:
                return True
        return False

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        n = float(np.hypot(*a))
        clipped = n > C.MAX_ACTION
        if clipped:
            a = a * (C.MAX_ACTION / n)
        nxt = self.pos + a
        collided = self._blocked(nxt)
        if not collided:
            self.pos = nxt
        self.block += 1
        terminated = bool(np.hypot(*(self.pos - self.goal)) <= self.job["success_radius"])
        truncated = self.block >= self.job["max_blocks"]
        return self._obs(), float(terminated), terminated, truncated, self._info(collided, clipped)


class PointMassPlanning(PointMassModel):
    """The analytic model as a closed-loop planning model: latent = measured position."""

    def observation_item(self, key, obs, info):
        return tuple(info["position"])

    def goal_item(self, key, job, obs, info):
        return tuple(info["goal"])


def zero_clock() -> float:
    return 0.0


def _run(tmp_path, name, policy="oracle", jobs=JOBS, seeds=(42, 43), **kw):
    return evaluate(
        jobs,
        list(seeds),
        ReferencePolicyFactory(policy),
        tmp_path / name,
        env_factory=ToyEnv,
        progress=False,
        **kw,
    )


def test_rollouts_contract_types_and_order(tmp_path):
    res = _run(tmp_path, "oracle", clock=zero_clock)
    t = pq.read_table(tmp_path / "oracle" / "rollouts.parquet")
    s = t.schema
    assert str(s.field("job_id").type) == "string"
    assert str(s.field("seed").type) == "int64"
    assert str(s.field("positions").type) == "list<element: list<element: double>>"
    assert str(s.field("success").type) == "bool"
    assert str(s.field("collided").type) == "list<element: bool>"
    assert str(s.field("policy_ms").type) == "list<element: double>"
    rows = t.to_pylist()
    # Suite order, then seed order.
    assert [(r["job_id"], r["seed"]) for r in rows] == [(j["job_id"], s) for j in JOBS for s in (42, 43)]
    for r, (j, _) in zip(rows, [(j, s) for j in JOBS for s in (42, 43)], strict=True):
        assert r["positions"][0] == [j["start_x"], j["start_z"]]
        assert all(len(p) == 2 for p in r["positions"])
        assert r["blocks"] == len(r["positions"]) - 1 == len(r["collided"]) == len(r["sim_ms"])
        steps = np.diff(np.asarray(r["positions"]), axis=0)
        assert (np.hypot(steps[:, 0], steps[:, 1]) <= C.MAX_ACTION + 1e-9).all()
        # The oracle reaches the goal; the rollout stops at the first successful block.
        assert r["success"]
        d = np.hypot(*(np.asarray(r["positions"]) - [j["goal_x"], j["goal_z"]]).T)
        assert d[-1] <= j["success_radius"] and (d[:-1] > j["success_radius"]).all()
    assert res.sr == 100.0
    run = json.loads((tmp_path / "oracle" / "run.json").read_text())
    assert run["name"] == "oracle" and run["seeds"] == [42, 43] and run["policy"] == "oracle"
    assert set(run["costs"]) >= {"params_loaded", "latency_ms_median", "latency_ms_p95", "gflops_per_action",
                                 "model_evals_per_action", "peak_mem_mb"}  # fmt: skip
    assert run["summary"]["rollouts"] == 6
    assert not (tmp_path / "oracle" / SIDE_CAR).exists()


def test_resume_skips_done_work_and_gives_identical_bytes(tmp_path):
    _run(tmp_path, "full", clock=zero_clock)
    full = (tmp_path / "full" / "rollouts.parquet").read_bytes()
    # An interruption after two rollouts (the third reset raises), then a resume.
    with pytest.raises(KeyboardInterrupt):
        evaluate(JOBS, [42, 43], ReferencePolicyFactory("oracle"), tmp_path / "cut",
                 env_factory=lambda: ToyEnv(fail_on_reset=3), progress=False, clock=zero_clock)  # fmt: skip
    assert len((tmp_path / "cut" / SIDE_CAR).read_text().splitlines()) == 2
    with pytest.raises(FileExistsError):
        _run(tmp_path, "cut", clock=zero_clock)
    res = _run(tmp_path, "cut", clock=zero_clock, resume=True)
    assert (res.skipped, res.ran) == (2, 4)
    assert (tmp_path / "cut" / "rollouts.parquet").read_bytes() == full
    # Resuming a finished run does nothing and rewrites the same bytes.
    again = _run(tmp_path, "cut", clock=zero_clock, resume=True)
    assert (again.skipped, again.ran) == (6, 0)
    assert (tmp_path / "cut" / "rollouts.parquet").read_bytes() == full
    # A resume must not mix runs: another seed list is refused.
    with pytest.raises(ValueError, match="seeds"):
        _run(tmp_path, "cut", seeds=(42,), resume=True)


def test_limit_then_resume_completes(tmp_path):
    a = _run(tmp_path, "lim", limit=1, clock=zero_clock)
    assert a.ran == 2
    b = _run(tmp_path, "lim", resume=True, clock=zero_clock)
    assert (b.skipped, b.ran) == (2, 4)
    _run(tmp_path, "ref", clock=zero_clock)
    assert (tmp_path / "lim" / "rollouts.parquet").read_bytes() == (
        tmp_path / "ref" / "rollouts.parquet"
    ).read_bytes()


def test_per_condition_sample_keeps_every_condition(tmp_path):
    """--per-condition N: the first N jobs of each condition in suite order (the stratified sample)."""
    import pyarrow as pa

    from eval.closed_loop import load_suite

    jobs = [make_job(i, c) for i, c in enumerate(["deformable", "distortion", "deformable", "aligned-canonical",
                                                     "distortion", "deformable"])]  # fmt: skip
    path = tmp_path / "suite.parquet"
    pq.write_table(pa.Table.from_pylist([dict(j) for j in jobs]), path)
    assert [j["job_id"] for j in load_suite(path, "all", per_condition=1)] == [
        jobs[0]["job_id"], jobs[1]["job_id"], jobs[3]["job_id"]
    ]  # fmt: skip
    picked = load_suite(path, "inconsistent", per_condition=2)
    assert [j["job_id"] for j in picked] == [jobs[i]["job_id"] for i in (0, 1, 2, 4)]
    assert len(load_suite(path, "inconsistent", limit=3, per_condition=2)) == 3
    res = evaluate(path, [42], ReferencePolicyFactory("random"), tmp_path / "r", suite="inconsistent",
                   per_condition=1, env_factory=ToyEnv, progress=False)  # fmt: skip
    run = json.loads((tmp_path / "r" / "run.json").read_text())
    assert res.ran == 2 and run["per_condition"] == 1
    with pytest.raises(ValueError, match="per_condition"):
        _run(tmp_path, "bad", per_condition=0, jobs=path)
    # a resume widens the sample into the whole group, keeping what is done: same bytes as one full run
    wide = evaluate(path, [42], ReferencePolicyFactory("random"), tmp_path / "r", suite="inconsistent",
                    resume=True, env_factory=ToyEnv, progress=False, clock=zero_clock)  # fmt: skip
    full = evaluate(path, [42], ReferencePolicyFactory("random"), tmp_path / "full", suite="inconsistent",
                    env_factory=ToyEnv, progress=False, clock=zero_clock)  # fmt: skip
    assert (
        wide.ran,
        wide.skipped,
        json.loads((tmp_path / "r" / "run.json").read_text())["per_condition"],
    ) == (3, 2, None)
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("policy_ms", "sim_ms")} for r in rows]  # noqa: E731
    assert strip(wide.rows) == strip(full.rows)
    # narrowing would drop finished rollouts: refused in one line, the run left as it was
    before = (tmp_path / "r" / "rollouts.parquet").read_bytes()
    with pytest.raises(ValueError, match="outside the selection"):
        evaluate(path, [42], ReferencePolicyFactory("random"), tmp_path / "r", suite="inconsistent",
                 per_condition=1, resume=True, env_factory=ToyEnv, progress=False)  # fmt: skip
    assert (tmp_path / "r" / "rollouts.parquet").read_bytes() == before


def test_random_policy_seeded_and_in_disk(tmp_path):
    a = _run(tmp_path, "r1", policy="random", jobs=JOBS[:2], clock=zero_clock)
    b = _run(tmp_path, "r2", policy="random", jobs=JOBS[:2], clock=zero_clock)
    assert [r["positions"] for r in a.rows] == [r["positions"] for r in b.rows]
    assert a.rows[0]["positions"] != a.rows[1]["positions"]  # seeds 42 and 43 differ
    pol = RandomPolicy()
    pol.begin(("j", 1), {}, {}, {})
    acts = pol.act([("j", 1)] * 1, [{}], [{}])
    for _ in range(200):
        acts = np.vstack([acts, pol.act([("j", 1)], [{}], [{}])])
    assert (np.hypot(acts[:, 0], acts[:, 1]) <= C.MAX_ACTION).all()
    assert np.hypot(acts[:, 0], acts[:, 1]).max() > 0.35  # covers the disk, not a smaller one


def test_planner_policy_batched_equals_sequential(tmp_path):
    cfg = get_preset("tiny")

    def run(name, batch):
        return evaluate(JOBS, [42], policy=PlannerPolicy(PointMassPlanning(), cfg), out_dir=tmp_path / name,
                        env_factory=ToyEnv, batch_envs=batch, progress=False, clock=zero_clock)  # fmt: skip

    seq, bat = run("seq", 1), run("bat", 3)
    assert [r["positions"] for r in seq.rows] == [r["positions"] for r in bat.rows]
    costs = seq.run["costs"]
    assert costs["model_evals_per_action"] == cfg.model_evals_per_action
    assert costs["latency_samples"] > 0
    assert seq.run["planner"]["num_candidates"] == cfg.num_candidates
    # what a replay needs to match bit for bit is recorded, and is not part of the resume identity
    assert (seq.run["runtime"]["batch_envs"], bat.run["runtime"]["batch_envs"]) == (1, 3)
    assert bat.run["runtime"]["workers"] == 1 and "python" in bat.run["runtime"]


def test_oracle_curtain_passable():
    """The evaluation oracle goes through the deformable curtain (the scorer's geodesic treats it as
    free), so its route is shorter than the blocked detour of the data-collection policy."""
    from goinav_sim.oracle import plan_route, route_length

    job = make_job(5, "deformable")
    pol = OraclePolicy()
    key = (job["job_id"], 42)
    pol.begin(key, job, {}, {})
    start = (job["start_x"], job["start_z"])
    a = pol.act([key], [{}], [{"position": start, "block": 0}])[0]
    open_len = route_length(plan_route(job, "shortest", blocking=("rigid",)))
    blocked_len = route_length(plan_route(job, "shortest"))
    assert open_len < blocked_len
    goal = np.array([job["goal_x"], job["goal_z"]]) - start
    assert np.dot(a, goal) / (np.linalg.norm(a) * np.linalg.norm(goal)) > 0.99  # straight at the goal


class JammedCurtainEnv(ToyEnv):
    """The curtain does not open (as when an obstacle behind it jams the slats)."""

    def _blocked(self, p):
        if super()._blocked(p):
            return True
        b = self.job["physical_boxes"][0]
        dx = max(abs(p[0] - b["cx"]) - b["size_x"] / 2, 0.0)
        dz = max(abs(p[1] - b["cz"]) - b["size_z"] / 2, 0.0)
        return math.hypot(dx, dz) < C.AGENT_RADIUS


def test_oracle_falls_back_when_the_curtain_jams(tmp_path):
    jobs = [make_job(5, "deformable")]
    free = evaluate(
        jobs, [42], ReferencePolicyFactory("oracle"), tmp_path / "a", env_factory=ToyEnv, progress=False
    )
    jam = evaluate(
        jobs,
        [42],
        ReferencePolicyFactory("oracle"),
        tmp_path / "b",
        env_factory=JammedCurtainEnv,
        progress=False,
    )
    assert free.rows[0]["success"] and free.rows[0]["collisions"] == 0
    assert jam.rows[0]["success"]  # via the detour, after a few blocked pushes
    assert jam.rows[0]["blocks"] > free.rows[0]["blocks"] and jam.rows[0]["collisions"] >= 1


# --------------------------------------------------------------------------- the SAPIEN environment


@pytest.fixture(scope="module")
def sim_env():
    env_mod = pytest.importorskip("goinav_sim.env")
    try:
        env = env_mod.GoinavEnv()
    except RuntimeError as exc:  # no Vulkan device
        pytest.skip(f"SAPIEN cannot render here: {exc}")
    yield env
    env.close()


@pytest.mark.slow  # the process's first SAPIEN render (shader compilation on lavapipe) takes 5-45 s
def test_oracle_in_sapien_scores(tmp_path, sim_env):
    """Oracle on two aligned jobs and a deformable one in the real simulator: every rollout succeeds,
    and the scorer accepts the files and agrees."""
    import polars as pl

    from eval.score import score_directory
    from goinav_data.suite import SUITE_SCHEMA, job_row, write_parquet_atomic
    from goinav_sim.jobs import job_condition

    jobs = [
        make_job(11, "aligned-canonical"),
        make_job(12, "aligned-matched_shuffled_barrier"),
        make_job(13, "deformable"),
    ]
    rows = [job_row(j, job_condition(j), j["job_id"], C.MAX_BLOCKS, C.SUCCESS_RADIUS) for j in jobs]
    suite = tmp_path / "suite.parquet"
    write_parquet_atomic(pl.DataFrame(rows, schema=SUITE_SCHEMA, orient="row"), suite)
    res = evaluate(suite, [42], ReferencePolicyFactory("oracle"), tmp_path / "results" / "oracle",
                   env_factory=lambda: sim_env, progress=False)  # fmt: skip
    assert res.sr == 100.0
    report = score_directory(tmp_path / "results")
    (run,) = report.runs
    assert run.per_rollout["success"].to_list() == [True, True, True]


def test_run_json_finds_its_suite_from_any_folder(tmp_path, monkeypatch):
    """run.json records the suite absolute and relative to the run folder (issue 17): `goinav score`
    finds it from any folder, and after the results and the dataset moved together."""
    import shutil

    import polars as pl

    from eval.score import score_directory
    from goinav_data.suite import SUITE_SCHEMA, job_row, write_parquet_atomic
    from goinav_sim.jobs import job_condition

    rows = [job_row(j, job_condition(j), j["job_id"], C.MAX_BLOCKS, C.SUCCESS_RADIUS) for j in JOBS[:1]]
    (tmp_path / "data").mkdir()
    write_parquet_atomic(
        pl.DataFrame(rows, schema=SUITE_SCHEMA, orient="row"), tmp_path / "data" / "suite.parquet"
    )
    monkeypatch.chdir(tmp_path)
    evaluate(Path("data/suite.parquet"), [42], ReferencePolicyFactory("oracle"), Path("results/toy"),
             env_factory=ToyEnv, progress=False)  # fmt: skip
    run = json.loads((tmp_path / "results" / "toy" / "run.json").read_text())
    assert run["suite"] == str((tmp_path / "data" / "suite.parquet").resolve())
    assert run["suite_from_run"] == "../../data/suite.parquet"
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert len(score_directory(tmp_path / "results").runs) == 1
    for d in ("data", "results"):
        shutil.move(tmp_path / d, tmp_path / "elsewhere" / d)
    assert len(score_directory(Path("results")).runs) == 1


def test_shards_are_disjoint_and_score_as_the_whole_run(tmp_path):
    """--shard K/N: every N-th job of the selection from the K-th; the shards are disjoint, together
    they are the selection, and under one --name goinav score merges them into the unsharded row."""
    import polars as pl

    from eval.closed_loop import check_shard, load_suite, take_shard
    from eval.score import contract_json, score_directory
    from goinav_data.suite import SUITE_SCHEMA, job_row, write_parquet_atomic
    from goinav_sim.jobs import job_condition

    assert take_shard(list("abcde"), (1, 2)) == ["a", "c", "e"]
    assert take_shard(list("abcde"), (2, 2)) == ["b", "d"]
    assert take_shard(list("abcde"), (3, 3)) == ["c"] and take_shard(list("ab"), None) == ["a", "b"]
    for bad in ((0, 2), (3, 2), (1, 0)):
        with pytest.raises(ValueError, match="1 <= K <= N"):
            check_shard(bad)
    rows = [job_row(j, job_condition(j), j["job_id"], C.MAX_BLOCKS, C.SUCCESS_RADIUS) for j in JOBS]
    suite = tmp_path / "data" / "suite.parquet"
    suite.parent.mkdir()
    write_parquet_atomic(pl.DataFrame(rows, schema=SUITE_SCHEMA, orient="row"), suite)
    ids = [r["job_id"] for r in load_suite(suite)]
    assert [r["job_id"] for r in load_suite(suite, shard=(1, 2))] == ids[0::2]
    assert [r["job_id"] for r in load_suite(suite, "aligned", limit=2, shard=(2, 2))] == ids[1:2]

    def play(folder, name, shard=None):
        return evaluate(suite, [42, 43], ReferencePolicyFactory("oracle"), tmp_path / "results" / folder,
                        name=name, shard=shard, env_factory=ToyEnv, progress=False, clock=zero_clock)  # fmt: skip

    one, two = play("s1", "sharded", (1, 2)), play("s2", "sharded", (2, 2))
    assert (one.ran, two.ran) == (4, 2)
    assert json.loads((tmp_path / "results" / "s1" / "run.json").read_text())["shard"] == [1, 2]
    whole = play("whole", "whole")
    assert "shard" not in json.loads((tmp_path / "results" / "whole" / "run.json").read_text())
    doc = contract_json(score_directory(tmp_path / "results"))["runs"]
    assert doc["sharded"] == doc["whole"]
    # a resume that drops --shard widens the shard into the whole selection
    wide = evaluate(suite, [42, 43], ReferencePolicyFactory("oracle"), tmp_path / "results" / "s2", name="sharded",
                    resume=True, env_factory=ToyEnv, progress=False, clock=zero_clock)  # fmt: skip
    assert (wide.skipped, wide.ran) == (2, 4)
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("policy_ms", "sim_ms")} for r in rows]  # noqa: E731
    assert strip(wide.rows) == strip(whole.rows)
    # and one that moves to the other shard would drop finished rollouts: refused
    with pytest.raises(ValueError, match="outside the selection"):
        evaluate(suite, [42, 43], ReferencePolicyFactory("oracle"), tmp_path / "results" / "s1", name="sharded",
                 shard=(2, 2), resume=True, env_factory=ToyEnv, progress=False)  # fmt: skip


# ------------------------------------------------------------------------------------------ the CLI


def _cli():
    import typer

    from eval.eval_command import register

    app = typer.Typer()
    register(app)

    @app.command("noop")
    def noop() -> None:  # a second command keeps typer from collapsing `eval` into the root
        pass

    return app


def test_eval_command_user_errors_exit_2(tmp_path):
    from typer.testing import CliRunner

    runner = CliRunner()
    app = _cli()
    r = runner.invoke(
        app, ["eval", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"), "--policy", "oracle"]
    )
    assert r.exit_code == 2 and "not a dataset root (no dataset.json)" in r.output
    (tmp_path / "dataset.json").write_text("{}")
    r = runner.invoke(
        app, ["eval", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"), "--policy", "oracle"]
    )
    assert r.exit_code == 2 and "no suite.parquet" in r.output
    (tmp_path / "suite.parquet").write_bytes(b"")
    r = runner.invoke(app, ["eval", "--dataset", str(tmp_path), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "exactly one of" in r.output
    r = runner.invoke(
        app, ["eval", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"), "--policy", "greedy"]
    )
    assert r.exit_code == 2 and "unknown --policy" in r.output
    for bad in ("3/2", "0/1", "x", "1/"):
        r = runner.invoke(app, ["eval", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"), "--policy",
                                "oracle", "--shard", bad])  # fmt: skip
        assert r.exit_code == 2 and f"--shard '{bad}': expected K/N with 1 <= K <= N" in r.output, r.output
    r = runner.invoke(app, ["eval", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"), "--policy", "oracle",
                            "--seeds", "42", "x"])  # fmt: skip
    assert r.exit_code == 2 and "--seeds takes integers" in r.output
    r = runner.invoke(app, ["eval", "--dataset", str(tmp_path), "--out", str(tmp_path / "o"),
                            "--checkpoint", str(tmp_path / "missing")])  # fmt: skip
    assert r.exit_code == 2 and "no checkpoint" in r.output
    assert "Traceback" not in r.output


def test_eval_set_accepts_planning_time_keys_only():
    """`goinav eval --set`: only fields that change how a trained model is used (A.5.4 noisy inference,
    Table 25's state reset), never its weights or training."""
    from eval.eval_command import PLANNING_KEYS, planning_overrides

    assert planning_overrides(["odometry.infer_radius=0.1", "corrector.reset_state=true"]) == [
        "odometry.infer_radius=0.1", "corrector.reset_state=true"
    ]  # fmt: skip
    assert "odometry.infer_radius" in PLANNING_KEYS
    for bad in ("train.batch_size=2", "odometry.infer_radius", "dim=64"):
        with pytest.raises(ValueError, match="--set"):
            planning_overrides([bad])


def test_eval_command_seeds_take_several_values():
    from eval.eval_command import _seeds

    assert _seeds([42], ["43", "44"]) == [42, 43, 44]
    assert _seeds(None, []) == [42, 43, 44]  # A.1.6
    assert _seeds([7, 8], []) == [7, 8]


def test_record_writes_readable_mcap(tmp_path):
    from goinav_data.mcap_io import read_episode

    res = _run(tmp_path, "rec", jobs=JOBS[:1], seeds=(42,), record=True, clock=zero_clock)
    (row,) = res.rows
    path = tmp_path / "rec" / "episodes" / f"{row['job_id']}__seed42.mcap"
    ep = read_episode(path)
    assert np.array_equal(ep.positions, np.asarray(row["positions"]))
    assert ep.n_steps == row["blocks"]
    assert ep.meta["job_id"] == row["job_id"]


class PatchStub(torch.nn.Module):
    """A frozen random stand-in for DINOv2 (no weights needed): 16 x 16 patches -> 256 tokens of 384."""

    def __init__(self):
        super().__init__()
        torch.manual_seed(3)
        self.proj = torch.nn.Conv2d(3, 384, 16, stride=16)

    def forward(self, images):
        x = images.permute(0, 3, 1, 2).float() / 255.0
        return self.proj(x).flatten(2).transpose(1, 2)


@pytest.mark.parametrize("model_kind", ["geomamba", "dino_wm"])
def test_world_model_planner_in_the_loop(tmp_path, model_kind, monkeypatch):
    """GeoMamba-WM and DINO-WM (tiny, random) through WorldModelPlanning in the runner: costs are
    filled, and the fast and naive planners give the same rollouts."""
    geomamba = pytest.importorskip("geomamba.baselines")
    import eval.wm_adapter as wa

    # The toy env has a blank prior; the map query at the goal (the first PriorQuery of a process
    # builds the room's KD-tree, seconds) is replaced by the same blank query.
    monkeypatch.setattr(
        wa,
        "goal_prior_query",
        lambda job, geometry_input="local": np.zeros((C.PRIOR_QUERY_POINTS, 5), np.float32),
    )
    from eval.closed_loop import evaluate_model
    from geomamba.config import apply_overrides, tiny

    cfg = (
        tiny()
        if model_kind == "geomamba"
        else apply_overrides(tiny(), ["model=dino_wm", "corrector.enabled=false", "aux.enabled=false"])
    )
    torch.manual_seed(0)
    wm = geomamba.build_model(cfg, vision=PatchStub())
    job = dict(JOBS[0], max_blocks=3)
    plan = get_preset("tiny")

    def run(name, naive):
        return evaluate_model(wm, plan, [job], [42], tmp_path / name, env_factory=ToyEnv, naive=naive,
                              progress=False, clock=zero_clock)  # fmt: skip

    fast, naive = run("fast", False), run("naive", True)
    assert fast.rows[0]["blocks"] == 3
    assert [r["positions"] for r in fast.rows] == [r["positions"] for r in naive.rows]
    c = fast.run["costs"]
    assert c["params_loaded"] == sum(p.numel() for p in wm.parameters())
    assert c["gflops_per_action"] > 0 and c["model_evals_per_action"] == plan.model_evals_per_action
    assert fast.run["model"] == model_kind and fast.run["planner"]["num_candidates"] == plan.num_candidates
    # A batched run counts its first call over all its environments: the same FLOPs per action.
    both = evaluate_model(wm, plan, [job, dict(JOBS[1], max_blocks=3)], [42], tmp_path / "batched",
                          env_factory=ToyEnv, batch_envs=2, progress=False, clock=zero_clock)  # fmt: skip
    assert both.run["costs"]["gflops_per_action"] == pytest.approx(c["gflops_per_action"], rel=0.01)


@pytest.mark.slow  # spawns two fresh Python processes
def test_workers_give_the_same_rollouts(tmp_path):
    one = _run(tmp_path, "w1", clock=zero_clock)
    two = _run(tmp_path, "w2", clock=zero_clock, workers=2)
    assert [(r["job_id"], r["seed"], r["positions"], r["success"]) for r in one.rows] == [
        (r["job_id"], r["seed"], r["positions"], r["success"]) for r in two.rows
    ]
    assert "note" in two.run["costs"]


def test_checkpoint_of_a_training_run_loads(tmp_path):
    """--checkpoint RUN: the newest *_last checkpoint of the run, through geomamba's trainer."""
    train = pytest.importorskip("geomamba.train")
    from eval.eval_command import CheckpointError, load_world_model
    from geomamba.baselines import build_model
    from geomamba.config import tiny

    cfg = tiny()
    ck = tmp_path / "run" / "checkpoints"
    ck.mkdir(parents=True)
    models = []
    for step, phase in ((10, "aligned"), (20, "variational")):
        torch.manual_seed(step)
        m = build_model(cfg, vision=PatchStub())
        train.save_checkpoint(
            ck / f"{phase}_last.safetensors", m, None, {"step": step, "phase": 0, "epoch": 0, "batch": 0}, cfg
        )
        models.append(m)
    wm, path = load_world_model(tmp_path / "run", vision=PatchStub())
    assert path.name == "variational_last.safetensors"
    a, b = wm.predictor.state_dict(), models[1].predictor.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not wm.training
    with pytest.raises(CheckpointError, match="no checkpoints"):
        load_world_model(tmp_path, vision=PatchStub())


def test_straight_policy_heads_at_the_goal_and_stops_at_the_barrier(tmp_path):
    from eval.policies import StraightPolicy

    job = dict(JOBS[0])
    pol = StraightPolicy()
    pol.begin(("j", 42), job, {}, {})
    far = pol.act([("j", 42)], [{}], [{"position": (job["start_x"], job["start_z"])}])[0]
    to_goal = np.array([job["goal_x"] - job["start_x"], job["goal_z"] - job["start_z"]])
    assert np.hypot(*far) == pytest.approx(C.MAX_ACTION)
    assert far[0] * to_goal[1] - far[1] * to_goal[0] == pytest.approx(0.0, abs=1e-12) and far @ to_goal > 0
    near = pol.act([("j", 42)], [{}], [{"position": (job["goal_x"] - 0.1, job["goal_z"])}])[0]
    assert near == pytest.approx([0.1, 0.0])  # the last step lands on the goal
    # every aligned job puts a rigid barrier across the straight line (A.1): blocked there, through without it
    open_job = dict(job, job_id=job["job_id"] + "-open", physical_boxes=[])
    res = evaluate([job, open_job], [42], ReferencePolicyFactory("straight"), tmp_path / "s", env_factory=ToyEnv,
                   progress=False, clock=zero_clock)  # fmt: skip
    assert [r["success"] for r in res.rows] == [False, True]
