"""`goinav train` end to end on the simulated tiny dataset (paper 5.1, A.2.4, A.2.5; issue 5).

The tiny preset trains from the session's pixelpool-384 feature cache (``tiny_feature_cache``: DINOv2's
token shape, no weights) built in a temporary cache root beside the read-only fixture. Checked: the run lowers the world-model loss and
writes config.json (resolved config, dataset hash, encoder id and hash, git commit), metrics.jsonl,
loss_curve.png and safetensors checkpoints; an interrupted run resumed with --resume ends with the
same bytes as a straight run; user mistakes are one line on stderr and exit code 2.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from goinav_cli import app
from tests.data_factories import TINY_ENCODER, synthetic_dataset, tiny_dataset, tiny_feature_cache  # noqa: F401  (session fixtures)

torch.set_num_threads(1)
ENCODER = TINY_ENCODER


def run(*args: str):
    return CliRunner().invoke(app, ["train", *map(str, args)], catch_exceptions=False)


def base_args(dataset, cache_root, out, *sets: str) -> list[str]:
    args = ["--dataset", dataset, "--preset", "tiny", "--out", out, "--features", ENCODER,
            "--cache-root", cache_root, "--threads", "1", "--no-progress", "--epoch-clips", "4"]  # fmt: skip
    for s in ("train.batch_size=2", *sets):  # 4 clips drawn per epoch: 2 updates
        args += ["--set", s]
    return args


def lines(path):
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln]


def model_tensors(out, name="variational_last"):
    from geomamba.train import read_checkpoint

    tensors, meta = read_checkpoint(out / "checkpoints" / f"{name}.safetensors")
    return {k: v for k, v in tensors.items() if k.startswith("model.")}, meta["position"]


def test_train_lowers_loss_and_writes_the_run(tiny_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    out = tmp_path / "run"
    res = run(
        *base_args(tiny_dataset, tiny_feature_cache, out, "train.stage1_epochs=6", "train.stage2_epochs=1")
    )
    assert res.exit_code == 0, res.output
    rows = lines(out / "metrics.jsonl")
    wm = [r["wm"] for r in rows if r.get("stage") == "aligned" and r.get("split") != "val"]
    assert len(wm) == 12
    assert np.mean(wm[-3:]) < np.mean(wm[:3])  # training lowers the world-model loss
    assert any(r.get("stage") == "geometry" for r in rows)
    stage2 = [r for r in rows if r.get("stage") == "variational" and r.get("split") != "val"]
    assert stage2 and all("teacher" in r for r in stage2)  # stage 2 runs with the frozen teacher

    cfg = json.loads((out / "config.json").read_text())
    assert cfg["config"]["name"] == "tiny" and cfg["config"]["train"]["stage1_epochs"] == 6
    info = cfg["run_info"]
    manifest = json.loads((tiny_dataset / "dataset.json").read_text())
    assert info["dataset_sha256"] == manifest["dataset_sha256"]
    from goinav_data.encoders import load_encoder

    assert info["encoder"]["encoder_id"] == ENCODER
    assert info["encoder"]["weights_sha256"] == load_encoder(ENCODER).weight_sha256()
    assert "git_commit" in info
    assert (out / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "geometry_encoder.safetensors").is_file()
    names = {p.name for p in (out / "checkpoints").glob("*.safetensors")}
    assert {"aligned_best.safetensors", "aligned_last.safetensors", "variational_last.safetensors"} <= names

    # goinav eval --checkpoint RUN loads the run's newest checkpoint through the trainer.
    from eval.eval_command import resolve_checkpoint
    from geomamba.train import load_model

    ckpt = resolve_checkpoint(out)
    assert ckpt.name == "variational_last.safetensors"
    model = load_model(ckpt)
    assert not model.training


def test_resume_continues_exactly(tiny_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    sets = ("train.stage1_epochs=2", "train.stage2_epochs=1")
    straight = tmp_path / "straight"  # also keeps every epoch, which must not change the training
    assert run(*base_args(tiny_dataset, tiny_feature_cache, straight, *sets), "--keep-epochs").exit_code == 0
    split = tmp_path / "split"
    args = base_args(tiny_dataset, tiny_feature_cache, split, *sets)
    first = run(*args, "--stop-after-steps", "2")  # the updates of epoch 0, before its validation
    assert first.exit_code == 0, first.output
    assert not (split / "checkpoints" / "variational_last.safetensors").exists()
    again = run(*args)
    assert again.exit_code == 2 and "--resume" in again.stderr  # never silently restarts
    middle = run(*args, "--resume", "--stop-after-steps", "3")  # stops inside epoch 1
    assert middle.exit_code == 0, middle.output
    resumed = run(*args, "--resume")
    assert resumed.exit_code == 0, resumed.output
    a, pos_a = model_tensors(straight)
    b, pos_b = model_tensors(split)
    assert pos_a == pos_b and a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    strip = lambda rs: [r for r in rs if r.get("stage") != "geometry"]  # noqa: E731
    assert strip(lines(straight / "metrics.jsonl")) == strip(lines(split / "metrics.jsonl"))
    from eval.eval_command import resolve_checkpoint
    from geomamba.train import read_checkpoint

    kept = {p.name for p in (straight / "checkpoints").glob("*_epoch*.safetensors")}
    assert kept == {
        "aligned_epoch0.safetensors",
        "aligned_epoch1.safetensors",
        "variational_epoch0.safetensors",
    }
    assert not any((split / "checkpoints").glob("*_epoch*"))
    assert resolve_checkpoint(straight).name == "variational_last.safetensors"
    epoch1, meta = read_checkpoint(straight / "checkpoints" / "aligned_epoch1.safetensors")
    assert meta["position"] == {**meta["position"], "phase": 0, "epoch": 2, "batch": 0}
    epoch0, _ = read_checkpoint(straight / "checkpoints" / "aligned_epoch0.safetensors")
    assert any(not torch.equal(epoch0[k], epoch1[k]) for k in epoch1 if k.startswith("model."))


def test_stages_run_separately(tiny_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    out = tmp_path / "staged"
    args = base_args(tiny_dataset, tiny_feature_cache, out)
    early = run(*args, "--stage", "2")
    assert early.exit_code == 2 and "--stage 1" in early.stderr
    assert run(*args, "--stage", "0").exit_code == 0
    assert (out / "geometry_encoder.safetensors").is_file() and not (out / "checkpoints").exists()
    assert run(*args, "--stage", "1").exit_code == 0
    assert (out / "checkpoints" / "aligned_best.safetensors").is_file()
    assert not (out / "checkpoints" / "variational_last.safetensors").exists()
    # a run an older build wrote (before the latent floor and the reversed clips existed) continues
    doc = json.loads((out / "config.json").read_text())
    del doc["config"]["floor"], doc["config"]["train"]["reverse_fraction"]
    (out / "config.json").write_text(json.dumps(doc))
    assert run(*args, "--stage", "2").exit_code == 0
    _, pos = model_tensors(out)
    assert pos["phase"] == 2


def test_a_new_stage_2_from_another_runs_stage_1(tiny_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    """--stage 2 --from RUN: a new run over RUN's stage 1. With RUN's own config its stage 2 is RUN's
    to the bit (the copied aligned_last carries the RNG state); a longer stage 2 differs; a stage-1
    key that differs, a missing --stage 2 and an existing --out are one line, exit 2, no folder."""
    sets = ("train.stage1_epochs=2", "train.stage2_epochs=1")
    src = tmp_path / "src"
    assert run(*base_args(tiny_dataset, tiny_feature_cache, src, *sets)).exit_code == 0
    same = tmp_path / "same"
    res = run(*base_args(tiny_dataset, tiny_feature_cache, same, *sets), "--stage", "2", "--from", src)
    assert res.exit_code == 0, res.output
    a, pos_a = model_tensors(src)
    b, pos_b = model_tensors(same)
    assert pos_a == pos_b and a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for name in ("aligned_best", "aligned_last"):
        path = f"checkpoints/{name}.safetensors"
        assert (src / path).read_bytes() == (same / path).read_bytes()
    assert json.loads((same / "config.json").read_text())["run_info"]["stage1_from"] == str(src)
    longer = tmp_path / "longer"
    res = run(*base_args(tiny_dataset, tiny_feature_cache, longer, "train.stage1_epochs=2", "train.stage2_epochs=2"),
              "--stage", "2", "--from", src)  # fmt: skip
    assert res.exit_code == 0, res.output
    c, pos_c = model_tensors(longer)
    assert pos_c["step"] > pos_a["step"] and any(not torch.equal(a[k], c[k]) for k in a)
    bad = tmp_path / "bad"
    _one_line_exit_2(run(*base_args(tiny_dataset, tiny_feature_cache, bad, "train.stage1_epochs=3"),
                         "--stage", "2", "--from", src), "train.stage1_epochs")  # fmt: skip
    _one_line_exit_2(
        run(*base_args(tiny_dataset, tiny_feature_cache, bad, *sets), "--from", src), "--stage 2"
    )
    _one_line_exit_2(run(*base_args(tiny_dataset, tiny_feature_cache, same, *sets), "--stage", "2", "--from", src),
                     "already exists")  # fmt: skip
    linked = tmp_path / "linked"  # a run whose checkpoint is a link (it may lead outside the run)
    shutil.copytree(src, linked)
    (linked / "checkpoints" / "aligned_last.safetensors").unlink()
    (linked / "checkpoints" / "aligned_last.safetensors").symlink_to(
        src / "checkpoints" / "aligned_last.safetensors"
    )
    _one_line_exit_2(run(*base_args(tiny_dataset, tiny_feature_cache, bad, *sets), "--stage", "2", "--from", linked),
                     "symbolic link")  # fmt: skip
    assert not bad.exists() and not list(tmp_path.glob(".*.tmp"))


def test_a_new_stage_2_from_the_average_of_stage_1(tiny_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    """--stage 2 --from RUN --set train.average_epochs=2 averages RUN's kept epoch ends into
    aligned_average and starts there; a RUN that kept none is one line, exit 2, no folder."""
    sets = ("train.stage1_epochs=2", "train.stage2_epochs=1")
    kept, plain = tmp_path / "kept", tmp_path / "plain"
    assert run(*base_args(tiny_dataset, tiny_feature_cache, kept, *sets), "--keep-epochs").exit_code == 0
    assert run(*base_args(tiny_dataset, tiny_feature_cache, plain, *sets)).exit_code == 0
    new = tmp_path / "new"
    res = run(
        *base_args(tiny_dataset, tiny_feature_cache, new, *sets, "train.average_epochs=2"),
        "--stage",
        "2",
        "--from",
        kept,
    )
    assert res.exit_code == 0, res.output
    from geomamba.averaging import average_checkpoints

    ck = new / "checkpoints"
    mean = average_checkpoints([ck / "aligned_epoch0.safetensors", ck / "aligned_epoch1.safetensors"])
    got = model_tensors(new, "aligned_average")[0]
    assert mean.keys() == got.keys() and all(torch.equal(mean[k], got[k]) for k in mean)
    bad = tmp_path / "bad"
    _one_line_exit_2(run(*base_args(tiny_dataset, tiny_feature_cache, bad, *sets, "train.average_epochs=2"),
                         "--stage", "2", "--from", plain), "--keep-epochs")  # fmt: skip
    assert not bad.exists()


def _one_line_exit_2(res, needle: str) -> None:
    assert res.exit_code == 2, res.output
    err = res.stderr.strip().splitlines()
    assert len(err) == 1 and needle in err[0], res.stderr
    assert "Traceback" not in res.output


def test_user_mistakes_are_one_line(tiny_dataset, synthetic_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    out = tmp_path / "bad"
    good = base_args(tiny_dataset, tiny_feature_cache, out)

    def with_(flag, value):
        args = list(good)
        args[args.index(flag) + 1] = str(value)
        return args

    _one_line_exit_2(run(*with_("--dataset", tmp_path / "nowhere")), "not a dataset root")
    _one_line_exit_2(run(*with_("--preset", "huge")), "unknown preset")
    _one_line_exit_2(run(*good, "--set", "train.nope=1"), "unknown config key")
    _one_line_exit_2(run(*good, "--set", "train.batch_size=many"), "many")
    _one_line_exit_2(run(*good, "--stage", "3"), "--stage")
    _one_line_exit_2(run(*good, "--ablation", "no_such"), "unknown ablation")
    _one_line_exit_2(run(*good, "--device", "tpu"), "--device")
    _one_line_exit_2(run(*with_("--cache-root", tmp_path / "empty")), "goinav encode")
    _one_line_exit_2(run(*with_("--features", "no-such-encoder")), "unknown encoder")
    _one_line_exit_2(run(*good, "--set", "geometry.input=full_map"), "geometry.input")
    # a cache built for another dataset is stale: refused with one line
    stale = tmp_path / "stale"
    from goinav_data.cache import build_feature_cache

    build_feature_cache(synthetic_dataset, ENCODER, cache_root=stale)
    _one_line_exit_2(run(*with_("--cache-root", stale)), "stale feature cache")
    # a 48-wide cache cannot feed the 384-wide model
    narrow = tmp_path / "narrow"
    build_feature_cache(tiny_dataset, "pixelpool", cache_root=narrow)
    _one_line_exit_2(run(*with_("--cache-root", narrow), "--features", "pixelpool"), "384")
    # a run folder's config.json that is not a run config (docs/training.md: checked on every read)
    out.mkdir()
    (out / "config.json").write_text("[1]")
    _one_line_exit_2(run(*good, "--resume"), "no config object")
    assert not (out / "checkpoints").exists()


def test_cached_geometry_tokens_match_the_frozen_encoder(tiny_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    """With all 1024 points, batches carry Z_g from the frozen stage-0 encoder instead of the points;
    they equal what the trained model's own encoder makes of the same clips' local queries."""
    from eval.eval_command import resolve_checkpoint
    from geomamba.config import preset
    from geomamba.data import TrainData
    from geomamba.train import load_model

    out = tmp_path / "zg"
    sets = ("geometry.points=1024", "train.stage1_epochs=1", "train.stage2_epochs=1")
    res = run(*base_args(tiny_dataset, tiny_feature_cache, out, *sets))
    assert res.exit_code == 0, res.output
    assert "geometry tokens:" in res.output
    cfg = preset("tiny", ["train.batch_size=2", *sets])
    phase = cfg.stages()[0]
    cached = TrainData(
        tiny_dataset, cfg, features=ENCODER, cache_root=tiny_feature_cache, epoch_clips=4, run_dir=out
    )
    raw = TrainData(tiny_dataset, cfg, features=ENCODER, cache_root=tiny_feature_cache, epoch_clips=4)
    a, b = next(iter(cached.train_batches(phase, 0))), next(iter(raw.train_batches(phase, 0)))
    assert "z_g" in a and "prior" not in a and "prior" in b and "z_g" not in b
    assert torch.equal(a["tokens"], b["tokens"]) and torch.equal(a["actions"], b["actions"])
    model = load_model(resolve_checkpoint(out))
    with torch.no_grad():
        expect = model.geometry(b["prior"])
    assert a["z_g"].shape == expect.shape
    assert torch.allclose(a["z_g"], expect, atol=1e-5)


@pytest.mark.slow
def test_torchrun_two_gloo_processes(tiny_dataset, tiny_feature_cache, tmp_path):  # noqa: F811
    """`torchrun --nproc_per_node 2 goinav_cli.py train ...` on CPU (gloo): rank 0 writes the run,
    each rank takes half of the global batch."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    out = tmp_path / "ddp"
    repo = Path(__file__).resolve().parents[1]
    torchrun = Path(sys.executable).with_name("torchrun")
    cmd = [str(torchrun), "--nproc_per_node", "2", str(repo / "goinav_cli.py"), "train",
           *map(str, base_args(tiny_dataset, tiny_feature_cache, out, "train.stage1_epochs=1"))]  # fmt: skip
    env = dict(os.environ, OMP_NUM_THREADS="1")
    res = subprocess.run(cmd, cwd=repo, env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "2 processes" in res.stdout
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["run_info"]["world_size"] == 2
    rows = [
        r for r in lines(out / "metrics.jsonl") if r.get("stage") == "aligned" and r.get("split") != "val"
    ]
    assert len(rows) == 2  # 4 clips per epoch, global batch 2: two updates, written once (rank 0)


def test_phase_mixes_follow_the_variational_fraction(tiny_dataset, tiny_feature_cache):  # noqa: F811
    """A.2.4 / A.10: fraction 0 draws aligned clips only; the stored cycle's share walks the 90/10
    cycle; another share (the ladder's 0.3) has exactly round(0.3 N) inconsistent clips; all
    deterministic per epoch and sharded disjointly across ranks."""
    from geomamba.config import preset
    from geomamba.data import TrainData

    cfg = preset("tiny")
    data = TrainData(tiny_dataset, cfg, features=ENCODER, cache_root=tiny_feature_cache, epoch_clips=20)
    ds = data.datasets["train"]

    def inconsistent(idx):
        return sum(ds.view_rows[ds.locate(int(i))[0]]["group"] != "aligned" for i in idx)

    assert inconsistent(data.epoch_indices("train", 0.0, 0)) == 0
    mixed = data.epoch_indices("train", 0.3, 1)
    assert len(mixed) == 20 and inconsistent(mixed) == 6
    assert np.array_equal(mixed, data.epoch_indices("train", 0.3, 1))
    cyc = data.epoch_indices("train", data.cycle_fraction(), 0)
    from goinav_data.sampler import CycleSampler

    assert np.array_equal(cyc, CycleSampler(ds, seed=cfg.train.seed, num_samples=20).epoch_indices(0))
    phase = {"variational_fraction": 0.3, "rank": 1, "world_size": 2}
    r1 = list(data.train_batches(phase, 1))
    assert sum(len(b["actions"]) for b in r1) == 10 and all(len(b["actions"]) == 4 for b in r1[:-1])


def test_stage0_reads_a_fixed_subset_of_the_stored_queries(tiny_dataset, tiny_feature_cache):  # noqa: F811
    """geometry.pretrain_clouds (the cpu preset's cheaper stage 0): that many distinct stored queries,
    a subset of all of them drawn once, the same in every epoch and every process."""
    from geomamba.config import preset
    from geomamba.data import TrainData

    def frames(*sets):
        cfg = preset("tiny", ["train.batch_size=2", *sets])
        return TrainData(tiny_dataset, cfg, features=ENCODER, cache_root=tiny_feature_cache).prior_frames()

    every = frames()
    some = frames("geometry.pretrain_clouds=5")
    assert len(every) > 5 and len(some) == 5
    assert {tuple(r) for r in some} <= {tuple(r) for r in every}
    assert np.array_equal(some, frames("geometry.pretrain_clouds=5"))
    assert np.array_equal(frames(f"geometry.pretrain_clouds={len(every) + 3}"), every)
