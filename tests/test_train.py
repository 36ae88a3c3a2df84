"""Two-stage trainer over synthetic batch sources (paper 5.1, A.2.5): outputs, teacher phase, exact resume."""

import json

import numpy as np
import pytest
import torch
from safetensors import safe_open

from geomamba.config import preset
from geomamba.train import load_model, read_checkpoint, train

torch.set_num_threads(1)


def cfg_small(*extra):
    return preset("tiny", ["train.stage1_epochs=2", "train.stage2_epochs=1", *extra])


def source(cfg, n_batches=2, b=4, t=4):
    """Deterministic synthetic clips per (phase, epoch); half the clips flagged aligned."""

    def batches(phase, epoch):
        rng = np.random.default_rng([epoch, len(phase["name"]), int(phase["variational_fraction"] * 100)])
        for _ in range(n_batches):
            acts = rng.uniform(-0.3, 0.3, (b, t - 1, 2)).astype(np.float32)
            tok = rng.standard_normal((b, 1, 256, 384)).astype(np.float32)
            frames = [tok]
            for k in range(t - 1):
                frames.append(frames[-1] * 0.9 + np.repeat(acts[:, k], 192, -1)[:, None, None, :])
            pts = rng.standard_normal((b, t, cfg.geometry.points, 5)).astype(np.float32)
            pts[..., 3:] = pts[..., 3:] > 0
            yield {
                "tokens": torch.from_numpy(np.concatenate(frames, 1)),
                "prior": torch.from_numpy(pts),
                "actions": torch.from_numpy(acts),
                "aligned": torch.from_numpy(rng.random(b) < 0.5),
            }

    return batches


def points(cfg):
    def batches(epoch):
        rng = np.random.default_rng([99, epoch])
        for _ in range(2):
            p = rng.standard_normal((4, cfg.geometry.points, 5)).astype(np.float32)
            p[..., 3:] = p[..., 3:] > 0
            yield torch.from_numpy(p)

    return batches


def _final_tensors(out):
    tensors, _ = read_checkpoint(out / "checkpoints" / "variational_last.safetensors")
    return {k: v for k, v in tensors.items() if k.startswith("model.")}


def _metric_lines(out):
    return [json.loads(ln) for ln in (out / "metrics.jsonl").read_text().splitlines()]


def test_two_stage_run_outputs(tmp_path):
    cfg = cfg_small()
    src = source(cfg)
    summary = train(
        cfg,
        tmp_path,
        src,
        val_batches=src,
        point_batches=points(cfg),
        run_info={"dataset_sha256": "abc"},
        log=lambda s: None,
    )
    assert [p["name"] for p in summary["phases"]] == ["aligned", "variational"]
    assert summary["steps"] == 2 * 2 + 2 * 1
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["run_info"]["dataset_sha256"] == "abc" and saved["config"]["name"] == "tiny"
    # bit-exactness depends on the thread count, so the run says which it had
    assert saved["run_info"]["torch_threads"] == torch.get_num_threads()
    for name in ("aligned_best", "aligned_last", "variational_best", "variational_last"):
        assert (tmp_path / "checkpoints" / f"{name}.safetensors").is_file()
    assert (tmp_path / "loss_curve.png").stat().st_size > 0
    rows = _metric_lines(tmp_path)
    stage2 = [r for r in rows if r["stage"] == "variational" and r.get("split") != "val"]
    stage1 = [r for r in rows if r["stage"] == "aligned" and r.get("split") != "val"]
    assert stage2 and all("teacher" in r and r["lr"] == 3e-5 for r in stage2)
    assert stage1 and all("teacher" not in r and r["lr"] == 3e-4 for r in stage1)
    assert any(r["stage"] == "geometry" for r in rows)
    # stage 0 checks once per epoch whether its decoder reads the latent (pointenc.latent_probe)
    probes = [r for r in rows if r.get("split") == "probe"]
    assert [r["epoch"] for r in probes] == list(range(cfg.geometry.pretrain_epochs))
    assert all(np.isfinite(r["latent_use"]) and r["zg_spread"] >= 0 for r in probes)
    # The frozen encoder of the run is the stage-0 one.
    model = load_model(tmp_path / "checkpoints" / "variational_last.safetensors")
    with safe_open(str(tmp_path / "geometry_encoder.safetensors"), framework="pt") as f:
        for k in f.keys():
            assert torch.equal(model.geometry.state_dict()[k], f.get_tensor(k))


@pytest.mark.parametrize("stop", [3, 4])  # inside epoch 1 of stage 1; exactly at the stage boundary
def test_resume_continues_exactly(tmp_path, stop):
    cfg = cfg_small()
    src = source(cfg)
    full = tmp_path / "full"
    train(cfg, full, src, val_batches=src, log=lambda s: None)
    part = tmp_path / "part"
    s1 = train(cfg, part, src, val_batches=src, stop_after_steps=stop, log=lambda s: None)
    assert s1["stopped"] and s1["steps"] == stop
    with pytest.raises(FileExistsError):
        train(cfg, part, src, log=lambda s: None)
    with pytest.raises(ValueError, match="different config"):
        train(cfg_small("train.stage2_lr=1e-4"), part, src, resume=True, log=lambda s: None)
    s2 = train(cfg, part, src, val_batches=src, resume=True, log=lambda s: None)
    assert s2["steps"] == 6 and not s2["stopped"]
    a, b = _final_tensors(full), _final_tensors(part)
    assert a.keys() == b.keys()
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert _metric_lines(full) == _metric_lines(part)


def test_ablation_curricula_phases(tmp_path):
    cfg = preset("tiny", ["train.curriculum=ladder"])
    summary = train(cfg, tmp_path, source(cfg, n_batches=1), log=lambda s: None)
    assert [p["name"] for p in summary["phases"]] == ["ladder0", "ladder1"]
    rows = _metric_lines(tmp_path)
    assert not any("teacher" in r for r in rows)  # the from-scratch ladder has no teacher (A.10)


def test_dino_wm_trains_through_the_same_loop(tmp_path):
    cfg = preset("tiny", ablation="dino_wm")
    summary = train(cfg, tmp_path, source(cfg, n_batches=1), log=lambda s: None)
    assert summary["steps"] == 2
    model = load_model(tmp_path / "checkpoints" / "variational_last.safetensors")
    assert type(model).__name__ == "DinoWM"


DDP_SCRIPT = """
import hashlib, sys
import torch, torch.distributed as dist
sys.path.insert(0, {tests!r})
from test_train import cfg_small, source
from geomamba.train import train
torch.set_num_threads(1)
dist.init_process_group("gloo")
rank = dist.get_rank()
cfg = cfg_small("train.stage1_epochs=1")
base = source(cfg)
def shard(phase, epoch):
    # each process sees its own clips: different data, so only gradient averaging keeps them equal
    return base(dict(phase, name=phase["name"] + "x" * phase["rank"]), epoch)
from geomamba.baselines import build_model
import geomamba.train as T
seen = []
orig = T.build_model
def spy(cfg, vision=None):
    m = orig(cfg, vision)
    seen.append(m)
    return m
T.build_model = spy
train(cfg, {out!r}, shard, log=lambda s: None)
h = hashlib.sha256()
for k, v in sorted(seen[0].state_dict().items()):
    h.update(k.encode()); h.update(v.detach().contiguous().numpy().tobytes())
open({out!r} + f"/rank{{rank}}.sha", "w").write(h.hexdigest())
dist.destroy_process_group()
"""


@pytest.mark.slow
def test_two_cpu_processes_under_torchrun_stay_equal(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "ddp_run.py"
    out = tmp_path / "run"
    out.mkdir()
    script.write_text(DDP_SCRIPT.format(tests=str(Path(__file__).parent), out=str(out)))
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        str(script),
    ]
    res = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        timeout=600,
        env={**__import__("os").environ, "OMP_NUM_THREADS": "1"},
    )
    assert res.returncode == 0, res.stderr[-3000:]
    a, b = (out / "rank0.sha").read_text(), (out / "rank1.sha").read_text()
    assert a == b
    assert (out / "checkpoints" / "variational_last.safetensors").is_file()
    rows = _metric_lines(out)
    assert len([r for r in rows if r.get("split") != "val"]) == 2 * 1 + 2 * 1  # rank 0 alone writes
