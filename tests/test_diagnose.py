"""`goinav diagnose` end to end (issue 15): tiny GeoMamba-WM, DINO-WM + Geometry (no_ssm) and DINO-WM
runs on a synthetic dataset with a validation split and 10-frame episodes; the JSON contract (every
metric a number or null with a reason) and the one-line errors."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from goinav_cli import app
from tests.data_factories import TINY_ENCODER, make_val_dataset, synthetic_dataset  # noqa: F401

torch.set_num_threads(1)
MODELS = {"geomamba": None, "no_ssm": "no_ssm", "dino_wm": "dino_wm"}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("diagnose")
    ds = make_val_dataset(base / "ds")
    out = {}
    for name, ablation in MODELS.items():
        run = base / f"run_{name}"
        args = ["train", "--dataset", ds, "--preset", "tiny", "--out", run, "--features", TINY_ENCODER,
                "--cache-root", base / "features", "--threads", "1", "--no-progress", "--epoch-clips", "2",
                "--set", "train.batch_size=2", "--set", "train.stage1_epochs=1", "--set", "train.stage2_epochs=1"]  # fmt: skip
        if ablation:
            args += ["--ablation", ablation]
        res = CliRunner().invoke(app, [str(a) for a in args], catch_exceptions=False)
        assert res.exit_code == 0, res.output
        out[name] = run
    return ds, out


def _diagnose(*args):
    return CliRunner().invoke(app, ["diagnose", *[str(a) for a in args]], catch_exceptions=False)


def _nulls_have_reasons(obj, path=""):
    """Every null at key k of an object has a string at k + '_reason' beside it."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if v is None:
                assert isinstance(obj.get(f"{k}_reason"), str) and obj[f"{k}_reason"], (
                    f"{path}{k} has no reason"
                )
            _nulls_have_reasons(v, f"{path}{k}.")
    elif isinstance(obj, list):
        for v in obj:
            _nulls_have_reasons(v, path)
    else:
        assert obj is None or isinstance(obj, int | float | str | bool), f"{path}: {obj!r}"


def test_json_contract_for_the_three_models(runs, tmp_path):
    from eval.diagnose.report import HEADLINES, TOP_LEVEL, headline

    ds, paths = runs
    docs = {}
    for name, run in paths.items():
        res = _diagnose("--checkpoint", run, "--dataset", ds, "--clips", 12, "--starts", 2, "--json",
                        "--out", tmp_path / name, "--cache-root", ds.parent / "features")  # fmt: skip
        assert res.exit_code == 0, res.output
        doc = json.loads((tmp_path / name / "diagnostics.json").read_text())
        assert list(doc)[1:] == list(TOP_LEVEL) and doc["format_version"] == 1
        for p in HEADLINES:
            headline(doc, p)  # present, number or null
        _nulls_have_reasons(doc)
        assert (tmp_path / name / "diagnostics.md").is_file() and (tmp_path / name / "cka.png").is_file()
        docs[name] = doc
    g, n, d = docs["geomamba"], docs["no_ssm"], docs["dino_wm"]
    # GeoMamba-WM: every part is there
    for p in ("stats.zg.erank", "stats.fused.erank", "stats.pred_h8.erank", "stats.hidden.erank",
              "perturbation.delta_fused", "perturbation.correction_fused", "ranking.fused.spearman", "ranking.hidden.spearman",
              "probes.hidden.wall_x.r", "history.t3.cka", "probes.horizon.h8.mean_r2", "stats.geometry_latent_use"):  # fmt: skip
        assert isinstance(headline(g, p), float), p
    assert g["history"]["t0"]["cka"] == pytest.approx(1.0) and g["history"]["t0"]["mse"] == 0.0
    # latent use on the held-out validation queries, through the stage-0 decoder kept beside the encoder
    use = g["stats"]["geometry_latent_use_detail"]
    assert use["source"] == "12 validation queries"
    assert headline(g, "stats.geometry_latent_use") == pytest.approx(
        use["chamfer_shuffled"] / use["chamfer_own"]
    )
    assert g["clips"]["n"] == 12 and g["ranking"]["fused"]["starts"] == 2 and g["ranking"]["jobs"] == "suite"
    assert g["clips"]["tokens"] == "cache"  # the run's feature cache holds every mix view, val included
    # the corrector's effect per scorer group: aligned and inconsistent split the clips
    by = g["perturbation"]["correction_fused_by_group"]
    assert by["aligned_clips"] + by["inconsistent_clips"] == g["clips"]["n"]
    assert {k for k in by if not k.endswith(("_clips", "_reason"))} == {
        "aligned", "inconsistent", "geometry", "deformation", "noise", "multi_factor"}  # fmt: skip
    # DINO-WM + Geometry: geometry, no SSM, no aux head
    assert isinstance(n["stats"]["zg"]["erank"], float) and isinstance(
        n["perturbation"]["delta_fused"], float
    )
    assert n["stats"]["hidden"]["erank"] is None and "SSM" in n["stats"]["hidden"]["erank_reason"]
    assert n["history"]["t1"]["cka"] is None and n["ranking"]["hidden"]["spearman"] is None
    assert (
        n["perturbation"]["correction_fused"] is None
        and "SSM" in n["perturbation"]["correction_fused_reason"]
        and n["perturbation"]["correction_fused_by_group"] is None
    )
    # DINO-WM: no geometry at all
    assert d["stats"]["zg"]["erank"] is None and d["perturbation"]["delta_fused"] is None
    assert d["stats"]["geometry_latent_use"] is None and d["probes"]["zg"]["nearest_obstacle"]["r2"] is None
    assert isinstance(d["stats"]["zo"]["erank"], float) and isinstance(
        d["ranking"]["fused"]["spearman"], float
    )
    # the same frozen tokens feed Z_o of every model
    assert g["stats"]["zo"]["erank"] == pytest.approx(d["stats"]["zo"]["erank"])


def test_default_out_is_the_run_and_the_table_is_printed(runs):
    ds, paths = runs
    res = _diagnose("--checkpoint", paths["dino_wm"], "--dataset", ds, "--clips", 4, "--starts", 0)
    assert res.exit_code == 0, res.output
    assert (
        "stats.zo.erank" in res.output and (paths["dino_wm"] / "diagnostics" / "diagnostics.json").is_file()
    )
    doc = json.loads((paths["dino_wm"] / "diagnostics" / "diagnostics.json").read_text())
    assert (
        doc["ranking"]["fused"]["spearman"] is None
        and "--starts 0" in doc["ranking"]["fused"]["spearman_reason"]
    )


def _one_line_error(res, needle):
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("goinav diagnose: ") and needle in lines[0], res.output


def test_errors_exit_2_with_one_line(runs, synthetic_dataset, tmp_path):  # noqa: F811
    ds, paths = runs
    _one_line_error(_diagnose("--checkpoint", tmp_path / "nope", "--dataset", ds), "no checkpoint")
    _one_line_error(_diagnose("--checkpoint", paths["geomamba"], "--dataset", tmp_path), "not a dataset root")
    # the synthetic tiny dataset has no validation split, and it is not what the run was trained on
    _one_line_error(
        _diagnose("--checkpoint", paths["geomamba"], "--dataset", synthetic_dataset), "trained on dataset"
    )
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint")
    _one_line_error(_diagnose("--checkpoint", bad, "--dataset", ds), "cannot load")
    import shutil

    copy = tmp_path / "run"  # a run whose config.json is no run config: checked before it is used
    shutil.copytree(paths["geomamba"], copy)
    (copy / "config.json").write_text('{"config": {}, "run_info": []}')
    _one_line_error(_diagnose("--checkpoint", copy, "--dataset", ds), "run_info is not an object")
    _one_line_error(_diagnose("--checkpoint", paths["geomamba"], "--dataset", ds, "--clips", 1), "--clips")


def test_damaged_episode_is_a_failed_check(runs, tmp_path):
    """A flipped byte in a validation episode: one line naming the file, exit 1 (a failed check), no
    diagnostics written."""
    import shutil

    import polars as pl

    ds, paths = runs
    copy = tmp_path / "ds"
    shutil.copytree(ds, copy)
    ep = (
        pl.read_parquet(copy / "episodes.parquet")
        .filter(pl.col("split") == "val")
        .sort("episode_id")
        .row(0, named=True)
    )
    f = copy / ep["file"]
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x01
    f.write_bytes(bytes(data))
    out = tmp_path / "out"
    res = _diagnose("--checkpoint", paths["geomamba"], "--dataset", copy, "--clips", 4, "--starts", 0, "--out", out,
                    "--cache-root", ds.parent / "features")  # fmt: skip
    assert res.exit_code == 1, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert lines[-1].startswith("goinav diagnose: ") and ep["file"].split("/")[-1] in lines[-1], res.output
    assert "Traceback" not in res.output and not out.exists()


def test_dataset_without_validation_split(synthetic_dataset, tmp_path):  # noqa: F811
    from eval.diagnose.run import DiagnoseError, _clip_source

    with pytest.raises(DiagnoseError, match="no validation split"):
        _clip_source(Path(synthetic_dataset), None, 4, None)


def test_ranking_on_validation_layouts(runs, tmp_path):
    """--ranking-jobs val ranks at the validation episodes' own jobs: layouts the suite never uses."""
    import polars as pl

    from goinav_data.tables import validation_jobs

    ds, paths = runs
    jobs = validation_jobs(ds)
    eps = pl.read_parquet(ds / "episodes.parquet")
    val_layouts = set(eps.filter(pl.col("split") == "val")["layout_id"])
    suite_layouts = set(pl.read_parquet(ds / "suite.parquet")["layout_id"])
    assert jobs and {j["layout_id"] for j in jobs} <= val_layouts and not val_layouts & suite_layouts
    assert [j["job_id"] for j in jobs] == sorted({j["job_id"] for j in jobs})
    res = _diagnose("--checkpoint", paths["geomamba"], "--dataset", ds, "--clips", 4, "--starts", 2, "--json",
                    "--ranking-jobs", "val", "--out", tmp_path / "v", "--cache-root", ds.parent / "features")  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "v" / "diagnostics.json").read_text())
    assert doc["ranking"]["jobs"] == "val" and doc["ranking"]["fused"]["starts"] == 2
    assert isinstance(doc["ranking"]["fused"]["spearman"], float)
    res = CliRunner().invoke(app, ["diagnose", "--checkpoint", str(paths["geomamba"]), "--dataset", str(ds),
                                   "--clips", "4", "--ranking-jobs", "test"])  # fmt: skip
    assert (
        res.exit_code == 2
        and "unknown --ranking-jobs 'test' (choose from suite, val, val-suite)" in res.stderr
    )


def test_ranking_on_the_suites_conditions_on_validation_layouts(runs, tmp_path, monkeypatch):
    """--ranking-jobs val-suite ranks at the jobs `goinav eval --jobs val-suite` plays: the suite's rule
    on the validation layouts (goinav_data.tables.validation_layout_suite), never a suite layout."""
    import polars as pl

    import eval.diagnose.ranking as ranking
    from goinav_data.tables import validation_layout_suite

    ds, paths = runs
    seen, study = [], ranking.ranking_study
    monkeypatch.setattr(
        ranking, "ranking_study", lambda wm, jobs, *a, **k: seen.append(jobs) or study(wm, jobs, *a, **k)
    )
    res = _diagnose("--checkpoint", paths["geomamba"], "--dataset", ds, "--clips", 4, "--starts", 2, "--json",
                    "--ranking-jobs", "val-suite", "--out", tmp_path / "v", "--cache-root", ds.parent / "features")  # fmt: skip
    assert res.exit_code == 0, res.output
    doc = json.loads((tmp_path / "v" / "diagnostics.json").read_text())
    assert doc["ranking"]["jobs"] == "val-suite" and doc["ranking"]["fused"]["starts"] == 2
    (jobs,) = seen
    assert jobs == validation_layout_suite(ds).to_dicts()
    suite_layouts = set(pl.read_parquet(ds / "suite.parquet")["layout_id"])
    assert jobs and not {j["layout_id"] for j in jobs} & suite_layouts


def _val_doc(ds, paths, out, *extra) -> dict:
    """diagnose the GeoMamba-WM run with 4 clips and 2 validation starts plus ``extra``; its JSON."""
    res = _diagnose("--checkpoint", paths["geomamba"], "--dataset", ds, "--clips", 4, "--starts", 2,
                    "--ranking-jobs", "val", *extra, "--out", out, "--cache-root", ds.parent / "features")  # fmt: skip
    assert res.exit_code == 0, res.output
    return json.loads((out / "diagnostics.json").read_text())


def test_planning_overrides_are_applied_and_recorded(runs, tmp_path):
    """--set takes goinav eval's planning keys: applied to the loaded model (the goal latent of the
    ranking study), recorded under model.overrides; any other key is refused in one line, exit 2."""
    ds, paths = runs
    common = ["--checkpoint", paths["geomamba"], "--dataset", ds, "--clips", 4,
              "--cache-root", ds.parent / "features"]  # fmt: skip
    doc = _val_doc(ds, paths, tmp_path / "ema", "--set", "planning.goal_fusion=ema")
    assert doc["model"]["overrides"] == ["planning.goal_fusion=ema"]
    plain = _val_doc(ds, paths, tmp_path / "online")
    assert plain["model"]["overrides"] == []
    # the EMA fusion is another module: the goal latents, so the fused costs, are not the online ones
    assert doc["ranking"]["fused"] != plain["ranking"]["fused"]
    bad_sets = (
        ("train.lr=1", "expected key=value with key one of"),
        ("planning.goal_fusion=x", "goal_fusion"),
    )
    for bad, says in bad_sets:
        res = CliRunner().invoke(app, ["diagnose", *[str(a) for a in common], "--starts", "0", "--set", bad])
        assert res.exit_code == 2, res.output
        err = res.stderr
        assert err.startswith("goinav diagnose: ") and says in err and err.count("\n") == 1


def test_ranking_preset_ranks_that_planner(runs, tmp_path):
    """--ranking-preset ranks the first iteration of the named preset (the planner a run really uses)
    and records it: cpu-h4's 64 candidates, 8 elites, H = 4 against the paper's 256, 25, 8; an
    unknown name is one line, exit 2, before anything loads."""
    ds, paths = runs
    paper = _val_doc(ds, paths, tmp_path / "paper")
    h4 = _val_doc(ds, paths, tmp_path / "h4", "--ranking-preset", "cpu-h4")
    for doc, (preset, n, elites, horizon) in ((paper, ("paper", 256, 25, 8)), (h4, ("cpu-h4", 64, 8, 4))):
        r = doc["ranking"]
        assert (r["preset"], r["candidates"], r["elites"], r["horizon"]) == (preset, n, elites, horizon)
        assert isinstance(r["fused"]["spearman"], float)
    assert h4["ranking"]["fused"] != paper["ranking"]["fused"]
    res = CliRunner().invoke(app, ["diagnose", "--checkpoint", str(paths["geomamba"]), "--dataset", str(ds),
                                   "--clips", "4", "--ranking-preset", "fast"])  # fmt: skip
    assert res.exit_code == 2 and res.stderr.count("\n") == 1
    assert "--ranking-preset 'fast': choose one of paper, cpu, cpu-h4, tiny" in res.stderr


@contextlib.contextmanager
def _at_first_val_start(ds, checkpoint):
    """(adapter, job, env, obs, info) of a checkpoint at the first validation job's start, seed 42;
    the environment closes when the block ends."""
    from eval.closed_loop import dataset_suite_path, run_scene_version
    from eval.eval_command import load_world_model
    from eval.runner import scene_env_factory
    from eval.wm_adapter import WorldModelPlanning
    from goinav_data.tables import validation_jobs

    wm, _ = load_world_model(checkpoint)
    adapter = WorldModelPlanning(wm)
    job = validation_jobs(ds)[0]
    env = scene_env_factory(run_scene_version(None, ds, dataset_suite_path(ds)))()
    try:
        obs, info = env.reset(seed=42, options={"job": job})
        yield adapter, job, env, obs, info
    finally:
        env.close()


def test_encoded_finals(runs, tmp_path):
    """--encoded-finals N ranks N candidates per start by the observation seen at their final
    position; the cost at the start position is the cost of the start's own observation, bit for bit."""
    import numpy as np

    from eval.diagnose.landscape import encoded_costs

    ds, paths = runs
    enc = _val_doc(ds, paths, tmp_path / "e", "--encoded-finals", 6)["ranking"]["encoded"]
    assert enc["candidates"] == 6 and enc["starts"] == 2
    _nulls_have_reasons(enc)

    with _at_first_val_start(ds, paths["geomamba"]) as (adapter, job, env, obs, info):
        key = (job["job_id"], 42)
        z_goal = adapter.goal_item(key, job, obs, info)
        z0 = adapter.observation_item(key, obs, info)
        x, z = info["position"]
        at_start = encoded_costs(adapter, env, key, np.array([[x, z]]), z_goal)  # one, as z0 was
        pair = encoded_costs(adapter, env, key, np.array([[x, z], [x + 0.3, z]]), z_goal)
    want = adapter.cost(z0[None, None], z_goal[None]).double().numpy()[0, 0]
    assert at_start.shape == (1,) and at_start[0] == want
    assert pair.shape == (2,) and abs(pair[0] - want) <= 1e-9 * abs(want) and pair[1] != pair[0]


def test_cost_landscape(runs, tmp_path):
    """--landscape N costs the free room on a grid at N start states: every point free and costed,
    Spearman of cost against the geodesic distance, a picture, a short markdown."""
    ds, paths = runs
    land = _val_doc(ds, paths, tmp_path / "l", "--landscape", 1)["ranking"]["landscape"]
    assert land["step"] == 0.2 and len(land["jobs"]) == 1
    job = land["jobs"][0]
    n = job["points"]
    assert 100 < n < 37 * 37 and all(len(job[k]) == n for k in ("x", "z", "distance", "cost"))
    assert min(job["distance"]) >= 0 and min(job["cost"]) >= 0
    assert -1 <= job["room_spearman"] <= 1 and job["near_points"] > 0
    # the visual tokens, their mean and the mean raw geometry token are ranked too (GeoMamba-WM has all)
    assert set(job["parts"]) == {"z_o_tokens", "z_o_pooled", "z_g_pooled"}
    assert all(-1 <= p["room_spearman"] <= 1 for p in job["parts"].values())
    assert (tmp_path / "l" / "landscape.png").stat().st_size > 1000
    md = (tmp_path / "l" / "diagnostics.md").read_text()
    assert "| landscape.jobs.0.room_spearman |" in md and f"({n} values: diagnostics.json)" in md


def test_near_start_geometry(runs, tmp_path):
    """--near-start-geometry ranks the cells near every start by the geometry's part of the cost
    alone; that part equals the planning cost of an observation with the goal's image and the
    cell's local query (the adapter's own path), and DINO-WM, without geometry, says why it has none."""
    import numpy as np

    from eval.diagnose.landscape import goal_view_costs
    from goinav_sim.prior import PriorQuery

    ds, paths = runs
    near = _val_doc(ds, paths, tmp_path / "n", "--near-start-geometry")["ranking"]["near_start_geometry"]
    assert near["starts"] == 2 and len(near["jobs"]) == 2
    assert all(
        r["points"] > 10 and -1 <= r["fused"] <= 1 and -1 <= r["z_g_pooled"] <= 1 for r in near["jobs"]
    )
    assert 0 <= near["fused"]["below_zero"] <= 1 and near["fused"]["mean"] == np.mean(
        [r["fused"] for r in near["jobs"]]
    )

    with _at_first_val_start(ds, paths["geomamba"]) as (adapter, job, _, obs, info):
        pass
    pts = np.array([[job["start_x"], job["start_z"]], [job["start_x"] + 0.4, job["start_z"]]])
    raw, fused = goal_view_costs(adapter, job, obs["goal_rgb"], pts)
    z_goal = adapter.goal_item(("g", 0), job, obs, info)
    query = PriorQuery.from_boxes(job["map_boxes"])
    for i, p in enumerate(pts):
        z = adapter.observation_item(
            ("p", i), {"rgb": obs["goal_rgb"], "prior": query.query(float(p[0]), float(p[1]))}, info
        )
        want = adapter.cost(z[None, None], z_goal[None]).double().numpy()[0, 0]
        assert abs(fused[i] - want) <= 1e-6 * abs(want)
    assert raw.shape == (2,) and raw[0] != raw[1]
    dino = _diagnose("--checkpoint", paths["dino_wm"], "--dataset", ds, "--clips", 4, "--starts", 1, "--json",
                     "--ranking-jobs", "val", "--near-start-geometry", "--out", tmp_path / "d",
                     "--cache-root", ds.parent / "features")  # fmt: skip
    assert dino.exit_code == 0, dino.output
    doc = json.loads((tmp_path / "d" / "diagnostics.json").read_text())["ranking"]["near_start_geometry"]
    assert doc["starts"] is None and doc["starts_reason"] == "the model has no geometry branch"


def test_near_goal(runs, tmp_path):
    """--near-goal costs the free cells within 1 m of every goal by the observation seen there: the
    command's row is the library function's, the reported cheapest cell costs no more than the goal's
    own cell (both re-encoded on the reference path), and the summary is over the rows."""
    import numpy as np

    from eval.diagnose.landscape import AXES, encoded_costs, near_goal
    from eval.geodesic import GeodesicOracle

    ds, paths = runs
    near = _val_doc(ds, paths, tmp_path / "g", "--near-goal")["ranking"]["near_goal"]
    assert near["goals"] == 2 and len(near["jobs"]) == 2 and near["radius"] == 1.0
    for r in near["jobs"]:
        assert 40 < r["points"] <= 81 and -1 <= r["spearman"] <= 1
        assert r["argmin_distance"] <= 1.0 + 1e-9 and len(r["argmin_offset"]) == 2
    assert near["spearman"]["mean"] == np.mean([r["spearman"] for r in near["jobs"]])
    assert near["argmin_in_radius"] == np.mean([r["argmin_in_radius"] for r in near["jobs"]])

    with _at_first_val_start(ds, paths["geomamba"]) as (adapter, job, env, obs, info):
        key = (job["job_id"], 42)
        z_goal = adapter.goal_item(key, job, obs, info)
        row = near_goal(adapter, env, job, GeodesicOracle(), key, z_goal, 0.2)
        goal = np.array([job["goal_x"], job["goal_z"]])
        ref = encoded_costs(adapter, env, key, np.array([goal, goal + row["argmin_offset"]]), z_goal)
        # the axes' rises: over the goal cell's cost, on one scale; re-encoded at a free cell of each
        rise = row["axis_rise"]
        (a, ka), (b, kb) = [next((n, k) for n in ns for k, v in enumerate(rise[n]) if v is not None)
                            for ns in (("behind", "ahead"), ("left", "right"))]  # fmt: skip
        cells = [goal + (k + 1) * 0.2 * np.array(AXES[n]) for n, k in ((a, ka), (b, kb))]
        axis_ref = encoded_costs(adapter, env, key, np.array([goal, *cells]), z_goal)
    assert row in near["jobs"]
    assert row["argmin_in_radius"] == (row["argmin_distance"] <= job["success_radius"])
    assert ref[1] <= ref[0] * (1 + 1e-9)
    assert set(rise) == set(AXES) and all(len(v) == 5 for v in rise.values())
    np.testing.assert_allclose(
        rise[a][ka] / rise[b][kb], (axis_ref[1] - axis_ref[0]) / (axis_ref[2] - axis_ref[0]), rtol=1e-3
    )
    # over the goals: the mean of their rises
    first = [r["axis_rise"]["left"][0] for r in near["jobs"] if r["axis_rise"]["left"][0] is not None]
    assert near["axis_rise"]["left"][0] == round(float(np.mean(first)), 4)


def test_plan_probe(runs, tmp_path):
    """--plans N solves the full planner at the oracle-path states of N starts: one first action per
    state, the start's equal to a direct CEM solve from the reset observation (the probe runs the
    planner goinav eval runs), summaries in range, plans.png drawn; a bad preset is one line, exit 2."""
    import numpy as np

    from eval.cem import get_preset, seed_generator, solve
    from eval.diagnose.plans import SOLVES

    ds, paths = runs
    plans = _val_doc(ds, paths, tmp_path / "p", "--plans", 1, "--plan-preset", "tiny")["ranking"]["plans"]
    assert (
        plans["preset"] == "tiny" and plans["horizon"] == get_preset("tiny").horizon and plans["jobs_n"] == 1
    )
    row = plans["jobs"][0]
    n = len(row["states"])
    assert n >= 5 and len(row["plan"]) == len(row["oracle"]) == len(row["progress"]) == n == plans["states"]
    assert -1 <= plans["cosine"] <= 1 and 0 <= plans["away"] <= 1 and 0 < plans["heading_concentration"] <= 1
    assert plans["groups"][row["group"]]["states"] == n
    assert (tmp_path / "p" / "plans.png").stat().st_size > 1000
    with _at_first_val_start(ds, paths["geomamba"]) as (adapter, job, _, obs, info):
        key = (job["job_id"], 42)
        z_goal = adapter.goal_item(key, job, obs, info)
        z0 = adapter.observation_item(key, obs, info)
        gen = [seed_generator(42, str(job["job_id"]), "plan", 0)]
        runs_ = [solve(adapter, get_preset("tiny"), [z0], None, gen, z_goal=z_goal[None])]
        for _ in range(SOLVES - 1):  # warm-started from the last plan, unshifted
            runs_.append(solve(adapter, get_preset("tiny"), [z0], None, gen, z_goal=z_goal[None],
                               init_mean=runs_[-1].plan))  # fmt: skip
    assert row["job_id"] == str(job["job_id"])
    assert np.allclose(row["states"][0], [job["start_x"], job["start_z"]], atol=1e-4)
    np.testing.assert_allclose(row["plan_fresh"][0], runs_[0].action.double().numpy()[0], atol=1e-3)
    np.testing.assert_allclose(row["plan"][0], runs_[-1].action.double().numpy()[0], atol=1e-3)
    assert plans["fresh"]["states"] == n and 0 < plans["step"] <= 0.4 + 1e-9
    assert len(row["horizon_progress"]) == n and plans["horizon_progress"] == np.mean(row["horizon_progress"])
    # straight at the goal can beat the best of 32 headings by a hair
    assert len(row["straight_progress"]) == n and -1 <= plans["straight_progress"] <= 1.1
    # near_goal: the same measures over the states within 1 m of the goal (the path ends inside 0.35 m)
    near = np.linalg.norm(np.array(row["states"]) - row["goal"], axis=1) < 1.0
    assert 0 < near.sum() < n and plans["near_goal"]["states"] == near.sum()
    assert plans["near_goal"]["progress"] == np.mean(np.array(row["progress"])[near])
    assert plans["near_goal"]["horizon_progress"] == np.mean(np.array(row["horizon_progress"])[near])
    assert plans["near_goal"]["horizon_away"] == np.mean(np.array(row["horizon_progress"])[near] < 0)
    assert plans["near_goal"]["away"] == np.mean(np.array(row["progress"])[near] < 0)
    res = CliRunner().invoke(app, ["diagnose", "--checkpoint", str(paths["geomamba"]), "--dataset", str(ds),
                                   "--clips", "4", "--plans", "1", "--plan-preset", "fast"])  # fmt: skip
    assert res.exit_code == 2 and "--plan-preset 'fast'" in res.stderr and res.stderr.count("\n") == 1


def test_goal_plans_end_on_the_goal():
    """home, spread and last end on the goal in blocks of at most 0.4 m; home stops there, last
    stands first, stay is zeros."""
    import numpy as np

    from eval.diagnose.homing import goal_plans

    goal = np.array([0.3, -0.2])
    for off in ([0.0, -0.5], [0.8, 0.0], [0.2, 0.3]):
        state = goal + np.array(off)
        home, spread, last, stay = goal_plans(state, goal, 4)
        for p in (home, spread, last):
            np.testing.assert_allclose(state + p.sum(0), goal, atol=1e-12)
            assert np.linalg.norm(p, axis=1).max() <= 0.4 + 1e-12
        assert not stay.any() and not home[-1].any() and not last[0].any()
        np.testing.assert_allclose(spread, np.tile((goal - state) / 4, (4, 1)))


def test_homing_probe(runs, tmp_path):
    """--homing N: free states within a metre of the goal; there the chosen plan is the probe preset's
    warm-started solve from the observation (the planner goinav eval runs), stay's predicted cost the
    rollout of zeros, home's encoded cost the goal cell's own; the summary is over the rows; --homing
    without --starts is one line, exit 2."""
    import numpy as np

    from eval.cem import get_preset, seed_generator, solve
    from eval.diagnose.homing import DIRECTIONS, GOAL_PLANS, PLANS, homing_states
    from eval.diagnose.landscape import encoded_costs, encoded_latents
    from eval.diagnose.plans import SOLVES
    from eval.geodesic import GeodesicOracle

    ds, paths = runs
    got = _val_doc(ds, paths, tmp_path / "h", "--homing", 1, "--plan-preset", "tiny")["ranking"]["homing"]
    tiny = get_preset("tiny")
    assert got["goals"] == 1 and got["horizon"] == tiny.horizon and got["preset"] == "tiny"
    rows = got["jobs"]
    assert got["states"] == len(rows) == sum(a["states"] for a in got["directions"].values())
    assert got["goal_ratio_predicted"] == np.median([r["goal_ratio_predicted"] for r in rows])
    assert got["goal_first_encoded"] == np.mean([r["goal_first_encoded"] for r in rows])
    assert got["chosen_reaches"] == np.mean([r["reaches"][0] for r in rows])
    # heading concentration: the directions to the goal are the states' own offsets, reversed
    away = np.mean([np.array(DIRECTIONS[r["direction"]]) for r in rows], 0)
    assert abs(got["goal_concentration"] - np.linalg.norm(away)) < 1e-3
    assert 0 < got["chosen_concentration"] <= 1 and -1 <= got["chosen_cosine"] <= 1
    # the goal-ending plans reach the goal and end on it: one view, one encoded cost
    goal_plans = [PLANS.index(g) for g in GOAL_PLANS]
    assert all(r["reaches"][k] for r in rows for k in goal_plans)
    assert all(len({r["encoded"][k] for k in goal_plans}) == 1 for r in rows)
    with _at_first_val_start(ds, paths["geomamba"]) as (adapter, job, env, obs, info):
        states, axes, dists = homing_states(job, GeodesicOracle())
        assert [r["direction"] for r in rows] == axes and [r["distance"] for r in rows] == dists
        goal = np.array([[job["goal_x"], job["goal_z"]]])
        assert 0 < len(states) <= 16 and np.all(np.linalg.norm(states - goal, axis=1) < 1)
        np.testing.assert_allclose([r["state"] for r in rows], states, atol=1e-4)
        z_goal = adapter.goal_item(("g", 0), job, obs, info)
        z0 = encoded_latents(adapter, env, ("s", 0), states[:1])[0]
        gen = [seed_generator(42, str(job["job_id"]), "homing", 0)]
        res = None
        for _ in range(SOLVES):  # warm-started from the last plan, unshifted
            res = solve(adapter, tiny, [z0], None, gen, z_goal=z_goal[None],
                        init_mean=None if res is None else res.plan)  # fmt: skip
        zeros = torch.zeros(1, 1, tiny.horizon, 2)
        want = adapter.cost(adapter.rollout(z0[None], zeros), z_goal[None]).double().numpy()[0, 0]
        goal_cost = encoded_costs(adapter, env, ("s", 1), goal, z_goal)[0]
    np.testing.assert_allclose(rows[0]["chosen_plan"], res.plan[0].double().numpy(), atol=1e-3)
    assert abs(rows[0]["predicted"][PLANS.index("stay")] - want) <= 1e-4 * abs(want)
    assert abs(rows[0]["encoded"][PLANS.index("home")] - goal_cost) <= 1e-4 * abs(goal_cost) + 1e-6
    assert rows[0]["home_error"] >= 0 and (tmp_path / "h" / "homing.png").stat().st_size > 1000
    res = CliRunner().invoke(app, ["diagnose", "--checkpoint", str(paths["geomamba"]), "--dataset", str(ds),
                                   "--clips", "4", "--starts", "0", "--homing", "2"])  # fmt: skip
    assert res.exit_code == 2 and "--homing probes" in res.stderr and res.stderr.count("\n") == 1


def test_blocked_probe(runs, tmp_path):
    """--blocked N: at the first blocked start, the predicted cost of standing still is the model's
    rollout of zero actions from the observation there, its encoded cost that observation's own cost
    (``encoded_costs``); summaries in range; --blocked without --starts is one line, exit 2."""
    import numpy as np

    from eval.cem import get_preset
    from eval.diagnose.blocked import FAMILIES, blocked_state
    from eval.diagnose.landscape import encoded_costs, encoded_latents
    from eval.geodesic import GeodesicOracle

    ds, paths = runs
    got = _val_doc(ds, paths, tmp_path / "b", "--blocked", 1, "--plan-preset", "tiny")["ranking"]["blocked"]
    assert got["states"] == 1 and got["horizon"] == get_preset("tiny").horizon and got["preset"] == "tiny"
    row = got["jobs"][0]
    assert row["families"] == list(FAMILIES) and len(row["predicted"]) == len(row["encoded"]) == len(FAMILIES)
    assert -1 <= got["spearman_encoded"] <= 1 and got["spread"] > 0 and got["action_effect"] >= 0
    assert 0 <= got["through"] <= 1 and got["chosen_stays_encoded"] in (0.0, 1.0)
    stay = FAMILIES.index("stay")
    with _at_first_val_start(ds, paths["geomamba"]) as (adapter, job, env, obs, info):
        assert row["job_id"] == str(job["job_id"])
        state = blocked_state(job, GeodesicOracle())
        np.testing.assert_allclose(row["state"], state, atol=1e-4)
        z_goal = adapter.goal_item(("g", 0), job, obs, info)
        z0 = encoded_latents(adapter, env, ("s", 0), state[None])[0]
        zeros = torch.zeros(1, 1, get_preset("tiny").horizon, 2)
        want = adapter.cost(adapter.rollout(z0[None], zeros), z_goal[None]).double().numpy()[0, 0]
        assert abs(row["predicted"][stay] - want) <= 1e-4 * abs(want)
        own = encoded_costs(adapter, env, ("s", 1), state[None], z_goal)[0]
        assert abs(row["encoded"][stay] - own) <= 1e-4 * abs(own)
    res = CliRunner().invoke(app, ["diagnose", "--checkpoint", str(paths["geomamba"]), "--dataset", str(ds),
                                   "--clips", "4", "--starts", "0", "--blocked", "2"])  # fmt: skip
    assert res.exit_code == 2 and "--blocked probes" in res.stderr and res.stderr.count("\n") == 1
